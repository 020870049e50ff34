from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_psmpc.dynamics import ProbabilisticEnsemble


def linear_data(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    delta = np.stack([0.1 * obs[:, 1], -0.2 * obs[:, 0] + 0.5 * act[:, 0]], axis=1)
    next_obs = obs + delta + noise * rng.standard_normal((n, 2)).astype(np.float32)
    return obs, act, next_obs.astype(np.float32)


def test_batched_forward_equals_each_member_alone() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=4, hidden_sizes=(16, 16))
    x = th.randn(4, 7, 5)
    mean, logvar = ens(x)
    for m in range(4):
        h = x[m]
        for i in range(3):
            h = h @ ens.weights[i][m] + ens.biases[i][m]
            if i < 2:
                h = th.nn.functional.silu(h)
        mu, raw = h.split(3, dim=-1)
        th.testing.assert_close(mean[m], mu)
        th.testing.assert_close(logvar[m], ens._bound_logvar(raw, ens.max_logvar[0], ens.min_logvar[0]))
    assert bool((logvar <= ens.max_logvar).all()) and bool((logvar >= ens.min_logvar).all())


def test_folded_normalizer_is_exact() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=3, hidden_sizes=(16,))
    obs, act = np.random.default_rng(0).normal(5.0, 3.0, size=(100, 3)), np.random.default_rng(1).normal(size=(100, 2))
    ens.fit_normalizer(obs, act)
    o, a = th.as_tensor(obs[:10], dtype=th.float32), th.as_tensor(act[:10], dtype=th.float32)
    ref_mean, ref_logvar = ens.predict(o, a)
    pw = ens.planning_weights(th.arange(3))
    mean, logvar = ens.rollout_step(pw, th.cat([o, a], -1).unsqueeze(0).expand(3, -1, -1).contiguous())
    th.testing.assert_close(mean, ref_mean, rtol=1e-4, atol=1e-5)
    th.testing.assert_close(logvar, ref_logvar, rtol=1e-4, atol=1e-5)
    # One selected member through the single-matrix path gives that member's rows.
    pw1 = ens.planning_weights(th.tensor([2]))
    mean1, _ = ens.rollout_step(pw1, th.cat([o, a], -1).unsqueeze(0))
    th.testing.assert_close(mean1[0], ref_mean[2], rtol=1e-4, atol=1e-5)


def test_rollout_mean_std_is_the_bounded_logvar_in_closed_form() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=3, hidden_sizes=(16,), learn_reward=True)
    with th.no_grad():  # bounds close together and raw log-variances on both sides of them: both softplus matter
        ens.max_logvar.fill_(0.3)
        ens.min_logvar.fill_(-1.0)
        ens.biases[-1][..., ens.out_dim :] += th.linspace(-4.0, 4.0, ens.out_dim)
    rows = th.randn(3, 50, 5) * 3
    for dtype, tol in ((th.float32, 1e-5), (th.bfloat16, 1e-5)):
        pw = ens.planning_weights(th.arange(3), dtype)
        ref_mean, ref_logvar = ens.rollout_step(pw, rows)
        mean, std = ens.rollout_mean_std(pw, rows)
        assert std.dtype == mean.dtype == th.float32
        th.testing.assert_close(mean, ref_mean, rtol=tol, atol=tol)
        th.testing.assert_close(std, ref_logvar.mul(0.5).exp(), rtol=tol, atol=tol)
        assert float(ref_logvar.max()) > 0.0 and float(ref_logvar.min()) < -0.9  # near both bounds
        # The results live in buffers: the next call on the same shape overwrites them, not a new tensor.
        mean2, std2 = ens.rollout_mean_std(pw, rows * 0.5)
        assert mean2.data_ptr() == mean.data_ptr() and std2.data_ptr() == std.data_ptr()


