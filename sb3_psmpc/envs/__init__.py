"""MuJoCo environments of the paper, registered with gymnasium when this package is imported.

* ``sb3_psmpc/Arm7DoFReach-v0``: 7-DoF torque-controlled arm reaching a random goal, 150-step episodes.
* ``sb3_psmpc/PointMass-v0``: force-actuated planar point mass driven to a target, 200-step episodes.
"""

from __future__ import annotations

import gymnasium

from sb3_psmpc.envs.arm import Arm7DoFReachEnv
from sb3_psmpc.envs.kinematics import (
    arm_end_effector,
    arm_fingertip_to_goal,
    arm_fingertip_to_goal_numpy,
    arm_reward,
    arm_termination,
)
from sb3_psmpc.envs.point_mass import PointMassEnv, point_mass_reward, point_mass_termination

__all__ = [
    "ARM_REACH_ID",
    "POINT_MASS_ID",
    "Arm7DoFReachEnv",
    "PointMassEnv",
    "arm_end_effector",
    "arm_fingertip_to_goal",
    "arm_fingertip_to_goal_numpy",
    "arm_reward",
    "arm_termination",
    "point_mass_reward",
    "point_mass_termination",
]

ARM_REACH_ID = "sb3_psmpc/Arm7DoFReach-v0"
POINT_MASS_ID = "sb3_psmpc/PointMass-v0"


def _register() -> None:
    # Guard against re-registration (e.g. importlib.reload), which gymnasium would warn about.
    if ARM_REACH_ID not in gymnasium.registry:
        gymnasium.register(id=ARM_REACH_ID, entry_point="sb3_psmpc.envs.arm:Arm7DoFReachEnv", max_episode_steps=150)
    if POINT_MASS_ID not in gymnasium.registry:
        gymnasium.register(id=POINT_MASS_ID, entry_point="sb3_psmpc.envs.point_mass:PointMassEnv", max_episode_steps=200)


_register()


def _register_rewards() -> None:
    # Our envs' rewards are exact batched torch functions: tell the planner about them by env id. A user's own
    # register_reward for one of these ids, made before this module was first imported, is kept, not replaced.
    from sb3_psmpc.rewards import ACTOR_FEATURES, REWARD_SPECS, register_actor_features, register_reward

    if ARM_REACH_ID not in REWARD_SPECS:
        register_reward(
            ARM_REACH_ID,
            arm_reward,
            None,
            "exact: batched forward kinematics in torch",
            exact=True,
            env_kwargs=("ctrl_cost_weight",),
        )
    if POINT_MASS_ID not in REWARD_SPECS:
        register_reward(POINT_MASS_ID, point_mass_reward, None, "exact", exact=True, env_kwargs=("ctrl_cost_weight",))
    if "arm_fingertip_to_goal" not in ACTOR_FEATURES:
        register_actor_features("arm_fingertip_to_goal", arm_fingertip_to_goal, arm_fingertip_to_goal_numpy)


_register_rewards()
