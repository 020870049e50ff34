"""PSMPC: model predictive control with posterior (Thompson) sampling, as a Stable-Baselines3 algorithm.

``PSMPC("MlpPolicy", env).learn(n)`` runs Algorithm 2 of the paper (see :meth:`PSMPC.learn`); ``MPC`` is the
same algorithm without posterior sampling (the paper's baseline).
"""

from __future__ import annotations

import copy
import inspect
import io
import math
import pathlib
import pickle
import sys
import time
import warnings
import zipfile
from collections import deque
from typing import Any, ClassVar, TypeVar, cast

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file, recursive_getattr, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import is_vectorized_observation, safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_psmpc.buffers import LabelChunk, TransitionBuffer, Transitions
from sb3_psmpc.dynamics import MIN_FIT_TRANSITIONS, check_fit_options, is_count
from sb3_psmpc.planning import cpu_has_native_bf16, resolve_terminal_cost
from sb3_psmpc.policies import (
    EXPLORATIONS,
    LABEL_WARM_STARTS,
    ActorPolicy,
    MPCPolicy,
    PlanState,
    zip_member_names,
    zip_members,
)
from sb3_psmpc.rewards import (
    GoalEnvReward,
    RewardSpec,
    changed_reward_kwargs,
    get_reward_spec,
    goal_layout,
    is_goal_space,
    resolve_fit_filter,
    resolve_reward_fn,
    resolve_termination_fn,
)

__all__ = ["PSMPC", "MPC"]

SelfPSMPC = TypeVar("SelfPSMPC", bound="PSMPC")
#: Steps per env without an episode's end (nor a refit) after which learn warns: refits count finished episodes.
#: Ten of the longest episodes in gymnasium's MuJoCo and classic-control suites (1,000 steps).
NO_EPISODE_END_WARNING_STEPS = 10_000
#: Settings that count something, and their least value (checked by the constructor and by load).
_COUNT_SETTINGS = {
    "ensemble_size": 1,
    "horizon": 1,
    "population_size": 1,
    "num_elites": 1,
    "buffer_size": MIN_FIT_TRANSITIONS,  # fewer: SB3 keeps one row, the model never fits and learn acts randomly
    "cem_iterations": 1,
    "num_particles": 1,
    "batch_size": 1,
    "model_epochs": 1,
    "actor_episodes_per_iter": 0,
    "actor_epochs": 1,
    "actor_batch_size": 1,
    "label_states_per_iter": 0,
    "label_max_age": 1,
}


def _env_name(env_id: str | None) -> str:
    return f"env {env_id!r}" if env_id is not None else "this env (it has no registered id)"


def _flatten_goal_env(env: Any) -> tuple[gym.Env | None, Any]:
    """``(goal_env, env)``: a GoalEnv given to :meth:`PSMPC.load` or ``set_env`` and its flattened wrapper (as the
    constructor flattens it), or ``(None, env)``; a VecEnv of one is refused, as the constructor refuses it."""
    if isinstance(env, gym.Env) and is_goal_space(env.observation_space):
        return env, FlattenObservation(env)
    if isinstance(env, VecEnv) and is_goal_space(env.observation_space):
        raise ValueError(_GOAL_VEC_ENV)
    return None, env


def _is_number(value: object) -> bool:
    """A finite int or float (not a bool, not NaN)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and math.isfinite(value)


# Observation bounds up to this size are sampled by the reward_fn probe; wider ones count as unbounded.
_PROBE_BOUND = 1e6
_GOAL_VEC_ENV = "Pass a GoalEnv (Dict observations) as a gymnasium.Env, not a VecEnv, so PSMPC can flatten it"
# SB3's load warns with this for each saved object it could not unpickle (and goes on without it).
_UNRESTORED_PREFIX = "Could not deserialize object "
RELABEL_MODES = ("ensemble-mean", "member", "executed", "executed+ensemble-mean", "executed+member")
LABEL_SOURCES = ("buffer", "actor")
FINAL_RELABEL_FITS = ("final", "kept")


def _env_spec(env: GymEnv | str | None) -> Any:
    """The gymnasium ``EnvSpec`` of an env (its first one for a VecEnv), or ``None``."""
    if env is None or isinstance(env, str):
        return None
    if isinstance(env, VecEnv):
        return env.get_attr("spec", indices=[0])[0]
    return getattr(getattr(env, "unwrapped", env), "spec", None) or getattr(env, "spec", None)


def _env_id(env: GymEnv | str | None) -> str | None:
    return env if isinstance(env, str) else getattr(_env_spec(env), "id", None)


def _settings_text(settings: dict[str, Any]) -> str:
    """``name=value, ...``, as the env was made with them, for warnings."""
    return ", ".join(f"{name}={value!r}" for name, value in settings.items())


def _make_env(env_id: str) -> gym.Env:
    """``gym.make``, registering our own ``sb3_psmpc/`` envs first, so that their ids work like gymnasium's."""
    if env_id.startswith("sb3_psmpc/"):
        import sb3_psmpc.envs  # noqa: F401  (registers on import)
    return gym.make(env_id)


def _check_observation_space(space: spaces.Space) -> None:
    supported = "a flat (1-D) gymnasium.spaces.Box"
    if isinstance(space, spaces.Dict):
        raise ValueError(
            f"Unsupported observation space {space}: PSMPC needs {supported}. Flatten Dict observations first, "
            "e.g. with gymnasium.wrappers.FlattenObservation"
        )
    if not isinstance(space, spaces.Box):
        raise ValueError(f"Unsupported observation space {type(space).__name__} ({space}): PSMPC needs {supported}")
    if is_image_space(space, check_channels=False) or len(space.shape) != 1:
        raise ValueError(f"Unsupported observation space {space} (image or multi-dimensional): PSMPC needs {supported}")


# The policy arguments PSMPC builds from its own, by the PSMPC argument that sets each where the names differ.
_POLICY_KWARG_SOURCES = {
    "model_learning_rate": "learning_rate",
    "actor_kwargs": "distill=True with actor_learning_rate, and policy_kwargs' actor_net_arch / actor_features",
}


def _check_no_built_policy_kwargs(user_kwargs: dict[str, Any], built: set[str]) -> None:
    """Refuses ``policy_kwargs`` that PSMPC builds itself: they replaced the model's own setting silently (a
    ``horizon`` there planned another horizon than ``model.horizon`` said, and ``load(horizon=...)`` did nothing)."""
    clashes = sorted(set(user_kwargs) & (built - {"frozen_obs_dims"}))
    if clashes:
        sources = ", ".join(f"{key} -> {_POLICY_KWARG_SOURCES.get(key, key)}" for key in clashes)
        raise ValueError(
            f"policy_kwargs sets {clashes}, which PSMPC builds from its own arguments: pass them to PSMPC directly "
            f"({sources}). A model saved with them loads with PSMPC.load(path, custom_objects={{'policy_kwargs': "
            "{...the saved policy_kwargs without them...}}, <argument>=<value>)"
        )


