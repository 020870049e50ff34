"""``sb3_psmpc/PointMass-v0``: a force-actuated point mass in a horizontal plane (paper Sec. III-A, Fig. 1)."""

from __future__ import annotations

import os
from typing import Any

import mujoco
import numpy as np
import torch
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from numpy.typing import NDArray

from sb3_psmpc.control.linear_sysid import zoh_discretize
from sb3_psmpc.envs.actions import clipped_action

__all__ = [
    "POINT_MASS_CTRL_COST_WEIGHT",
    "POINT_MASS_FRAME_SKIP",
    "POINT_MASS_XML_PATH",
    "PointMassEnv",
    "point_mass_reward",
    "point_mass_termination",
]

POINT_MASS_XML_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "point_mass.xml")
POINT_MASS_FRAME_SKIP = 5  # 0.01 s physics step -> 0.05 s control step, 200 steps = 10 s
POINT_MASS_CTRL_COST_WEIGHT = 0.01


class PointMassEnv(MujocoEnv, utils.EzPickle):
    """Drive a point mass to a target with forces along x and y.

    * Observation (6): position (2), velocity (2), target position (2). The physical state used by
      :meth:`continuous_system` is the first four entries.
    * Action (2): forces in ``[-1, 1]`` (clipped), scaled by the motor gear.
    * Reward: ``-(||p' - target||^2 + ctrl_cost_weight * ||u||^2)`` with ``p'`` the position after the step.
    * ``reset(options={"target": (x, y), "position": (x, y)})`` fixes the target / start position, otherwise
      the target is uniform in ``[-target_range, target_range]^2`` and the start is near the origin. Any other
      key, or a value that is not 2 finite numbers, raises ``ValueError``.
    * Never terminates; registration adds a 200-step time limit.

    :param ctrl_cost_weight: weight of the squared-force penalty.
    :param target_range: half-width of the square the random target is drawn from.
    :param reset_noise_scale: half-width of the uniform noise on the initial position (a tenth on the velocity).
    :param render_mode: gymnasium render mode.
    :param kwargs: forwarded to :class:`~gymnasium.envs.mujoco.mujoco_env.MujocoEnv`.
    """

    metadata = {
        "render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"],
        "render_fps": 20,
    }

    def __init__(
        self,
        ctrl_cost_weight: float = POINT_MASS_CTRL_COST_WEIGHT,
        target_range: float = 1.0,
        reset_noise_scale: float = 0.1,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        utils.EzPickle.__init__(self, ctrl_cost_weight, target_range, reset_noise_scale, render_mode, **kwargs)
        self._ctrl_cost_weight = ctrl_cost_weight
        self._target_range = target_range
        self._reset_noise_scale = reset_noise_scale
        observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(6,), dtype=np.float64)
        kwargs.setdefault("default_camera_config", {"distance": 4.0, "elevation": -60.0, "lookat": np.zeros(3)})
        MujocoEnv.__init__(
            self,
            POINT_MASS_XML_PATH,
            POINT_MASS_FRAME_SKIP,
            observation_space=observation_space,
            render_mode=render_mode,
            **kwargs,
        )
        self._target_mocap = int(self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "target")])
        self._ctrl_low, self._ctrl_high = self.model.actuator_ctrlrange.T.copy()
        self._target = np.zeros(2)
        self._reset_options: dict[str, Any] = {}

    @property
    def target(self) -> NDArray[np.float64]:
        """Current target position (copy)."""
        return self._target.copy()

    def continuous_system(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Continuous-time model ``dx/dt = A x + B u`` of the state ``x = (position, velocity)``.

        Read from the compiled MuJoCo model (mass matrix, joint damping, motor gears) rather than from
        constants duplicated here, so it always describes the simulated physics.

        :return: ``A`` of shape (4, 4) and ``B`` of shape (4, 2).
        """
        nv, nu = self.model.nv, self.model.nu
        scratch = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, scratch)
        mass = np.zeros((nv, nv))
        mujoco.mj_fullM(self.model, scratch, mass)
        damping = np.diag(self.model.dof_damping)
        gear = np.zeros((nv, nu))
        for act in range(nu):
            dof = self.model.jnt_dofadr[self.model.actuator_trnid[act, 0]]
            gear[dof, act] = self.model.actuator_gear[act, 0]
        mass_inv = np.linalg.inv(mass)
        a = np.zeros((2 * nv, 2 * nv))
        a[:nv, nv:] = np.eye(nv)
        a[nv:, nv:] = -mass_inv @ damping
        b = np.zeros((2 * nv, nu))
        b[nv:] = mass_inv @ gear
        return a, b

    def discrete_system(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Exact zero-order-hold discretisation ``x_{t+1} = A' x_t + B' u_t`` over one env step.

        The model uses the RK4 integrator, whose error on this linear system is far below the
        observation noise of the Fig. 1 experiment, so this is the ground truth for system identification.

        :return: ``A'`` of shape (4, 4) and ``B'`` of shape (4, 2).
        """
        a, b = self.continuous_system()
        return zoh_discretize(a, b, self.dt)

    def _get_obs(self) -> NDArray[np.float64]:
        return np.concatenate([self.data.qpos, self.data.qvel, self._target]).astype(np.float64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict]:
        # MujocoEnv.reset does not hand options to reset_model, so stash them for it, checked: a misspelt key was
        # ignored (a random target instead of the asked one) and a NaN target reached the observations.
        options = dict(options or {})
        unknown = sorted(set(options) - {"target", "position"})
        if unknown:
            raise ValueError(f"Unknown reset option(s) {unknown}: PointMass takes 'target' and 'position', each (x, y)")
        for key, value in options.items():
            point = np.asarray(value, dtype=np.float64)
            if point.size != 2 or not np.isfinite(point).all():
                raise ValueError(f"reset option {key!r} must be 2 finite numbers (x, y), got {value!r}")
        self._reset_options = options
        return super().reset(seed=seed, options=options)

    def step(self, action: NDArray[np.float32]) -> tuple[NDArray[np.float64], np.float64, bool, bool, dict[str, np.float64]]:
        ctrl = clipped_action(action, self._ctrl_low, self._ctrl_high)
        self.do_simulation(ctrl, self.frame_skip)
        dist_sq = np.float64(np.sum((self.data.qpos - self._target) ** 2))
        ctrl_cost = np.float64(self._ctrl_cost_weight * np.sum(ctrl**2))
        info = {"distance": np.sqrt(dist_sq), "ctrl_cost": ctrl_cost}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), -(dist_sq + ctrl_cost), False, False, info

    def reset_model(self) -> NDArray[np.float64]:
        options = self._reset_options
        if "target" in options:
            self._target = np.asarray(options["target"], dtype=np.float64).reshape(2)
        else:
            self._target = self.np_random.uniform(-self._target_range, self._target_range, size=2)
        self.data.mocap_pos[self._target_mocap, :2] = self._target
        noise = self._reset_noise_scale
        if "position" in options:
            qpos = np.asarray(options["position"], dtype=np.float64).reshape(2)
            qvel = np.zeros(2)
        else:
            qpos = self.init_qpos + self.np_random.uniform(-noise, noise, size=2)
            qvel = self.init_qvel + self.np_random.uniform(-0.1 * noise, 0.1 * noise, size=2)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def _get_reset_info(self) -> dict[str, Any]:
        return {"distance": float(np.linalg.norm(self.data.qpos - self._target))}


def point_mass_reward(
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor,
    ctrl_cost_weight: float = POINT_MASS_CTRL_COST_WEIGHT,
) -> torch.Tensor:
    """Torch version of the ``PointMass-v0`` reward, for planning with a learned model.

    :param obs: observations before the step, shape (..., 6) (unused).
    :param action: forces, shape (..., 2); clipped to ``[-1, 1]`` like the env does.
    :param next_obs: observations after the step, shape (..., 6).
    :param ctrl_cost_weight: weight of the squared-force penalty.
    :return: rewards, shape (...).
    """
    del obs
    dist_sq = ((next_obs[..., 0:2] - next_obs[..., 4:6]) ** 2).sum(dim=-1)
    return -(dist_sq + ctrl_cost_weight * (action.clamp(-1.0, 1.0) ** 2).sum(dim=-1))


def point_mass_termination(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``PointMass-v0`` never terminates.

    :param obs: observations before the step, shape (..., 6).
    :param action: actions, shape (..., 2).
    :param next_obs: observations after the step, shape (..., 6).
    :return: all-False boolean tensor, shape (...).
    """
    del obs, action
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