def test_bf16_planning_standardises_inputs_before_rounding_them() -> None:
    """An input far from 0 with a small spread (5 +- 0.01): rounded raw to bf16 (spacing 0.03 at 5), its spread is
    gone; standardised in fp32 first, bf16 predicts it to bf16's usual relative precision."""
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(32, 32))
    rng = np.random.default_rng(0)
    obs, act = rng.normal(5.0, 0.01, size=(500, 2)), rng.normal(size=(500, 1))
    ens.fit_normalizer(obs, act)
    inputs = th.as_tensor(np.concatenate([obs, act], axis=1), dtype=th.float32)[None].expand(2, -1, -1)
    mean32, _ = ens.rollout_step(ens.planning_weights(th.arange(2), th.float32), inputs)
    mean16, _ = ens.rollout_step(ens.planning_weights(th.arange(2), th.bfloat16), inputs)
    spread = float(mean32.std(dim=1).mean())
    assert float((mean16 - mean32).pow(2).mean().sqrt()) < 0.05 * spread


def test_bf16_planning_keeps_a_predicted_delta_far_from_0_with_a_small_spread() -> None:
    """The output's analogue: a delta of 5 +- 0.01 that the model predicts well. With the target normaliser folded
    into a bf16 head, the head output raw units in bf16 and every prediction rounded to one value."""
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(1, 1, ensemble_size=2, hidden_sizes=(32, 32))
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(1000, 1)), rng.uniform(-1, 1, size=(1000, 1))
    deltas = 5.0 + 0.01 * act
    ens.fit(obs, act, obs + deltas, np.zeros(1000), epochs=60, batch_size=100, holdout_ratio=0.0, learning_rate=3e-3)
    inputs = th.as_tensor(np.concatenate([obs, act], axis=1), dtype=th.float32)[None].expand(2, -1, -1).contiguous()
    truth = th.as_tensor(deltas, dtype=th.float32)
    for call in ("rollout_step", "rollout_mean_std"):
        mean32, _ = getattr(ens, call)(ens.planning_weights(th.arange(2), th.float32), inputs)
        mean16, std16 = getattr(ens, call)(ens.planning_weights(th.arange(2), th.bfloat16), inputs)
        error32 = float((mean32 - truth).abs().mean())
        assert error32 < 0.2 * float(truth.std())  # the model itself has the spread
        assert float((mean16 - truth).abs().mean()) < 2 * error32 + 0.05 * float(truth.std()), call
    pw32 = ens.planning_weights(th.arange(2), th.float32)
    std32 = ens.rollout_mean_std(pw32, inputs)[1]
    th.testing.assert_close(std16, std32, rtol=3e-2, atol=0.0)


def test_a_refit_on_other_data_starts_from_the_previous_models_predictions() -> None:
    """A refit fits the normalisers on its own data first; the weights were left as they were, so before a single
    step the model predicted something else (here 100x worse), and "kept its previous weights" did not mean it."""
    th.manual_seed(0)
    rng = np.random.default_rng(0)

    def transitions(n: int, low: float, high: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        obs, act = rng.uniform(low, high, size=(n, 2)), rng.uniform(-1, 1, size=(n, 1))
        return obs, act, obs + 0.1 * obs[:, ::-1] + 0.3 * act + 0.5

    ens = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(32, 32))
    wide = transitions(2000, -2.0, 2.0)
    ens.fit(*wide, epochs=30, batch_size=128, holdout_ratio=0.0, rng=np.random.default_rng(0))
    probe = [th.as_tensor(x[:200], dtype=th.float32) for x in transitions(200, -2.0, 2.0)[:2]]
    before, _ = ens.predict(*probe)
    narrow = transitions(60, 0.0, 1.0)  # scales 3.3-4x smaller: re-expressed
    ens.fit(*narrow, epochs=1, learning_rate=0.0, holdout_ratio=0.0, bootstrap=False)  # no step: the normalisers only
    assert not th.allclose(ens.input_std, th.ones_like(ens.input_std))
    after, _ = ens.predict(*probe)
    th.testing.assert_close(after, before, rtol=1e-4, atol=1e-4)
    # A scale that changed 10^4-fold is left in standardised units: re-expressed, its layer-0 weights would grow
    # 10^4-fold and saturate the hidden units.
    resting = transitions(200, 0.0, 1.0)
    resting[0][:, 1] = 0.3 + 1e-4 * rng.normal(size=200)
    ens.fit(*resting, epochs=1, learning_rate=0.0, holdout_ratio=0.0, bootstrap=False)
    largest = float(ens.weights[0].detach().abs().max())
    ens.fit(*transitions(200, -1.0, 1.0), epochs=1, learning_rate=0.0, holdout_ratio=0.0, bootstrap=False)
    assert float(ens.weights[0].detach().abs().max()) < 2 * largest
    # So is a mean that moved by 200 of its old scales: re-expressed, layer 0's biases would grow ~200-fold.
    largest_bias = float(ens.biases[0].detach().abs().max())
    moved = transitions(200, -1.0, 1.0)
    moved[0][:, 0] += 200 * float(ens.input_std[0, 0])
    ens.fit(*moved, epochs=1, learning_rate=0.0, holdout_ratio=0.0, bootstrap=False)
    assert float(ens.biases[0].detach().abs().max()) < 2 * largest_bias + 1.0


