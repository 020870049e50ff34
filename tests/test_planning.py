from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th

from sb3_psmpc.control import riccati_residual
from sb3_psmpc.dynamics import ProbabilisticEnsemble
from sb3_psmpc.planning import (
    OPTIMIZERS,
    CEMOptimizer,
    ICEMOptimizer,
    LQRTerminalCost,
    Planner,
    RandomShootingOptimizer,
    TrajectoryEvaluator,
    colored_noise,
    make_optimizer,
    make_terminal_cost,
)

LOW, HIGH = th.tensor([-1.0, -1.0]), th.tensor([1.0, 1.0])


def quadratic_objective(target: th.Tensor):
    def objective(samples: th.Tensor) -> th.Tensor:  # (E, N, H, A) -> (E, N)
        return -((samples - target) ** 2).sum(dim=(-1, -2))

    return objective


@pytest.mark.parametrize(
    "optimizer,tol",
    [
        (CEMOptimizer(population_size=300, num_elites=30, iterations=8), 0.05),
        (ICEMOptimizer(population_size=300, num_elites=30, iterations=8, beta=0.0), 0.05),
        (ICEMOptimizer(population_size=300, num_elites=30, iterations=8, beta=0.0, act_on="elite-mean"), 0.05),
        (RandomShootingOptimizer(population_size=4000), 0.6),
    ],
)
def test_optimizer_finds_quadratic_optimum(optimizer, tol: float) -> None:
    th.manual_seed(0)
    target = th.tensor([[0.3, -0.6], [0.5, 0.0], [-0.2, 0.9]])  # (H=3, A=2), inside the bounds
    init = th.zeros(2, 3, 2)  # two envs solved at once
    result = optimizer.optimize(quadratic_objective(target), init, LOW, HIGH, generator=th.Generator().manual_seed(1))
    assert result.solution.shape == (2, 3, 2)
    assert float((result.solution - target).abs().max()) < tol
    assert bool((result.solution >= LOW).all() and (result.solution <= HIGH).all())


@pytest.mark.parametrize(
    "optimizer",
    [
        CEMOptimizer(population_size=8, num_elites=1, iterations=2),
        ICEMOptimizer(8, 1, 2, beta=0.0),
        RandomShootingOptimizer(8),
    ],
)
def test_a_proposal_competes_with_the_samples(optimizer) -> None:
    """A fixed proposal that is the optimum wins the elites of a search far too small to find it alone."""
    target = th.tensor([[0.3, -0.6], [0.5, 0.0], [-0.2, 0.9]])
    objective, init = quadratic_objective(target), th.zeros(2, 3, 2)
    alone = optimizer.optimize(objective, init, LOW, HIGH, generator=th.Generator().manual_seed(1))
    assert float((alone.solution - target).abs().max()) > 0.2  # 8 candidates do not find it
    proposals = th.stack([target, target + 2.0])[None].expand(2, -1, -1, -1)  # the second leaves the bounds: clipped
    helped = optimizer.optimize(objective, init, LOW, HIGH, generator=th.Generator().manual_seed(1), proposals=proposals)
    th.testing.assert_close(helped.solution, target.expand(2, -1, -1))


def test_icem_acting_on_the_elite_mean_is_steadier_under_a_noisy_objective() -> None:
    """With scores as noisy as a learned model's, the best-scored sequence is a lucky draw, not the best one; the
    elites' mean averages the noise out (why ``act_on="elite-mean"`` exists: docs/paper.md, HalfCheetah)."""
    target = th.tensor([[0.3, -0.6], [0.5, 0.0], [-0.2, 0.9]])
    clean = quadratic_objective(target)
    noise_gen = th.Generator().manual_seed(7)

    def noisy(samples: th.Tensor) -> th.Tensor:
        return clean(samples) + 0.5 * th.randn(samples.shape[:2], generator=noise_gen)

    errors = {}
    for act_on in ("best", "elite-mean"):
        optimizer = ICEMOptimizer(200, 20, 3, beta=0.0, act_on=act_on)
        result = optimizer.optimize(noisy, th.zeros(64, 3, 2), LOW, HIGH, generator=th.Generator().manual_seed(1))
        errors[act_on] = float(-clean(result.solution).mean())  # true cost, averaged over 64 problems
    assert errors["elite-mean"] < 0.5 * errors["best"], errors


