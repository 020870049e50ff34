"""GoalEnv path on gymnasium-robotics' FetchReachDense-v4 (skipped where the robotics extra is not installed)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
gym.register_envs(gymnasium_robotics)

from sb3_psmpc import PSMPC  # noqa: E402
from sb3_psmpc.rewards import GoalEnvReward, goal_layout  # noqa: E402

ENV_ID = "FetchReachDense-v4"


def test_goal_reward_matches_env_on_real_transitions() -> None:
    env = gym.make(ENV_ID)
    layout = goal_layout(env.observation_space)
    reward_fn = GoalEnvReward(ENV_ID, layout)  # made from the id, as after a load
    obs, _ = env.reset(seed=0)
    flat = lambda o: np.concatenate([o[k].ravel() for k in layout])  # noqa: E731
    rows, rewards = [], []
    for _ in range(40):
        action = env.action_space.sample()
        next_obs, reward, *_ = env.step(action)
        rows.append((flat(obs), action, flat(next_obs)))
        rewards.append(reward)
        obs = next_obs
    o, a, n = (th.as_tensor(np.array(x), dtype=th.float32) for x in zip(*rows))
    ours = reward_fn(o, a, n).numpy()
    np.testing.assert_allclose(ours, np.array(rewards), atol=1e-6)
    # Any leading batch shape, as the other reward functions take (it took only (N, obs_dim)).
    batched = reward_fn(o.reshape(4, 10, -1), a.reshape(4, 10, -1), n.reshape(4, 10, -1))
    assert batched.shape == (4, 10)
    np.testing.assert_array_equal(batched.reshape(-1).numpy(), ours)
    one_value = GoalEnvReward(ENV_ID, layout, compute_reward=lambda achieved, desired, info: 0.0)
    with pytest.raises(ValueError, match="returned 1 values for a batch of 40"):
        one_value(o, a, n)


def test_psmpc_on_fetch_reach(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", ENV_ID, seed=0, **tiny_kwargs)
    assert model.policy.reward_fn is not None and not model.policy.learn_reward
    assert model.observation_space.shape == (16,)
    model.learn(120)
    raw = gym.make(ENV_ID)
    obs, _ = raw.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)  # Dict observation straight from the env
    assert action.shape == (4,)
    from stable_baselines3.common.evaluation import evaluate_policy

    mean, _ = evaluate_policy(model, raw, n_eval_episodes=1)
    assert np.isfinite(mean)


def test_desired_goal_is_frozen_in_planning(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", ENV_ID, seed=0, **tiny_kwargs)
    layout = model._goal_layout
    assert layout is not None
    goal = layout["desired_goal"]
    assert model.policy.evaluator.frozen_dims == list(range(goal.start, goal.stop))
    # Dims the user freezes add to the goal's (they replaced them, and the planner let the goal drift).
    extra = PSMPC("MlpPolicy", ENV_ID, seed=0, **{**tiny_kwargs, "policy_kwargs": {"net_arch": [32], "frozen_obs_dims": [0]}})
    assert extra.policy.evaluator.frozen_dims == [0, *range(goal.start, goal.stop)]


def test_load_with_a_goal_env_flattens_it_as_the_constructor_does(tiny_kwargs, tmp_path) -> None:
    model = PSMPC("MlpPolicy", ENV_ID, seed=0, **tiny_kwargs)
    model.learn(60)
    model.save(tmp_path / "fetch")
    obs, _ = gym.make(ENV_ID).reset(seed=3)
    expected, _ = model.predict(obs, deterministic=True)
    for env in (ENV_ID, gym.make(ENV_ID)):
        loaded = PSMPC.load(tmp_path / "fetch", env=env)
        assert loaded.get_env() is not None and loaded.observation_space.shape == (16,)
        action, _ = loaded.predict(obs, deterministic=True)
        np.testing.assert_allclose(action, expected, atol=1e-6)


def _planner_reward(model: PSMPC) -> np.ndarray:
    gen = th.Generator().manual_seed(0)
    assert model.observation_space.shape is not None and model.policy.reward_fn is not None
    obs = 0.1 * th.randn(4, model.observation_space.shape[0], generator=gen)
    return model.policy.reward_fn(obs, th.zeros(4, 4), obs).numpy()


def test_a_loaded_goal_model_keeps_the_reward_its_env_was_made_with(tiny_kwargs, tmp_path) -> None:
    """``reward_type="dense"`` given to ``gym.make``: before the fix the load made the env again from its id
    alone and planned with the sparse reward (-1 everywhere) with weights trained for the dense task."""
    model = PSMPC("MlpPolicy", gym.make("FetchReach-v4", reward_type="dense"), seed=0, **tiny_kwargs)
    expected = _planner_reward(model)
    assert not np.all(expected == -1.0)  # dense: a distance, not the sparse -1 / 0
    model.save(tmp_path / "fetch_dense")
    np.testing.assert_allclose(_planner_reward(PSMPC.load(tmp_path / "fetch_dense")), expected, atol=1e-6)


def test_a_goal_env_without_an_id_is_taken_by_load_and_set_env(tiny_kwargs, tmp_path) -> None:
    from gymnasium.wrappers import TimeLimit
    from gymnasium_robotics.envs.fetch.reach import MujocoFetchReachEnv

    def make() -> gym.Env:
        return TimeLimit(MujocoFetchReachEnv(reward_type="dense"), 50)  # no registry id: nothing to make it from

    model = PSMPC("MlpPolicy", make(), seed=0, **tiny_kwargs)
    model.learn(60)
    model.save(tmp_path / "fetch_noid")
    obs, _ = make().reset(seed=3)
    expected, _ = model.predict(obs, deterministic=True)
    loaded = PSMPC.load(tmp_path / "fetch_noid", env=make())  # before the fix: predict raised (no compute_reward)
    action, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, expected, atol=1e-6)

    reloaded = PSMPC.load(tmp_path / "fetch_noid")
    with pytest.raises(ValueError, match="set_env"):
        reloaded.predict(obs, deterministic=True)  # no env given anywhere: the error says how to give one
    reloaded.set_env(make())  # before the fix: "Observation spaces do not match" (Dict vs the flat Box)
    action, _ = reloaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, expected, atol=1e-6)
    reloaded.learn(20, reset_num_timesteps=False)
    assert reloaded.num_timesteps == 80
    # A set_env refused for other spaces changes nothing: it made the planner score with the refused env's reward.
    from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv

    assert reloaded._goal_reward_fn is not None
    scoring = reloaded._goal_reward_fn._compute_reward
    with pytest.raises(ValueError, match="spaces do not match"):
        reloaded.set_env(TimeLimit(MujocoFetchPushEnv(reward_type="dense"), 50))
    assert reloaded._goal_reward_fn._compute_reward == scoring


def test_the_harness_runs_a_goal_env_by_id(tiny_kwargs) -> None:
    # The harness made every env a VecEnv, which PSMPC refuses for a GoalEnv (it flattens the env itself), and SAC's
    # MlpPolicy cannot take Dict observations: FetchReachDense-v4 failed for both.
    from sb3_psmpc.compare import RunSpec, run_one

    for algo, overrides in (("psmpc", {**tiny_kwargs, "learning_starts": 30}), ("sac", {"learning_starts": 30})):
        rows = run_one(RunSpec(algo, "FetchReachDense-v4", 0, 60, 60, 1, overrides))
        assert [(r.algo, r.timesteps) for r in rows] == [(algo, 60)] and np.isfinite(rows[0].eval_mean)


def test_a_goal_env_whose_goals_are_not_flat_boxes_is_refused(tiny_kwargs) -> None:
    """FlattenObservation one-hot encodes a Discrete goal: the slices sized by its shape () read the wrong numbers,
    and PSMPC planned on rewards of garbage without a word."""
    from stable_baselines3.common.envs import BitFlippingEnv

    env = BitFlippingEnv(n_bits=4, continuous=True, discrete_obs_space=True)
    with pytest.raises(ValueError, match=r"'achieved_goal' entry is Discrete\(16\).*1-D Boxes"):
        goal_layout(env.observation_space)
    with pytest.raises(ValueError, match="Unsupported GoalEnv observation space"):
        PSMPC("MlpPolicy", env, **tiny_kwargs)
    binary = BitFlippingEnv(n_bits=4, continuous=True)  # MultiBinary entries flatten to their own values: taken
    assert [s.stop - s.start for s in goal_layout(binary.observation_space).values()] == [4, 4, 4]
    PSMPC("MlpPolicy", binary, **tiny_kwargs).learn(60)