def test_folded_target_normalizer_is_exact() -> None:
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=3, hidden_sizes=(16,), learn_reward=True)
    rng = np.random.default_rng(0)
    obs, act = rng.normal(5.0, 3.0, size=(100, 3)), rng.normal(size=(100, 2))
    ens.fit_normalizer(obs, act)
    ens.fit_target_normalizer(rng.normal([0.0, 1.0, -3.0, 7.0], [0.01, 1.0, 20.0, 3.0], size=(100, 4)))
    o, a = th.as_tensor(obs[:10], dtype=th.float32), th.as_tensor(act[:10], dtype=th.float32)
    ref_mean, ref_logvar = ens.predict(o, a)
    net_mean, net_logvar = ens(ens.normalize(o, a).unsqueeze(0).expand(3, -1, -1))
    th.testing.assert_close(ref_mean, net_mean * ens.target_std + ens.target_mean)
    th.testing.assert_close(ref_logvar, net_logvar + 2 * th.log(ens.target_std))
    for dtype, tol in ((th.float32, 1e-4), (th.bfloat16, 3e-2)):
        pw = ens.planning_weights(th.arange(3), dtype)
        mean, logvar = ens.rollout_step(pw, th.cat([o, a], -1).unsqueeze(0).expand(3, -1, -1).contiguous())
        th.testing.assert_close(mean, ref_mean, rtol=tol, atol=tol * ens.target_std.max().item())
        th.testing.assert_close(logvar, ref_logvar, rtol=tol, atol=tol * 10)


def test_state_dict_from_before_the_target_normalizer_loads_unchanged() -> None:
    th.manual_seed(0)
    old = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(8,))
    state = {k: v for k, v in old.state_dict().items() if not k.startswith("target_")}  # an older save
    new = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(8,))
    new.fit_target_normalizer(np.random.default_rng(0).normal(size=(50, 3)) * 5.0)  # not the identity any more
    new.load_state_dict(state)
    x, u = th.randn(4, 3), th.randn(4, 2)
    for a, b in zip(new.predict(x, u), old.predict(x, u)):
        th.testing.assert_close(a, b)
    del state["biases.0"]
    with pytest.raises(RuntimeError, match="biases.0"):
        new.load_state_dict(state)  # any other missing key still fails


def test_fit_learns_every_dim_whatever_its_scale() -> None:
    # Deltas 1000x apart in scale (HalfCheetah: 0.03 for the height, ~10 for joint velocities): a short fit must
    # explain both; with raw targets the log-variance bound capped the large dim and it learned nothing.
    th.manual_seed(0)
    obs, act, next_obs = linear_data(1000, 0.0)
    delta = (next_obs - obs) * np.array([0.01, 10.0], dtype=np.float32)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(64, 64))
    ens.fit(obs, act, obs + delta, epochs=20, batch_size=64, patience=20, rng=np.random.default_rng(0))
    with th.no_grad():
        mean, _ = ens.predict(th.as_tensor(obs), th.as_tensor(act))
    residual = mean.mean(dim=0).numpy() - delta
    r2 = 1.0 - residual.var(axis=0) / delta.var(axis=0)
    assert (r2 > 0.95).all(), r2