def test_icem_refuses_an_unknown_act_on_and_settings_that_change_its_state_shape() -> None:
    with pytest.raises(ValueError, match="act_on"):
        ICEMOptimizer(10, 2, 2, act_on="median")
    with pytest.raises(ValueError, match=r"keep_elites_fraction must be in \[0, 1\], got 1.5"):
        ICEMOptimizer(10, 2, 2, keep_elites_fraction=1.5)  # 3 kept of 2 elites
    with pytest.raises(ValueError, match="iterations must be >= 1, got 0"):
        ICEMOptimizer(10, 2, 0)


@pytest.mark.parametrize(
    "optimizer",
    [CEMOptimizer(300, 30, 3), ICEMOptimizer(300, 30, 3, beta=0.0, act_on="elite-mean"), RandomShootingOptimizer(300)],
)
def test_a_candidate_scored_nan_is_never_chosen(optimizer) -> None:
    """``topk``/``argmax`` rank NaN above every number: an objective that is NaN where the first action is negative
    drew the plan below 0 (CEM -0.41, iCEM -0.38) instead of to its optimum at 0.5."""
    target = th.full((3, 2), 0.5)

    def objective(samples: th.Tensor) -> th.Tensor:
        values = quadratic_objective(target)(samples)
        return values.masked_fill(samples[..., 0, 0] < 0, float("nan"))

    result = optimizer.optimize(objective, th.zeros(2, 3, 2), LOW, HIGH, generator=th.Generator().manual_seed(1))
    assert bool((result.solution[..., 0, 0] >= 0).all()), result.solution[..., 0, 0]


def test_optimizers_refuse_settings_that_plan_nan_or_nothing() -> None:
    with pytest.raises(ValueError, match=r"alpha .* must be in \[0, 1\), got -0.5"):
        CEMOptimizer(10, 2, 2, alpha=-0.5)  # a negative variance: NaN actions
    with pytest.raises(ValueError, match=r"alpha .* must be in \[0, 1\), got 1.0"):
        ICEMOptimizer(10, 2, 2, alpha=1.0)
    with pytest.raises(ValueError, match="iterations must be >= 1, got 0"):
        CEMOptimizer(10, 2, 0)  # returned the initial mean, unsearched
    with pytest.raises(ValueError, match="population_decay must be > 0, got 0"):
        ICEMOptimizer(10, 2, 2, population_decay=0)
    with pytest.raises(ValueError, match="init_std must be > 0"):
        ICEMOptimizer(10, 2, 2, init_std=0.0)
    with pytest.raises(ValueError, match="population_size must be >= 1"):
        RandomShootingOptimizer(0)
    with pytest.raises(TypeError, match=r"optimizer='random' takes no optimizer_kwargs, got \['beta'\]"):
        make_optimizer("random", 10, 2, 2, beta=2.5)  # an iCEM option left over was dropped silently
    for name in OPTIMIZERS:
        assert make_optimizer(name, 10, 2, 2).population_size == 10


def test_cem_respects_bounds_when_optimum_is_outside() -> None:
    target = th.full((4, 2), 3.0)
    g = th.Generator().manual_seed(0)
    clipped = CEMOptimizer(200, 20, 10).optimize(quadratic_objective(target), th.zeros(1, 4, 2), LOW, HIGH, generator=g)
    shrunk = CEMOptimizer(200, 20, 10, bound_handling="shrink").optimize(
        quadratic_objective(target), th.zeros(1, 4, 2), LOW, HIGH, generator=g
    )
    for result in (clipped, shrunk):
        assert bool((result.solution <= HIGH + 1e-6).all())
    assert float(clipped.solution.mean()) > 0.95  # at the upper bound
    assert float(shrunk.solution.mean()) < float(clipped.solution.mean())  # PETS' rule creeps towards it


