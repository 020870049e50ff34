"""Tests of the MuJoCo environments, the arm's torch kinematics/reward and the point mass's linear model."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import cast

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_psmpc.envs import (
    ARM_REACH_ID,
    POINT_MASS_ID,
    Arm7DoFReachEnv,
    PointMassEnv,
    arm_end_effector,
    arm_fingertip_to_goal,
    arm_fingertip_to_goal_numpy,
    arm_reward,
    arm_termination,
    point_mass_reward,
    point_mass_termination,
)
from sb3_psmpc.envs.arm_model import ARM_JOINTS, ARM_XML_PATH, arm_xml
from sb3_psmpc.envs.kinematics import ARM_OBS_DIM

ARM_REACH = sum(abs(j.offset[0]) for j in ARM_JOINTS) + 0.15  # link lengths + fingertip offset


@pytest.fixture
def arm() -> Iterator[gym.Env]:
    env = gym.make(ARM_REACH_ID)
    yield env
    env.close()


@pytest.fixture
def point_mass() -> Iterator[gym.Env]:
    env = gym.make(POINT_MASS_ID)
    yield env
    env.close()


@pytest.mark.parametrize("env_id", [ARM_REACH_ID, POINT_MASS_ID])
def test_env_checkers(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings():
        # Unbounded Box observations are correct here (joint velocities, free plane); the checkers only warn.
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value is.*")
        # No display on the test machine, so rendering is not checked.
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped, warn=True)
    env.close()


@pytest.mark.parametrize(("env_id", "steps", "obs_dim", "act_dim"), [(ARM_REACH_ID, 150, 17, 7), (POINT_MASS_ID, 200, 6, 2)])
def test_registration_and_time_limit(env_id: str, steps: int, obs_dim: int, act_dim: int) -> None:
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == steps
    assert env.observation_space.shape == (obs_dim,)
    assert env.action_space.shape == (act_dim,)
    assert isinstance(env.action_space, gym.spaces.Box)
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    env.reset(seed=0)
    for t in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == steps - 1)
    env.close()


def test_arm_asset_is_generated_from_constants() -> None:
    with open(ARM_XML_PATH, encoding="utf-8") as f:
        on_disk = f.read()
    assert on_disk == arm_xml(), "assets/arm7dof.xml is stale: run `python -m sb3_psmpc.envs.arm_model`"


def test_arm_model_structure(arm: gym.Env) -> None:
    model = cast(Arm7DoFReachEnv, arm.unwrapped).model
    assert model.nq == model.nv == model.nu == 7
    assert all(model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(7))
    assert np.all(model.dof_damping > 0)
    assert np.all(model.actuator_ctrllimited == 1)
    np.testing.assert_array_equal(model.actuator_ctrlrange, np.tile([-1.0, 1.0], (7, 1)))
    assert np.all(model.actuator_gear[:, 0] > 0)
    # Nothing can collide, so the goal marker (a site) and the links never generate contacts.
    assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)
    assert ARM_REACH == pytest.approx(0.9)


def test_fk_matches_mujoco() -> None:
    env = cast(Arm7DoFReachEnv, gym.make(ARM_REACH_ID).unwrapped)
    rng = np.random.default_rng(0)
    # Angles well outside the joint limits too: FK must hold for any configuration a model might predict.
    angles = rng.uniform(-np.pi, np.pi, size=(200, 7))
    reference = np.stack([env.forward_kinematics(q) for q in angles])
    ours = arm_end_effector(torch.as_tensor(angles, dtype=torch.float64)).numpy()
    max_err = float(np.abs(ours - reference).max())
    print(f"torch FK vs MuJoCo site position, max error over {len(angles)} configurations: {max_err:.3e}")
    assert max_err < 1e-5
    # float32 (as used by learned models) stays well inside the tolerance too.
    ours32 = arm_end_effector(torch.as_tensor(angles, dtype=torch.float32))
    assert ours32.dtype == torch.float32
    assert float(np.abs(ours32.double().numpy() - reference).max()) < 1e-5
    # Arbitrary batch shapes.
    batched = arm_end_effector(torch.as_tensor(angles[:12].reshape(3, 4, 7)))
    assert batched.shape == (3, 4, 3)
    np.testing.assert_allclose(batched.reshape(12, 3).numpy(), reference[:12], atol=1e-12)
    # The current fingertip position the env reports agrees with FK of its joint angles.
    obs, _ = env.reset(seed=1)
    np.testing.assert_allclose(env.end_effector_position(), arm_end_effector(torch.as_tensor(obs[3:10])).numpy(), atol=1e-10)
    with pytest.raises(ValueError):
        arm_end_effector(torch.zeros(5, 6))


def test_arm_fingertip_to_goal_is_the_sites_offset_from_the_goal_along_real_episodes() -> None:
    env = cast(Arm7DoFReachEnv, gym.make(ARM_REACH_ID).unwrapped)
    rng = np.random.default_rng(4)
    observations, offsets = [], []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(20):
            observations.append(obs)
            offsets.append(env.end_effector_position() - env.goal)
            obs, *_ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
    features = arm_fingertip_to_goal(torch.as_tensor(np.array(observations)))
    assert features.shape == (60, 3)
    np.testing.assert_allclose(features.numpy(), np.array(offsets), atol=1e-9)
    # The NumPy twin (the actor's single-observation path), on a batch and on one observation.
    np.testing.assert_allclose(arm_fingertip_to_goal_numpy(np.array(observations)), np.array(offsets), atol=1e-9)
    np.testing.assert_allclose(arm_fingertip_to_goal_numpy(observations[7]), offsets[7], atol=1e-9)


def test_arm_reward_matches_env(arm: gym.Env) -> None:
    obs, _ = arm.reset(seed=3)
    rng = np.random.default_rng(3)
    observations, actions, next_observations, rewards, distances = [], [], [], [], []
    for _ in range(120):
        # Some actions outside [-1, 1]: the env clips them, and the torch reward must do the same.
        action = rng.uniform(-1.5, 1.5, size=7).astype(np.float32)
        next_obs, reward, _, _, info = arm.step(action)
        observations.append(obs)
        actions.append(action)
        next_observations.append(next_obs)
        rewards.append(reward)
        distances.append(info["distance"])
        obs = next_obs
    o, a, n = (torch.as_tensor(np.array(x)) for x in (observations, actions, next_observations))
    predicted = arm_reward(o, a, n)
    assert predicted.shape == (120,)
    np.testing.assert_allclose(predicted.numpy(), np.array(rewards), rtol=0, atol=1e-6)
    # The distance in info is that of the end effector after the step.
    ee = arm_end_effector(n[:, 3:10]).numpy()
    np.testing.assert_allclose(np.linalg.norm(ee - n[:, :3].numpy(), axis=1), np.array(distances), atol=1e-9)
    # Reward is not trivially constant: it changes along the trajectory and penalises the action.
    assert np.ptp(np.array(rewards)) > 1e-3
    assert float(arm_reward(o[:1], torch.zeros(1, 7), n[:1])) > float(arm_reward(o[:1], torch.ones(1, 7), n[:1]))
    done = arm_termination(o, a.double(), n)
    assert done.dtype == torch.bool and done.shape == (120,) and not bool(done.any())


def test_arm_observation_layout(arm: gym.Env) -> None:
    obs, _ = arm.reset(seed=5)
    obs, *_ = arm.step(arm.action_space.sample())
    env = cast(Arm7DoFReachEnv, arm.unwrapped)
    np.testing.assert_array_equal(obs[:3], env.goal)
    np.testing.assert_array_equal(obs[3:10], env.data.qpos)
    np.testing.assert_array_equal(obs[10:17], env.data.qvel)


def test_arm_goal_is_reachable(arm: gym.Env) -> None:
    env = cast(Arm7DoFReachEnv, arm.unwrapped)
    low = np.array([j.joint_range[0] for j in ARM_JOINTS])
    high = np.array([j.joint_range[1] for j in ARM_JOINTS])
    goal_site = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "goal")
    for seed in range(3):
        obs, info = arm.reset(seed=seed)
        goal_q = info["goal_joint_angles"]
        assert np.all(goal_q >= low) and np.all(goal_q <= high)
        np.testing.assert_allclose(arm_end_effector(torch.as_tensor(goal_q)).numpy(), obs[:3], atol=1e-10)
        assert np.linalg.norm(obs[:3]) <= ARM_REACH + 1e-9
        # The marker shows the goal.
        np.testing.assert_allclose(env.data.site_xpos[goal_site], obs[:3], atol=1e-12)
        # The ±1 motors really get there: a joint-space PD controller reaches the goal well inside an episode.
        for _ in range(100):
            action = np.clip(8.0 * (goal_q - obs[3:10]) - 1.0 * obs[10:17], -1.0, 1.0)
            obs, _, _, _, info = arm.step(action.astype(np.float32))
        assert info["distance"] < 0.02
        assert env.data.ncon == 0


@pytest.mark.parametrize("env_id", [ARM_REACH_ID, POINT_MASS_ID])
def test_seeding_is_reproducible(env_id: str) -> None:
    env_a, env_b = gym.make(env_id), gym.make(env_id)
    obs_a, _ = env_a.reset(seed=42)
    obs_b, _ = env_b.reset(seed=42)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert isinstance(env_a.action_space, gym.spaces.Box)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(20, env_a.action_space.shape[0])).astype(np.float32)
    for action in actions:
        obs_a, r_a, *_ = env_a.step(action)
        obs_b, r_b, *_ = env_b.step(action)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert r_a == r_b
    # Re-seeding restores the same initial state; another seed gives a different one.
    np.testing.assert_array_equal(env_a.reset(seed=42)[0], env_b.reset(seed=42)[0])
    assert not np.allclose(env_a.reset(seed=43)[0], env_b.reset(seed=42)[0])
    env_a.close()
    env_b.close()


def test_point_mass_linear_model(point_mass: gym.Env) -> None:
    env = cast(PointMassEnv, point_mass.unwrapped)
    a_c, b_c = env.continuous_system()
    model = env.model
    mass = float(model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "mass")])
    np.testing.assert_allclose(a_c[:2, 2:], np.eye(2))
    np.testing.assert_allclose(a_c[2:, 2:], -np.diag(model.dof_damping) / mass)
    np.testing.assert_allclose(b_c[2:], np.diag(model.actuator_gear[:, 0]) / mass)
    np.testing.assert_array_equal(b_c[:2], 0.0)
    a_d, b_d = env.discrete_system()
    obs, _ = point_mass.reset(seed=0)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(100):
        action = rng.uniform(-1, 1, size=2)
        next_obs, *_ = point_mass.step(action.astype(np.float32))
        predicted = a_d @ obs[:4] + b_d @ action.astype(np.float32).astype(np.float64)
        worst = max(worst, float(np.abs(predicted - next_obs[:4]).max()))
        obs = next_obs
    # The simulator is exactly the discretised linear system (up to RK4 error), so Fig. 1's ground truth is right.
    assert worst < 1e-8


def test_point_mass_reward_and_options(point_mass: gym.Env) -> None:
    obs, info = point_mass.reset(seed=0, options={"target": (0.3, -0.4), "position": (0.1, 0.2)})
    np.testing.assert_allclose(obs, [0.1, 0.2, 0.0, 0.0, 0.3, -0.4])
    assert info["distance"] == pytest.approx(np.hypot(0.2, 0.6))
    env = cast(PointMassEnv, point_mass.unwrapped)
    target_site = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "target")
    np.testing.assert_allclose(env.data.site_xpos[target_site][:2], [0.3, -0.4])
    rng = np.random.default_rng(1)
    rows = []
    for _ in range(30):
        action = rng.uniform(-1.5, 1.5, size=2).astype(np.float32)
        next_obs, reward, terminated, _, info = point_mass.step(action)
        assert not terminated
        assert info["distance"] == pytest.approx(np.linalg.norm(next_obs[:2] - next_obs[4:]))
        rows.append((obs, action, next_obs, reward))
        obs = next_obs
    o, a, n = (torch.as_tensor(np.array([row[i] for row in rows])) for i in range(3))
    np.testing.assert_allclose(point_mass_reward(o, a, n).numpy(), np.array([row[3] for row in rows]), atol=1e-6)
    assert not bool(point_mass_termination(o, a, n).any())
    # Random targets lie in the configured square and differ between seeds.
    targets = np.array([point_mass.reset(seed=s)[0][4:] for s in range(5)])
    assert np.all(np.abs(targets) <= 1.0) and len(np.unique(targets[:, 0])) == 5
    # A misspelt key gave a random target instead of the asked one; a NaN target reached the observations.
    with pytest.raises(ValueError, match="Unknown reset option.*'goal'"):
        point_mass.reset(seed=0, options={"goal": (0.3, -0.4)})
    with pytest.raises(ValueError, match="'target' must be 2 finite numbers"):
        point_mass.reset(seed=0, options={"target": (float("nan"), 0.0)})
    with pytest.raises(ValueError, match="'position' must be 2 finite numbers"):
        point_mass.reset(seed=0, options={"position": (0.1, 0.2, 0.3)})


def test_the_arm_reward_has_gradients_after_a_plan_evaluated_it_in_inference_mode() -> None:
    # The kinematics' cached constants were made by the first call: after a plan (inference_mode), inference tensors,
    # with which any gradient through the reward raised "Inference tensors cannot be saved for backward".
    with torch.inference_mode():
        arm_reward(torch.zeros(8, ARM_OBS_DIM), torch.zeros(8, 7), torch.zeros(8, ARM_OBS_DIM))
    next_obs = torch.zeros(1, ARM_OBS_DIM, requires_grad=True)
    arm_reward(torch.zeros(1, ARM_OBS_DIM), torch.zeros(1, 7), next_obs).sum().backward()
    assert next_obs.grad is not None and float(next_obs.grad.abs().sum()) > 0.0
    with torch.inference_mode():  # and planning still works after the gradient
        assert arm_reward(torch.zeros(2, ARM_OBS_DIM), torch.zeros(2, 7), torch.zeros(2, ARM_OBS_DIM)).shape == (2,)


@pytest.mark.parametrize("env_id", [ARM_REACH_ID, POINT_MASS_ID])
def test_an_action_of_the_wrong_shape_is_refused_not_broadcast(env_id: str) -> None:
    # np.clip broadcast a (1,) action onto every actuator before MuJoCo's shape check could see it.
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Action dimension mismatch: expected shape \(\d,\), got \(1,\)"):
        env.unwrapped.step(np.array([0.5], dtype=np.float32))
    env.close()


def test_a_users_reward_registered_for_our_env_id_is_kept_when_the_envs_are_imported() -> None:
    # sb3_psmpc.envs registered its built-in rewards on import over the user's own, and PSMPC imports it.
    import subprocess
    import sys

    script = (
        "import torch\n"
        "from sb3_psmpc import register_reward\n"
        "def mine(obs, action, next_obs):\n"
        "    return torch.zeros(obs.shape[:-1])\n"
        f"register_reward({POINT_MASS_ID!r}, mine)\n"
        "import sb3_psmpc.envs\n"
        "from sb3_psmpc.rewards import REWARD_SPECS\n"
        f"print(REWARD_SPECS[{POINT_MASS_ID!r}].reward_fn.__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "mine"