@pytest.mark.parametrize("loss_type", ["nll", "mse"])
def test_fit_learns_linear_dynamics_and_noise(loss_type: str) -> None:
    th.manual_seed(0)
    noise = 0.05
    obs, act, next_obs = linear_data(2000, noise)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(64, 64))
    before = ens.fit(obs, act, next_obs, epochs=0, rng=np.random.default_rng(0)).holdout_mse
    report = ens.fit(
        obs, act, next_obs, epochs=60, batch_size=64, loss_type=loss_type, patience=60, rng=np.random.default_rng(0)
    )
    assert report.holdout_mse < 0.2 * before
    # The noise floor is noise^2 = 0.0025; a good fit sits close to it.
    assert report.holdout_mse < 2.5 * noise**2
    assert report.n_holdout == 200 and report.n_train == 1800
    assert bool(ens.fitted)
    if loss_type == "nll":
        # Aleatoric: the predicted std approaches the true noise std (Eq. 4-5 fit the variance).
        assert 0.5 * noise < report.aleatoric_std < 2.0 * noise
    else:
        # Eq. 2 fits no variance: none is reported, and rollouts follow the mean (no untrained noise added).
        assert report.aleatoric_std == 0.0
    assert bool(ens.learns_variance) == (loss_type == "nll")
    from sb3_psmpc.planning import TrajectoryEvaluator

    evaluator = TrajectoryEvaluator(ens, lambda o, a, n: -(n**2).sum(-1), num_particles=3, propagation="tsinf")
    start, plans = th.zeros(1, 2), th.rand(1, 4, 5, 1, generator=th.Generator().manual_seed(0)) * 2 - 1
    with th.inference_mode():
        first, second = (evaluator.evaluate(start, plans, generator=th.Generator().manual_seed(s)) for s in (1, 2))
    assert th.equal(first, second) == (loss_type == "mse")
    reloaded = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(64, 64))
    reloaded.load_state_dict(ens.state_dict())
    assert bool(reloaded.learns_variance) == (loss_type == "nll")


def test_epistemic_uncertainty_grows_away_from_data() -> None:
    th.manual_seed(0)
    obs, act, next_obs = linear_data(500, 0.01)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=5, hidden_sizes=(64, 64))
    ens.fit(obs, act, next_obs, epochs=40, batch_size=64, rng=np.random.default_rng(0))
    with th.no_grad():
        near_epi, _ = ens.uncertainty(th.zeros(50, 2), th.zeros(50, 1))
        far_epi, _ = ens.uncertainty(th.full((50, 2), 8.0), th.full((50, 1), 8.0))
    assert float(far_epi.mean()) > 5 * float(near_epi.mean())


def test_learned_reward_needs_rewards() -> None:
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(8,), learn_reward=True)
    obs, act, next_obs = linear_data(50, 0.0)
    assert ens.out_dim == 3
    with pytest.raises(ValueError, match="learns the reward"):
        ens.fit(obs, act, next_obs)
    report = ens.fit(obs, act, next_obs, rewards=-(obs[:, 0] ** 2), epochs=2)
    assert np.isfinite(report.holdout_mse)


def test_holdout_selection_keeps_the_epoch_best_by_its_own_score() -> None:
    """selection='nll' keeps epochs by holdout NLL, 'mse' by holdout MSE: each wins on its own measure."""
    obs, act, nxt = linear_data(1500, noise=0.05)
    reports = {}
    for selection in ("mse", "nll"):
        th.manual_seed(0)
        ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(32, 32))
        # Same seeds and no early stop: both see the same training run and differ only in the epochs they keep.
        reports[selection] = ens.fit(obs, act, nxt, epochs=30, patience=31, selection=selection, rng=np.random.default_rng(0))
    assert reports["nll"].holdout_nll <= reports["mse"].holdout_nll + 0.02
    assert reports["mse"].holdout_mse <= reports["nll"].holdout_mse * 1.05
    with pytest.raises(ValueError, match="selection"):
        ProbabilisticEnsemble(2, 1).fit(obs, act, nxt, epochs=1, selection="bogus")


