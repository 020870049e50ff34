"""Each known reward/termination function against the env's own reward on real transitions."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_psmpc.rewards import REWARD_SPECS, changed_reward_kwargs, get_reward_spec

#: The smallest planner: these tests only look at which functions a model was built with.
ONE_MEMBER: dict[str, Any] = dict(ensemble_size=1, num_particles=1, population_size=8, num_elites=2)

# Max and mean |ours - env| per step allowed. Exact ones differ only by float32 rounding of the observation.
# The locomotion envs reward the x displacement over a frame of 4-5 substeps, and x is not observed: ours uses
# the mean of the observed start and end velocities. Measured on 300 random steps, seed 0 (gymnasium 1.4,
# mujoco 3.11): max/mean error HalfCheetah 0.76/0.15, Hopper 0.03/0.002, Walker2d 0.07/0.008, Swimmer 0.27/0.009,
# against reward std 0.5-0.6; the end velocity alone gave 0.86/0.24, 0.13/0.04, 0.46/0.10, 0.47/0.12.
TOLERANCE = {
    "Pendulum-v1": (1e-4, 1e-5),
    "MountainCarContinuous-v0": (1e-5, 1e-6),
    "InvertedPendulum-v5": (0.0, 0.0),
    "Reacher-v5": (1e-5, 1e-6),
    "Pusher-v5": (1e-5, 1e-6),
    "HalfCheetah-v5": (1.0, 0.2),
    "Hopper-v5": (0.1, 0.01),
    "Walker2d-v5": (0.15, 0.02),
    "Swimmer-v5": (0.4, 0.02),
}
CORRELATION_MIN = {"HalfCheetah-v5": 0.95, "Hopper-v5": 0.99, "Walker2d-v5": 0.99, "Swimmer-v5": 0.99}


def collect(env_id: str, n_steps: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows: list[tuple] = []
    for _ in range(n_steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, reward, terminated))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    obs_a, act_a, next_a, rew_a, term_a = (np.array(x) for x in zip(*rows))
    return obs_a, act_a, next_a, rew_a, term_a


@pytest.mark.parametrize("env_id", sorted(TOLERANCE))
def test_known_reward_matches_env(env_id: str) -> None:
    spec = get_reward_spec(env_id)
    assert spec is not None
    obs, act, next_obs, reward, terminated = collect(env_id, 300)
    t = lambda x: th.as_tensor(x, dtype=th.float32)  # noqa: E731
    ours = spec.reward_fn(t(obs), t(act), t(next_obs)).numpy()
    assert ours.shape == reward.shape
    err = np.abs(ours - reward)
    print(f"{env_id}: max |reward error| {err.max():.3g}, mean {err.mean():.3g} ({spec.note})")
    max_tol, mean_tol = TOLERANCE[env_id]
    assert err.max() <= max_tol + 1e-6
    assert err.mean() <= mean_tol + 1e-7
    if env_id in CORRELATION_MIN:
        assert np.corrcoef(ours, reward)[0, 1] >= CORRELATION_MIN[env_id]
    if spec.termination_fn is not None:
        done = spec.termination_fn(t(obs), t(act), t(next_obs)).numpy()
        assert done.dtype == bool
        np.testing.assert_array_equal(done, terminated)


def test_mountain_car_goal_bonus() -> None:
    spec = REWARD_SPECS["MountainCarContinuous-v0"]
    obs = th.tensor([[0.44, 0.01], [0.44, 0.01]])
    nxt = th.tensor([[0.46, 0.02], [0.40, 0.02]])
    act = th.tensor([[1.0], [1.0]])
    np.testing.assert_allclose(spec.reward_fn(obs, act, nxt).numpy(), [100.0 - 0.1, -0.1], rtol=1e-6)
    assert spec.termination_fn is not None
    assert spec.termination_fn(obs, act, nxt).tolist() == [True, False]


def test_unknown_env_has_no_spec() -> None:
    assert get_reward_spec("NoSuchEnv-v0") is None
    assert get_reward_spec(None) is None


def test_planning_reward_by_name() -> None:
    from sb3_psmpc import PSMPC
    from sb3_psmpc.rewards import inverted_pendulum_centered_reward, inverted_pendulum_reward, resolve_reward_fn

    assert resolve_reward_fn("inverted_pendulum_centered") is inverted_pendulum_centered_reward
    # Cart position 0.5, then a fallen pole, then a moving cart (obs: x, angle, x velocity, angular velocity).
    obs = th.tensor([[0.5, 0.0, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0], [0.0, 0.0, -1.0, 0.7]])
    act = th.zeros(3, 1)
    shaped = inverted_pendulum_centered_reward(obs, act, obs)
    expected = inverted_pendulum_reward(obs, act, obs).numpy() - [0.025, 0.0, 0.0]
    np.testing.assert_allclose(shaped.numpy(), expected, rtol=1e-6)
    model = PSMPC("MlpPolicy", "InvertedPendulum-v5", reward_fn="inverted_pendulum_centered", **ONE_MEMBER)
    assert model.policy.reward_fn is inverted_pendulum_centered_reward
    assert model.policy.termination_fn is not None  # the env's termination still applies
    with pytest.raises(ValueError, match="Unknown reward_fn name"):
        PSMPC("MlpPolicy", "InvertedPendulum-v5", reward_fn="no-such-reward")


def test_pusher_behind_draws_the_tip_behind_the_object() -> None:
    from sb3_psmpc.rewards import PUSHER_BEHIND, pusher_behind_reward, pusher_reward

    # Object at the origin, goal 0.3 m along +x: "behind" is PUSHER_BEHIND m along -x.
    tips = th.tensor([[-PUSHER_BEHIND, 0.0, 0.0], [PUSHER_BEHIND, 0.0, 0.0], [0.0, PUSHER_BEHIND, 0.0]])
    next_obs = th.zeros(3, 23)
    next_obs[:, 14:17] = tips
    next_obs[:, 20] = 0.3
    act = th.zeros(3, 7)
    shaped = pusher_behind_reward(next_obs, act, next_obs).numpy()
    # Behind: no distance to pay; in front (between object and goal) or beside: 0.5 x the distance to that point.
    np.testing.assert_allclose(
        shaped, [-0.3, -0.3 - 0.5 * 2 * PUSHER_BEHIND, -0.3 - 0.5 * np.sqrt(2) * PUSHER_BEHIND], rtol=1e-5
    )
    # The env's reward cannot tell the three apart: all at the same distance from the object.
    env_reward = pusher_reward(next_obs, act, next_obs).numpy()
    np.testing.assert_allclose(env_reward, env_reward[0], rtol=1e-6)


def test_inverted_pendulum_fit_filter_drops_the_rail_impacts_and_keeps_the_free_dynamics() -> None:
    from sb3_psmpc.rewards import FIT_FILTERS, inverted_pendulum_off_rail

    assert FIT_FILTERS["inverted_pendulum_off_rail"] is inverted_pendulum_off_rail
    env: Any = gym.make("InvertedPendulum-v5").unwrapped  # a MujocoEnv: set_state, state_vector
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step_from(x: float, v: float, action: float) -> tuple[np.ndarray, np.ndarray]:
        env.set_state(np.array([x, 0.0]), np.array([v, 0.0]))
        obs = env.state_vector().astype(np.float32)
        next_obs, *_ = env.step(np.array([action], dtype=np.float32))
        return obs, next_obs

    # Free dynamics: the cart well inside its rail, at the speeds a balancing planner reaches.
    free = [step_from(rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 0.5), rng.uniform(-1, 1)) for _ in range(50)]
    # Impacts: the cart one step from the rail, running into it and pushed (or let run) into it.
    starts = [(side, rng.uniform(0.5, 1.0), rng.uniform(0, 1)) for side in (1, -1) for _ in range(10)]
    impacts = [step_from(side * 0.99, side * v, side * u) for side, v, u in starts]
    for rows, expected in ((free, True), (impacts, False)):
        obs, next_obs = (np.stack(column) for column in zip(*rows))
        assert (inverted_pendulum_off_rail(obs, np.zeros((len(obs), 1)), next_obs) == expected).all()
    # The reason to drop them: the same step in the middle of the rail moves the pole's angular velocity by
    # 0.75-2.7 rad/s less (measured here) than the impact does. The model cannot fit both from one smooth map.
    for (side, v, u), (obs, next_obs) in zip(starts, impacts):
        middle_obs, middle_next = step_from(0.0, side * v, side * u)
        assert abs((next_obs[3] - obs[3]) - (middle_next[3] - middle_obs[3])) > 0.5


def test_the_inverted_pendulum_rail_termination_is_named_and_ends_plans_where_the_fit_filter_stops() -> None:
    from sb3_psmpc import PSMPC
    from sb3_psmpc.rewards import inverted_pendulum_off_rail, inverted_pendulum_rail_termination

    model = PSMPC("MlpPolicy", "InvertedPendulum-v5", termination_fn="inverted_pendulum_rail", **ONE_MEMBER)
    assert model.policy.termination_fn is inverted_pendulum_rail_termination
    cart = np.linspace(-1.1, 1.1, 221)
    next_obs = np.zeros((len(cart), 4), dtype=np.float32)
    next_obs[:, 0] = cart
    obs = np.zeros_like(next_obs)
    ends = inverted_pendulum_rail_termination(*(th.as_tensor(x) for x in (obs, np.zeros((len(cart), 1)), next_obs)))
    # Exactly where the model has no data, the plan ends; elsewhere only a fallen pole ends it.
    assert (ends.numpy() == ~inverted_pendulum_off_rail(obs, np.zeros((len(cart), 1)), next_obs)).all()
    next_obs[:, 1] = 0.25
    assert inverted_pendulum_rail_termination(*(th.as_tensor(x) for x in (obs, np.zeros((len(cart), 1)), next_obs))).all()
    with pytest.raises(ValueError, match="Unknown termination_fn name"):
        PSMPC("MlpPolicy", "InvertedPendulum-v5", termination_fn="no-such-termination")


@pytest.mark.parametrize(
    "env_id, kwargs, changed",
    [
        ("Hopper-v5", {"ctrl_cost_weight": 0.1}, {"ctrl_cost_weight": 0.1}),
        ("Hopper-v5", {"terminate_when_unhealthy": False}, {"terminate_when_unhealthy": False}),
        ("Hopper-v5", {"healthy_z_range": (0.7, float("inf"))}, {}),  # the default, given by name
        ("Hopper-v5", {"reset_noise_scale": 0.1}, {}),  # changes the start states, not the reward
        ("Walker2d-v5", {"healthy_z_range": (1.0, 2.0)}, {"healthy_z_range": (1.0, 2.0)}),
        ("Swimmer-v5", {"ctrl_cost_weight": 0.1}, {"ctrl_cost_weight": 0.1}),
        (
            "HalfCheetah-v5",
            {"exclude_current_positions_from_observation": False},
            {"exclude_current_positions_from_observation": False},
        ),
        ("Reacher-v5", {"reward_control_weight": 0.5}, {"reward_control_weight": 0.5}),
        ("MountainCarContinuous-v0", {"goal_velocity": 0.05}, {"goal_velocity": 0.05}),
        ("Pendulum-v1", {"g": 9.0}, {}),  # the dynamics, not the reward
    ],
)
def test_changed_reward_kwargs_names_the_settings_the_known_reward_does_not_assume(
    env_id: str, kwargs: dict[str, Any], changed: dict[str, Any]
) -> None:
    assert changed_reward_kwargs(gym.make(env_id, **kwargs).spec) == changed


@pytest.mark.parametrize("env_id", sorted(REWARD_SPECS))
def test_known_rewards_keep_extra_leading_dims(env_id: str) -> None:
    # Indexed with [:, i], a (2, 5, D) batch gave Pendulum's reward the shape (2, 3) and MountainCar's (2, 2):
    # values of the wrong rows, silently. Each leading index must score as its own flat batch does.
    spec = REWARD_SPECS[env_id]
    env = gym.make(env_id)
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    assert obs_shape is not None and act_shape is not None
    obs_dim, act_dim = obs_shape[0], act_shape[0]
    gen = th.Generator().manual_seed(0)
    obs, next_obs = th.randn(2, 5, obs_dim, generator=gen), th.randn(2, 5, obs_dim, generator=gen)
    action = th.randn(2, 5, act_dim, generator=gen)
    for fn in (spec.reward_fn, spec.termination_fn):
        if fn is None:
            continue
        batched = fn(obs, action, next_obs)
        flat = fn(obs.reshape(10, -1), action.reshape(10, -1), next_obs.reshape(10, -1))
        assert batched.shape == (2, 5) and th.equal(batched.reshape(10), flat)


def test_changed_reward_kwargs_of_an_id_registered_elsewhere_leaves_the_check_to_the_first_fit(monkeypatch) -> None:
    # An id registered in SubprocVecEnv workers only: gym.spec raised NameNotFound in the constructor.
    from types import SimpleNamespace

    from sb3_psmpc.rewards import RewardSpec, pendulum_reward

    monkeypatch.setitem(REWARD_SPECS, "OnlyInWorkers-v0", RewardSpec(pendulum_reward, env_kwargs=("weight",)))
    assert changed_reward_kwargs(SimpleNamespace(id="OnlyInWorkers-v0", kwargs={"weight": 2.0})) == {}


def test_register_reward_refuses_env_kwargs_that_could_never_be_compared(monkeypatch) -> None:
    # A string became its letters and a misspelt name was skipped: an env made with another ctrl_cost_weight was
    # then planned with the registered reward, without a word.
    from sb3_psmpc.rewards import half_cheetah_reward, register_reward

    monkeypatch.setitem(REWARD_SPECS, "HalfCheetah-v5", REWARD_SPECS["HalfCheetah-v5"])
    with pytest.raises(TypeError, match="tuple of argument names"):
        register_reward("HalfCheetah-v5", half_cheetah_reward, env_kwargs="ctrl_cost_weight")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\['ctrl_cost_weigth'\].*misspelt"):
        register_reward("HalfCheetah-v5", half_cheetah_reward, env_kwargs=("ctrl_cost_weigth",))
    register_reward("HalfCheetah-v5", half_cheetah_reward, env_kwargs=(name for name in ["ctrl_cost_weight"]))
    made = gym.make("HalfCheetah-v5", ctrl_cost_weight=0.5)
    assert changed_reward_kwargs(made.spec) == {"ctrl_cost_weight": 0.5}
    made.close()

    # A factory taking only **kwargs has no defaults to check names against, and an entry point that cannot be
    # imported here (a worker's plugin) none at all: both are taken, their settings left to the first fit's check.
    def factory(**kwargs: Any) -> gym.Env:
        return gym.make("Pendulum-v1")

    for env_id, entry_point in (("FactoryForRewardTest-v0", factory), ("PluginForRewardTest-v0", "not_installed:Env")):
        gym.register(env_id, entry_point=entry_point)
        try:
            monkeypatch.setitem(REWARD_SPECS, env_id, REWARD_SPECS["Pendulum-v1"])
            register_reward(env_id, half_cheetah_reward, env_kwargs=("weight",))
            assert REWARD_SPECS[env_id].env_kwargs == ("weight",)
        finally:
            del gym.registry[env_id]


def test_hopper_at_infinite_height_is_terminal_as_in_the_env() -> None:
    # healthy_z_range is (0.7, inf), open: a diverged rollout at z = inf earned +1 and lived on.
    spec = REWARD_SPECS["Hopper-v5"]
    assert spec.termination_fn is not None
    next_obs = th.zeros(2, 11)
    next_obs[:, 0] = th.tensor([1.2, float("inf")])
    obs, action = th.zeros(2, 11), th.zeros(2, 3)
    assert spec.termination_fn(obs, action, next_obs).tolist() == [False, True]
    assert spec.reward_fn(obs, action, next_obs)[1] == 0.0
