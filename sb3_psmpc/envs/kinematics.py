"""Batched torch forward kinematics, reward and termination of the 7-DoF reaching arm.

These functions let a planner evaluate the *true* task reward on states predicted by a learned
dynamics model (the paper's cost ``||g(x) - x_goal||^2 + 0.01 ||u||^2`` needs the end-effector
position ``g(x)``, which is not part of the observation). They are built from the same constants
as the MuJoCo asset (:mod:`sb3_psmpc.envs.arm_model`).

Observation layout (17 numbers): ``[goal xyz (3), joint angles (7), joint velocities (7)]``.
"""

from __future__ import annotations

import torch

from sb3_psmpc.envs.arm_model import ARM_BASE_POS, ARM_END_EFFECTOR_OFFSET, ARM_JOINTS

__all__ = [
    "ARM_CTRL_COST_WEIGHT",
    "ARM_N_JOINTS",
    "ARM_OBS_DIM",
    "arm_end_effector",
    "arm_reward",
    "arm_termination",
]

ARM_N_JOINTS = len(ARM_JOINTS)
ARM_OBS_DIM = 3 + 2 * ARM_N_JOINTS
ARM_CTRL_COST_WEIGHT = 0.01

_GOAL = slice(0, 3)
_QPOS = slice(3, 3 + ARM_N_JOINTS)


def _axis_rotation(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula ``I + sin(q) K + (1 - cos(q)) K^2`` for a fixed unit axis and batched angles.

    :param axis: unit rotation axis, shape (3,).
    :param angle: angles, shape (...).
    :return: rotation matrices, shape (..., 3, 3).
    """
    x, y, z = axis.unbind()
    zero = torch.zeros((), dtype=axis.dtype, device=axis.device)
    skew = torch.stack([torch.stack([zero, -z, y]), torch.stack([z, zero, -x]), torch.stack([-y, x, zero])])
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    s = torch.sin(angle)[..., None, None]
    c = torch.cos(angle)[..., None, None]
    return eye + s * skew + (1.0 - c) * (skew @ skew)


def arm_end_effector(joint_angles: torch.Tensor) -> torch.Tensor:
    """Forward kinematics: end-effector (fingertip site) position in the world frame.

    :param joint_angles: joint angles in radians, shape (..., 7), in the order of ``ARM_JOINTS``.
    :return: positions, shape (..., 3), in the dtype/device of the input (integers are promoted to the
        default float dtype).
    """
    if joint_angles.shape[-1] != ARM_N_JOINTS:
        raise ValueError(f"expected joint angles of shape (..., {ARM_N_JOINTS}), got {tuple(joint_angles.shape)}")
    q = joint_angles if joint_angles.is_floating_point() else joint_angles.to(torch.get_default_dtype())

    def vec(values: tuple[float, float, float]) -> torch.Tensor:
        return torch.tensor(values, dtype=q.dtype, device=q.device)

    batch = q.shape[:-1]
    rot = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, 3, 3)
    pos = vec(ARM_BASE_POS).expand(*batch, 3)
    for i, joint in enumerate(ARM_JOINTS):
        # Co-located joints (offset 0) are common in the chain; skipping them saves a batched matmul each.
        if any(joint.offset):
            pos = pos + (rot @ vec(joint.offset)[:, None])[..., 0]
        rot = rot @ _axis_rotation(vec(joint.axis), q[..., i])
    return pos + (rot @ vec(ARM_END_EFFECTOR_OFFSET)[:, None])[..., 0]


def arm_reward(
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor,
    ctrl_cost_weight: float = ARM_CTRL_COST_WEIGHT,
) -> torch.Tensor:
    """Reward of ``Arm7DoFReach-v0``: ``-(||g(next_obs) - goal||^2 + ctrl_cost_weight * ||clip(u)||^2)``.

    The distance uses the end effector *after* the step and the action is clipped to the
    actuator range ``[-1, 1]`` exactly as the environment does, so this equals the env reward.

    :param obs: observations before the step, shape (..., 17) (unused: the reward depends on the next state).
    :param action: actions, shape (..., 7).
    :param next_obs: observations after the step, shape (..., 17).
    :param ctrl_cost_weight: weight of the squared-torque penalty (0.01 in the paper).
    :return: rewards, shape (...).
    """
    del obs
    goal = next_obs[..., _GOAL]
    ee = arm_end_effector(next_obs[..., _QPOS])
    dist_sq = ((ee - goal) ** 2).sum(dim=-1)
    ctrl_cost = (action.clamp(-1.0, 1.0) ** 2).sum(dim=-1)
    return -(dist_sq + ctrl_cost_weight * ctrl_cost)


def arm_fingertip_to_goal(obs: torch.Tensor) -> torch.Tensor:
    """Actor features of ``Arm7DoFReach-v0``: the fingertip's offset from the goal, ``g(x) - goal``, shape (..., 3).

    The observation holds the goal and the joint angles but not where the fingertip is; an actor that must infer
    ``g(x)`` from 100-odd goals of training generalises poorly to new ones (docs/benchmarks.md, "Distillation",
    twenty-third session), while the planner computes it exactly. Registered as ``obs_features="arm_fingertip_to_goal"``.

    :param obs: observations, shape (..., 17).
    """
    return arm_end_effector(obs[..., _QPOS]) - obs[..., _GOAL]


def arm_termination(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Termination function of ``Arm7DoFReach-v0``: the task never terminates (only the time limit truncates).

    :param obs: observations before the step, shape (..., 17).
    :param action: actions, shape (..., 7).
    :param next_obs: observations after the step, shape (..., 17).
    :return: all-False boolean tensor, shape (...).
    """
    del obs, action
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