def test_colored_noise_is_time_correlated() -> None:
    g = th.Generator().manual_seed(0)
    white = colored_noise(0.0, (200, 1), 32, g)
    red = colored_noise(2.5, (200, 1), 32, g)
    assert white.shape == red.shape == (200, 32, 1)

    def lag1(x: th.Tensor) -> float:
        return float((x[:, 1:] * x[:, :-1]).mean() / (x * x).mean())

    assert abs(lag1(white)) < 0.15
    assert lag1(red) > 0.7


@pytest.mark.parametrize("beta", [0.0, 2.5])
@pytest.mark.parametrize("horizon", [2, 3, 15])
def test_colored_noise_has_standard_normal_marginals_at_any_horizon(beta: float, horizon: int) -> None:
    """Each step's noise is N(0, 1). Dividing each sample by its own std over a few steps (the old code) gave white
    noise over 3 steps a std of 1.5 and 2.3% of values beyond 3 sigma (Gaussian: 0.27%); over 2 steps, worse."""
    noise = colored_noise(beta, (40000, 2), horizon, th.Generator().manual_seed(0))
    per_step_std = noise.std(dim=(0, 2))
    assert float((per_step_std - 1.0).abs().max()) < 0.03
    assert float(noise.mean().abs()) < 0.02
    assert float((noise.abs() > 3.0).float().mean()) < 0.0045


@pytest.mark.parametrize("horizon", [3, 4, 30])
def test_white_colored_noise_is_uncorrelated_across_steps_and_red_noise_keeps_its_dc_power(horizon: int) -> None:
    """irfft drops the imaginary part of the DC (and an even horizon's Nyquist) term: without making up its power,
    beta=0 was anti-correlated across steps (-0.33 between steps 0 and 2 at horizon 4) and a sequence's mean had
    half a white sequence's variance, so iCEM under-explored constant action offsets."""
    n = 40000
    white = colored_noise(0.0, (n, 1), horizon, th.Generator().manual_seed(0))[..., 0]
    corr = th.corrcoef(white.T)
    off_diagonal = corr - th.diag(th.diagonal(corr))
    assert float(off_diagonal.abs().max()) < 0.03
    assert abs(float(white.mean(dim=1).var()) * horizon - 1.0) < 0.05
    # beta=2.5: the DC term's share of the variance is its 1/f^beta weight's, 2 s0^2 / sum(weights * s^2).
    red = colored_noise(2.5, (n, 1), horizon, th.Generator().manual_seed(1))[..., 0]
    freqs = th.fft.rfftfreq(horizon, dtype=th.float64)
    freqs[0] = 1.0 / horizon
    power = freqs**-2.5
    weight = th.full_like(power, 4.0)
    weight[0] = 2.0
    if horizon % 2 == 0:
        weight[-1] = 2.0
    dc_share = float(2.0 * power[0] / (weight * power).sum())
    assert abs(float(red.mean(dim=1).var()) - dc_share) < 0.05 * dc_share


def test_icem_searches_at_horizon_one() -> None:
    """One time step has no spectrum: the noise is white there, never NaN (which scored every sample -1e10)."""
    noise = colored_noise(2.5, (50, 2), 1, th.Generator().manual_seed(0))
    assert noise.shape == (50, 1, 2) and bool(noise.isfinite().all())
    target = th.tensor([[0.4, -0.7]])
    result = ICEMOptimizer(100, 10, 4).optimize(
        quadratic_objective(target), th.zeros(1, 1, 2), LOW, HIGH, generator=th.Generator().manual_seed(1)
    )
    assert float((result.solution - target).abs().max()) < 0.1
    assert bool(result.next_mean.isfinite().all())