def test_raw_targets_leave_the_target_normalizer_at_identity() -> None:
    obs, act, nxt = linear_data(400, noise=0.01)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(16,))
    ens.fit(obs, act, nxt, epochs=2)
    assert not th.allclose(ens.target_std, th.ones_like(ens.target_std))  # standardised by default
    raw = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(16,))
    report = raw.fit(obs, act, nxt, epochs=60, patience=61, standardize_targets=False)
    th.testing.assert_close(raw.target_mean, th.zeros_like(raw.target_mean))
    th.testing.assert_close(raw.target_std, th.ones_like(raw.target_std))
    assert report.holdout_mse < 0.5 * float(((nxt - obs) ** 2).mean())  # and it still learns the deltas


def _transitions(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs, act = rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
    return obs, act, obs + 0.1 * np.tanh(act @ np.ones((2, 3)))


def test_fit_refuses_non_finite_data_and_bad_split_settings() -> None:
    obs, act, next_obs = _transitions(200)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    for name, array in (("obs", obs), ("actions", act), ("next_obs", next_obs)):
        bad = array.copy()
        bad[7, 1] = np.inf if name == "next_obs" else np.nan
        data = {"obs": obs, "actions": act, "next_obs": next_obs, name: bad}
        with pytest.raises(ValueError, match=rf"NaN or inf in {name} at rows \[7\]"):
            ens.fit(data["obs"], data["actions"], data["next_obs"], epochs=1)
    assert not ens.fitted  # a refused fit leaves no NaN weights marked as fitted
    for ratio in (-0.1, 1.0):
        with pytest.raises(ValueError, match="holdout_ratio"):
            ens.fit(obs, act, next_obs, epochs=1, holdout_ratio=ratio)
    with pytest.raises(ValueError, match="patience"):
        ens.fit(obs, act, next_obs, epochs=1, patience=0)
    with pytest.raises(ValueError, match="selection='nll' needs loss_type='nll'"):
        ens.fit(obs, act, next_obs, epochs=1, loss_type="mse", selection="nll")


def test_holdout_keys_fix_the_split_and_rng_alone_fixes_the_fit() -> None:
    """The rows whose key is below holdout_ratio are the holdout, whatever the rng: rows with keys below 0.1 carry
    targets 100 off, so only a holdout of exactly those rows scores an MSE of ~1e4 (a random split of 10%: ~1e3)."""
    obs, act, next_obs = _transitions(400)
    keys = np.random.default_rng(3).random(400)
    corrupt = next_obs.copy()
    corrupt[keys < 0.1] += 100.0
    for seed in (0, 1):
        ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
        report = ens.fit(obs, act, corrupt, epochs=3, rng=np.random.default_rng(seed), holdout_keys=keys)
        assert report.n_holdout == int((keys < 0.1).sum())
        assert report.holdout_mse > 5e3
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    report = ens.fit(obs, act, corrupt, epochs=3, max_holdout=10, holdout_keys=keys)
    assert report.n_holdout == 10 and report.holdout_mse > 5e3  # the cap keeps some of those rows, never others
    # The key rule holds at any n (a first fit under 10 rows trained on rows a later holdout scored), and leaves a
    # row to train on: a ratio near 1 held every row out, and the fit crashed.
    few = np.array([0.05, 0.5, 0.7, 0.2, 0.9])
    report = ens.fit(obs[:5], act[:5], next_obs[:5], epochs=1, holdout_keys=few)
    assert (report.n_holdout, report.n_train) == (1, 4)
    report = ens.fit(obs[:5], act[:5], next_obs[:5], epochs=1, holdout_ratio=0.95, holdout_keys=few)
    assert (report.n_holdout, report.n_train) == (4, 1)
    for bad in (keys[:-1], np.where(keys < 0.5, keys, 1.0)):
        with pytest.raises(ValueError, match="holdout_keys must be 400 numbers in"):
            ens.fit(obs, act, next_obs, epochs=1, holdout_keys=bad)
    # The epochs' minibatch order comes from rng too: torch's global RNG no longer changes the result.
    first = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    second = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    second.load_state_dict(first.state_dict())
    for torch_seed, ens in ((0, first), (1, second)):
        th.manual_seed(torch_seed)
        ens.fit(obs, act, next_obs, epochs=2, rng=np.random.default_rng(5))
    for a, b in zip(first.parameters(), second.parameters()):
        assert th.equal(a, b)


def test_a_refit_that_improves_the_holdout_by_less_than_1_percent_keeps_its_trained_weights() -> None:
    """Patience counts 1% improvements, but the kept epoch is each member's best: a refit whose epochs each improved
    the holdout a little (a converged model given a little new data) kept every member's previous weights."""
    obs, act, next_obs = linear_data(600, 0.05)
    keys = np.random.default_rng(0).random(600)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(32, 32))
    ens.fit(obs, act, next_obs, epochs=3, rng=np.random.default_rng(0), holdout_keys=keys)
    # A tiny rate: every epoch improves the holdout, none by 1%, so patience stops the refit after 5 epochs.
    report = ens.fit(
        obs, act, next_obs, epochs=30, learning_rate=1e-6, patience=5, rng=np.random.default_rng(1), holdout_keys=keys
    )
    assert report.epochs == 5
    assert all(epoch > 0 for epoch in report.best_epoch_per_member), report.best_epoch_per_member
    assert report.members_improved == 3


