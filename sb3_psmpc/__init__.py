"""sb3-psmpc: Model Predictive Control with Posterior Sampling for Stable-Baselines3."""

from sb3_psmpc.buffers import TransitionBuffer
from sb3_psmpc.callbacks import ActorEvalCallback
from sb3_psmpc.dynamics import ProbabilisticEnsemble
from sb3_psmpc.hyperparams import load_hyperparams
from sb3_psmpc.planning import CEMOptimizer, ICEMOptimizer, Planner, RandomShootingOptimizer, TrajectoryEvaluator
from sb3_psmpc.policies import ActorPolicy, MPCPolicy
from sb3_psmpc.psmpc import MPC, PSMPC
from sb3_psmpc.rewards import get_reward_spec, register_reward

__version__ = "0.1.0"

__all__ = [
    "PSMPC",
    "MPC",
    "MPCPolicy",
    "ActorPolicy",
    "ActorEvalCallback",
    "ProbabilisticEnsemble",
    "TransitionBuffer",
    "Planner",
    "TrajectoryEvaluator",
    "CEMOptimizer",
    "ICEMOptimizer",
    "RandomShootingOptimizer",
    "get_reward_spec",
    "register_reward",
    "load_hyperparams",
    "__version__",
]