def constant_ensemble(members: int = 2, step: float = 1.0) -> ProbabilisticEnsemble:
    """Every member predicts delta = (step, 0) with (almost) no noise, whatever the input."""
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=members, hidden_sizes=(4,))
    with th.no_grad():
        for w in ens.weights:
            w.zero_()
        for b in ens.biases:
            b.zero_()
        ens.biases[-1][:, :, 0] = step
        ens.biases[-1][:, :, 2:] = -30.0  # log-variance: pinned at its lower soft bound
    return ens


def test_no_reward_after_predicted_termination() -> None:
    ens = constant_ensemble()
    ones = lambda o, a, n: th.ones(o.shape[0])  # noqa: E731
    terminal = lambda o, a, n: n[:, 0] > 2.5  # noqa: E731
    ev = TrajectoryEvaluator(ens, ones, terminal, num_particles=2, propagation="tsinf")
    returns = ev.evaluate(th.zeros(1, 2), th.zeros(1, 3, 10, 1))
    # x: 0 -> 1 -> 2 -> 3 (terminal, its reward counts) and nothing after.
    th.testing.assert_close(returns, th.full((1, 3), 3.0))
    ev_free = TrajectoryEvaluator(ens, ones, None, num_particles=2, propagation="tsinf")
    th.testing.assert_close(ev_free.evaluate(th.zeros(1, 2), th.zeros(1, 3, 10, 1)), th.full((1, 3), 10.0))


def test_terminal_cost_is_charged_once_for_the_state_a_particle_ends_in() -> None:
    ens = constant_ensemble()
    ones = lambda o, a, n: th.ones(o.shape[0])  # noqa: E731
    terminal = lambda o, a, n: n[:, 0] > 2.5  # noqa: E731
    cost = lambda o: 10.0 * o[:, 0].round()  # noqa: E731  (rounded: the model's tiny noise is not the point)
    # x: 0 -> 1 -> 2 -> 3, where the particle ends: 3 rewards, and the cost of x = 3 once (none for later states).
    ended = TrajectoryEvaluator(ens, ones, terminal, num_particles=2, propagation="tsinf", terminal_cost=cost)
    th.testing.assert_close(ended.evaluate(th.zeros(1, 2), th.zeros(1, 3, 10, 1)), th.full((1, 3), 3.0 - 30.0))
    # Alive through a horizon of 2: 2 rewards and the cost of the last state, x = 2.
    th.testing.assert_close(ended.evaluate(th.zeros(1, 2), th.zeros(1, 3, 2, 1)), th.full((1, 3), 2.0 - 20.0))
    free = TrajectoryEvaluator(ens, ones, None, num_particles=2, propagation="tsinf", terminal_cost=cost)
    th.testing.assert_close(free.evaluate(th.zeros(1, 2), th.zeros(1, 3, 4, 1)), th.full((1, 3), 4.0 - 40.0))
    bad = TrajectoryEvaluator(ens, ones, None, num_particles=2, terminal_cost=lambda o: o)
    with pytest.raises(ValueError, match=r"terminal_cost must return a tensor of shape \(batch,\)"):
        bad.evaluate(th.zeros(1, 2), th.zeros(1, 3, 2, 1))