class PSMPC(BaseAlgorithm):
    """Model Predictive Control with Posterior Sampling (Cao et al.), PETS-style ensemble and CEM planner.

    :param policy: ``"MlpPolicy"`` or an :class:`~sb3_psmpc.policies.MPCPolicy` subclass
    :param env: the environment (a Box action space with finite bounds, a flat Box observation space)
    :param ensemble_size: ensemble members ``M``
    :param horizon: planning horizon ``h``
    :param population_size: CEM candidates per iteration
    :param num_elites: CEM elites
    :param cem_iterations: CEM iterations per action
    :param num_particles: particles per candidate (a multiple of ``ensemble_size`` for ``ts1``/``tsinf``)
    :param propagation: how the whole ensemble is used when not Thompson sampling: ``"tsinf"``, ``"ts1"``, ``"expectation"``
    :param optimizer: ``"cem"``, ``"icem"`` or ``"random"``
    :param exploration: ``"thompson"`` (PSMPC: one member per episode, Sec. IV-B) or ``"none"`` (plain MPC)
    :param learning_starts: random-action steps before the first model fit (Algorithm 2, line 1)
    :param train_freq: refit the model after this many iterations of Algorithm 2 (line 13) of each env, counted
        in finished episodes summed over all envs: an iteration is one MPC episode, plus ``actor_episodes_per_iter``
        actor episodes when ``distill=True``, so a refit comes every ``train_freq * n_envs * (1 + ...)`` episodes
        (with episodes of unequal lengths in different envs, that refit may come inside one env's iteration:
        between its MPC episode and its actor episodes). Episodes must end: an env without a time limit is fitted
        once (``learn`` warns after 10,000 steps per env without an episode's end)
    :param model_epochs: maximum epochs of one refit (early stopping on the holdout set may stop sooner)
    :param batch_size: minibatch size of model training
    :param learning_rate: Adam learning rate of the model, or a schedule of the remaining progress (read at each refit)
    :param weight_decay: L2 weight decay of the model
    :param holdout_ratio: fraction of transitions held out for validation and early stopping
    :param patience: epochs without holdout improvement before a refit stops
    :param model_loss: ``"nll"`` (Eq. 5) or ``"mse"`` (Eq. 2)
    :param bootstrap: train each member on its own bootstrap resample
    :param model_selection: holdout score that picks each member's kept epoch: ``"mse"`` or ``"nll"``
    :param standardize_targets: train the model on per-dim standardised deltas (needed where delta scales differ
        by orders of magnitude, e.g. HalfCheetah-v5); ``False`` trains on raw deltas (the InvertedPendulum-v5 YAML:
        docs/benchmarks.md)
    :param buffer_size: transitions kept in all (SB3 splits them evenly over the envs)
    :param reward_fn: batched torch ``(obs, action, next_obs) -> (N,)``, or the name of one in
        ``sb3_psmpc.rewards.PLANNING_REWARDS``; defaults to the known reward of the env id
    :param termination_fn: batched torch ``(obs, action, next_obs) -> (N,) bool``, or the name of one in
        ``sb3_psmpc.rewards.PLANNING_TERMINATIONS``; defaults to the env id's
    :param fit_filter: which stored transitions the model is fitted on: a batched NumPy ``(obs, actions, next_obs)
        -> (N,) bool`` mask (``True``: fit it), or the name of one in ``sb3_psmpc.rewards.FIT_FILTERS``; ``None``
        fits every transition. For dynamics the model should not learn, such as InvertedPendulum-v5's rail impacts:
        3% of its data, they made the velocities' fit 13-49x worse everywhere else (``inverted_pendulum_off_rail``;
        that model then planned worse, so the YAML does not use it: docs/benchmarks.md, seventeenth session)
    :param terminal_cost: charge each planned particle the LQR cost-to-go of the state its horizon (or its
        termination) ends in, ``P`` re-solved on the model's linearisation after every refit: a name in
        ``sb3_psmpc.planning.TERMINAL_COSTS`` (``"inverted_pendulum_lqr"``), a dict of
        :class:`~sb3_psmpc.planning.LQRTerminalCost`'s keyword arguments, or ``None`` (no terminal cost). It holds no
        trained weights, so ``load(path, terminal_cost=...)`` may add one (solved on the loaded ensemble) or drop one
    :param learn_reward: make the ensemble predict the reward; ``None``: only when no reward function is known
        (resolved when the model is built, and saved resolved, so that a load builds the head its weights fit).
        ``True`` with a ``reward_fn`` is refused: the planner would use the learned reward, not the function
    :param planning_dtype: the planner's matmul dtype: ``"auto"`` (bfloat16 on a CPU with native bf16 matmuls,
        AMX or AVX512-BF16, where it was measured 1.6-2.5x faster and close to fp32 on trained models; float32
        elsewhere), ``"float32"`` or ``"bfloat16"``.
        Sensitive planners may need fp32: InvertedPendulum-v5's YAML pins it (docs/benchmarks.md). ``"bfloat16"`` on
        a CPU without native bf16 warns: torch emulates it there, 13x slower than fp32 on an AVX2-only CPU
    :param distill: guided policy optimization (Sec. IV-C): also train an :class:`ActorPolicy` on planner labels,
        alternating MPC episodes with actor episodes whose transitions feed the model too
    :param actor_episodes_per_iter: actor episodes after each MPC episode (Algorithm 2, lines 9-12)
    :param actor_epochs: epochs of each actor fit
    :param actor_batch_size: minibatch size of the actor fit
    :param actor_learning_rate: Adam rate of the actor
    :param label_states_per_iter: states of D' labelled by the planner per iteration (``relabel`` != ``"executed"``)
    :param relabel: label of a state: ``"ensemble-mean"`` (the paper's ``1/M sum_j P_j(x)``: M plans per state),
        ``"member"`` (one random member's plan: 1/M of that cost), or ``"executed"`` (the action the planner took
        there: free, but only at states the planner visited). ``"executed+ensemble-mean"`` and
        ``"executed+member"`` use both: every executed planner action, plus ``label_states_per_iter`` states of D'
        (which also holds the actor's states, DAgger-style) labelled by the planner. Under Thompson sampling an
        executed action comes from a uniformly drawn member, so the actor's Gaussian mean, fitted by likelihood,
        tends to ``1/M sum_j P_j(x)`` on those states too.
    :param label_max_age: actor fits a label is kept for. Eq. 7's label is the *current* planner's action, so
        labels made by the planners of earlier, weaker models may be dropped: ``1`` keeps only the labels made
        since the last fit (the last MPC episode's executed actions and this iteration's relabelled states);
        ``None`` keeps every label (DAgger's aggregation). On Pendulum-v1 (one seed) ``2`` gave 0.88 of the
        planner's return against 0.82 with every label kept, within evaluation noise (docs/benchmarks.md).
    :param label_from: where the ``label_states_per_iter`` relabelled states come from: ``"buffer"`` (uniformly from
        D', mostly the planner's and the random phase's states) or ``"actor"`` (DAgger proper: the states the actor
        visited since the last actor fit, subsampled if more, topped up from the buffer if fewer), which labels the
        states the actor's own mistakes lead to
    :param label_warm_start: where the planner's labelling plans start: ``"none"`` (the middle of the bounds: a
        cold plan, weaker than the warm-started plans the planner acts with) or ``"actor"`` (the actor's own action
        sequence rolled through the labelling member's mean dynamics; the same CEM cost per label)
    :param final_relabel_states: when ``learn`` reaches its budget, label this many of the buffer's most recent
        states (whole episodes, newest first) with the final planner, walking each episode in time order with the
        plan warm-started from one state to the next as when acting (:meth:`relabel_with_final_planner`), and
        refit the actor on those labels (alone, or with the older ones: ``final_relabel_fit``): Eq. 7 with the final
        planner as ``P``, where the run's own labels came from the planners of earlier models. ``0`` (default)
        ends with Algorithm 2's last fit. Costs one plan
        per state: 3,000 InvertedPendulum-v5 states took 289-557 s on one thread beside two to four other runs
        (docs/benchmarks.md, "Distillation", fifteenth session)
    :param final_relabel_fit: what the actor is refitted on after the final relabelling: ``"final"`` (the final
        planner's labels alone) or ``"kept"`` (those plus every earlier label ``label_max_age`` keeps). On a
        goal-reaching task the final labels cover the goals of their few episodes only (3,000 states of the
        7-DoF arm are its last 20 goals), while the whole data set holds every goal the run saw. On the arm,
        ``"kept"`` scored above ``"final"`` on each of 3 seeds (docs/benchmarks.md, "Distillation", twentieth session)
    :param final_fresh_actor: when ``learn`` reaches its budget, replace the actor by a newly initialised one (same
        size, features and rate, its own optimiser) fitted on the labels D' keeps (``refit_actor("kept", fresh=True)``),
        or with ``final_relabel_states > 0`` on the final relabelling's labels (``final_relabel_fit``). The actor that
        Algorithm 2 warm-starts from fit to fit is fitted on labels that change under it; on the arm a fresh fit of a
        whole run's own kept labels scored 0.94-0.99 of the planner where the run's last fit scored 0.87-0.89 (seeds
        0-1), and a seed 2 run with this option 0.98 (docs/benchmarks.md, "Distillation", twenty-fourth and
        twenty-fifth sessions). Costs ``actor_epochs`` over every kept label. This final fit, and the final
        relabelling, come at the end of each ``learn`` call that reaches its budget: a run trained in several calls
        makes one per call, and the next call goes on from the actor the last one returned (its labels aged as in
        one call)
    :param plan_with_actor: every plan also scores the actor's own action sequence as one more candidate of each
        CEM iteration (TD-MPC2's policy prior), so the planner keeps what the actor does when the model rates it
        higher than anything the search found; needs ``distill=True``
    :param policy_kwargs: extra arguments of the policy (``net_arch``, ``activation``, ``optimizer_kwargs``,
        ``actor_net_arch``, ``actor_features``: the actor's ``obs_features``, see :class:`ActorPolicy`, ...)
    :param stats_window_size: episodes averaged for the rollout logs
    :param tensorboard_log: TensorBoard log folder
    :param verbose: 0 silent, 1 training logs, 2 debug
    :param seed: seed of the RNGs (numpy, torch, env)
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks now (SB3's ``load`` passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MPCPolicy}
    #: State dicts every save file holds (the actor's optimizer is added when distilling); ``load`` checks them.
    _SAVED_STATE_DICTS: ClassVar[tuple[str, ...]] = ("policy", "policy.model_optimizer")
    policy: MPCPolicy
    policy_class: type[MPCPolicy]
    replay_buffer: TransitionBuffer
    _actor_episodes_left: np.ndarray  # per env, set by _fit_schedule_to
    _planned_in_episode: np.ndarray
    #: Settings the planner is built from: set on a built model, the live planner would go on without them while
    #: save wrote them, so the loaded model planned otherwise. ``load(path, name=...)`` sets them.
    _BUILT_INTO_PLANNER: ClassVar[frozenset[str]] = frozenset(
        {
            "horizon",
            "population_size",
            "num_elites",
            "cem_iterations",
            "num_particles",
            "propagation",
            "optimizer",
            "planning_dtype",
            "terminal_cost",
            "plan_with_actor",
            "buffer_size",
            "reward_fn",
            "termination_fn",
        }
    )
    #: Settings the networks' shapes follow: the saved weights fit only the values they were trained with.
    _BUILT_INTO_WEIGHTS: ClassVar[frozenset[str]] = frozenset({"ensemble_size", "distill", "policy_kwargs", "learn_reward"})
    _BUILT_IN: ClassVar[frozenset[str]] = _BUILT_INTO_PLANNER | _BUILT_INTO_WEIGHTS

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._BUILT_IN and "policy" in self.__dict__:
            how = (
                f"Pass it to the constructor, or to {type(self).__name__}.load(path, {name}=...)"
                if name in self._BUILT_INTO_PLANNER
                else "The weights are shaped by it: make a new model with it"
            )
            raise AttributeError(
                f"{name} is built into this model's planner and networks when it is made: setting it now would not "
                f"change how it plans, only what save() writes. {how}"
            )
        if name == "exploration" and "policy" in self.__dict__:
            # The policy plans deterministic=False as its own exploration says (model.policy.predict, evaluate_policy
            # on model.policy, model.policy.save): keep the two one setting.
            if value not in EXPLORATIONS:
                raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {value!r}")
            if value != "none" and isinstance(self, MPC):  # MPC.load then refused the file it saved
                raise ValueError("MPC plans without posterior sampling; use PSMPC for exploration='thompson'")
            self.policy.exploration = value
        super().__setattr__(name, value)

    def __init__(
        self,
        policy: str | type[MPCPolicy],
        env: GymEnv | str | None,
        ensemble_size: int = 5,
        horizon: int = 30,
        population_size: int = 500,
        num_elites: int = 50,
        cem_iterations: int = 5,
        num_particles: int = 20,
        propagation: str = "tsinf",
        optimizer: str = "cem",
        exploration: str = "thompson",
        learning_starts: int = 1000,
        train_freq: int = 1,
        model_epochs: int = 50,
        batch_size: int = 256,
        learning_rate: float | Schedule = 1e-3,
        weight_decay: float = 5e-5,
        holdout_ratio: float = 0.1,
        patience: int = 5,
        model_loss: str = "nll",
        bootstrap: bool = True,
        model_selection: str = "mse",
        standardize_targets: bool = True,
        buffer_size: int = 1_000_000,
        reward_fn: Any = None,
        termination_fn: Any = None,
        fit_filter: Any = None,
        terminal_cost: str | dict[str, Any] | None = None,
        learn_reward: bool | None = None,
        planning_dtype: str = "auto",
        distill: bool = False,
        actor_episodes_per_iter: int = 1,
        actor_epochs: int = 20,
        actor_batch_size: int = 256,
        actor_learning_rate: float = 1e-3,
        label_states_per_iter: int = 100,
        relabel: str = "ensemble-mean",
        label_max_age: int | None = None,
        label_from: str = "buffer",
        label_warm_start: str = "none",
        plan_with_actor: bool = False,
        final_relabel_states: int = 0,
        final_relabel_fit: str = "final",
        final_fresh_actor: bool = False,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        self._goal_layout: dict[str, slice] | None = None
        self._goal_reward_fn: GoalEnvReward | None = None
        # Returns of the "mpc" and "actor" episodes of distill=True (__init__ runs in load too: older files lack it).
        self._returns_by_kind: dict[str, deque[float]] = {}
        self._rollout_plan_time: list[float] = [0.0, 0]  # seconds and actions planned by learn since the last log row
        env_id = _env_id(env)
        # Made with another weight or healthy range than the id's (gym.make("Hopper-v5", ctrl_cost_weight=0.1)): the
        # reward known by id is another one, so it is not planned with. Saved: a loaded model keeps its choice.
        self._changed_reward_kwargs = changed_reward_kwargs(_env_spec(env))
        if isinstance(env, str) and _init_setup_model:
            env = _make_env(env)
        if isinstance(env, gym.Env) and is_goal_space(env.observation_space):
            # GoalEnv: the model sees the flattened Dict; the planner scores predicted achieved goals with the
            # env's own compute_reward.
            self._goal_layout = goal_layout(env.observation_space)
            compute_reward = env.unwrapped.compute_reward  # type: ignore[attr-defined]
            self._goal_reward_fn = GoalEnvReward(env_id, self._goal_layout, compute_reward, env_spec=env.spec)
            env = FlattenObservation(env)
        elif isinstance(env, VecEnv) and is_goal_space(env.observation_space):
            raise ValueError(_GOAL_VEC_ENV)
        if env is not None and not isinstance(env, str) and hasattr(env, "observation_space"):
            _check_observation_space(env.observation_space)  # before SB3's own, less specific, checks
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            # A copy: the caller's dict (load_hyperparams' result, reused for a second model) changed afterwards would
            # change what save() writes but not how this model plans, the same split __setattr__ refuses.
            policy_kwargs=copy.deepcopy(policy_kwargs),
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
        )
        self.ensemble_size = ensemble_size
        self.horizon = horizon
        self.population_size = population_size
        self.num_elites = num_elites
        self.cem_iterations = cem_iterations
        self.num_particles = num_particles
        self.propagation = propagation
        self.optimizer = optimizer
        self.exploration = exploration
        self.learning_starts = learning_starts
        self.train_freq = train_freq
        self.model_epochs = model_epochs
        self.batch_size = batch_size
        self.weight_decay = weight_decay
        self.holdout_ratio = holdout_ratio
        self.patience = patience
        self.model_loss = model_loss
        self.bootstrap = bootstrap
        self.model_selection = model_selection
        self.standardize_targets = standardize_targets
        self.buffer_size = buffer_size
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        resolve_fit_filter(fit_filter)  # an unknown name fails here, not at the first refit
        self.fit_filter = fit_filter
        resolve_terminal_cost(terminal_cost)  # an unknown name fails here, not when the policy is built
        self.terminal_cost = terminal_cost
        self.learn_reward = learn_reward
        self.planning_dtype = planning_dtype
        self.distill = distill
        self.actor_episodes_per_iter = actor_episodes_per_iter
        self.actor_epochs = actor_epochs
        self.actor_batch_size = actor_batch_size
        self.actor_learning_rate = actor_learning_rate
        self.label_states_per_iter = label_states_per_iter
        self.relabel = relabel
        self.label_max_age = label_max_age
        self.label_from = label_from
        self.label_warm_start = label_warm_start
        self.plan_with_actor = plan_with_actor  # MPCPolicy checks that there is an actor to plan with
        self.final_relabel_states = final_relabel_states
        self.final_relabel_fit = final_relabel_fit
        self.final_fresh_actor = final_fresh_actor
        self._check_settings()
        self.final_fresh_actor = bool(final_fresh_actor)
        self._act_with = "planner"
        # D' (labelled states, in chunks tagged by the actor fit they were made before) and the DAgger states of
        # label_from="actor" live in the replay buffer; this counts the actor's fits, the chunks' clock.
        self._actor_fits = 0
        self.env_id = env_id
        self._n_updates = 0
        # The known reward is checked against the env's own rewards at the first refit on each env the model is
        # given (constructor, load(env=...), set_env): a wrapper may change what the planner must optimise.
        self._check_reward_at_fit = True
        self._episodes_since_fit = 0
        self._dump_due = False  # an episode's log row waits for the refit it may make due (learn)
        self._plan_state: PlanState | None = None
        self._note_obs_normalization()
        if getattr(self, "observation_space", None) is not None:
            _check_observation_space(self.observation_space)
        if getattr(self, "action_space", None) is not None:
            if not isinstance(self.action_space, spaces.Box):
                raise ValueError(
                    f"Unsupported action space {type(self.action_space).__name__} ({self.action_space}): "
                    "PSMPC plans continuous actions and needs a gymnasium.spaces.Box"
                )
            if len(self.action_space.shape) != 1:
                raise ValueError(
                    f"Unsupported action space {self.action_space}: PSMPC plans flat action vectors and needs a 1-D Box "
                    f"(this one has shape {self.action_space.shape}); flatten it with a gymnasium.ActionWrapper"
                )
            if not (np.isfinite(self.action_space.low).all() and np.isfinite(self.action_space.high).all()):
                raise ValueError(f"The action space {self.action_space} must have finite bounds for the planner to sample")
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    def _known_reward_spec(self) -> RewardSpec | None:
        """The reward and termination known for the env's id, unless the env was made with settings they do not assume."""
        return None if getattr(self, "_changed_reward_kwargs", None) else get_reward_spec(self.env_id)

    def _resolve_rewards(self) -> tuple[Any, Any, bool]:
        spec = self._known_reward_spec()
        user_reward_fn = resolve_reward_fn(self.reward_fn)
        reward_fn = user_reward_fn if user_reward_fn is not None else (spec.reward_fn if spec else self._goal_reward_fn)
        user_termination_fn = resolve_termination_fn(self.termination_fn)
        termination_fn = user_termination_fn if user_termination_fn is not None else (spec.termination_fn if spec else None)
        learn_reward = self.learn_reward if self.learn_reward is not None else reward_fn is None
        changed = getattr(self, "_changed_reward_kwargs", None)
        if learn_reward and user_reward_fn is not None:
            # The planner takes the reward from the ensemble's head then: the function would be kept, saved and shown
            # as the model's reward_fn, and never called.
            raise ValueError(
                "reward_fn was given, but this model learns its reward (learn_reward=True; a loaded model keeps the "
                "choice it was trained with, so its weights fit) and plans with the learned one, not with reward_fn. "
                "Pass one or the other: to plan with reward_fn, make a new model with it (learn_reward unset or False); "
                "to load such a model as it planned, custom_objects={'reward_fn': None}"
            )
        if not learn_reward and reward_fn is None:
            none_known = (
                f"the one known for this env id assumes other settings than the env was made with ({changed})"
                if changed
                else "none is registered for this env id"
            )
            raise ValueError(
                f"No reward function for env {self.env_id!r}: this model plans with a known reward (learn_reward=False; "
                f"a loaded model keeps the choice it was trained with, so its weights fit), but {none_known} and no "
                "reward_fn was given. Call sb3_psmpc.register_reward(...) first, or pass reward_fn= "
                "(to PSMPC.load: custom_objects={'reward_fn': fn})."
            )
        known = get_reward_spec(self.env_id) if changed else None
        if changed and known is not None:
            consequences = []
            if user_reward_fn is None and learn_reward:
                consequences.append("the ensemble will LEARN the reward (no reward_fn= given)")
            if user_termination_fn is None and known.termination_fn is not None:
                consequences.append("the planner assumes no predicted state is terminal (no termination_fn= given)")
            if consequences:
                warnings.warn(
                    f"The env {self.env_id!r} was made with {_settings_text(changed)}, but the reward and termination "
                    f"PSMPC knows for this id assume its registered settings, so they are not used: "
                    f"{'; '.join(consequences)}. Pass "
                    "functions for these settings (the defaults in sb3_psmpc.rewards are a start).",
                    stacklevel=3,
                )
        elif learn_reward and self.learn_reward is None:
            warnings.warn(
                f"No reward function is known for {_env_name(self.env_id)} and none was given (reward_fn=...): the ensemble "
                "will LEARN the reward, which plans worse than an exact one. Pass reward_fn, or register one with "
                "sb3_psmpc.register_reward.",
                stacklevel=3,
            )
        if learn_reward and termination_fn is None and self.verbose >= 1:
            print("PSMPC: no termination function known; the planner assumes no predicted state is terminal")
        return reward_fn, termination_fn, bool(learn_reward)

    def _check_reward_fn(self, reward_fn: Any, what: str) -> None:
        """Call a user function on a small batch so that a wrong shape fails now, not mid-training."""
        assert isinstance(self.observation_space, spaces.Box) and isinstance(self.action_space, spaces.Box)
        n = 4
        # A generator of its own: sampling the spaces would move the random phase's actions for this seed.
        rng = np.random.default_rng(0)
        # Inside the space's bounds (arccos of Pendulum's cos is finite there), standard normal where a dim is unbounded
        # or bounded only nominally (+-1e30, float32 max: a quadratic cost of such states overflows).
        low, high = np.asarray(self.observation_space.low), np.asarray(self.observation_space.high)
        bounded = (np.abs(low) <= _PROBE_BOUND) & (np.abs(high) <= _PROBE_BOUND)
        obs_np = np.where(
            bounded,
            rng.uniform(np.where(bounded, low, 0.0), np.where(bounded, high, 1.0), (n, *self.observation_space.shape)),
            rng.standard_normal((n, *self.observation_space.shape)),
        )
        act_np = rng.uniform(self.action_space.low, self.action_space.high, (n, *self.action_space.shape))
        obs = th.as_tensor(obs_np, dtype=th.float32, device=self.device)
        act = th.as_tensor(act_np, dtype=th.float32, device=self.device)
        out = reward_fn(obs, act, obs.clone())
        if not isinstance(out, th.Tensor) or tuple(out.shape) != (n,):
            shape = tuple(out.shape) if isinstance(out, th.Tensor) else type(out).__name__
            raise ValueError(
                f"{what} must return a torch tensor of shape (batch,), one value per transition: for obs of shape "
                f"({n}, {obs.shape[1]}) and actions ({n}, {act.shape[1]}) it returned {shape}, expected ({n},)"
            )
        if out.is_floating_point() and not bool(th.isfinite(out).any()):
            # The planner scores a non-finite return as the worst one: with every value so, all candidates tie. A
            # warning, not an error: a model saved with such a function must still load.
            warnings.warn(
                f"{what} returned NaN or inf on every sample transition (observations inside the space's bounds, or "
                f"standard normal where they are wide; uniform actions): {out.tolist()}. The planner scores a "
                "non-finite return as the worst, so it cannot tell candidates apart where the function gives no "
                "finite value",
                stacklevel=2,
            )

    def _check_settings(self) -> None:
        """The constructor's checks of its settings, run again by ``_setup_model``, which :meth:`load` calls after
        writing its keyword arguments: a value the constructor refuses (``label_max_age=0``, ``actor_epochs=0``, ...)
        must not slip in through ``load``."""
        if not is_count(self.train_freq, 1):
            raise ValueError(f"train_freq counts episodes between refits and must be an int >= 1, got {self.train_freq!r}")
        if not is_count(self.learning_starts, 0):
            raise ValueError(
                f"learning_starts must be an int >= 0 (random env steps before planning), got {self.learning_starts!r}"
            )
        for name, least in _COUNT_SETTINGS.items():
            value = getattr(self, name)
            if name == "label_max_age" and value is None:
                continue  # labels never age
            if not is_count(value, least):
                raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
        if self.exploration not in EXPLORATIONS:
            raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {self.exploration!r}")
        check_fit_options(
            self.model_loss, self.model_selection, self.holdout_ratio, self.patience, "model_loss", "model_selection"
        )
        if self.relabel not in RELABEL_MODES:
            raise ValueError(f"relabel must be one of {RELABEL_MODES}, got {self.relabel!r}")
        if not (_is_number(self.actor_learning_rate) and self.actor_learning_rate > 0):
            raise ValueError(f"actor_learning_rate must be a finite number > 0, got {self.actor_learning_rate!r}")
        if not callable(self.learning_rate) and not (_is_number(self.learning_rate) and self.learning_rate >= 0):
            # A schedule's values are checked by each refit (ProbabilisticEnsemble.fit).
            raise ValueError(f"learning_rate must be a finite number >= 0 or a schedule, got {self.learning_rate!r}")
        if not (_is_number(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {self.weight_decay!r}")
        if self.distill and self.label_states_per_iter == 0 and not self.relabel.startswith("executed"):
            raise ValueError(
                f"label_states_per_iter=0 with relabel={self.relabel!r} gives the actor no labels: label some states, or "
                "use relabel='executed' (the planner's executed actions)"
            )
        if self.label_from not in LABEL_SOURCES:
            raise ValueError(f"label_from must be one of {LABEL_SOURCES}, got {self.label_from!r}")
        if self.label_warm_start not in LABEL_WARM_STARTS:
            raise ValueError(f"label_warm_start must be one of {LABEL_WARM_STARTS}, got {self.label_warm_start!r}")
        final_states = self.final_relabel_states
        if isinstance(final_states, bool) or not isinstance(final_states, (int, np.integer)):
            raise ValueError(f"final_relabel_states must be an int >= 0, got {final_states!r}")
        if final_states < 0 or (final_states > 0 and not self.distill):
            raise ValueError(
                f"final_relabel_states={final_states} relabels states for the actor: it must be >= 0, and > 0 "
                "only with distill=True"
            )
        if self.final_relabel_fit not in FINAL_RELABEL_FITS:
            raise ValueError(f"final_relabel_fit must be one of {FINAL_RELABEL_FITS}, got {self.final_relabel_fit!r}")
        fresh = self.final_fresh_actor
        if not isinstance(fresh, (bool, np.bool_)) or (fresh and not self.distill):
            raise ValueError(
                "final_fresh_actor fits a new actor at the end of learn: it must be a bool, and True only with "
                f"distill=True, got {fresh!r}"
            )

    def _setup_model(self) -> None:
        # Again here for load: SB3 writes its keyword arguments into __dict__, past the constructor's checks.
        self._check_settings()
        if not self._custom_logger:
            # A logger that writes nothing, so that the fits a model offers outside learn() (refit_actor,
            # relabel_with_final_planner on a loaded model) can record; _setup_learn replaces it with the real one.
            self._logger = Logger(folder=None, output_formats=[])
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        reward_fn, termination_fn, learn_reward = self._resolve_rewards()
        # Saved resolved: on load the registry may differ, and a head with or without the reward output must
        # match the saved weights. (Through __dict__: a second _setup_model of a built model may set it too.)
        self.__dict__["learn_reward"] = learn_reward
        if self.reward_fn is not None:
            self._check_reward_fn(resolve_reward_fn(self.reward_fn), "reward_fn")
        if self.termination_fn is not None:
            self._check_reward_fn(resolve_termination_fn(self.termination_fn), "termination_fn")
        fit_filter = resolve_fit_filter(self.fit_filter)
        if fit_filter is not None:  # a wrong mask fails now, not at the first refit after learning_starts
            # A generator of its own: sampling the spaces would move the random phase's actions for this seed.
            rng = np.random.default_rng(0)
            assert isinstance(self.observation_space, spaces.Box) and isinstance(self.action_space, spaces.Box)
            obs = rng.standard_normal((4, *self.observation_space.shape)).astype(np.float32)
            actions = rng.uniform(self.action_space.low, self.action_space.high, (4, *self.action_space.shape))
            _fit_filter_mask(fit_filter, obs, actions.astype(np.float32), obs.copy())
        saved_buffer = getattr(self, "replay_buffer", None)  # in the file only after save(include=["replay_buffer"])
        if saved_buffer is not None:
            mismatched = self._buffer_mismatch(saved_buffer)
            if mismatched:
                raise ValueError(
                    f"The replay buffer saved in this model's file does not fit the env it is loaded with: it has "
                    f"{', '.join(mismatched)}. Load it with an env like the one it was saved with, or save without "
                    "include=['replay_buffer']"
                )
        else:
            self.replay_buffer = TransitionBuffer(
                self.buffer_size, self.observation_space, self.action_space, device="cpu", n_envs=self.n_envs
            )
        policy_kwargs = dict(
            ensemble_size=self.ensemble_size,
            learn_reward=learn_reward,
            reward_fn=None if learn_reward else reward_fn,
            termination_fn=termination_fn,
            horizon=self.horizon,
            population_size=self.population_size,
            num_elites=self.num_elites,
            cem_iterations=self.cem_iterations,
            num_particles=self.num_particles,
            propagation=self.propagation,
            optimizer=self.optimizer,
            planning_dtype=self.planning_dtype,
            terminal_cost=self.terminal_cost,
            model_learning_rate=self.lr_schedule(1.0),
            weight_decay=self.weight_decay,
        )
        user_kwargs = dict(self.policy_kwargs)
        actor_net_arch = user_kwargs.pop("actor_net_arch", None)
        actor_features = user_kwargs.pop("actor_features", None)
        if self._goal_layout is not None:
            goal = self._goal_layout["desired_goal"]
            policy_kwargs["frozen_obs_dims"] = list(range(goal.start, goal.stop))
        if self.distill:
            policy_kwargs["actor_kwargs"] = dict(
                learning_rate=self.actor_learning_rate, net_arch=actor_net_arch, obs_features=actor_features
            )
        policy_kwargs["plan_with_actor"] = self.plan_with_actor
        policy_kwargs["exploration"] = self.exploration  # what predict(deterministic=False) plans with
        _check_no_built_policy_kwargs(user_kwargs, set(policy_kwargs) | {"actor_kwargs"})
        if "frozen_obs_dims" in policy_kwargs and "frozen_obs_dims" in user_kwargs:
            # A GoalEnv's goal stays frozen: the user's dims add to it rather than replace it.
            user_kwargs["frozen_obs_dims"] = sorted(
                set(policy_kwargs["frozen_obs_dims"]) | set(user_kwargs["frozen_obs_dims"])
            )
        policy_kwargs.update(user_kwargs)
        self._fit_schedule_to(self.n_envs)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **policy_kwargs)
        self.policy = self.policy.to(self.device)
        if self.policy.planning_dtype == "bfloat16" and self.device.type == "cpu" and not cpu_has_native_bf16():
            # "auto" would pick float32 here; a forced (or saved) bfloat16 would plan many times slower, silently.
            warnings.warn(
                "planning_dtype='bfloat16' on a CPU without native bf16 matmuls (no AMX or AVX512-BF16): torch emulates "
                "them, and on such a CPU (AVX2 only) the 7-DoF arm's planner took 2.85 s per action against 0.22 s in "
                "float32 (docs/benchmarks.md, nineteenth session). Pass planning_dtype='auto' or 'float32' to plan in "
                "float32 here",
                stacklevel=2,
            )

    # ------------------------------------------------------------------ Algorithm 2
    def learn(
        self: SelfPSMPC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1,
        tb_log_name: str = "PSMPC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPSMPC:
        """Algorithm 2: random exploration, fit the ensemble, then episodes of MPC with a sampled member.

        With ``distill=True`` each MPC episode is followed by ``actor_episodes_per_iter`` episodes of the actor,
        and every refit of the model is followed by one of the actor. A log row is written every ``log_interval``
        episodes and after each refit (``None``: none); a callback whose ``on_step`` returns False stops training.
        """
        if self.env is None:  # SB3's _setup_learn would only assert
            raise ValueError("You must set the environment before calling learn(): PSMPC.load(path, env=...) or set_env(env)")
        obs_before, starts_before = self._last_obs, self._last_episode_starts
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        env_was_reset = self._last_obs is not obs_before  # by _setup_learn
        callback.on_training_start(locals(), globals())
        assert self.env is not None
        self._plan_state = self._plan_state_for(self.env.num_envs)
        self._fit_schedule_to(self.env.num_envs)
        if env_was_reset:
            # The episode stored last was cut by that reset: mark its end, or recent_episodes (the final
            # relabelling) would join it to the next one. The new episodes get a member and a plan of their own
            # (a random phase first would leave episode_start False at their first plan), and an env whose episode
            # was cut (not one saved as it ended) the next place in the MPC / actor alternation.
            self.replay_buffer.close_episodes()
            self._plan_state = self.policy.initial_state(self.env.num_envs)
            if starts_before is not None and len(starts_before) == self.env.num_envs:
                cut = ~np.asarray(starts_before, dtype=bool)
                self._episodes_since_fit += int(cut.sum())  # it ended, so the refit comes where it would have
                self._end_episodes(cut)
        self._check_finite(self._current_obs(), "the env's reset")
        if self.policy.ensemble.fitted and self.replay_buffer.num_transitions() < MIN_FIT_TRANSITIONS:
            # A loaded model without its replay buffer: the next refits see only the transitions collected from now
            # on. If one is due already (the file was saved as an iteration ended, e.g. by a callback that stopped
            # learn on an episode's last step), there is nothing to fit on: plan with the loaded model for an
            # iteration first.
            warnings.warn(
                "The replay buffer is empty but the model is fitted (loaded without load_replay_buffer()): its next "
                "refits are on the transitions collected from now on only. Call model.load_replay_buffer(path) "
                "before learn() to refit on the old data too",
                stacklevel=2,
            )
            self._episodes_since_fit = 0
        callback.on_rollout_start()
        steps_without_an_end = 0  # env steps since an episode ended or the model was fitted
        while self.num_timesteps < total_timesteps:
            random_phase = self.num_timesteps < self.learning_starts or not self._can_fit()
            if not random_phase and self._refit_due():
                callback.on_rollout_end()
                self._fit_iteration()
                steps_without_an_end = 0
                # Its own row at its own step: dumped with the next episode's, a refit's losses were written an
                # episode late, and a learn that ended mid-episode never wrote its last ones.
                self._dump_due = self._dump_due or log_interval is not None
                callback.on_rollout_start()
            if self._dump_due:  # the episode that ended on the last step, and the refit it made due
                self.dump_logs()
                self._dump_due = False
            if random_phase:
                actions = np.stack([self.action_space.sample() for _ in range(self.env.num_envs)])  # line 1: random
            else:
                actions = self._collect_actions()  # lines 4-6 (planner, member j) and 9-10 (actor samples)
            if not self._step_env(actions, callback, log_interval):  # lines 7 and 11: act, augment D'
                break
            steps_without_an_end = 0 if np.any(self._last_episode_starts) else steps_without_an_end + self.env.num_envs
            if steps_without_an_end == NO_EPISODE_END_WARNING_STEPS * self.env.num_envs:
                # Refits come every train_freq episodes (Algorithm 2), not every so many steps as SAC's updates: an
                # env without a time limit planned on its first model forever, without a word.
                warnings.warn(
                    f"No episode has ended in the {steps_without_an_end} env steps since the last refit (or episode "
                    f"end): PSMPC refits the model every train_freq={self.train_freq} finished episodes, so it is not "
                    "refitting. Give the env a time limit (gym.make(id, max_episode_steps=...) or a TimeLimit wrapper)",
                    stacklevel=2,
                )
        callback.on_rollout_end()
        if self.num_timesteps >= max(total_timesteps, self.learning_starts) and self._can_fit() and self._refit_due():
            # The budget ended with an iteration: fit on its data now, not at the next learn(), so the model
            # returned (and saved, and evaluated) has learned from every episode it collected.
            self._fit_iteration()
            self._dump_due = log_interval is not None
        final_fit = self.final_relabel_states > 0 or self.final_fresh_actor
        if final_fit and self.num_timesteps >= total_timesteps and self._actor_fits > 0:  # the budget reached, an actor fitted
            # Not on the clock label_max_age ages by: a run continued by another learn(reset_num_timesteps=False)
            # keeps the labels one learn of the whole budget would (an MPC episode's executed labels, still waiting
            # for their iteration's fit, were one fit too old for label_max_age=1 and dropped).
            actor_fits = self._actor_fits
            if self.final_relabel_states > 0:
                self.relabel_with_final_planner(self.final_relabel_states, fresh=self.final_fresh_actor)
                if self.label_max_age is not None:
                    # One learn of the whole budget fits on its final labels no more; a continued run's next fit must
                    # not either (they would join that iteration's labels while young). Unset, D' keeps every label.
                    chunks = self.replay_buffer.label_chunks
                    chunks[-1] = chunks[-1]._replace(made_at=actor_fits - self.label_max_age)
            elif self.replay_buffer.label_chunks:
                self.refit_actor("kept", fresh=True)
            else:
                # Loaded without its replay buffer, and the budget ended before this learn's first actor fit.
                warnings.warn(
                    "final_fresh_actor: D' holds no labels (the model was loaded without its replay buffer, and this "
                    "learn ended before its first actor fit), so the actor is kept as loaded. Call "
                    "model.load_replay_buffer(path) before learn() to refit it on the old labels",
                    stacklevel=2,
                )
            self._actor_fits = actor_fits
            self._dump_due = self._dump_due or log_interval is not None  # one row with the last refit's
        if self._dump_due:
            self.dump_logs()
            self._dump_due = False
        callback.on_training_end()
        return self

    def _plan_state_for(self, n_envs: int) -> PlanState:
        """The saved or running plan state, if it fits the planner; else a fresh one (the Thompson members kept).

        A state saved under other planner settings (``load(path, horizon=3, force_reset=False)``, another optimizer
        or ``num_elites``) has plans or kept elites of other shapes: planned from, it crashed or silently planned
        with the old horizon."""
        state = self._plan_state
        if state is None or len(state[0]) != n_envs:
            return self.policy.initial_state(n_envs)
        if self.policy.state_fits(state):
            return state
        mean, _, elites = self.policy.initial_state(n_envs)
        return mean, np.asarray(state[1]).copy(), elites

    def _can_fit(self) -> bool:
        # A fitted model plans; an unfitted one needs a few transitions first, whatever learning_starts says.
        return bool(self.policy.ensemble.fitted) or self.replay_buffer.num_transitions() >= MIN_FIT_TRANSITIONS

    def _refit_due(self) -> bool:
        return not bool(self.policy.ensemble.fitted) or self._episodes_since_fit >= self._episodes_per_iteration

    def _fit_iteration(self) -> None:
        self.train()  # lines 2 and 13: fit the M networks on D' (Eq. 5)
        if self.distill:
            self.train_actor()  # line 14: fit pi to planner labels on states of D' (Eq. 7)

    @property
    def _episodes_per_iteration(self) -> int:
        # Each env plays its own iterations: with 2 envs, 2 MPC episodes and then 2 actor episodes make one
        # iteration of each, not two (which put a refit between each env's MPC episode and its actor's).
        return self.train_freq * self.n_envs * (1 + (self.actor_episodes_per_iter if self.distill else 0))

    def _collect_actions(self) -> np.ndarray:
        """Planner actions for envs in an MPC episode, actor samples for envs in an actor episode.

        Each env plans with its member j, drawn when its episode starts (PSMPC), or with the whole ensemble
        (plain MPC); all planning envs share one batched planner call.
        """
        obs = self._current_obs()
        planning = self._actor_episodes_left == 0
        assert self.action_space.shape is not None
        actions = np.zeros((len(obs), *self.action_space.shape), dtype=np.float32)
        if planning.any():
            assert self._plan_state is not None
            assert self._last_episode_starts is not None
            sub_state = tuple(part[planning] for part in self._plan_state)
            seconds_before = self.policy.plan_seconds
            planned, new_state = self.policy.plan(
                obs[planning], sub_state, self._last_episode_starts[planning], thompson=self.exploration == "thompson"
            )
            self._rollout_plan_time[0] += self.policy.plan_seconds - seconds_before
            self._rollout_plan_time[1] += int(planning.sum())
            for part, new_part in zip(self._plan_state, new_state):
                part[planning] = new_part
            actions[planning] = planned
            self._planned_in_episode[planning] = True
            if self.distill and self.relabel.startswith("executed"):
                self._add_labels(obs[planning], planned)
        if (~planning).any():
            assert self.policy.actor is not None
            actions[~planning], _ = self.policy.actor.predict(obs[~planning], deterministic=False)
            if self.label_from == "actor":
                self.replay_buffer.actor_states.append(obs[~planning])
        return actions

    def _current_obs(self) -> np.ndarray:
        """The raw (not VecNormalize-d) last observation, as the model and planner see states."""
        obs = self._last_original_obs if self._vec_normalize_env is not None else self._last_obs
        return np.asarray(obs, dtype=np.float32).reshape(self.n_envs, -1)

    def _check_finite(self, obs: np.ndarray, where: str) -> None:
        if not np.isfinite(obs).all():
            bad = np.argwhere(~np.isfinite(np.asarray(obs).reshape(obs.shape[0], -1)).all(axis=1)).flatten().tolist()
            raise ValueError(
                f"NaN or inf in the observation of env(s) {bad} after {where} (step {self.num_timesteps}); "
                "refusing to store it, it would corrupt the model"
            )

    def _clipped_by_vec_normalize(self, terminal: np.ndarray, env_index: int) -> bool:
        """Whether VecNormalize clipped this normalised terminal observation, losing its raw value.

        VecNormalize hands the terminal observation over normalised and clipped to ``clip_obs``, and keeps no raw
        copy (``get_original_obs`` holds the reset observation). Un-normalising a clipped value gives a state the
        env never reached, so such a transition is left out of the model's data, with a warning.
        """
        vec_normalize = self._vec_normalize_env
        assert vec_normalize is not None
        if not vec_normalize.norm_obs or not (np.abs(terminal) >= vec_normalize.clip_obs).any():
            return False
        warnings.warn(
            f"VecNormalize clipped the terminal observation of env {env_index} at step {self.num_timesteps} to "
            f"+-clip_obs={vec_normalize.clip_obs}; its raw value is lost, so this transition is left out of the "
            "model's data. Give VecNormalize a larger clip_obs (e.g. VecNormalize(env, clip_obs=1e6)) to keep every "
            "transition",
            stacklevel=3,
        )
        return True

    def _step_env(self, actions: np.ndarray, callback: BaseCallback, log_interval: int | None) -> bool:
        assert self.env is not None
        new_obs, rewards, dones, infos = self.env.step(actions)
        self.num_timesteps += self.env.num_envs
        # As SAC does every step: a learning-rate schedule is read at the progress of the refit that uses it.
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        callback.update_locals(locals())
        self._update_info_buffer(infos, dones)

        if self._vec_normalize_env is not None:
            new_obs_raw = self._vec_normalize_env.get_original_obs()
            rewards_raw = self._vec_normalize_env.get_original_reward()
        else:
            # Observation spaces are checked to be flat Boxes, so the VecEnv returns arrays, never tuples.
            new_obs_raw, rewards_raw = cast(np.ndarray, new_obs), rewards
        next_obs = np.array(new_obs_raw, dtype=np.float32, copy=True)
        lost = np.zeros(self.env.num_envs, dtype=bool)  # transitions whose raw next state cannot be known
        for i, done in enumerate(dones):
            if done and infos[i].get("terminal_observation") is not None:
                terminal = infos[i]["terminal_observation"]
                if self._vec_normalize_env is not None:
                    lost[i] = self._clipped_by_vec_normalize(terminal, int(i))
                    terminal = self._vec_normalize_env.unnormalize_obs(terminal)
                    if np.issubdtype(self.observation_space.dtype, np.integer):
                        # 5 comes back as 4.9999995, and the buffer's integer arrays truncated it to 4.
                        terminal = np.rint(cast(np.ndarray, terminal))
                next_obs[i] = terminal
        self._check_finite(next_obs, "env.step")
        # Where an env ended its episode, new_obs holds its reset observation: the next transition's obs.
        self._check_finite(np.asarray(new_obs_raw, dtype=np.float32), "the env's reset")
        if not np.isfinite(rewards_raw).all():
            raise ValueError(f"NaN or inf reward {rewards_raw} at step {self.num_timesteps}")
        self.replay_buffer.add(
            self._current_obs(),
            next_obs,
            actions,
            rewards_raw,
            dones,
            infos,
            lost=lost,  # type: ignore[arg-type]
        )

        self._last_obs = new_obs  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = new_obs_raw
        self._last_episode_starts = dones
        if self.distill:
            self._record_episode_kinds(np.asarray(dones, dtype=bool), infos)
        self._end_episodes(np.asarray(dones, dtype=bool))
        n_done = int(np.sum(dones))
        if n_done:
            self._episode_num += n_done
            self._episodes_since_fit += n_done
            if log_interval is not None and self._episode_num % log_interval < n_done:
                self._dump_due = True  # at the next loop step: after the refit this episode may make due
        # Called once the step is stored and counted (SAC calls it before): a CheckpointCallback's file then holds
        # the step's transition and the episode it may end, so the resumed run refits (or switches to the actor)
        # where the live one does. When it stops learn, nothing of the step is lost either.
        return callback.on_step()

    def _record_episode_kinds(self, ended: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """Keep the returns of the MPC and the actor episodes apart (before ``_end_episodes`` moves the schedule on):
        with ``distill=True`` SB3's ``rollout/ep_rew_mean`` averages both kinds (and the random phase's)."""
        returns = self._returns_by_kind
        for i in np.flatnonzero(ended):
            episode = infos[i].get("episode")  # from SB3's Monitor, as ep_info_buffer's
            kind = "actor" if self._actor_episodes_left[i] > 0 else "mpc" if self._planned_in_episode[i] else None
            if episode is not None and kind is not None:
                returns.setdefault(kind, deque(maxlen=self._stats_window_size)).append(float(episode["r"]))

    def _fit_schedule_to(self, n_envs: int) -> None:
        """Per-env schedule state of Algorithm 2 for ``n_envs`` envs: kept where it is for as many (restored by load,
        so a run resumes where it was), a fresh schedule otherwise."""
        # _actor_episodes_left: actor episodes before the env's next MPC episode. _planned_in_episode: whether the
        # planner acted in the env's current episode (one of random actions only is no MPC episode); saved, so that
        # an MPC episode cut by the reset after load moves the env on to its actor episode.
        for name, dtype in (("_actor_episodes_left", np.int64), ("_planned_in_episode", bool)):
            saved = getattr(self, name, None)
            if saved is None or len(saved) != n_envs:
                setattr(self, name, np.zeros(n_envs, dtype=dtype))

    def _end_episodes(self, ended: np.ndarray) -> None:
        """Move the envs whose episode ended on in the schedule of Algorithm 2."""
        if self.distill:
            # Alternate per env: one MPC episode, then actor_episodes_per_iter actor episodes. An episode of random
            # actions only (before the first fit) is not the MPC one: the actor comes after MPC.
            for i in np.flatnonzero(ended):
                left = self._actor_episodes_left[i]
                if left > 0:
                    self._actor_episodes_left[i] = left - 1
                elif self._planned_in_episode[i]:
                    self._actor_episodes_left[i] = self.actor_episodes_per_iter
        self._planned_in_episode[ended] = False

    def train(self) -> None:
        """Refit the ensemble on every stored transition and log the fit."""
        data = self.replay_buffer.all_transitions()
        if getattr(self, "_check_reward_at_fit", self._n_updates == 0):  # older save files lack the flag
            self._check_known_reward(data)
            self._check_reward_at_fit = False
        n_stored = len(data.obs)
        data = self._fitted_transitions(data)
        self.policy.set_training_mode(True)
        learning_rate = self.lr_schedule(self._current_progress_remaining)
        report = self.policy.ensemble.fit(
            data.obs,
            data.actions,
            data.next_obs,
            data.rewards,
            optimizer=self.policy.model_optimizer,
            epochs=self.model_epochs,
            batch_size=self.batch_size,
            learning_rate=learning_rate,
            weight_decay=self.weight_decay,
            holdout_ratio=self.holdout_ratio,
            patience=self.patience,
            loss_type=self.model_loss,
            bootstrap=self.bootstrap,
            selection=self.model_selection,
            standardize_targets=self.standardize_targets,
            rng=np.random.default_rng(np.random.randint(2**31 - 1)),
            holdout_keys=data.holdout_keys,
        )
        self.policy.set_training_mode(False)
        terminal_cost_solved = self.policy.fit_terminal_cost()
        if terminal_cost_solved is not None:
            self.logger.record("train/terminal_cost_solved", float(terminal_cost_solved))
        self._n_updates += 1
        # Episodes past this iteration's (two envs ending on one step) count towards the next refit, as the
        # train_freq docstring counts them; the first fit starts the count afresh (the random phase's episodes).
        first_fit = self._n_updates == 1
        self._episodes_since_fit = 0 if first_fit else max(0, self._episodes_since_fit - self._episodes_per_iteration)
        self.logger.record("train/learning_rate", learning_rate)
        self.logger.record("train/model_loss", report.train_loss)
        self.logger.record("train/holdout_mse", report.holdout_mse)
        self.logger.record("train/holdout_nll", report.holdout_nll)
        self.logger.record("train/epistemic_std", report.epistemic_std)
        self.logger.record("train/aleatoric_std", report.aleatoric_std)
        self.logger.record("train/model_epochs", report.epochs)
        # Members whose kept (best trained) epoch scores better on the holdout than their weights before the refit:
        # few of them, refit after refit, means the new data no longer improves the model.
        self.logger.record("train/members_improved", report.members_improved)
        self.logger.record("train/fit_time", report.seconds)
        self.logger.record("train/n_transitions", report.n_train + report.n_holdout)
        self.logger.record("train/n_filtered_out", n_stored - len(data.obs))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _fitted_transitions(self, data: Transitions) -> Transitions:
        """The transitions ``fit_filter`` keeps (all of them without one)."""
        fit_filter = resolve_fit_filter(self.fit_filter)
        if fit_filter is None:
            return data
        n = len(data.obs)
        keep = _fit_filter_mask(fit_filter, data.obs, data.actions, data.next_obs)
        if keep.sum() < MIN_FIT_TRANSITIONS:
            raise ValueError(
                f"fit_filter kept {int(keep.sum())} of {n} transitions: a fit needs at least {MIN_FIT_TRANSITIONS}"
            )
        return data.select(keep)

    def _check_known_reward(self, data: Transitions) -> None:
        """Warn when the reward looked up by env id does not give the rewards the env returned.

        The lookup sees the unwrapped env's id, so a wrapper that changes rewards, observations or actions
        (``TransformReward``, ``NormalizeObservation``, ``RescaleAction``, ...) would have the planner optimise
        another reward without a word. Exact rewards must match to float rounding; the approximate locomotion
        rewards (``rewards.py``) only to within half the rewards' spread, with a correlation of 0.9.
        """
        spec = self._known_reward_spec()
        if spec is None:
            return
        inputs = tuple(th.as_tensor(x) for x in (data.obs, data.actions, data.next_obs))
        if spec.termination_fn is not None and self.termination_fn is None:
            with th.no_grad():
                predicted_done = spec.termination_fn(*inputs).cpu().numpy().astype(bool)
            wrong = int((predicted_done != data.terminated.astype(bool)).sum())
            if wrong:
                warnings.warn(
                    f"The termination function PSMPC uses for {self.env_id!r} (looked up by env id) disagrees with the "
                    f"env's own terminations on {wrong} of the {len(predicted_done)} stored transitions: the env is "
                    "probably wrapped or made with other settings. Pass termination_fn= for it.",
                    stacklevel=2,
                )
        if self.reward_fn is not None or self.policy.learn_reward:
            return
        with th.no_grad():
            predicted = spec.reward_fn(*inputs).numpy()
        error = np.abs(predicted - data.rewards)
        if spec.exact:
            bad, size = error.max() > 1e-4 * (1.0 + np.abs(data.rewards).max()), f"max |difference| {error.max():.4g}"
        else:  # tests/test_rewards.py: mean error up to ~0.3 of the rewards' std, correlation >= 0.95
            spread = float(data.rewards.std())
            corr = float(np.corrcoef(predicted, data.rewards)[0, 1]) if spread > 0 and predicted.std() > 0 else 1.0
            bad = error.mean() > 0.5 * spread + 1e-6 or corr < 0.9
            size = f"mean |difference| {error.mean():.4g} against a reward std of {spread:.4g}, correlation {corr:.3f}"
        if bad:
            warnings.warn(
                f"The reward function PSMPC uses for {self.env_id!r} (looked up by env id) does not reproduce the rewards "
                f"the env returned on the {len(error)} stored transitions ({size}): the env is probably wrapped "
                "(reward, observation or action wrappers change what the planner must optimise). Pass reward_fn= "
                "for the wrapped env, or learn_reward=True.",
                stacklevel=2,
            )

    def train_actor(self) -> None:
        """Label states of D' with the planner and fit the actor by maximum likelihood (Eq. 7).

        ``relabel="ensemble-mean"``/``"member"``: ``label_states_per_iter`` states drawn from the buffer (which
        holds the states of MPC and actor episodes, DAgger-style) are labelled by the current planner and added
        to the aggregated data set. ``"executed"``: the planner's executed actions at the states it visited
        (collected while acting); ``"executed+..."``: both.
        """
        assert self.policy.actor is not None
        if self.relabel != "executed" and self.label_states_per_iter > 0:
            rng = np.random.default_rng(np.random.randint(2**31 - 1))
            states = self._states_to_label(rng)
            began = time.perf_counter()
            labels = self.policy.label_states(states, self.relabel.removeprefix("executed+"), warm_start=self.label_warm_start)
            self.logger.record("time/label_time_per_state", (time.perf_counter() - began) / len(states))
            self._add_labels(states, labels)
        self.replay_buffer.actor_states = []  # DAgger states are labelled once, by the planner current at this fit
        self._drop_aged_labels()
        self._actor_fits += 1
        if not self.replay_buffer.label_chunks:
            return
        nll, n_states = self._fit_actor_on(self.replay_buffer.label_chunks)
        self.logger.record("train/actor_nll", nll)
        self.logger.record("train/actor_dataset_size", n_states)

    def _drop_aged_labels(self) -> None:
        if self.label_max_age is not None:
            max_age, buffer = self.label_max_age, self.replay_buffer
            buffer.label_chunks = [c for c in buffer.label_chunks if self._actor_fits - c.made_at < max_age]

    def _fit_actor_on(self, chunks: list[LabelChunk]) -> tuple[float, int]:
        """Fit the actor on the labels of ``chunks`` (Eq. 7): its last epoch's NLL, and the states it saw."""
        assert self.policy.actor is not None
        states = np.concatenate([c.states for c in chunks])
        labels = np.concatenate([c.labels for c in chunks])
        # The loaded optimiser state carries the rate it was saved with; load(actor_learning_rate=...) must win.
        for group in self.policy.actor.optimizer.param_groups:
            group["lr"] = self.actor_learning_rate
        return self.policy.actor.fit(states, labels, self.actor_epochs, self.actor_batch_size), len(states)

    def relabel_with_final_planner(self, max_states: int, fit_on: str | None = None, fresh: bool = False) -> float:
        """Label the buffer's most recent states with the current planner and refit the actor on those labels.

        The states are the last ``max_states`` of D (whole episodes from the newest back: the planner's and the
        actor's), each episode walked in time order by :meth:`MPCPolicy.label_episodes`, so that a label is the
        action of a warm-started plan in mid-episode. The labels join D' as one chunk (a later ``learn`` keeps
        them; those of ``learn``'s own final relabelling age out at its next fit when ``label_max_age`` is set).
        The refit uses them alone (``fit_on="final"``: the older chunks hold the actions of earlier models'
        planners) or together with every older label D' keeps (``"kept"``), as :meth:`refit_actor` says.

        :param max_states: states to label at most
        :param fit_on: ``"final"`` or ``"kept"``; ``None`` takes the model's ``final_relabel_fit``
        :param fresh: fit a newly initialised actor, as :meth:`refit_actor` says
        :return: the actor's NLL after the fit (last epoch)
        """
        if self.policy.actor is None:
            raise ValueError("relabel_with_final_planner needs a distilled actor (distill=True)")
        if not self.policy.ensemble.fitted:
            raise ValueError("relabel_with_final_planner needs a fitted model: call learn() first")
        fit_on = self.final_relabel_fit if fit_on is None else fit_on
        if fit_on not in FINAL_RELABEL_FITS:
            raise ValueError(f"fit_on must be one of {FINAL_RELABEL_FITS}, got {fit_on!r}")
        began = time.perf_counter()
        episodes = self.replay_buffer.recent_episodes(max_states)
        if not episodes:
            raise ValueError(
                "relabel_with_final_planner labels states of the replay buffer, and it is empty: after load(), "
                "load_replay_buffer() first"
            )
        states = np.concatenate(episodes)
        labels = np.concatenate(self.policy.label_episodes(episodes))
        self._add_labels(states, labels, final=True)
        self._drop_aged_labels()  # these labels are the next fit's: the older ones age by it, as in train_actor
        nll = self.refit_actor(fit_on, fresh)
        self.logger.record("time/final_relabel_s", time.perf_counter() - began)
        return nll

    def refit_actor(self, fit_on: str = "kept", fresh: bool = False) -> float:
        """One more actor fit on D' as it stands, with no new labels: on its newest chunk of labels alone
        (``"final"``, after :meth:`relabel_with_final_planner` the final planner's) or on every chunk D' holds
        (``"kept"``: what the last fit saw, as ``label_max_age`` kept it, and any executed labels collected since).
        Called by you, it counts as an actor fit (the clock ``label_max_age`` ages by); the one ``learn`` ends with
        (``final_fresh_actor``, ``final_relabel_states``) does not.

        :param fit_on: ``"final"`` or ``"kept"``
        :param fresh: fit a newly initialised actor of the same size and features, with its own optimiser, instead
            of the current one. On the arm, two runs' actors as Algorithm 2 left them scored 0.89 / 0.87 of the
            planner; fresh actors fitted on the same kept labels scored 0.94-0.99 (docs/benchmarks.md, "Distillation",
            twenty-fourth session)
        :return: the actor's NLL after the fit (last epoch)
        """
        if self.policy.actor is None:
            raise ValueError("refit_actor needs a distilled actor (distill=True)")
        if fit_on not in FINAL_RELABEL_FITS:
            raise ValueError(f"fit_on must be one of {FINAL_RELABEL_FITS}, got {fit_on!r}")
        if not self.replay_buffer.label_chunks:
            raise ValueError(
                "refit_actor fits on the labels of D', and it holds none: call learn() first (after load(), "
                "load_replay_buffer(): the labels are kept in the replay buffer file)"
            )
        if fit_on == "final" and not self.replay_buffer.label_chunks[-1].final:
            raise ValueError(
                "refit_actor('final') fits on the final planner's labels, and the newest labels of D' are not theirs "
                "(they are one iteration's, or one executed step's): call relabel_with_final_planner() first, or "
                "refit_actor('kept')"
            )
        # No labels are dropped here: with none added since the last fit, "kept" is what that fit saw (dropping by
        # the advanced clock would leave label_max_age=1 with nothing to fit on).
        if fresh:
            self.policy.actor = ActorPolicy(**self.policy.actor._get_constructor_parameters()).to(self.device)
        elif fit_on == "final":
            # A new label set: Adam's moments from the earlier fits' labels sent the first steps far off (Pendulum,
            # 300 final labels: NLL 0.83 -> 1.43 over 4 epochs; 0.83 -> 0.73 with fresh moments). Restart them.
            actor = self.policy.actor
            actor.optimizer = th.optim.Adam(actor.parameters(), lr=actor.learning_rate)
        chunks = self.replay_buffer.label_chunks
        nll, n_states = self._fit_actor_on(chunks[-1:] if fit_on == "final" else chunks)
        self._actor_fits += 1
        self.logger.record("train/actor_final_nll", nll)
        self.logger.record("train/actor_final_states", n_states)
        return nll

    def _states_to_label(self, rng: np.random.Generator) -> np.ndarray:
        n_states = self.label_states_per_iter
        # label_from="buffer", or no actor episode yet; a buffer saved by a label_from="actor" run and loaded with
        # label_from="buffer" holds that run's pending actor states, which are not this run's to label.
        if self.label_from == "buffer" or not self.replay_buffer.actor_states:
            return self.replay_buffer.sample_states(n_states, rng)
        visited = np.concatenate(self.replay_buffer.actor_states)  # emptied by train_actor once labelled
        if len(visited) >= n_states:
            return visited[rng.choice(len(visited), size=n_states, replace=False)]
        return np.concatenate([visited, self.replay_buffer.sample_states(n_states - len(visited), rng)])

    def _add_labels(self, states: np.ndarray, labels: np.ndarray, final: bool = False) -> None:
        self.replay_buffer.label_chunks.append(LabelChunk(self._actor_fits, states, labels, final))

    @property
    def actor(self) -> ActorPolicy | None:
        """The distilled :class:`~sb3_psmpc.policies.ActorPolicy` (``None`` when ``distill=False``)."""
        return self.policy.actor

    @property
    def act_with(self) -> str:
        """What ``predict`` acts with: ``"planner"`` (MPC) or ``"actor"`` (the distilled policy); saved with the model."""
        return self._act_with

    @act_with.setter
    def act_with(self, value: str) -> None:
        if value not in ("planner", "actor"):
            raise ValueError(f"act_with must be 'planner' or 'actor', got {value!r}")
        if value == "actor" and getattr(self, "policy", None) is not None and self.policy.actor is None:
            raise ValueError("act_with='actor' needs a distilled actor: construct the model with distill=True")
        self._act_with = value

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Act with the planner or the distilled actor, as :attr:`act_with` says (same signature as SB3).

        ``observation`` is what the model's env returns, as for SAC: under ``VecNormalize`` a normalised
        observation, which is un-normalised here with that env's running statistics, because the ensemble, the
        planner and the actor all work on raw states (:meth:`policy.predict <MPCPolicy.predict>` and an exported
        actor take raw observations). With ``deterministic=False`` the planner explores as :attr:`exploration`
        says: PSMPC plans each env's episode with one member, drawn where ``episode_start`` is true and carried in
        ``state`` (thread the state through, as for sb3-contrib's recurrent policies).
        """
        if isinstance(observation, dict) and self._goal_layout is not None:
            observation = self._flatten_goal_obs(observation)
        if self._vec_normalize_env is not None:
            # Checked first: un-normalising broadcasts, and would stretch a wrong-shaped observation to a valid one.
            observation = np.asarray(observation)
            is_vectorized_observation(observation, self.observation_space)
            vec_normalize = self._vec_normalize_env
            if vec_normalize.norm_obs and (np.abs(observation) >= vec_normalize.clip_obs).any():
                warnings.warn(
                    f"This observation was clipped by VecNormalize to +-clip_obs={vec_normalize.clip_obs}: its raw value "
                    "is lost, and the planner plans from the un-normalised clipped value, a state the env is not in. "
                    "Give VecNormalize a larger clip_obs (e.g. VecNormalize(env, clip_obs=1e6)), or pass raw "
                    "observations to model.policy.predict",
                    stacklevel=2,
                )
            observation = cast(np.ndarray, vec_normalize.unnormalize_obs(observation))
        elif self.env is None and self._env_normalizes_obs:
            raise ValueError(
                "This model was trained under VecNormalize(norm_obs=True): predict takes the normalised observations "
                "that env returns, and needs its statistics to un-normalise them. Attach it: "
                "PSMPC.load(path, env=VecNormalize.load(stats_path, venv)) or model.set_env(vec_normalize_env); "
                "or pass raw observations to model.policy.predict"
            )
        if self._act_with == "actor":
            assert self.policy.actor is not None
            return self.policy.actor.predict(observation, state, episode_start, deterministic)
        return self.policy.predict(observation, state, episode_start, deterministic)

    def _flatten_goal_obs(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        assert self._goal_layout is not None
        parts = [np.asarray(observation[key], dtype=np.float32) for key in self._goal_layout]
        flat_size = sum(s.stop - s.start for s in self._goal_layout.values())
        vectorized = parts[0].ndim > 1
        n = parts[0].shape[0] if vectorized else 1
        flat = np.concatenate([p.reshape(n, -1) for p in parts], axis=-1)
        assert flat.shape[-1] == flat_size
        return flat if vectorized else flat[0]

    def export_actor(self, path: str | pathlib.Path | io.IOBase) -> None:
        """Write the distilled actor alone as an SB3 policy file (``ActorPolicy.load(path)`` reads it); ``path`` may be
        a file object."""
        if self.policy.actor is None:
            raise ValueError("No actor to export: this model was built with distill=False")
        self.policy.actor.save(path)  # not str(path): a BytesIO became a file named "<_io.BytesIO object at ...>"

    def dump_logs(self) -> None:
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", safe_mean([info["r"] for info in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([info["l"] for info in self.ep_info_buffer]))
        if self.ep_success_buffer:
            self.logger.record("rollout/success_rate", safe_mean(self.ep_success_buffer))
        for kind, returns in self._returns_by_kind.items():
            self.logger.record(f"rollout/{kind}_ep_rew_mean", safe_mean(list(returns)))  # distill=True: by who acted
        seconds, actions = self._rollout_plan_time
        if actions:
            # learn's own planning since the last row: the policy's lifetime counters also held every EvalCallback
            # plan (deterministic ones, row by row) and never showed a recent value.
            self.logger.record("time/plan_time_per_action", seconds / actions)
            self._rollout_plan_time = [0.0, 0]
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ save / load
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "replay_buffer",
        ]  # _plan_state is saved: a load(force_reset=False) goes on with the episode, its member and warm start

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        # The policy's state dict holds every weight: ensemble members, logvar bounds, input normaliser, actor.
        names = list(self._SAVED_STATE_DICTS)
        if self.policy.actor is not None:
            names.append("policy.actor.optimizer")
        return names, []

    def set_parameters(
        self,
        load_path_or_dict: str | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``, which also lets ``load(..., terminal_cost=...)`` add or drop a terminal cost.

        A terminal cost holds no trained weights, only its set point and the cost-to-go solved from the model. So
        the model's own cost (the one given to ``load``, or the file's own spec) is kept and solved here on the
        loaded ensemble, whatever the file holds; a file's cost is dropped when the model being loaded into has
        none. Every other missing or unexpected weight still fails ``exact_match``.
        """
        if isinstance(load_path_or_dict, dict):
            params = dict(load_path_or_dict)
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        solve_terminal_cost = False
        policy_params = params.get("policy")
        if policy_params is not None:
            prefix = "terminal_cost."
            saved_keys = [key for key in policy_params if key.startswith(prefix)]
            if self.policy.terminal_cost is None and saved_keys:
                policy_params = {key: value for key, value in policy_params.items() if not key.startswith(prefix)}
            elif self.policy.terminal_cost is not None:
                # The file's set point and cost-to-go belong to the spec it was saved with, which load(...,
                # terminal_cost=...) may have replaced: build the model's own and solve it on the loaded ensemble
                # (the same P for an unchanged spec: it is a function of the ensemble and the spec).
                kept = {key: value for key, value in policy_params.items() if not key.startswith(prefix)}
                fresh = {prefix + key: value for key, value in self.policy.terminal_cost.state_dict().items()}
                policy_params = {**kept, **fresh}
                solve_terminal_cost = True
            params["policy"] = policy_params
        # torch's load_state_dict copies every tensor that fits before it raises on one that does not: a file of
        # another ensemble size left this model with its bounds, normalisers and fitted flag on its own random
        # weights. So all or nothing: on any failure every state dict is put back as it was.
        before = {name: copy.deepcopy(recursive_getattr(self, name).state_dict()) for name in self._get_torch_save_params()[0]}
        try:
            super().set_parameters(params, exact_match=exact_match, device=device)
        except (RuntimeError, ValueError, KeyError) as error:
            for name, state in before.items():
                recursive_getattr(self, name).load_state_dict(state)
            # A RuntimeError, which SB3's load passes on: on a ValueError it retries a DQN patch that reads
            # params["policy.optimizer"], which a PSMPC file has not, and raised KeyError('policy.optimizer').
            raise RuntimeError(
                f"Could not set this {type(self).__name__} model's parameters (nothing was changed): the weights or "
                f"optimizer state given do not fit this model's: {error}"
            ) from error
        if solve_terminal_cost and self.policy.ensemble.fitted:
            self.policy.fit_terminal_cost()

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Pickle the transition buffer, with the distillation labels it holds (used by
        ``CheckpointCallback(save_replay_buffer=True)``)."""
        save_to_pkl(path, self.replay_buffer, self.verbose)

    def _buffer_mismatch(self, buffer: Any) -> list[str]:
        """What keeps ``buffer`` from being this model's replay buffer (nothing: an empty list)."""
        if not isinstance(buffer, TransitionBuffer):
            return [f"type {type(buffer).__name__}, not a TransitionBuffer"]
        return [
            f"{what} {theirs} (this model: {ours})"
            for what, theirs, ours in (
                ("observation space", buffer.observation_space, self.observation_space),
                ("action space", buffer.action_space, self.action_space),
                ("n_envs", buffer.n_envs, self.n_envs),
            )
            if theirs != ours
        ]

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``; ``truncate_last_traj`` is taken for its signature and has nothing to do
        here (it only concerns HER's episode buffer: this one stores whole transitions)."""
        try:
            buffer = load_from_pkl(path, self.verbose)
        except (pickle.UnpicklingError, EOFError, zipfile.BadZipFile, AttributeError, ImportError) as error:
            names = zip_member_names(path) if isinstance(path, (str, pathlib.Path)) else None
            if names is not None and "data" in names:
                raise ValueError(
                    f"{str(path)!r} is a model file (PSMPC.save), not a replay buffer: pass the buffer's own file "
                    "(model.save_replay_buffer; CheckpointCallback writes it as *_replay_buffer_*_steps.pkl)"
                ) from error
            raise ValueError(
                f"Could not load a replay buffer from {str(path)!r}: the file is truncated or corrupt ({error})"
            ) from error
        if not isinstance(buffer, TransitionBuffer):
            raise ValueError(
                f"{str(path)!r} holds a {type(buffer).__name__}, not this package's TransitionBuffer: a replay buffer "
                "of another algorithm cannot be refitted on (it keeps no raw next states of episode ends)"
            )
        mismatched = self._buffer_mismatch(buffer)
        if mismatched:
            # Caught now: the first refit would fail on a reshape, or fit a model of another env.
            raise ValueError(f"The replay buffer in {path} does not fit this model: it has {', '.join(mismatched)}")
        # SB3 splits buffer_size over the envs (buffer.buffer_size is per env), so compare per env: a model of
        # 2 envs and its own buffer differ by 2x in the totals.
        if buffer.buffer_size != max(self.buffer_size // buffer.n_envs, 1):
            # The loaded buffer keeps its own capacity (as in SB3); model.buffer_size said otherwise and was saved so.
            total = buffer.buffer_size * buffer.n_envs
            warnings.warn(
                f"The replay buffer in {path} holds up to {buffer.buffer_size} transitions per env ({total} over its "
                f"{buffer.n_envs} envs), not this model's buffer_size={self.buffer_size}: it keeps its own, and "
                "model.buffer_size now says so",
                stacklevel=2,
            )
            self.__dict__["buffer_size"] = total  # past __setattr__'s guard: the buffer it built is replaced
        self.replay_buffer = buffer

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfPSMPC],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfPSMPC:
        """SB3's ``load``; a truncated or corrupt file is one clear error instead of a half-loaded model.

        The file is read and checked first, on its own, so that only a broken file is reported as one: a wrong
        ``env`` or a mismatched space raises SB3's own error. ``env`` may also be an env id, and a GoalEnv is
        flattened, as in the constructor.
        """
        if isinstance(env, str):
            env = _make_env(env)
        goal_env, env = _flatten_goal_env(env)
        rewind = path.tell() if isinstance(path, io.IOBase) and path.seekable() else None
        with warnings.catch_warnings(record=True) as caught:
            warnings.filterwarnings("always", message=_UNRESTORED_PREFIX)
            try:
                data, params, _ = load_from_zip_file(path, custom_objects=custom_objects, device="cpu")
                missing = [key for key in ("policy_class", "observation_space", "action_space") if key not in (data or {})]
            except (FileNotFoundError, IsADirectoryError, PermissionError):
                raise  # the path is wrong, not the file
            except ImportError as error:  # a function saved by reference (reward_fn, ...) whose module is not here
                raise ValueError(
                    f"Could not load a {cls.__name__} model from {path!r}: it refers to module {error.name!r}, which "
                    f"cannot be imported here ({error}). Make that module importable (the one defining the model's "
                    "reward_fn, termination_fn or another function it was given), or pass the objects that use it to "
                    "load: custom_objects={'reward_fn': ..., ...} (None for one the model never called, as a reward_fn "
                    "saved with a learned reward by an older version)"
                ) from error
            except (zipfile.BadZipFile, EOFError, RuntimeError, KeyError, ValueError, OSError) as error:
                cls._refuse_a_policy_file(path, rewind)
                raise ValueError(
                    f"Could not load a {cls.__name__} model from {path!r}: the file is truncated or corrupt ({error})"
                ) from error
        unrestored = []
        for warning in caught:
            message = str(warning.message)
            if not message.startswith(_UNRESTORED_PREFIX):
                # Another warning (a user's module that warns when unpickling imports it): not ours to judge.
                warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
                continue
            name = message.removeprefix(_UNRESTORED_PREFIX).split(".", 1)[0]
            if name == "lr_schedule":  # rebuilt from learning_rate by _setup_model: SB3's warning is enough
                warnings.warn(warning.message, stacklevel=2)
            elif name not in missing:
                unrestored.append(name)
        if unrestored:
            # SB3 would warn and go on without them; a model without its reward_fn (say) would plan another task.
            raise ValueError(
                f"Could not restore {unrestored} from {path!r} (pickled by another Python or package version, their "
                f"code moved, or the file is damaged); pass them to load: "
                f"custom_objects={{{', '.join(map(repr, unrestored))}: ...}}"
            )
        policy_class = (data or {}).get("policy_class")
        if isinstance(policy_class, type) and not issubclass(policy_class, MPCPolicy):
            raise ValueError(
                f"{path!r} holds a model with policy {policy_class.__name__}, not a {cls.__name__} model: load it "
                "with the algorithm that saved it (e.g. SAC.load)"
            )
        expected = [*cls._SAVED_STATE_DICTS, *(["policy.actor.optimizer"] if (data or {}).get("distill") else [])]
        missing += [name for name in expected if name not in params]
        if missing:
            cls._refuse_a_policy_file(path, rewind)
            raise ValueError(
                f"Could not load a {cls.__name__} model from {path!r}: the file is truncated or corrupt "
                f"(missing from the file: {missing})"
            )
        if rewind is not None:
            cast(io.IOBase, path).seek(rewind)
        # SB3 writes every keyword into the model's __dict__: load(path, horizn=7) planned with the saved horizon
        # and kept a stray attribute, where the constructor raises TypeError.
        # The named arguments of every constructor from cls up to PSMPC (MPC's own takes **kwargs and passes them on).
        arguments = sorted(
            {
                name
                for klass in cls.__mro__
                if issubclass(klass, PSMPC)
                for name, parameter in inspect.signature(klass.__init__).parameters.items()
                if parameter.kind not in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD)
                and name not in ("self", "policy", "env", "device")
                and not name.startswith("_")
            }
        )
        settable = {*arguments, *(data or {}), "act_with"}
        misspelt = sorted(name for name in kwargs if name not in settable)
        if misspelt:
            import difflib

            meant = {name: difflib.get_close_matches(name, arguments, n=1) for name in misspelt}
            hints = ", ".join(f"{name!r}" + (f" (did you mean {near[0]!r}?)" if near else "") for name, near in meant.items())
            raise TypeError(f"{cls.__name__}.load got keyword arguments that are not {cls.__name__} arguments: {hints}")
        if "stats_window_size" in kwargs:  # SB3 keeps it as _stats_window_size: written as given, it was never read
            kwargs["_stats_window_size"] = kwargs.pop("stats_window_size")
        act_with = kwargs.pop("act_with", None)  # a property: SB3 would write it into __dict__, unread
        given_reward_fn = "reward_fn" in (custom_objects or {}) or "reward_fn" in kwargs
        if (data or {}).get("learn_reward") and (data or {}).get("reward_fn") is not None and not given_reward_fn:
            # Saved by a version that took both: the planner used the learned reward and never called the function.
            warnings.warn(
                f"{path!r} holds a reward_fn and a learned reward (learn_reward=True): the model planned with the "
                "learned one, as it does now; the unused reward_fn is dropped",
                stacklevel=2,
            )
            custom_objects = {**(custom_objects or {}), "reward_fn": None}
        if "_changed_reward_kwargs" not in (data or {}):
            kwargs.setdefault("_changed_reward_kwargs", {})  # saved before it was: plan with the reward trained with
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if act_with is not None:
            model.act_with = act_with
        if env is not None:
            model._note_obs_normalization()  # the env given, not the saved flag of the env it was trained with
            model._check_reward_at_fit = True
            model._warn_if_env_settings_differ(env)
        if goal_env is not None and model._goal_reward_fn is not None:
            model._goal_reward_fn.use_env(goal_env)  # the env at hand, not one made again from the saved spec
        return model

    @classmethod
    def _refuse_a_policy_file(cls, path: str | pathlib.Path | io.BufferedIOBase, rewind: int | None) -> None:
        """Raise a clear error when ``path`` is a policy file (``ActorPolicy.save``, ``export_actor``): torch's own
        archive format, which is a zip too, but without a model's ``data``."""
        if rewind is not None:
            cast(io.IOBase, path).seek(rewind)
        members = zip_members(path) or []
        if rewind is not None:
            cast(io.IOBase, path).seek(rewind)
        names = [member.filename for member in members]
        # A model file cut short can end with a whole policy.pth, itself a torch zip: zipfile then finds that inner
        # archive's end record and opens it, which starts past the file's start (a real policy file starts at it).
        starts_at_the_start = bool(members) and min(member.header_offset for member in members) == (rewind or 0)
        if starts_at_the_start and "data" not in names and any(name.endswith("/data.pkl") for name in names):
            # Which policy would need its pickle read: both are named (only the actor was, and model.policy.save's
            # file then failed in ActorPolicy.load too).
            raise ValueError(
                f"{path!r} holds a single policy saved by torch, not a {cls.__name__} model: load a file of "
                "model.policy.save with sb3_psmpc.MPCPolicy.load, an exported actor (export_actor, ActorPolicy.save) "
                "with sb3_psmpc.ActorPolicy.load"
            )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``; a GoalEnv (Dict observations) is flattened, as in the constructor and :meth:`load`."""
        goal_env, env = _flatten_goal_env(env)
        super().set_env(env, force_reset)
        # After SB3's space check: a set_env refused for other spaces planned with the refused env's compute_reward.
        if goal_env is not None and self._goal_reward_fn is not None:
            self._goal_reward_fn.use_env(goal_env)
        self._note_obs_normalization()
        self._check_reward_at_fit = True
        self._warn_if_env_settings_differ(env)

    def _warn_if_env_settings_differ(self, env: GymEnv) -> None:
        """Warn when this model plans with a reward or termination looked up by id and ``env`` was made with settings
        they do not assume (the model's choice is kept: a learned-reward head would not fit the weights)."""
        spec = self._known_reward_spec()
        changed = changed_reward_kwargs(_env_spec(env))
        if spec is None or not changed:
            return
        used = [
            what
            for what, own, looked_up in (
                ("reward", self.reward_fn is not None or bool(self.policy.learn_reward), spec.reward_fn),
                ("termination", self.termination_fn is not None, spec.termination_fn),
            )
            if not own and looked_up is not None
        ]
        if used:
            warnings.warn(
                f"This model plans with the {' and '.join(used)} known for {self.env_id!r} at its registered settings, "
                f"but the env given was made with {_settings_text(changed)}: it plans for the registered settings. Pass "
                "custom_objects={'reward_fn': ..., 'termination_fn': ...} to load for these settings, or train a "
                "model on this env",
                stacklevel=3,
            )

    def _note_obs_normalization(self) -> None:
        # Saved with the model: after a load without an env, predict can tell that its input would be normalised
        # and refuse it, instead of planning on it as if it were raw.
        vec_normalize = getattr(self, "_vec_normalize_env", None)
        self._env_normalizes_obs = vec_normalize is not None and bool(vec_normalize.norm_obs)


def _fit_filter_mask(fit_filter: Any, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """``fit_filter``'s mask of the transitions to fit on, checked to be one bool per transition."""
    n = len(obs)
    keep = np.asarray(fit_filter(obs, actions, next_obs))
    if keep.shape != (n,) or keep.dtype != np.bool_:
        raise ValueError(
            f"fit_filter must return a bool mask of shape ({n},) for {n} transitions, got {keep.dtype} {keep.shape}"
        )
    return keep


class MPC(PSMPC):
    """The paper's baseline: the same learned ensemble and planner, no posterior sampling (``exploration="none"``)."""

    def __init__(self, policy: str | type[MPCPolicy], env: GymEnv | str | None, **kwargs: Any) -> None:
        if kwargs.get("exploration", "none") != "none":
            raise ValueError("MPC plans without posterior sampling; use PSMPC for exploration='thompson'")
        kwargs["exploration"] = "none"
        super().__init__(policy, env, **kwargs)

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1,
        tb_log_name: str = "MPC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> MPC:
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    @classmethod
    def load(cls, path: str | pathlib.Path | io.BufferedIOBase, *args: Any, **kwargs: Any) -> MPC:  # type: ignore[override]
        """:meth:`PSMPC.load`, refusing a file saved with posterior sampling (load that with ``PSMPC.load``)."""
        model = super().load(path, *args, **kwargs)
        if model.exploration != "none":
            raise ValueError(
                f"{path!r} holds a model saved with exploration={model.exploration!r} (PSMPC); load it with PSMPC.load, "
                "or set exploration='none' on the loaded PSMPC to plan without posterior sampling"
            )
        return model