def test_a_refit_keeps_each_members_best_trained_epoch_even_when_none_beats_its_previous_weights() -> None:
    """Kept whenever no epoch of a refit bettered them, the weights a member came in with froze Pusher-v5's model
    refit after refit (all 5 members in every refit after ~2,900 steps), and by 4,900 steps its holdout MSE was 1.5x
    that of a run whose refits kept their trained epochs (thirty-fifth session)."""
    obs, act, next_obs = linear_data(600, 0.05)
    keys = np.random.default_rng(0).random(600)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden_sizes=(32, 32))
    first = ens.fit(obs, act, next_obs, epochs=30, rng=np.random.default_rng(0), holdout_keys=keys)
    assert first.members_improved == 3  # over random weights
    before = [p.detach().clone() for p in ens.parameters()]
    # A rate far too large: every epoch is worse on the holdout than the weights the refit started from.
    report = ens.fit(
        obs, act, next_obs, epochs=2, learning_rate=0.5, patience=5, rng=np.random.default_rng(1), holdout_keys=keys
    )
    assert report.members_improved == 0 and all(epoch > 0 for epoch in report.best_epoch_per_member)
    assert report.holdout_mse > first.holdout_mse
    assert not all(th.equal(a, b) for a, b in zip(before, ens.parameters()))
    # Without epochs nothing is trained, and nothing changes.
    trained = [p.detach().clone() for p in ens.parameters()]
    none = ens.fit(obs, act, next_obs, epochs=0, rng=np.random.default_rng(2), holdout_keys=keys)
    assert none.members_improved == 0 and none.best_epoch_per_member == [0, 0, 0]
    assert all(th.allclose(a, b) for a, b in zip(trained, ens.parameters()))


def test_fit_refuses_mismatched_shapes_values_beyond_float32_and_bad_rates() -> None:
    obs, act, next_obs = _transitions(200)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,), learn_reward=True)
    rewards = obs[:, 0].copy()
    # Each of these broadcast (or scrambled the rewards) and fitted silently.
    for shapes, match in (
        ((obs, act, next_obs[:1], rewards), r"next_obs of shape \(N, 3\) with N = 200, got \(1, 3\)"),
        ((obs, act, next_obs[0], rewards), r"next_obs of shape \(N, 3\) with N = 200, got \(3,\)"),
        ((obs, act[:, :1], next_obs, rewards), r"actions of shape \(N, 2\)"),
        ((obs, act, next_obs, rewards.reshape(100, 2)), r"rewards of shape \(200,\), got \(100, 2\)"),
    ):
        with pytest.raises(ValueError, match=match):
            ens.fit(*shapes, epochs=1)  # type: ignore[misc]
    huge = obs * 1e39  # finite in float64: the model's float32 copy was inf, then every weight NaN
    with pytest.raises(ValueError, match="obs hold values beyond the model's float32 range"):
        ens.fit(huge, act, huge + 1.0, rewards, epochs=1)
    with pytest.raises(ValueError, match="hidden_sizes must be a list of positive int"):
        ProbabilisticEnsemble(3, 2, hidden_sizes="64")  # type: ignore[arg-type]
    for learning_rate, weight_decay, match in (
        (np.nan, None, "learning_rate"),
        (-0.01, None, "learning_rate"),
        (1e-3, np.inf, "weight_decay"),
    ):
        with pytest.raises(ValueError, match=rf"{match} must be finite and >= 0"):
            optimizer = th.optim.Adam(ens.parameters())  # built valid: Adam checks its settings only then
            ens.fit(obs, act, next_obs, rewards, optimizer, 1, learning_rate=learning_rate, weight_decay=weight_decay)
    for counts, match in (
        ({"batch_size": 0}, "batch_size must be an int >= 1"),
        ({"epochs": -1}, "epochs must be an int >= 0"),
    ):
        with pytest.raises(ValueError, match=match):
            ens.fit(obs, act, next_obs, rewards, **counts)  # type: ignore[arg-type]
    assert not ens.fitted