def test_lqr_terminal_cost_is_the_riccati_solution_of_the_models_linearisation() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(16,))
    with th.no_grad():
        ens.weights[-1][..., :2] *= 0.05  # a gently moving model, so that its linearisation is stabilisable
    cost = LQRTerminalCost(2, 1, state_cost=(1.0, 0.5), action_cost=0.1, weight=0.3, set_point_obs=(0.2, -0.1))
    a, b = cost.linearise(ens)
    # Against central differences of the members' mean predicted next state.
    point, eps, no_action = th.tensor([[0.2, -0.1]], dtype=th.float64), 1e-4, th.zeros(1, 1, dtype=th.float64)

    def next_state(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return obs[0] + ens.double().predict(obs, action)[0][:, 0, :2].mean(0)

    for j in range(2):
        step = th.zeros(1, 2, dtype=th.float64)
        step[0, j] = eps
        column = (next_state(point + step, no_action) - next_state(point - step, no_action)) / (2 * eps)
        assert abs(column.numpy() - a[:, j]).max() < 1e-4
    ens.float()
    assert cost.fit(ens) and bool(cost.solved)
    p = cost.cost_matrix.double().numpy() / 0.3
    assert riccati_residual(a, b, th.diag(th.tensor([1.0, 0.5])).numpy(), [[0.1]], p) < 1e-5
    # The cost is d^T (0.3 P) d of the deviation from the set point.
    obs = th.tensor([[0.2, -0.1], [1.2, 0.4]])
    d = obs - th.tensor([0.2, -0.1])
    th.testing.assert_close(cost(obs), ((d @ cost.cost_matrix) * d).sum(-1))
    assert cost(obs)[0] == 0.0


def test_lqr_terminal_cost_without_a_riccati_solution_warns_and_charges_the_state_cost() -> None:
    cost = LQRTerminalCost(2, 1, state_cost=(1.0, 2.0), action_cost=0.1, weight=0.5)
    # A constant model: A = I and B = 0, not stabilisable.
    with pytest.warns(UserWarning, match="no LQR solution"):
        assert not cost.fit(constant_ensemble())
    th.testing.assert_close(cost.cost_matrix, th.diag(th.tensor([0.5, 1.0])))
    with pytest.raises(ValueError, match="Unknown terminal_cost name 'nope'"):
        make_terminal_cost("nope", 2, 1)
    with pytest.raises(ValueError, match="state_cost of 2 weights"):
        make_terminal_cost(dict(state_cost=(1.0,), action_cost=0.1), 2, 1)


def test_propagation_modes_agree_when_members_agree() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(16,))
    with th.no_grad():
        for params in (ens.weights, ens.biases):
            for p in params:
                p[1:] = p[0]  # identical members
        ens.min_logvar.fill_(-40.0)
        ens.biases[-1][:, :, 2:] = -40.0  # no aleatoric noise to speak of
    reward = lambda o, a, n: -(n**2).sum(-1)  # noqa: E731
    obs, acts = th.randn(2, 2), th.rand(2, 5, 4, 1) * 2 - 1
    results = {}
    for mode in ("ts1", "tsinf", "expectation"):
        ev = TrajectoryEvaluator(ens, reward, None, num_particles=6, propagation=mode)
        results[mode] = ev.evaluate(obs, acts, generator=th.Generator().manual_seed(0))
        assert results[mode].shape == (2, 5)
    results["fixed"] = TrajectoryEvaluator(ens, reward, None, num_particles=6).evaluate(obs, acts, th.tensor([0, 2]))
    for mode in ("ts1", "expectation", "fixed"):
        th.testing.assert_close(results[mode], results["tsinf"], rtol=1e-4, atol=1e-4)


def test_fixed_member_is_that_member_alone() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(16,))
    single = copy.deepcopy(ens)
    single.ensemble_size = 1
    with th.no_grad():
        for name, p in list(single.named_parameters()):
            if name.startswith(("weights", "biases")):
                p.data = p.data[1:2].clone()
    reward = lambda o, a, n: -(n**2).sum(-1)  # noqa: E731
    obs, acts = th.randn(1, 2), th.rand(1, 7, 4, 1)
    got = TrajectoryEvaluator(ens, reward, None, 6).evaluate(obs, acts, th.tensor([1]), th.Generator().manual_seed(3))
    ref = TrajectoryEvaluator(single, reward, None, 6, "tsinf").evaluate(obs, acts, None, th.Generator().manual_seed(3))
    th.testing.assert_close(got, ref)


