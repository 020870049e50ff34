"""``sb3_psmpc/Arm7DoFReach-v0``: a torque-controlled 7-DoF arm reaching a random goal (paper Sec. V-A)."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from numpy.typing import NDArray

from sb3_psmpc.envs.actions import clipped_action
from sb3_psmpc.envs.arm_model import ARM_FRAME_SKIP, ARM_JOINTS, ARM_TIMESTEP, ARM_XML_PATH
from sb3_psmpc.envs.kinematics import ARM_CTRL_COST_WEIGHT, ARM_OBS_DIM

__all__ = ["Arm7DoFReachEnv"]


class Arm7DoFReachEnv(MujocoEnv, utils.EzPickle):
    """Reach a random, reachable goal with the fingertip of a 7-joint torque-controlled arm.

    * Observation (17): goal position (3), joint angles (7), joint velocities (7).
    * Action (7): motor commands in ``[-1, 1]`` (clipped), scaled by each motor's gear.
    * Reward: ``-(||g(x') - x_goal||^2 + ctrl_cost_weight * ||u||^2)`` with ``g(x')`` the end-effector
      position after the step; :func:`sb3_psmpc.envs.kinematics.arm_reward` computes the same value in torch.
    * The goal is the fingertip position of joint angles drawn uniformly inside the joint limits, so it is
      always reachable; the angles are returned in the reset ``info`` as ``goal_joint_angles``.
    * Never terminates; registration adds a 150-step time limit.

    :param ctrl_cost_weight: weight of the squared-action penalty.
    :param reset_noise_scale: half-width of the uniform noise added to the initial joint angles
        (the velocities get a tenth of it).
    :param render_mode: gymnasium render mode.
    :param kwargs: forwarded to :class:`~gymnasium.envs.mujoco.mujoco_env.MujocoEnv` (e.g. ``width``, ``height``).
    """

    metadata = {
        "render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"],
        "render_fps": int(round(1.0 / (ARM_TIMESTEP * ARM_FRAME_SKIP))),
    }

    def __init__(
        self,
        ctrl_cost_weight: float = ARM_CTRL_COST_WEIGHT,
        reset_noise_scale: float = 0.1,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        utils.EzPickle.__init__(self, ctrl_cost_weight, reset_noise_scale, render_mode, **kwargs)
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(ARM_OBS_DIM,), dtype=np.float64)
        kwargs.setdefault("default_camera_config", {"distance": 3.0, "elevation": -25.0, "lookat": np.zeros(3)})
        MujocoEnv.__init__(
            self, ARM_XML_PATH, ARM_FRAME_SKIP, observation_space=observation_space, render_mode=render_mode, **kwargs
        )
        self._ee_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self._goal_mocap = int(self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "goal")])
        self._ctrl_low, self._ctrl_high = self.model.actuator_ctrlrange.T.copy()
        self._joint_low = np.array([j.joint_range[0] for j in ARM_JOINTS])
        self._joint_high = np.array([j.joint_range[1] for j in ARM_JOINTS])
        self._goal = np.zeros(3)
        self._goal_qpos = np.zeros(len(ARM_JOINTS))

    @property
    def goal(self) -> NDArray[np.float64]:
        """Current goal position (copy)."""
        return self._goal.copy()

    def end_effector_position(self) -> NDArray[np.float64]:
        """Fingertip position for the current joint angles, from MuJoCo's own kinematics.

        :return: position, shape (3,).
        """
        return self.data.site_xpos[self._ee_site].copy()

    def forward_kinematics(self, joint_angles: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fingertip position MuJoCo computes for ``joint_angles``; the simulation state is left untouched.

        :param joint_angles: joint angles, shape (7,).
        :return: position, shape (3,).
        """
        scratch = mujoco.MjData(self.model)
        scratch.qpos[:] = joint_angles
        mujoco.mj_kinematics(self.model, scratch)
        return scratch.site_xpos[self._ee_site].copy()

    def _get_obs(self) -> NDArray[np.float64]:
        return np.concatenate([self._goal, self.data.qpos, self.data.qvel]).astype(np.float64)

    def step(self, action: NDArray[np.float32]) -> tuple[NDArray[np.float64], np.float64, bool, bool, dict[str, np.float64]]:
        ctrl = clipped_action(action, self._ctrl_low, self._ctrl_high)
        self.do_simulation(ctrl, self.frame_skip)
        # mj_step computes positions *before* integrating, so site_xpos would lag one physics step
        # behind qpos; refresh it so the reward is g(x_{t+1}), matching arm_reward on next_obs.
        mujoco.mj_kinematics(self.model, self.data)
        ee = self.data.site_xpos[self._ee_site]
        dist_sq = np.float64(np.sum((ee - self._goal) ** 2))
        ctrl_cost = np.float64(self._ctrl_cost_weight * np.sum(ctrl**2))
        reward = -(dist_sq + ctrl_cost)
        info = {"distance": np.sqrt(dist_sq), "ctrl_cost": ctrl_cost}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, False, False, info

    def reset_model(self) -> NDArray[np.float64]:
        self._goal_qpos = self.np_random.uniform(self._joint_low, self._joint_high)
        self._goal = self.forward_kinematics(self._goal_qpos)
        self.data.mocap_pos[self._goal_mocap] = self._goal
        noise = self._reset_noise_scale
        qpos = self.init_qpos + self.np_random.uniform(-noise, noise, size=self.model.nq)
        qvel = self.init_qvel + self.np_random.uniform(-0.1 * noise, 0.1 * noise, size=self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def _get_reset_info(self) -> dict[str, Any]:
        return {
            "distance": float(np.linalg.norm(self.data.site_xpos[self._ee_site] - self._goal)),
            "goal_joint_angles": self._goal_qpos.copy(),
        }
