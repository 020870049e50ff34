from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

# Two cores: keep torch from oversubscribing them when pytest runs alongside other work.
th.set_num_threads(2)

# A planner and model small enough that a few hundred env steps take seconds.
TINY: dict[str, Any] = dict(
    ensemble_size=2,
    horizon=5,
    population_size=24,
    num_elites=4,
    cem_iterations=2,
    num_particles=2,
    learning_starts=50,
    model_epochs=3,
    batch_size=32,
    policy_kwargs=dict(net_arch=[32, 32]),
)


@pytest.fixture
def tiny_kwargs() -> dict[str, Any]:
    return {**TINY, "policy_kwargs": dict(TINY["policy_kwargs"])}


class PointEnv(gym.Env):
    """1-D point with velocity: obs (x, v), action force in [-1, 1], reward -x^2; unknown to rewards.py."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, nan_at: int | None = None, max_steps: int = 40) -> None:
        self.observation_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.nan_at = nan_at
        self.max_steps = max_steps
        self.state = np.zeros(2)
        self.steps = 0
        self.total_steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1.0, 1.0, size=2)
        self.steps = 0
        return self.state.astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        x, v = self.state
        v = 0.9 * v + 0.1 * float(np.clip(action[0], -1, 1))
        x = x + 0.1 * v
        self.state = np.array([x, v])
        self.steps += 1
        self.total_steps += 1
        obs = self.state.astype(np.float32)
        if self.nan_at is not None and self.total_steps >= self.nan_at:
            obs = np.array([np.nan, 0.0], dtype=np.float32)
        return obs, float(-(x**2)), False, self.steps >= self.max_steps, {}


def point_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return -(next_obs[:, 0] ** 2)


@pytest.fixture
def point_env() -> PointEnv:
    return PointEnv()
