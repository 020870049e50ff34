"""Reward and termination functions the planner evaluates on predicted transitions.

Each function is a batched torch function of ``(obs, action, next_obs)`` (shapes ``(N, obs_dim)``,
``(N, act_dim)``, ``(N, obs_dim)``, or more leading dims than ``N``) returning shape ``(N,)`` (the leading dims):
float rewards, or bools for terminations. They are exact re-statements of the gymnasium envs' own rewards in terms
of what the observation holds; where the observation lacks a quantity (the x position of the locomotion envs), the
nearest observed one is used and ``tests/test_rewards.py`` measures the difference.

Look-up is by env id (:func:`get_reward_spec`); a user ``reward_fn``/``termination_fn`` overrides; an env with
neither makes the ensemble learn the reward (see ``PSMPC``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th

__all__ = [
    "RewardSpec",
    "REWARD_SPECS",
    "PLANNING_REWARDS",
    "FIT_FILTERS",
    "PLANNING_TERMINATIONS",
    "get_reward_spec",
    "changed_reward_kwargs",
    "register_reward",
    "resolve_reward_fn",
    "resolve_fit_filter",
    "resolve_termination_fn",
    "ACTOR_FEATURES",
    "ACTOR_FEATURES_NUMPY",
    "register_actor_features",
    "resolve_actor_features",
    "is_goal_space",
    "goal_layout",
    "GoalEnvReward",
]

TransitionFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
#: A batched NumPy ``(obs, actions, next_obs) -> (N,) bool`` mask of the transitions the model is fitted on.
FitFilter = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: A batched torch ``(N, obs_dim) -> (N, k)`` function of observations whose outputs join them as actor inputs.
ObsFeatureFn = Callable[[th.Tensor], th.Tensor]


@dataclass(frozen=True)
class RewardSpec:
    """The reward and (optional) termination function of one env, and a note on how exact they are.

    ``exact``: the env's own reward to float rounding. The first model fit checks the looked-up reward against the
    rewards the env returned: strictly for an exact one, loosely (mean error, correlation) for an approximate one.
    """

    reward_fn: TransitionFn
    termination_fn: TransitionFn | None = None
    note: str = "exact"
    exact: bool = True
    #: The env's constructor arguments the two functions assume at their registered values (weights, healthy ranges,
    #: the observation's layout): an env made with another value of one is not planned with them (see
    #: :func:`changed_reward_kwargs`).
    env_kwargs: tuple[str, ...] = ()


# ---------------------------------------------------------------- classic control
def pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    # The env charges the state *before* the step: cost = theta^2 + 0.1 thdot^2 + 0.001 u^2, u clipped to +-2.
    theta = th.atan2(obs[..., 1], obs[..., 0])
    torque = action[..., 0].clamp(-2.0, 2.0)
    return -(theta**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * torque**2)


def mountain_car_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return (next_obs[..., 0] >= 0.45) & (next_obs[..., 1] >= 0.0)


def mountain_car_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    # +100 on reaching the flag, minus 0.1 a^2 on the (unclipped) action, as MountainCarContinuous-v0.
    return 100.0 * mountain_car_termination(obs, action, next_obs).float() - 0.1 * action[..., 0] ** 2


# ---------------------------------------------------------------- MuJoCo v5
def inverted_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return (next_obs[..., 1].abs() > 0.2) | ~th.isfinite(next_obs).all(dim=-1)


def inverted_pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return (~inverted_pendulum_termination(obs, action, next_obs)).float()


def inverted_pendulum_centered_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """A *planning* reward for InvertedPendulum-v5: the env's reward minus ``0.1 x_cart^2``.

    The env pays 1 per upright step whatever the cart does, so every candidate that keeps the pole up within the
    horizon ties, and the plan wanders: measured here (seed 0, YAML config), the cart drifted onto its rail at
    x = 1 and the pole fell after 71-183 steps although the model was accurate. The small centring term breaks
    the ties and costs less over the horizon than one fallen step. It does not stop every slow drift: models whose
    one-step cart error stayed below 0.02 still planned the cart onto the rail; a cart-velocity term and a longer
    horizon rescued those models but not a fresh 3-seed sweep (``benchmarks/ip_planning_reward.py``,
    docs/benchmarks.md, fourth session). Evaluation still uses the env's reward.
    """
    return inverted_pendulum_reward(obs, action, next_obs) - 0.1 * next_obs[..., 0] ** 2


def reacher_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    # v5 charges the state after the step; next_obs[8:10] is fingertip - target in the plane. The control
    # weight is 1, the default of gymnasium's reacher_v5.py (its docstring says 0.1; the code, and so the env, 1).
    return -next_obs[..., 8:10].norm(dim=-1) - 1.0 * (action**2).sum(dim=-1)


def _pusher_reward(action: th.Tensor, next_obs: th.Tensor, behind: float) -> th.Tensor:
    """Pusher-v5's reward with the tip's target ``behind`` m behind the object's centre, away from the goal (0: the
    object's centre itself, the env's own reward)."""
    tips, obj, goal = next_obs[..., 14:17], next_obs[..., 17:20], next_obs[..., 20:23]
    reach = obj
    if behind:
        away = obj - goal
        reach = obj + behind * away / away.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    return -(obj - goal).norm(dim=-1) - 0.5 * (reach - tips).norm(dim=-1) - 0.1 * (action**2).sum(dim=-1)


def pusher_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return _pusher_reward(action, next_obs, behind=0.0)


def pusher_behind_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """A *planning* reward for Pusher-v5: the env's reward with the fingertip drawn to a point behind the object.

    The env's ``-0.5 ||tip - object||`` pulls the gripper onto the object from any side; a planner that follows it
    hovers at the object without pushing it (our CEM with the simulator itself as the model: object-goal part
    no better than leaving the object alone, ``benchmarks/oracle_planner.py``). Here the tip is drawn to the point
    ``PUSHER_BEHIND`` m behind the object's centre on the line from the goal, where a push moves the object
    towards the goal. Evaluation still uses the env's reward.
    """
    return _pusher_reward(action, next_obs, behind=PUSHER_BEHIND)


#: How far behind the object's centre (m) ``pusher_behind`` draws the tip: the object's radius (0.05) plus the
#: gripper's capsule (0.02).
PUSHER_BEHIND = 0.07


def _frame_velocity(obs: th.Tensor, next_obs: th.Tensor, index: int) -> th.Tensor:
    # The locomotion envs reward (x_after - x_before) / dt over a frame of several substeps, but the x position
    # is not observed. The trapezoid rule on the observed start and end velocities estimates the mean velocity
    # over the frame better than the end velocity alone (tests/test_rewards.py measures both errors).
    return 0.5 * (obs[..., index] + next_obs[..., index])


def half_cheetah_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return _frame_velocity(obs, next_obs, 8) - 0.1 * (action**2).sum(dim=-1)


def hopper_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    # The env's |state| < 100 test is on the raw state; the observation clips the velocities to +-10, so that part
    # cannot fire here (nor, with realistic dynamics, in the env).
    z, angle = next_obs[..., 0], next_obs[..., 1]
    state_ok = ((next_obs[..., 1:] > -100.0) & (next_obs[..., 1:] < 100.0)).all(dim=-1)
    # healthy_z_range is (0.7, inf), open at both ends: a diverged model rollout at z = inf is not healthy.
    healthy = state_ok & (z > 0.7) & (z < float("inf")) & (angle > -0.2) & (angle < 0.2)
    return ~healthy


def hopper_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    healthy = (~hopper_termination(obs, action, next_obs)).float()
    return _frame_velocity(obs, next_obs, 5) + healthy - 1e-3 * (action**2).sum(dim=-1)


def walker_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    z, angle = next_obs[..., 0], next_obs[..., 1]
    return ~((z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0))


def walker_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    healthy = (~walker_termination(obs, action, next_obs)).float()
    return _frame_velocity(obs, next_obs, 8) + healthy - 1e-3 * (action**2).sum(dim=-1)


def swimmer_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return _frame_velocity(obs, next_obs, 3) - 1e-4 * (action**2).sum(dim=-1)


_LOCOMOTION_NOTE = "approximate: mean of observed start/end x velocity for the env's finite difference over the frame"

_LOCOMOTION = ("forward_reward_weight", "ctrl_cost_weight", "exclude_current_positions_from_observation")
_HEALTH = ("healthy_reward", "terminate_when_unhealthy", "healthy_z_range", "healthy_angle_range")

REWARD_SPECS: dict[str, RewardSpec] = {
    "Pendulum-v1": RewardSpec(pendulum_reward, None),
    "MountainCarContinuous-v0": RewardSpec(mountain_car_reward, mountain_car_termination, env_kwargs=("goal_velocity",)),
    "InvertedPendulum-v5": RewardSpec(inverted_pendulum_reward, inverted_pendulum_termination),
    "Reacher-v5": RewardSpec(reacher_reward, None, env_kwargs=("reward_dist_weight", "reward_control_weight")),
    "Pusher-v5": RewardSpec(
        pusher_reward, None, env_kwargs=("reward_near_weight", "reward_dist_weight", "reward_control_weight")
    ),
    "HalfCheetah-v5": RewardSpec(half_cheetah_reward, None, _LOCOMOTION_NOTE, exact=False, env_kwargs=_LOCOMOTION),
    "Hopper-v5": RewardSpec(
        hopper_reward,
        hopper_termination,
        _LOCOMOTION_NOTE,
        exact=False,
        env_kwargs=(*_LOCOMOTION, *_HEALTH, "healthy_state_range"),
    ),
    "Walker2d-v5": RewardSpec(
        walker_reward, walker_termination, _LOCOMOTION_NOTE, exact=False, env_kwargs=(*_LOCOMOTION, *_HEALTH)
    ),
    "Swimmer-v5": RewardSpec(swimmer_reward, None, _LOCOMOTION_NOTE, exact=False, env_kwargs=_LOCOMOTION),
}


#: Planning rewards that differ from the env's own on purpose (named in YAML as ``reward_fn: <name>``).
PLANNING_REWARDS: dict[str, TransitionFn] = {
    "inverted_pendulum_centered": inverted_pendulum_centered_reward,
    "pusher_behind": pusher_behind_reward,
}


#: InvertedPendulum-v5's cart stops on a joint limit at |x| = 1.
INVERTED_PENDULUM_RAIL = 1.0
#: Where the off-rail fit filter stops and the rail termination starts: 5 cm from the rail. One constant, so that
#: the planner's terminal region is exactly where the filtered model has no data.
INVERTED_PENDULUM_FIT_EDGE = INVERTED_PENDULUM_RAIL - 0.05


def inverted_pendulum_off_rail(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """Fit filter for InvertedPendulum-v5: the transitions that start and end with the cart 5 cm or more off its rail.

    An impact on the rail (the slider's joint limit) kicks the pole's angular velocity by up to ~5 rad/s within
    one step, ten times the spread of the free deltas. Those transitions were 3% of a 3,000-step buffer, yet fresh
    fits of two such buffers predicted the velocities 13-49x worse with them than without (3.1-7.8% against
    0.16-0.25% relative error; ``benchmarks/ip_rail_fit.py``). Without them the model extrapolates the free dynamics
    past the rail, so plan with :func:`inverted_pendulum_rail_termination` beside it.

    **Not in the YAML: the better model planned worse.** Trained with this filter and that termination, 3 seeds
    scored 57.5 / 65.0 / 58.4 at 3,000 steps, against 1000.0 / 960.9 / 220.2 without (docs/benchmarks.md,
    seventeenth session). Why is not established. The model foresees its own plans (over the 15 steps, to 0.006 in
    x), so the planner intends the drift. Neither 5-10x its predicted noise nor a cost on the last planned state
    stopped it; a longer horizon did not either, and a search of 6 CEM iterations kept 2 episodes of 5.
    """
    return (np.abs(obs[:, 0]) < INVERTED_PENDULUM_FIT_EDGE) & (np.abs(next_obs[:, 0]) < INVERTED_PENDULUM_FIT_EDGE)


def inverted_pendulum_rail_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """A *planning* termination for InvertedPendulum-v5: the env's, or the cart where :func:`inverted_pendulum_off_rail`
    stops fitting the model (5 cm from its rail).

    Fitted without the rail's impacts, the model runs the cart through the rail as if it were not there (with the
    filter alone two seeds scored 53.5 and 57.8), so the planner has to be told that the rail ends the episode. The
    env does not end it there, but a pole is seldom saved once the cart hits the rail. On a model that balances,
    this termination cost nothing (500 of 500 steps in 5 episodes; docs/benchmarks.md, seventeenth session).
    """
    near_rail = next_obs[..., 0].abs() >= INVERTED_PENDULUM_FIT_EDGE
    return inverted_pendulum_termination(obs, action, next_obs) | near_rail


#: Planning terminations that differ from the env's own on purpose (named in YAML as ``termination_fn: <name>``).
PLANNING_TERMINATIONS: dict[str, TransitionFn] = {"inverted_pendulum_rail": inverted_pendulum_rail_termination}


#: Fit filters named in YAML as ``fit_filter: <name>`` (see ``PSMPC``'s ``fit_filter``).
FIT_FILTERS: dict[str, FitFilter] = {"inverted_pendulum_off_rail": inverted_pendulum_off_rail}


def resolve_named(value: Any, registry: dict[str, Any], what: str) -> Any:
    """``value`` if a callable (or ``None``), else the entry of ``registry`` it names (every name look-up of the
    package: rewards, terminations, fit filters, terminal costs)."""
    if value is None or callable(value):
        return value
    if value not in registry:
        raise ValueError(f"Unknown {what} name {value!r}; known names: {sorted(registry)}")
    return registry[value]


def resolve_fit_filter(fit_filter: FitFilter | str | None) -> FitFilter | None:
    """A callable as given, or the fit filter named by a string (see :data:`FIT_FILTERS`)."""
    return resolve_named(fit_filter, FIT_FILTERS, "fit_filter")


def resolve_termination_fn(termination_fn: TransitionFn | str | None) -> TransitionFn | None:
    """A callable as given, or the planning termination named by a string (see :data:`PLANNING_TERMINATIONS`)."""
    return resolve_named(termination_fn, PLANNING_TERMINATIONS, "termination_fn")


def resolve_reward_fn(reward_fn: TransitionFn | str | None) -> TransitionFn | None:
    """A callable as given, or the planning reward named by a string (see :data:`PLANNING_REWARDS`)."""
    return resolve_named(reward_fn, PLANNING_REWARDS, "reward_fn")


#: Extra actor inputs named as ``ActorPolicy(obs_features=<name>)``; our envs add theirs on import of ``sb3_psmpc.envs``.
ACTOR_FEATURES: dict[str, ObsFeatureFn] = {}
#: NumPy twins of some of them, for the actor's single-observation fast path.
ACTOR_FEATURES_NUMPY: dict[str, Callable[[np.ndarray], np.ndarray]] = {}


def register_actor_features(
    name: str, features_fn: ObsFeatureFn, numpy_fn: Callable[[np.ndarray], np.ndarray] | None = None
) -> None:
    """Make ``features_fn`` (a batched torch function ``(N, obs_dim) -> (N, k)``) nameable as actor inputs.

    :param numpy_fn: the same function on NumPy arrays, if there is one: the actor's deterministic CPU ``predict``
        then computes the features without torch (faster for one observation)
    """
    ACTOR_FEATURES[name] = features_fn
    if numpy_fn is not None:
        ACTOR_FEATURES_NUMPY[name] = numpy_fn
    else:
        ACTOR_FEATURES_NUMPY.pop(name, None)


def resolve_actor_features(obs_features: ObsFeatureFn | str | None) -> ObsFeatureFn | None:
    """A callable as given, or the actor features named by a string (see :data:`ACTOR_FEATURES`)."""
    if isinstance(obs_features, str) and obs_features not in ACTOR_FEATURES:
        import sb3_psmpc.envs  # noqa: F401  (our envs register their features when imported)
    return resolve_named(obs_features, ACTOR_FEATURES, "obs_features")


def register_reward(
    env_id: str,
    reward_fn: TransitionFn,
    termination_fn: TransitionFn | None = None,
    note: str = "",
    exact: bool = False,
    env_kwargs: Iterable[str] = (),
) -> None:
    """Make ``PSMPC`` plan with ``reward_fn`` (and ``termination_fn``) whenever it meets ``env_id``.

    :param exact: ``reward_fn`` is the env's reward to float rounding, so the first fit checks it strictly; by default
        it is checked as an approximation (see :class:`RewardSpec`)
    :param env_kwargs: the env's constructor arguments the functions assume at their registered values: ``PSMPC``
        does not use them for an env made with another value of one of these
    """
    if isinstance(env_kwargs, str):  # tuple("ctrl_cost_weight") would be its letters: the check would never fire
        raise TypeError(f"register_reward: env_kwargs must be a tuple of argument names, got {env_kwargs!r}")
    env_kwargs = tuple(env_kwargs)
    if not all(isinstance(name, str) for name in env_kwargs):
        raise TypeError(f"register_reward: env_kwargs must be a tuple of argument names, got {env_kwargs!r}")
    # A factory taking only **kwargs (or one without a signature) has no defaults to compare with: its settings are
    # left to the first fit's check of the rewards, so any name is taken.
    assumed = _assumed_settings(env_id, only_with_defaults=True) if env_kwargs else None
    unknown = [name for name in env_kwargs if assumed is not None and name not in assumed]
    if unknown:
        raise ValueError(
            f"register_reward: env_kwargs {unknown} are neither constructor arguments with a default of {env_id!r}'s "
            "env nor set by its registration, so an env's setting of them could never be compared (misspelt?)"
        )
    REWARD_SPECS[env_id] = RewardSpec(reward_fn, termination_fn, note or "registered by user", exact, env_kwargs)


def _assumed_settings(env_id: str | None, only_with_defaults: bool = False) -> dict[str, Any] | None:
    """The settings a registered ``env_id`` is made with unless told otherwise: its creator's defaults, overridden by
    its registration's kwargs; ``None`` when the id is not registered in this process (a ``SubprocVecEnv`` worker's)
    or its entry point cannot be imported here, and (``only_with_defaults``) when its creator has no defaults."""
    import inspect

    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    if env_id is None:
        return None
    try:
        registered = gym.spec(env_id)
        entry_point = registered.entry_point
        creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
    except (gym.error.Error, ImportError, AttributeError):
        return None
    try:
        parameters = inspect.signature(creator).parameters  # type: ignore[arg-type]
    except (TypeError, ValueError):  # a creator without a signature: only the registered kwargs are known
        parameters = {}  # type: ignore[assignment]
    defaults = {name: p.default for name, p in parameters.items() if p.default is not inspect.Parameter.empty}
    if only_with_defaults and not defaults:
        return None
    return {**defaults, **registered.kwargs}


def get_reward_spec(env_id: str | None) -> RewardSpec | None:
    """The known reward of ``env_id`` (our own ``sb3_psmpc/`` envs included), or ``None``."""
    if env_id is None:
        return None
    if env_id.startswith("sb3_psmpc/") and env_id not in REWARD_SPECS:
        # Our own envs register their rewards when their module is imported.
        import sb3_psmpc.envs  # noqa: F401
    return REWARD_SPECS.get(env_id)


def changed_reward_kwargs(env_spec: Any) -> dict[str, Any]:
    """The constructor arguments of ``env_spec`` (a gymnasium ``EnvSpec``, as ``env.spec`` gives) that the known
    reward of its id assumes (:attr:`RewardSpec.env_kwargs`) and that it sets to other values than its id's
    registration does (the registered kwargs, else the env class's defaults): ``{name: value}``, empty when the known
    reward applies (or there is none).

    ``gym.make("Hopper-v5", ctrl_cost_weight=0.1)`` returns ``{"ctrl_cost_weight": 0.1}``: the id alone would plan
    with the default weight of 1e-3.
    """
    env_id = getattr(env_spec, "id", None)
    spec = get_reward_spec(env_id)
    made_with = getattr(env_spec, "kwargs", None) or {}
    if spec is None or not spec.env_kwargs or not any(name in made_with for name in spec.env_kwargs):
        return {}
    assumed = _assumed_settings(env_id)
    if assumed is None:  # registered in SubprocVecEnv workers only: the first fit's check of the rewards is left
        return {}
    # A setting without a known default (a factory's **kwargs) is left to the first fit's check of the rewards.
    return {
        name: made_with[name]
        for name in spec.env_kwargs
        if name in made_with and name in assumed and not _same_setting(made_with[name], assumed[name])
    }


def _same_setting(a: Any, b: Any) -> bool:
    try:
        a_array, b_array = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return bool(a == b)
    # np.float32(1e-3) is the default 1e-3; inf bounds of a healthy range compare equal to themselves.
    return a_array.shape == b_array.shape and bool(np.allclose(a_array, b_array, rtol=1e-6, atol=0.0, equal_nan=True))


# ---------------------------------------------------------------- GoalEnv (gymnasium-robotics)
GOAL_KEYS = frozenset({"observation", "achieved_goal", "desired_goal"})


def is_goal_space(space: object) -> bool:
    """A ``Dict`` observation space of a GoalEnv (``observation``, ``achieved_goal``, ``desired_goal``)."""
    from gymnasium import spaces

    return isinstance(space, spaces.Dict) and set(space.spaces) == GOAL_KEYS


def goal_layout(space: object) -> dict[str, slice]:
    """Where each key lands in the flat vector of ``gymnasium.spaces.flatten`` (the Dict's own key order)."""
    from gymnasium import spaces

    assert isinstance(space, spaces.Dict)
    layout, start = {}, 0
    for key, sub in space.spaces.items():
        # FlattenObservation one-hot encodes a Discrete entry (and nests a Dict), so prod(shape) put the slices in the
        # wrong places; and compute_reward expects the goals' own values, not their one-hot codes.
        if not isinstance(sub, (spaces.Box, spaces.MultiBinary)) or (key != "observation" and len(sub.shape) != 1):
            raise ValueError(
                f"Unsupported GoalEnv observation space: its {key!r} entry is {sub}. PSMPC plans with GoalEnvs whose "
                "achieved_goal and desired_goal are 1-D Boxes (or MultiBinary) and whose observation is a Box"
            )
        size = int(np.prod(sub.shape))
        layout[key] = slice(start, start + size)
        start += size
    return layout


class GoalEnvReward:
    """Planner reward from a GoalEnv's own vectorised ``compute_reward`` on predicted achieved goals.

    It runs the env's numpy function, so each call copies the predicted goals to the host: exact, but slower
    than a torch reward on a GPU. Pickles as (env spec, layout): the env is made again where it is loaded, with the
    keyword arguments it was made with (``gym.make("FetchReach-v4", reward_type="dense")`` stays dense), unless
    :meth:`use_env` hands it the env at hand first (``PSMPC.load(..., env=...)`` and ``set_env`` do).

    :param env_id: gymnasium id of the GoalEnv
    :param layout: slices of ``achieved_goal`` and ``desired_goal`` in the flat observation (:func:`goal_layout`)
    :param compute_reward: the env's ``compute_reward``, if at hand (else made from the spec or id on first use)
    :param env_spec: the env's ``spec`` (id plus the keyword arguments it was made with), preferred over ``env_id``
    """

    def __init__(
        self,
        env_id: str | None,
        layout: dict[str, slice],
        compute_reward: Callable[..., object] | None = None,
        env_spec: object | None = None,
    ) -> None:
        self.env_id = env_id
        self.env_spec = env_spec
        self.layout = layout
        self._compute_reward = compute_reward

    def __getstate__(self) -> dict[str, object]:
        return {"env_id": self.env_id, "env_spec": self.env_spec, "layout": self.layout, "_compute_reward": None}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update({"env_spec": None, **state})  # pickled before the spec was kept: the id alone

    def use_env(self, env: object) -> None:
        """Score with this env's ``compute_reward`` (a GoalEnv, possibly wrapped)."""
        self._compute_reward = env.unwrapped.compute_reward  # type: ignore[attr-defined]

    def __call__(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        if self._compute_reward is None:
            import gymnasium as gym

            if self.env_spec is None and self.env_id is None:
                raise ValueError(
                    "GoalEnvReward needs an env id or a compute_reward function: this GoalEnv has no registered id, so "
                    "pass the env to PSMPC.load(path, env=...) or to model.set_env(env)"
                )
            self.use_env(gym.make(self.env_spec if self.env_spec is not None else self.env_id))  # type: ignore[arg-type]
        # Any leading batch shape, as the other reward functions take: compute_reward gets them flattened to (N, goal).
        batch_shape = next_obs.shape[:-1]
        flat = next_obs.reshape(-1, next_obs.shape[-1])
        achieved = flat[:, self.layout["achieved_goal"]].detach().cpu().numpy()
        desired = flat[:, self.layout["desired_goal"]].detach().cpu().numpy()
        compute_reward = self._compute_reward
        assert compute_reward is not None
        try:
            values = np.asarray(compute_reward(achieved, desired, None), dtype=np.float32).reshape(-1)
        except Exception as error:  # the user's env code, deep inside a plan: say what it was called with
            raise ValueError(
                f"The GoalEnv's compute_reward failed on a batch of predicted goals ({type(error).__name__}: {error}). "
                f"The planner calls compute_reward(achieved_goal, desired_goal, info=None) with arrays of shape "
                f"{achieved.shape} and no info (predicted transitions have none). Make compute_reward work so, or pass "
                "reward_fn= (a batched torch function of obs, action, next_obs) or learn_reward=True"
            ) from error
        if values.size != flat.shape[0]:
            raise ValueError(
                f"The GoalEnv's compute_reward returned {values.size} values for a batch of {flat.shape[0]} goals: it "
                "must return one reward per row of achieved_goal"
            )
        return th.as_tensor(values, device=next_obs.device).reshape(batch_shape)