def test_a_refused_fit_leaves_a_fitted_model_as_it_was() -> None:
    obs, act, next_obs = _transitions(200)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    ens.fit(obs, act, next_obs, epochs=2)
    before = {key: value.clone() for key, value in ens.state_dict().items()}
    huge = obs.copy()
    huge[0, 0] = 2e38  # within float32, beyond half its range (a normaliser difference can overflow)
    with pytest.raises(ValueError, match="beyond the model's float32 range"):
        ens.fit(huge, act, next_obs, epochs=1)
    for key, value in ens.state_dict().items():
        assert th.equal(value, before[key]), key  # the old check refitted the normalisers first


def test_fit_takes_integer_observations_as_numbers() -> None:
    rng = np.random.default_rng(0)
    obs = rng.integers(1, 250, size=(200, 2)).astype(np.uint8)
    act = rng.uniform(-1, 1, size=(200, 1)).astype(np.float32)
    next_obs = (obs.astype(np.int64) + np.where(act > 0, 1, -1)).astype(np.uint8)  # a step of +-1
    as_uint8 = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(16,))
    as_float = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(16,))
    as_uint8.fit(obs, act, next_obs, epochs=1, rng=np.random.default_rng(1))
    as_float.fit(obs.astype(np.float64), act, next_obs.astype(np.float64), epochs=1, rng=np.random.default_rng(1))
    # uint8 subtraction wrapped -1 to 255: target mean ~122 and std ~127 instead of ~0 and ~1.
    th.testing.assert_close(as_uint8.target_mean, as_float.target_mean)
    th.testing.assert_close(as_uint8.target_std, as_float.target_std)
    assert float(as_uint8.target_std.max()) < 1.5


def test_without_a_holdout_early_stopping_scores_a_bounded_sample_of_training_rows(monkeypatch) -> None:
    import sb3_psmpc.dynamics

    monkeypatch.setattr(sb3_psmpc.dynamics, "SCORED_TRAIN_ROWS", 30)
    obs, act, next_obs = _transitions(400)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    rows_seen: list[int] = []
    loss = ens.loss

    def recording_loss(inputs: th.Tensor, targets: th.Tensor, loss_type: str = "nll") -> tuple[th.Tensor, th.Tensor]:
        rows_seen.append(inputs.shape[1])
        return loss(inputs, targets, loss_type)

    ens.loss = recording_loss  # type: ignore[method-assign,assignment]
    report = ens.fit(obs, act, next_obs, epochs=2, batch_size=16, holdout_ratio=0.0)
    assert report.n_holdout == 0
    # Minibatches of 16 and scores of 30 rows; the old code scored all 400 training rows every epoch.
    assert max(rows_seen) == 30 and 16 in rows_seen
    # max_holdout=0 (no holdout) still trains and selects epochs on the training rows.
    report = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,)).fit(obs, act, next_obs, epochs=8, max_holdout=0)
    assert report.n_holdout == 0 and np.isfinite(report.holdout_mse) and max(report.best_epoch_per_member) > 0


def test_an_mse_fit_reports_no_holdout_nll() -> None:
    obs, act, next_obs = _transitions(200)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    report = ens.fit(obs, act, next_obs, epochs=3, loss_type="mse", rng=np.random.default_rng(0))
    assert np.isfinite(report.holdout_mse) and np.isnan(report.holdout_nll)  # its variance head was never trained
    report = ens.fit(obs, act, next_obs, epochs=3, loss_type="nll", rng=np.random.default_rng(0))
    assert np.isfinite(report.holdout_nll)


