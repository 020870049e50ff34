"""Batched torch forward kinematics, reward and termination of the 7-DoF reaching arm.

These functions let a planner evaluate the *true* task reward on states predicted by a learned
dynamics model (the paper's cost ``||g(x) - x_goal||^2 + 0.01 ||u||^2`` needs the end-effector
position ``g(x)``, which is not part of the observation). They are built from the same constants
as the MuJoCo asset (:mod:`sb3_psmpc.envs.arm_model`).

Observation layout (17 numbers): ``[goal xyz (3), joint angles (7), joint velocities (7)]``.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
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


def _fk_constants(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
    """:func:`_fk_constants_of_mode` for the current inference mode: tensors made under ``inference_mode`` (the
    planner's) cannot be saved for backward, so a gradient through the kinematics after a plan would raise."""
    return _fk_constants_of_mode(dtype, device, torch.is_inference_mode_enabled())


# Cached per (dtype, device): creating these small tensors on every call cost more than the kinematics of one state.
@functools.cache
def _fk_constants_of_mode(dtype: torch.dtype, device: torch.device, inference: bool) -> tuple[torch.Tensor, ...]:
    """``K`` and ``K^2`` of each joint axis (Rodrigues: ``R(q) = I + sin(q) K + (1 - cos(q)) K^2`` for a unit axis),
    shape (7, 3, 3) each, stacked so that one batched expression gives all seven rotations; the joint offsets
    (7, 3, 1), the base position (3,) and the fingertip offset (3, 1)."""
    skews = []
    for joint in ARM_JOINTS:
        x, y, z = joint.axis
        skews.append([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    skew = torch.tensor(skews, dtype=torch.float64)
    offsets = torch.tensor([joint.offset for joint in ARM_JOINTS], dtype=torch.float64)[..., None]
    base_pos = torch.tensor(ARM_BASE_POS, dtype=torch.float64)
    end_offset = torch.tensor(ARM_END_EFFECTOR_OFFSET, dtype=torch.float64)[:, None]
    constants = (skew, skew @ skew, offsets, base_pos, end_offset)
    return tuple(c.to(dtype=dtype, device=device) for c in constants)


@functools.cache
def _fk_constants_numpy() -> tuple[np.ndarray, ...]:
    """:func:`_fk_constants` in float64 NumPy, and the identity."""
    return (*(c.numpy() for c in _fk_constants(torch.float64, torch.device("cpu"))), np.eye(3))


def arm_end_effector(joint_angles: torch.Tensor) -> torch.Tensor:
    """Forward kinematics: end-effector (fingertip site) position in the world frame.

    :param joint_angles: joint angles in radians, shape (..., 7), in the order of ``ARM_JOINTS``.
    :return: positions, shape (..., 3), in the dtype/device of the input (integers are promoted to the
        default float dtype).
    """
    if joint_angles.shape[-1] != ARM_N_JOINTS:
        raise ValueError(f"expected joint angles of shape (..., {ARM_N_JOINTS}), got {tuple(joint_angles.shape)}")
    q = joint_angles if joint_angles.is_floating_point() else joint_angles.to(torch.get_default_dtype())
    skew, skew_sq, offsets, base_pos, end_offset = _fk_constants(q.dtype, q.device)
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    # All seven joint rotations at once, shape (..., 7, 3, 3).
    rotations = eye + torch.sin(q)[..., None, None] * skew + (1.0 - torch.cos(q))[..., None, None] * skew_sq
    return _chain(rotations, offsets, base_pos.expand(*q.shape[:-1], 3), end_offset)


def _chain(rotations: Any, offsets: Any, pos: Any, end_offset: Any) -> Any:
    """The fingertip from the joint rotations (..., 7, 3, 3), down the chain: the same code for torch and NumPy."""
    rot = None  # the identity before the first joint
    for i, joint in enumerate(ARM_JOINTS):
        # Co-located joints (offset 0) are common in the chain; skipping them saves a batched matmul each.
        if any(joint.offset):
            pos = pos + (offsets[i, :, 0] if rot is None else (rot @ offsets[i])[..., 0])
        rot = rotations[..., i, :, :] if rot is None else rot @ rotations[..., i, :, :]
    assert rot is not None
    return pos + (rot @ end_offset)[..., 0]


def arm_end_effector_numpy(joint_angles: np.ndarray) -> np.ndarray:
    """:func:`arm_end_effector` in NumPy (float64), for single observations: an actor acting on one state at a time
    pays torch's per-operation overhead on every one of the ~25 small operations (NumPy's is ~10x smaller).

    :param joint_angles: joint angles in radians, shape (..., 7).
    :return: positions, shape (..., 3), float64.
    """
    q = np.asarray(joint_angles, dtype=np.float64)
    if q.shape[-1] != ARM_N_JOINTS:
        raise ValueError(f"expected joint angles of shape (..., {ARM_N_JOINTS}), got {q.shape}")
    skew, skew_sq, offsets, base_pos, end_offset, eye = _fk_constants_numpy()
    rotations = eye + np.sin(q)[..., None, None] * skew + (1.0 - np.cos(q))[..., None, None] * skew_sq
    return _chain(rotations, offsets, np.broadcast_to(base_pos, (*q.shape[:-1], 3)), end_offset)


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


def arm_fingertip_to_goal_numpy(obs: np.ndarray) -> np.ndarray:
    """:func:`arm_fingertip_to_goal` in NumPy (float64): the actor's fast path for one observation."""
    obs = np.asarray(obs)
    return arm_end_effector_numpy(obs[..., _QPOS]) - obs[..., _GOAL]


def arm_termination(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Termination function of ``Arm7DoFReach-v0``: the task never terminates (only the time limit truncates).

    :param obs: observations before the step, shape (..., 17).
    :param action: actions, shape (..., 7).
    :param next_obs: observations after the step, shape (..., 17).
    :return: all-False boolean tensor, shape (...).
    """
    del obs, action
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