def test_wrong_reward_shape_is_named() -> None:
    ens = constant_ensemble()
    bad = lambda o, a, n: th.ones(o.shape[0], 1)  # noqa: E731
    ev = TrajectoryEvaluator(ens, bad, None, 2)
    with pytest.raises(ValueError, match=r"shape \(batch,\)"):
        ev.evaluate(th.zeros(1, 2), th.zeros(1, 3, 2, 1))


def test_particles_must_split_over_members() -> None:
    with pytest.raises(ValueError, match="multiple of ensemble_size"):
        TrajectoryEvaluator(constant_ensemble(3), lambda o, a, n: o[:, 0], None, 4, "tsinf")
    for count in (0, -3, 1.5):  # 0 and -3 pass the multiple test: 0 divided by zero at plan time, -3 planned with 3
        with pytest.raises(ValueError, match=f"num_particles must be an int >= 1, got {count}"):
            TrajectoryEvaluator(constant_ensemble(3), lambda o, a, n: o[:, 0], None, count, "tsinf")  # type: ignore[arg-type]
    numpy_count = TrajectoryEvaluator(constant_ensemble(3), lambda o, a, n: o[:, 0], None, np.int64(6), "tsinf")  # type: ignore[arg-type]
    assert numpy_count.num_particles == 6 and type(numpy_count.num_particles) is int  # as PSMPC's counts take them


@pytest.mark.parametrize("n_envs", [1, 3])
def test_planner_batches_envs(n_envs: int) -> None:
    ens = constant_ensemble()
    # Reward favours action +1 on env 0 and -1 elsewhere: every env must get its own plan from one call.
    sign = th.tensor([1.0] + [-1.0] * (n_envs - 1))

    def reward(o: th.Tensor, a: th.Tensor, n: th.Tensor) -> th.Tensor:
        rows_per_env = o.shape[0] // n_envs
        return a[:, 0] * sign.repeat_interleave(rows_per_env)

    planner = Planner(
        TrajectoryEvaluator(ens, reward, None, 2), CEMOptimizer(64, 8, 4), th.tensor([-1.0]), th.tensor([1.0]), 3
    )
    result = planner.plan(th.zeros(n_envs, 2), planner.initial_mean(n_envs), members=th.zeros(n_envs, dtype=th.long))
    assert result.solution.shape == (n_envs, 3, 1)
    first = result.solution[:, 0, 0]
    assert float(first[0]) > 0.5
    if n_envs > 1:
        assert bool((first[1:] < -0.5).all())
    shifted = planner.shift(result.next_mean)
    th.testing.assert_close(shifted[:, :-1], result.next_mean[:, 1:])
    th.testing.assert_close(shifted[:, -1], th.zeros(n_envs, 1))


def test_frozen_dims_are_not_predicted() -> None:
    ens = constant_ensemble()  # predicts delta = (1, 0) everywhere
    x0 = lambda o, a, n: n[:, 0]  # noqa: E731
    moving = TrajectoryEvaluator(ens, x0, None, 2).evaluate(th.zeros(1, 2), th.zeros(1, 2, 3, 1))
    frozen = TrajectoryEvaluator(ens, x0, None, 2, frozen_dims=[0]).evaluate(th.zeros(1, 2), th.zeros(1, 2, 3, 1))
    th.testing.assert_close(moving, th.full((1, 2), 1.0 + 2.0 + 3.0), atol=0.1, rtol=0)  # up to aleatoric noise
    th.testing.assert_close(frozen, th.zeros(1, 2))