def test_predict_takes_float64_tensors() -> None:
    obs, act, next_obs = _transitions(200)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden_sizes=(16,))
    ens.fit(obs, act, next_obs, epochs=2, rng=np.random.default_rng(0))
    mean64, logvar64 = ens.predict(th.as_tensor(obs[:5]), th.as_tensor(act[:5]))  # float64, as numpy gives them
    mean32, logvar32 = ens.predict(th.as_tensor(obs[:5], dtype=th.float32), th.as_tensor(act[:5], dtype=th.float32))
    th.testing.assert_close(mean64, mean32)
    th.testing.assert_close(logvar64, logvar32)


def test_a_dim_whose_delta_never_varies_is_predicted_as_that_constant_with_no_spread() -> None:
    # Pusher's object height and goal: before, the target normaliser left such dims at scale 1, so the networks'
    # errors and the log-variance floor (std ~7e-3 after a fit) came out in raw units as drift and noise per step.
    obs, act, nxt = linear_data(400, noise=0.01)
    const = np.full((len(obs), 1), 0.3, dtype=np.float32)  # a fixed goal coordinate: delta 0
    clock = np.arange(len(obs), dtype=np.float32).reshape(-1, 1) * 0.1  # moves by exactly 0.05 every step
    obs_c, nxt_c = np.hstack([obs, const, clock]), np.hstack([nxt, const, clock + 0.05])
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(4, 1, ensemble_size=3, hidden_sizes=(32, 32))
    ens.fit(obs_c, act, nxt_c, epochs=60, patience=61, rng=np.random.default_rng(0))
    o, a = th.as_tensor(obs_c[:50]), th.as_tensor(act[:50])
    with th.no_grad():
        mean, logvar = ens.predict(o, a)
    true_delta = th.as_tensor(nxt[:50] - obs[:50])
    assert float(((mean[..., :2] - true_delta) ** 2).mean()) < 0.5 * float((true_delta**2).mean())  # still learned
    th.testing.assert_close(mean[..., 2:], th.tensor([0.0, 0.05]).expand_as(mean[..., 2:]), rtol=0, atol=1e-5)
    assert float(th.exp(0.5 * logvar[..., 2:]).max()) < 1e-5
    assert float(th.exp(0.5 * logvar[..., :2]).min()) > 1e-4  # the varying dims keep their predicted spread
    # The planner's folded weights give the same, in fp32 and in bf16 (whose head bias holds 0.05 to ~5e-5).
    for dtype, atol in ((th.float32, 1e-5), (th.bfloat16, 2e-4)):
        pw = ens.planning_weights(th.arange(3), dtype=dtype)
        with th.no_grad():
            plan_mean, plan_std = ens.rollout_mean_std(pw, th.cat([o, a], dim=-1).unsqueeze(0).expand(3, -1, -1))
        th.testing.assert_close(plan_mean[..., 2:], th.tensor([0.0, 0.05]).expand_as(plan_mean[..., 2:]), rtol=0, atol=atol)
        assert float(plan_std[..., 2:].max()) < 1e-5


def test_fp32_planning_weights_stay_exact_for_an_input_far_from_its_mean_in_units_of_its_spread() -> None:
    # Folding ((x - m) / s) W + b into x (W / s) + (b - (m / s) W) cancels two terms of size |m / s| |W|: at
    # m / s = 3e6 the fp32 fold was 36% of the prediction's spread off predict. Such an input is standardised first.
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(32,))
    with th.no_grad():
        ens.input_mean[0, 0], ens.input_std[0, 0] = 300.0, 1e-4
        ens.target_std.fill_(0.1)
    x = th.stack([300.0 + 1e-4 * th.randn(200), th.randn(200)], -1)
    u = th.randn(200, 1)
    with th.no_grad():
        reference, _ = ens.predict(x, u)
        weights = ens.planning_weights(th.arange(2), th.float32)
        planned, _ = ens.rollout_step(weights, th.cat([x, u], -1).unsqueeze(0).expand(2, -1, -1).contiguous())
    assert float((planned - reference).abs().max() / reference.std()) < 1e-4