@pytest.mark.parametrize("members", [None, th.tensor([1, 0])])
def test_weights_prepared_once_per_plan_give_the_same_returns(members: th.Tensor | None) -> None:
    """Planner.plan folds the weights once for all its iterations; that must not change any return."""
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(8,))
    reward = lambda o, a, n: -(n**2).sum(-1)  # noqa: E731
    obs = th.randn(2, 2)
    ev = TrajectoryEvaluator(ens, reward, None, num_particles=2, propagation="tsinf")
    prepared = ev.prepare_weights(members, obs.device)
    for _ in range(3):  # several calls on one prepared set, as CEM's iterations make
        acts = th.rand(2, 5, 3, 1)
        fresh = ev.evaluate(obs, acts, members, th.Generator().manual_seed(1))
        reused = ev.evaluate(obs, acts, members, th.Generator().manual_seed(1), prepared)
        th.testing.assert_close(reused, fresh, rtol=0, atol=0)


def test_risk_aversion_scores_mean_minus_std_of_the_members_returns() -> None:
    """With a deterministic model and one particle per member under tsinf, each particle's return is its member's:
    the pessimistic score is their mean minus kappa times their std, and kappa 0 is the plain mean (Eq. 6)."""
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(8,))
    ens.learns_variance.fill_(False)  # an MSE fit: no sampled noise, so each member's path is fixed
    reward = lambda o, a, n: n[:, 0] - 0.1 * a[:, 0] ** 2  # noqa: E731
    obs = th.tensor([[0.2, -0.4], [-1.0, 0.7]])  # two envs: a candidate's particles must not mix across them
    acts = th.rand(2, 16, 4, 1, generator=th.Generator().manual_seed(1)) * 2 - 1
    single = TrajectoryEvaluator(ens, reward, None, 3, "tsinf")
    per_member = th.stack([single.evaluate(obs, acts, th.tensor([m, m])) for m in range(3)])  # (M, E, N)
    assert float(per_member.std(dim=0).min()) > 1e-3  # the members disagree: the test can tell the scores apart
    for kappa in (0.0, 1.5):
        scored = TrajectoryEvaluator(ens, reward, None, 3, "tsinf", risk_aversion=kappa).evaluate(obs, acts)
        expected = per_member.mean(dim=0) - kappa * per_member.std(dim=0, unbiased=False)
        th.testing.assert_close(scored, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kappa,propagation", [(-0.5, "tsinf"), (float("nan"), "tsinf"), (1.0, "expectation")])
def test_risk_aversion_refuses_negative_nan_or_a_single_path(kappa: float, propagation: str) -> None:
    with pytest.raises(ValueError, match="risk_aversion"):
        TrajectoryEvaluator(constant_ensemble(), lambda o, a, n: o[:, 0], None, 2, propagation, risk_aversion=kappa)


@pytest.mark.parametrize(
    "ensemble_size, num_particles, propagation, members",
    [(3, 1, "expectation", th.tensor([1])), (3, 1, "expectation", None), (1, 1, "tsinf", None)],
    ids=["fixed-member-one-particle", "expectation", "one-member-one-particle"],
)
def test_evaluating_one_row_per_group_leaves_the_callers_observation_as_it_was(
    ensemble_size: int, num_particles: int, propagation: str, members: th.Tensor | None
) -> None:
    # One candidate with one particle per group: the expanded start state is a view of obs itself, which the
    # rollout's in-place state buffers used to overwrite with predicted states (and so the next call planned from
    # there: the same seed gave another return).
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=ensemble_size, hidden_sizes=(8,))
    evaluator = TrajectoryEvaluator(ens, lambda o, a, n: -(n**2).sum(-1), None, num_particles, propagation)
    obs = th.tensor([[0.5, -0.25]])
    sequences = th.zeros(1, 1, 3, 1)
    with th.inference_mode():
        first = evaluator.evaluate(obs, sequences, members, th.Generator().manual_seed(0))
        second = evaluator.evaluate(obs, sequences, members, th.Generator().manual_seed(0))
    assert obs.tolist() == [[0.5, -0.25]]
    assert th.equal(first, second)
