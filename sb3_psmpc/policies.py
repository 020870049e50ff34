"""SB3 policies of PSMPC: the planning policy (owns the ensemble and the planner).

:class:`MPCPolicy` is a :class:`~stable_baselines3.common.policies.BasePolicy` whose ``predict`` plans. Its
``state`` (what SB3 passes back into ``predict``, as for sb3-contrib's recurrent policies) is a tuple of numpy
arrays ``(plan_mean (E, H, A), member (E,), kept_elites (E, K, H, A))``: the warm-start plan, the ensemble member
each env plans with under Thompson sampling (``-1``: the whole ensemble), and iCEM's carried elites. It is
reset where ``episode_start`` is true, so ``evaluate_policy`` works unchanged.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import time
import zipfile
from collections.abc import Callable
from typing import Any

import cloudpickle
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from sb3_psmpc.dynamics import MAX_FOLDED_INPUT_OFFSET, ProbabilisticEnsemble, hidden_widths, is_count, moderate_change
from sb3_psmpc.planning import PROPAGATIONS, Planner, TrajectoryEvaluator, make_optimizer, make_terminal_cost
from sb3_psmpc.rewards import ACTOR_FEATURES_NUMPY, resolve_actor_features

__all__ = ["MPCPolicy", "ActorPolicy", "PlanState"]

PlanState = tuple[np.ndarray, np.ndarray, np.ndarray]
TransitionFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
#: ``"thompson"``: one member per episode (PSMPC, Sec. IV-B); ``"none"``: the whole ensemble (plain MPC).
EXPLORATIONS = ("thompson", "none")

#: Seed of the generator that deterministic planning draws its samples from: a fixed seed makes the action a
#: pure function of the weights, the observation and the state.
DETERMINISTIC_SEED = 0
#: Where deterministic planning takes its noise from (``MPCPolicy(deterministic_noise=...)``).
DETERMINISTIC_NOISES = ("fixed", "observation")
# Where a labelling plan starts (MPCPolicy.label_states).
LABEL_WARM_STARTS = ("none", "actor")

#: ``"auto"`` (``None`` for the evaluator): bf16 on a CPU with native bf16 matmuls, else fp32 (see
#: :func:`~sb3_psmpc.planning.auto_planning_dtype`).
_DTYPES: dict[str, th.dtype | None] = {"auto": None, "float32": th.float32, "bfloat16": th.bfloat16}


def zip_members(path: Any) -> list[zipfile.ZipInfo] | None:
    """The members of the zip archive at ``path`` (a path or a file object at the archive's start), or ``None`` where
    it is no zip. Their names tell a model file (SB3's ``data`` and ``policy.pth``) from a policy file (torch's own
    archive) when either is loaded with the other's ``load``; their header offsets tell a whole archive from one that
    ``zipfile`` found inside a file cut short."""
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return None


def zip_member_names(path: Any) -> list[str] | None:
    """The names of :func:`zip_members`, or ``None`` where ``path`` is no zip."""
    members = zip_members(path)
    return None if members is None else [member.filename for member in members]


def load_policy_file(cls: type[BasePolicy], path: Any, device: th.device | str = "auto") -> BasePolicy:
    """SB3's ``BasePolicy.load`` of a policy file (``policy.save``, ``PSMPC.export_actor``), whose errors name the
    file's problem: a model file given instead, another policy's file, a truncated or corrupt file.

    ``th.load`` does not check the CRCs of its zip archive, so a file with flipped bytes in its weights would load
    as other weights without a word; the archive is checked first.
    """
    name = cls.__name__
    if hasattr(path, "read") and not (hasattr(path, "seekable") and path.seekable()):
        path = io.BytesIO(path.read())  # a stream: read once, so the archive can be checked and then loaded
    try:
        rewind = path.tell() if hasattr(path, "read") else None
        checkable = isinstance(path, (str, os.PathLike)) or rewind is not None
        damaged = None
        if checkable and zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                damaged = archive.testzip()
        if rewind is not None:
            path.seek(rewind)  # a file object is read again from where it was given
        if damaged is not None:
            raise ValueError(
                f"Could not load an {name} from {str(path)!r}: the file is corrupt (its member {damaged!r} fails its "
                "CRC check)"
            )
        return BasePolicy.load.__func__(cls, path, device)  # type: ignore[attr-defined]
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except TypeError as error:  # the file's constructor arguments are another class's
        raise ValueError(
            f"{str(path)!r} holds no {name} ({error}): a file of model.policy.save is an MPCPolicy "
            "(MPCPolicy.load), a file of model.export_actor an ActorPolicy (ActorPolicy.load)"
        ) from error
    except (RuntimeError, pickle.UnpicklingError, EOFError, KeyError, zipfile.BadZipFile, OSError) as error:
        names = zip_member_names(path) or []
        if "data" in names and "policy.pth" in names:
            raise ValueError(
                f"{str(path)!r} is a model file (PSMPC.save), not an {name}: load the model with PSMPC.load(path) and "
                "use model.policy or model.actor, or write the actor alone with model.export_actor"
            ) from error
        raise ValueError(f"Could not load an {name} from {str(path)!r}: the file is truncated or corrupt ({error})") from error


def save_policy_file(policy: BasePolicy, path: Any) -> None:
    """SB3's ``BasePolicy.save`` (read back by its ``load``), written in memory first: a payload that cannot be
    pickled raises before the file at ``path`` is opened, so a good file there is never cut to a broken one.

    cloudpickle stores a lambda or closure ``reward_fn`` / ``termination_fn`` by value, as ``PSMPC.save`` does; plain
    ``pickle`` (``th.load``) reads it back.
    """
    payload = io.BytesIO()
    th.save(
        {"state_dict": policy.state_dict(), "data": policy._get_constructor_parameters()}, payload, pickle_module=cloudpickle
    )
    if hasattr(path, "write"):  # a file object, as SB3's BasePolicy.save (th.save) and our load take
        path.write(payload.getbuffer())
        return
    with open(path, "wb") as file:
        file.write(payload.getbuffer())


def _observation_seed(obs: np.ndarray) -> int:
    """A 56-bit seed from the bytes of the float32 observation: equal observations give equal seeds."""
    digest = hashlib.blake2b(np.ascontiguousarray(obs, dtype=np.float32).tobytes(), digest_size=7).digest()
    return int.from_bytes(digest, "little")


def _in_action_space(action: np.ndarray, action_space: spaces.Space) -> np.ndarray:
    """``action`` in the Box's dtype, clipped to its bounds in that dtype, as SB3's ``predict`` returns actions.

    The networks and the planner work (and clip) in float32: cast alone, a saturated action of a float64 Box with
    high 0.3 came back as 0.30000001, outside the space."""
    assert isinstance(action_space, spaces.Box)
    return np.clip(action.astype(action_space.dtype, copy=False), action_space.low, action_space.high)


class MPCPolicy(BasePolicy):
    """Model-predictive control with a probabilistic ensemble, as an SB3 policy.

    :param observation_space: a flat ``Box``
    :param action_space: a ``Box`` with finite bounds
    :param lr_schedule: unused (kept for SB3's policy signature); the model's rate is ``model_learning_rate``
    :param net_arch: hidden widths of each ensemble member (PETS: ``[200, 200, 200, 200]``)
    :param activation: activation of the members (``"silu"`` is PETS' swish)
    :param ensemble_size: members ``M``
    :param learn_reward: the ensemble also predicts the reward (for envs whose reward is not known)
    :param reward_fn: batched ``(obs, action, next_obs) -> (N,)`` reward used by the planner
    :param termination_fn: batched ``(obs, action, next_obs) -> (N,)`` bool, or ``None``
    :param horizon: planning horizon
    :param population_size: candidates per optimizer iteration
    :param num_elites: elites per iteration
    :param cem_iterations: optimizer iterations per action
    :param num_particles: particles per candidate
    :param propagation: how particles use members when not Thompson sampling: ``"tsinf"``, ``"ts1"``, ``"expectation"``
    :param optimizer: ``"cem"``, ``"icem"`` or ``"random"``
    :param optimizer_kwargs: extra arguments of the optimizer (e.g. iCEM's ``beta``)
    :param alpha: CEM smoothing of mean and variance
    :param planning_dtype: ``"auto"`` (bf16 on a CPU with AMX or AVX512-BF16, else fp32), ``"float32"`` or
        ``"bfloat16"`` for the rollout matmuls
    :param model_learning_rate: Adam rate of the ensemble
    :param weight_decay: L2 weight decay of the ensemble
    :param frozen_obs_dims: observation dims the planner keeps fixed over the horizon (a GoalEnv's desired goal)
    :param actor_kwargs: arguments of the distilled :class:`ActorPolicy` (``net_arch``, ``learning_rate``, ...);
        ``None``: no actor (distillation off)
    :param risk_aversion: score plans by the mean minus this many standard deviations of their particles' returns
        (:class:`~sb3_psmpc.planning.TrajectoryEvaluator`); 0 is PETS' mean
    :param warm_start: start each plan from the previous one shifted by a step (and, for iCEM, its kept elites),
        as PETS and TD-MPC2 do; ``False`` starts every plan afresh from the middle of the bounds. On
        InvertedPendulum-v5 the warm start let the plan's barely-scored tail drift and carry the cart onto its rail
        (docs/benchmarks.md, "Sample efficiency", sixteenth session)
    :param deterministic_noise: the samples of deterministic planning: ``"fixed"`` draws the same ones at every
        call (seed :data:`DETERMINISTIC_SEED`); ``"observation"`` seeds them from the observation's bytes. Both
        keep the action a pure function of the weights, the observation and the state, but the fixed samples bias
        every plan the same way. On three accurate InvertedPendulum models (``fit_filter``) observation-seeded
        samples scored 273.0 / 496.5 / 159.7 against 57.5 / 65.0 / 58.4; on a less accurate one they did not help
        (docs/benchmarks.md, "Sample efficiency", seventeenth session). Not measured on other envs.
    :param terminal_cost: a cost charged to each particle once, for the state it ends in
        (:class:`~sb3_psmpc.planning.LQRTerminalCost`): a name in :data:`~sb3_psmpc.planning.TERMINAL_COSTS`, a
        dict of that class's keyword arguments, or ``None`` (none). :meth:`fit_terminal_cost` re-solves it on
        the current model; PSMPC does so after every refit
    :param plan_with_actor: add the actor's own action sequence (:meth:`actor_plan`) to every CEM iteration's
        candidates, so the plan is never scored worse under the model than what the actor would do (TD-MPC2's
        policy prior); needs an actor
    :param exploration: what :meth:`predict` does with ``deterministic=False``: ``"thompson"`` plans each env with
        one member drawn when its episode starts, as PSMPC explores (Sec. IV-B); ``"none"`` plans with the whole
        ensemble, as plain MPC does. PSMPC passes its own ``exploration``
    """

    # Registered as buffers in __init__; declared here so type checkers see tensors, not ``Tensor | Module``.
    action_low: th.Tensor
    action_high: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Callable[[float], float] | None = None,
        net_arch: list[int] | None = None,
        activation: str = "silu",
        ensemble_size: int = 5,
        learn_reward: bool = False,
        reward_fn: TransitionFn | None = None,
        termination_fn: TransitionFn | None = None,
        horizon: int = 30,
        population_size: int = 500,
        num_elites: int = 50,
        cem_iterations: int = 5,
        num_particles: int = 20,
        propagation: str = "tsinf",
        optimizer: str = "cem",
        optimizer_kwargs: dict[str, Any] | None = None,
        alpha: float = 0.1,
        planning_dtype: str = "auto",
        model_learning_rate: float = 1e-3,
        weight_decay: float = 5e-5,
        actor_kwargs: dict[str, Any] | None = None,
        frozen_obs_dims: list[int] | None = None,
        plan_with_actor: bool = False,
        risk_aversion: float = 0.0,
        warm_start: bool = True,
        deterministic_noise: str = "fixed",
        terminal_cost: str | dict[str, Any] | None = None,
        exploration: str = "none",
    ) -> None:
        super().__init__(observation_space, action_space)
        if exploration not in EXPLORATIONS:
            raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {exploration!r}")
        self.exploration = exploration
        if plan_with_actor and actor_kwargs is None:
            raise ValueError("plan_with_actor=True needs a distilled actor: construct the model with distill=True")
        assert isinstance(observation_space, spaces.Box) and isinstance(action_space, spaces.Box)
        if propagation not in PROPAGATIONS or propagation == "fixed":
            raise ValueError(f"propagation must be one of {[p for p in PROPAGATIONS if p != 'fixed']}, got {propagation!r}")
        if not isinstance(warm_start, (bool, np.bool_)):
            # A string such as "false" would otherwise be truthy and plan warm-started without a word.
            raise ValueError(f"warm_start must be True or False, got {warm_start!r}")
        if planning_dtype not in _DTYPES:
            raise ValueError(f"planning_dtype must be one of {sorted(_DTYPES)}, got {planning_dtype!r}")
        if deterministic_noise not in DETERMINISTIC_NOISES:
            raise ValueError(f"deterministic_noise must be one of {DETERMINISTIC_NOISES}, got {deterministic_noise!r}")
        self.deterministic_noise = deterministic_noise
        self.net_arch = hidden_widths(net_arch, [200, 200, 200, 200], "net_arch")
        self.activation = activation
        self.ensemble_size = ensemble_size
        self.learn_reward = learn_reward
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.horizon = horizon
        self.population_size = population_size
        self.num_elites = num_elites
        self.cem_iterations = cem_iterations
        self.num_particles = num_particles
        self.propagation = propagation
        self.optimizer_name = optimizer
        self.optimizer_kwargs = dict(optimizer_kwargs or {})
        self.alpha = alpha
        self.planning_dtype = planning_dtype
        self.model_learning_rate = model_learning_rate
        self.weight_decay = weight_decay

        self.obs_dim = int(np.prod(observation_space.shape))
        self.action_dim = int(np.prod(action_space.shape))
        self.ensemble = ProbabilisticEnsemble(
            self.obs_dim, self.action_dim, ensemble_size, self.net_arch, activation, learn_reward=learn_reward
        )
        self.model_optimizer = th.optim.Adam(self.ensemble.parameters(), lr=model_learning_rate, weight_decay=weight_decay)
        # Bounds move with .to(device) but are not weights: derived from the action space, not saved.
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32), persistent=False)
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32), persistent=False)
        self.frozen_obs_dims = list(frozen_obs_dims) if frozen_obs_dims else None
        self.risk_aversion = risk_aversion
        self.warm_start = warm_start
        self.terminal_cost_spec = terminal_cost
        # A submodule: its Riccati solution is in the state dict, saved and loaded with the ensemble it came from.
        self.terminal_cost = make_terminal_cost(terminal_cost, self.obs_dim, self.action_dim)
        self.evaluator = TrajectoryEvaluator(
            self.ensemble,
            reward_fn,
            termination_fn,
            num_particles,
            propagation,
            _DTYPES[planning_dtype],
            self.frozen_obs_dims,
            risk_aversion,
            self.terminal_cost,
        )
        self.planner = Planner(
            self.evaluator,
            make_optimizer(optimizer, population_size, num_elites, cem_iterations, alpha, **self.optimizer_kwargs),
            self.action_low,
            self.action_high,
            horizon,
        )
        self.plan_seconds = 0.0
        self.plan_calls = 0
        self.actor_kwargs = dict(actor_kwargs) if actor_kwargs is not None else None
        self.plan_with_actor = plan_with_actor
        # The distilled policy (Sec. IV-C); a submodule, so its weights are part of this policy's state dict.
        self.actor: ActorPolicy | None = (
            ActorPolicy(observation_space, action_space, **self.actor_kwargs) if self.actor_kwargs is not None else None
        )

    def save(self, path: str | os.PathLike[str] | io.IOBase) -> None:
        """SB3's ``save``, with a lambda ``reward_fn`` / ``termination_fn`` stored by value (``save_policy_file``)."""
        save_policy_file(self, path)

    @classmethod
    def load(  # type: ignore[override]
        cls, path: str | os.PathLike[str] | io.IOBase, device: th.device | str = "auto"
    ) -> MPCPolicy:
        """SB3's ``load`` of a ``policy.save`` file; a model file, another policy's file or a broken file is named as
        such, not a bare torch error."""
        return load_policy_file(cls, path, device)  # type: ignore[return-value]

    def fit_terminal_cost(self) -> bool | None:
        """Re-solve the terminal cost on the current ensemble: whether its Riccati equation was solved (``None``
        without a terminal cost)."""
        if self.terminal_cost is None:
            return None
        return self.terminal_cost.fit(self.ensemble)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # Only our own arguments (SB3's base adds normalize_images, which these policies do not take).
        data: dict[str, Any] = dict(observation_space=self.observation_space, action_space=self.action_space)
        data.update(
            net_arch=self.net_arch,
            activation=self.activation,
            ensemble_size=self.ensemble_size,
            learn_reward=self.learn_reward,
            reward_fn=self.reward_fn,
            termination_fn=self.termination_fn,
            horizon=self.horizon,
            population_size=self.population_size,
            num_elites=self.num_elites,
            cem_iterations=self.cem_iterations,
            num_particles=self.num_particles,
            propagation=self.propagation,
            optimizer=self.optimizer_name,
            optimizer_kwargs=self.optimizer_kwargs,
            alpha=self.alpha,
            planning_dtype=self.planning_dtype,
            model_learning_rate=self.model_learning_rate,
            weight_decay=self.weight_decay,
            actor_kwargs=self.actor_kwargs,
            frozen_obs_dims=self.frozen_obs_dims,
            plan_with_actor=self.plan_with_actor,
            risk_aversion=self.risk_aversion,
            warm_start=self.warm_start,
            deterministic_noise=self.deterministic_noise,
            terminal_cost=self.terminal_cost_spec,
            exploration=self.exploration,
        )
        return data

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        # Keep the planner's view of the bounds on the same device as the buffers after .to(device).
        module = super()._apply(fn, recurse)
        if hasattr(self, "planner"):
            self.planner.action_low = self.action_low
            self.planner.action_high = self.action_high
        return module

    # ------------------------------------------------------------------ planning
    def initial_state(self, n_envs: int) -> PlanState:
        mean = self.planner.initial_mean(n_envs).cpu().numpy()
        members = np.full(n_envs, -1, dtype=np.int64)
        # iCEM carries K elites between calls; a fresh episode has none, so they start as copies of the initial plan
        # (and the state keeps one shape for the whole run, which PSMPC.learn's per-env updates rely on).
        elites = np.repeat(mean[:, None], self.planner.optimizer.kept_count, axis=1).astype(np.float32)
        return mean, members, elites

    def state_fits(self, state: PlanState) -> bool:
        """Whether a plan state has the shapes this planner's own (:meth:`initial_state`) has, for its envs."""
        if len(state) != 3:
            return False
        n, horizon, kept = len(state[0]), self.planner.horizon, self.planner.optimizer.kept_count
        expected = ((n, horizon, self.action_dim), (n,), (n, kept, horizon, self.action_dim))
        return all(np.shape(part) == shape for part, shape in zip(state, expected))

    def _reset_where(self, state: PlanState, episode_start: np.ndarray | None) -> PlanState:
        mean, members, elites = (np.array(s, copy=True) for s in state)
        if episode_start is None:
            return mean, members, elites
        starts = np.asarray(episode_start, dtype=bool).reshape(-1)
        if len(starts) != len(mean):
            raise ValueError(f"episode_start has {len(starts)} entries but the plan state is for {len(mean)} envs")
        if starts.any():
            fresh_mean = self.initial_state(int(starts.sum()))[0]
            mean[starts] = fresh_mean
            members[starts] = -1
            elites[starts] = fresh_mean[:, None]  # a fresh episode carries no elites: repeat the initial plan
        return mean, members, elites

    def plan(
        self,
        obs: np.ndarray,
        state: PlanState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        thompson: bool = False,
    ) -> tuple[np.ndarray, PlanState]:
        """First planned action for each env, and the state for the next call.

        :param obs: ``(E, obs_dim)`` raw observations
        :param thompson: plan each env with its own member, drawn uniformly when its episode starts (PSMPC);
            otherwise plan with the whole ensemble under :attr:`propagation` (plain MPC, and evaluation)
        """
        n_envs = obs.shape[0]
        if not np.isfinite(obs).all():
            bad = np.argwhere(~np.isfinite(obs).all(axis=1)).flatten().tolist()
            raise ValueError(f"Observation of env(s) {bad} holds NaN or inf: {obs[bad]}")
        if state is None:
            state = self.initial_state(n_envs)
        if not isinstance(state, (tuple, list)) or len(state) != 3:
            # (zip in state_fits stops at the shorter of two sequences: an LSTM's (h, c) passed its check.)
            raise ValueError(
                f"The plan state must be the (plan_mean, member, kept_elites) triple that predict returns, got "
                f"{type(state).__name__} of {len(state) if isinstance(state, (tuple, list)) else 'no'} parts. "
                "Pass state=None to start afresh"
            )
        if len(state[0]) != n_envs:
            raise ValueError(f"The plan state is for {len(state[0])} envs but {n_envs} observations were given")
        if not self.state_fits(state):
            # Planned from, another planner's plans set the horizon (the optimizers read it from their shape).
            raise ValueError(
                f"The plan state (plans {np.shape(state[0])}, kept elites {np.shape(state[2])}) was made by another "
                f"planner: this one plans horizon {self.planner.horizon} with {self.planner.optimizer.kept_count} kept "
                "elites. Pass state=None (or episode_start=True) to start afresh"
            )
        if episode_start is not None and np.size(episode_start) != n_envs:
            # Checked here, before the deterministic split into rows would slice it without a word.
            raise ValueError(f"episode_start has {np.size(episode_start)} entries but {n_envs} observations were given")
        if deterministic and n_envs > 1:
            # One seeded generator draws the noise of a whole batch, so a row's plan would depend on its place
            # and on the other rows: plan each row as if alone, so its action is a function of its own
            # observation and state (the same as a one-observation predict).
            starts = None if episode_start is None else np.asarray(episode_start, dtype=bool).reshape(-1)
            mean, members, elites = state
            rows = [
                self.plan(
                    obs[i : i + 1],
                    (mean[i : i + 1], members[i : i + 1], elites[i : i + 1]),
                    None if starts is None else starts[i : i + 1],
                    True,
                    thompson,
                )
                for i in range(n_envs)
            ]
            means, member_rows, elite_rows = zip(*(row_state for _, row_state in rows))
            actions = np.concatenate([action for action, _ in rows])
            return actions, (np.concatenate(means), np.concatenate(member_rows), np.concatenate(elite_rows))
        mean, members, elites = self._reset_where(state, episode_start)
        members_t = None
        if thompson:
            unset = members < 0
            # Sec. IV-B: j ~ Unif(1..M) once per episode, kept for the whole episode.
            members[unset] = np.random.randint(self.ensemble_size, size=int(unset.sum()))
            members_t = th.as_tensor(members, device=self.device)
        generator = None
        if deterministic:
            seed = DETERMINISTIC_SEED if self.deterministic_noise == "fixed" else _observation_seed(obs)
            generator = th.Generator(device=self.device).manual_seed(seed)
        start = time.perf_counter()
        obs_t = th.as_tensor(obs, dtype=th.float32, device=self.device)
        proposals = self.actor_plan(obs_t, members_t)[:, None] if self.plan_with_actor and self.actor is not None else None
        result = self.planner.plan(
            obs_t,
            th.as_tensor(mean, device=self.device),
            th.as_tensor(elites, device=self.device),
            members_t,
            generator,
            proposals,
        )
        action = th.maximum(th.minimum(result.solution[:, 0], self.action_high), self.action_low).cpu().numpy()
        if self.warm_start:
            next_state = (self.planner.shift(result.next_mean).cpu().numpy(), members, result.kept_elites.cpu().numpy())
        else:
            # The next plan starts as a fresh episode's would, keeping only the episode's Thompson member.
            fresh_mean, _, fresh_elites = self.initial_state(n_envs)
            next_state = (fresh_mean, members, fresh_elites)
        self.plan_seconds += time.perf_counter() - start
        self.plan_calls += n_envs
        return action, next_state

    @th.inference_mode()
    def actor_plan(self, obs: th.Tensor, members: th.Tensor | None) -> th.Tensor:
        """The actor's own action sequence from each state, ``(N, H, A)``: its deterministic action, then the mean
        next state of member ``members[i]``, for the planner's horizon (a warm start for labelling plans, a
        candidate for ``plan_with_actor``).

        :param obs: ``(N, obs_dim)`` raw observations
        :param members: ``(N,)`` member whose mean dynamics each row follows; ``None``: the members' average
        """
        assert self.actor is not None
        rows = th.arange(len(obs), device=obs.device)
        state = obs.float()
        sequence = []
        for _ in range(self.planner.horizon):
            action = self.actor(state, deterministic=True)
            sequence.append(action)
            mean, _ = self.ensemble.predict(state, action)
            step = mean.mean(dim=0) if members is None else mean[members, rows]
            next_state = state + step[:, : self.obs_dim]
            if self.frozen_obs_dims is not None:
                next_state[:, self.frozen_obs_dims] = state[:, self.frozen_obs_dims]
            state = next_state
        return th.stack(sequence, dim=1)

    def label_states(
        self, states: np.ndarray, relabel: str = "ensemble-mean", chunk: int = 16, warm_start: str = "none"
    ) -> np.ndarray:
        """The planner's action at each state, to supervise the actor (Eq. 7).

        ``"ensemble-mean"``: the paper's label ``P(x) = 1/M sum_j P_j(x)``, the first actions of M plans, one per
        member, averaged (M plans a state, batched as M x chunk envs of one planner call). ``"member"``: the plan
        of one random member (1/M of the cost).

        :param states: ``(N, obs_dim)`` raw observations
        :param warm_start: where each labelling plan starts: ``"none"`` (the middle of the bounds, as a fresh
            episode's first plan) or ``"actor"`` (the actor's own sequence through that plan's member,
            :meth:`actor_plan`): a label then costs the same CEM iterations but starts, like an executed plan, from
            a sequence that already acts, instead of from nothing
        """
        if relabel not in ("ensemble-mean", "member"):
            raise ValueError(f"relabel must be 'ensemble-mean' or 'member' here, got {relabel!r}")
        if warm_start not in LABEL_WARM_STARTS:
            raise ValueError(f"warm_start must be one of {LABEL_WARM_STARTS}, got {warm_start!r}")
        if warm_start == "actor" and self.actor is None:
            raise ValueError("warm_start='actor' needs a distilled actor (distill=True)")
        n_members = self.ensemble_size
        labels = []
        for start in range(0, len(states), chunk):
            block = np.asarray(states[start : start + chunk], dtype=np.float32)
            if relabel == "ensemble-mean":
                obs = np.repeat(block, n_members, axis=0)
                members = np.tile(np.arange(n_members), len(block))
            else:
                obs, members = block, np.random.randint(n_members, size=len(block))
            obs_t, members_t = th.as_tensor(obs, device=self.device), th.as_tensor(members, device=self.device)
            with_actor = self.plan_with_actor and self.actor is not None
            actor_sequence = self.actor_plan(obs_t, members_t) if warm_start == "actor" or with_actor else None
            init_mean = self.planner.initial_mean(len(obs))
            if actor_sequence is not None and warm_start == "actor":
                init_mean = actor_sequence
            # The labels are the acting planner's actions: with plan_with_actor it scores the actor's own sequence too.
            proposals = actor_sequence[:, None] if with_actor and actor_sequence is not None else None
            result = self.planner.plan(obs_t, init_mean, None, members_t, proposals=proposals)
            first = th.maximum(th.minimum(result.solution[:, 0], self.action_high), self.action_low)
            if relabel == "ensemble-mean":
                first = first.reshape(len(block), n_members, -1).mean(dim=1)
            labels.append(first.cpu().numpy())
        return np.concatenate(labels, axis=0)

    def label_episodes(self, episodes: list[np.ndarray]) -> list[np.ndarray]:
        """The planner's action at every state of recorded episodes, each walked in time order with the plan of one
        state shifted into the next, as when acting.

        A label is then the action the planner takes there in the middle of an episode, from a warm-started plan,
        not the cold plan of an isolated state (:meth:`label_states`): on a balancing task the warm start carries
        the slow corrections (the cart's drift) that a cold plan of a few iterations misses. The episodes are
        planned side by side as the envs of one batched call, with the whole ensemble (as evaluation plans).
        The planning-time statistics are left as they were: labels are not actions.

        :param episodes: ``(T_i, obs_dim)`` raw observations of each episode, in time order
        :return: ``(T_i, act_dim)`` planner actions, one array per episode
        """
        if not episodes:
            return []
        lengths = np.array([len(episode) for episode in episodes])
        labels = [np.empty((length, self.action_dim), dtype=np.float32) for length in lengths]
        plan_stats = (self.plan_seconds, self.plan_calls)
        state = self.initial_state(len(episodes))
        for t in range(int(lengths.max())):
            active = np.flatnonzero(lengths > t)
            obs = np.stack([episodes[i][t] for i in active]).astype(np.float32)
            active_rows = tuple(part[active] for part in state)
            action, active_state = self.plan(obs, active_rows, deterministic=False, thompson=False)  # type: ignore[arg-type]
            for part, new_part in zip(state, active_state):
                part[active] = new_part
            for row, i in enumerate(active):
                labels[i][t] = action[row]
        self.plan_seconds, self.plan_calls = plan_stats
        return labels

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """``policy(obs)`` as for other SB3 policies: one planned action per row of raw observations, each planned
        afresh (no warm start; :meth:`predict` carries it)."""
        return self._predict(obs, deterministic)

    def _predict(self, observation: th.Tensor | dict[str, th.Tensor], deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        action, _ = self.plan(observation.cpu().numpy().reshape(-1, self.obs_dim), deterministic=deterministic)
        return th.as_tensor(action)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Plan from raw observations; ``state`` carries the warm-start plan between calls (see module doc).

        ``deterministic=True`` plans with the whole ensemble under ``propagation`` (the Thompson member in
        ``state`` is not used: evaluation scores the posterior mean, not one sample of it), drawing its samples
        from a generator seeded at every call with :data:`DETERMINISTIC_SEED` (or from the observation, with
        ``deterministic_noise="observation"``). With no ``state`` the action is
        then a pure function of the weights and the observation; with one, also of its warm-start plan.
        ``deterministic=False`` (training) plans as :attr:`exploration` says: with ``"thompson"`` each env with its
        member (in ``state``), drawn anew where ``episode_start`` is true; with ``"none"`` with the whole ensemble.
        """
        if isinstance(observation, dict):
            raise ValueError("MPCPolicy takes flat Box observations; wrap Dict observation envs in FlattenObservation")
        obs = np.asarray(observation, dtype=np.float32)
        obs_shape = self.observation_space.shape
        assert obs_shape is not None
        if obs.shape != obs_shape and obs.shape[1:] != obs_shape:
            raise ValueError(
                f"Unexpected observation shape {obs.shape}: expected {obs_shape} (one observation) or (n_env, *{obs_shape})"
            )
        vectorized = obs.shape != obs_shape
        obs = obs.reshape(-1, self.obs_dim)
        thompson = not deterministic and self.exploration == "thompson"
        action, next_state = self.plan(obs, state, episode_start, deterministic, thompson)  # type: ignore[arg-type]
        if not vectorized:
            action = action[0]
        # The space's dtype, as SB3's predict gives (SAC: float64 for a float64 Box); the planner works in float32.
        return _in_action_space(action, self.action_space), next_state


class ActorPolicy(BasePolicy):
    """The distilled planner (paper Sec. IV-C): a Gaussian MLP policy ``p(u | x; gamma)`` trained by Eq. 7.

    The Gaussian lives in actions rescaled to ``[-1, 1]``; its mean is a ``tanh`` so it stays inside the bounds,
    and samples are clipped to them, as the planner clips its own. A standard SB3 policy: ``save``,
    ``ActorPolicy.load(path)`` and ``evaluate_policy(actor, env)`` work without the model or planner.

    :param observation_space: a flat ``Box``
    :param action_space: a bounded ``Box``
    :param lr_schedule: unused (SB3 signature); the rate is ``learning_rate``
    :param net_arch: hidden widths (default ``[256, 256]``)
    :param activation: ``"relu"``, ``"silu"``, ``"tanh"`` or ``"elu"``
    :param learning_rate: Adam rate of :meth:`fit`
    :param log_std_bounds: clamp of the state-dependent log standard deviation
    :param obs_features: extra inputs: a batched torch function ``(N, obs_dim) -> (N, k)`` of the observation, or
        the name it is registered under (:func:`~sb3_psmpc.rewards.register_actor_features`; our arm registers
        ``"arm_fingertip_to_goal"``), whose outputs join the observation as the MLP's inputs; ``None``: the
        observation alone. A name persists through save/load; so does a module-level function, by reference
    """

    # Registered as buffers in __init__; declared here so type checkers see tensors, not ``Tensor | Module``.
    obs_mean: th.Tensor
    obs_std: th.Tensor
    action_low: th.Tensor
    action_high: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Callable[[float], float] | None = None,
        net_arch: list[int] | None = None,
        activation: str = "relu",
        learning_rate: float = 1e-3,
        log_std_bounds: tuple[float, float] = (-5.0, 1.0),
        obs_features: Callable[[th.Tensor], th.Tensor] | str | None = None,
    ) -> None:
        super().__init__(observation_space, action_space)
        assert isinstance(observation_space, spaces.Box) and isinstance(action_space, spaces.Box)
        if len(action_space.shape) != 1 or not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
            # The Gaussian is squashed into the bounds: unbounded dims gave NaN actions, a (2, 2) Box a shape error.
            raise ValueError(f"The actor needs a bounded 1-D action Box, got {action_space}")
        fixed = np.flatnonzero(~(np.asarray(action_space.high) > np.asarray(action_space.low))).tolist()
        if fixed:
            # The Gaussian lives in actions rescaled to [-1, 1] by the bounds' range: a zero range has no such scale.
            raise ValueError(
                f"The actor needs low < high in every action dim; dims {fixed} of {action_space} have low == high (a "
                "fixed action): drop them from the env's action space (a wrapper) to distil, or plan without distill"
            )
        activations = {"relu": th.nn.ReLU, "silu": th.nn.SiLU, "tanh": th.nn.Tanh, "elu": th.nn.ELU}
        if activation not in activations:
            raise ValueError(f"Unknown activation {activation!r}; choose one of {sorted(activations)}")
        self.net_arch = hidden_widths(net_arch, [256, 256], "The actor's net_arch (PSMPC's policy_kwargs actor_net_arch)")
        self.activation = activation
        self.learning_rate = learning_rate
        self.log_std_bounds = tuple(log_std_bounds)
        self.obs_dim = obs_dim = int(np.prod(observation_space.shape))
        self.action_dim = int(np.prod(action_space.shape))
        self.obs_features = obs_features
        self._features_fn = resolve_actor_features(obs_features)
        self._features_numpy = ACTOR_FEATURES_NUMPY.get(obs_features) if isinstance(obs_features, str) else None
        input_dim = obs_dim + self._feature_dim(obs_dim)
        layers: list[th.nn.Module] = []
        width = input_dim
        for hidden in self.net_arch:
            layers += [th.nn.Linear(width, hidden), activations[activation]()]
            width = hidden
        self.body = th.nn.Sequential(*layers)
        self.head = th.nn.Linear(width, 2 * self.action_dim)
        # Statistics of the MLP's inputs: the observation and its features.
        self.register_buffer("obs_mean", th.zeros(input_dim))
        self.register_buffer("obs_std", th.ones(input_dim))
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32))
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32))
        self.optimizer = th.optim.Adam(self.parameters(), lr=learning_rate)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data: dict[str, Any] = dict(observation_space=self.observation_space, action_space=self.action_space)
        data.update(
            net_arch=self.net_arch,
            activation=self.activation,
            learning_rate=self.learning_rate,
            log_std_bounds=self.log_std_bounds,
            obs_features=self.obs_features,
        )
        return data

    def save(self, path: str | os.PathLike[str] | io.IOBase) -> None:
        """SB3's ``save``; refuses, before writing anything, ``obs_features`` that pickle cannot store by reference."""
        if callable(self.obs_features):
            try:
                pickle.dumps(self.obs_features)
            except (pickle.PicklingError, AttributeError, TypeError) as error:
                raise ValueError(
                    f"obs_features={self.obs_features!r} cannot be saved with the actor ({error}): register it with "
                    "sb3_psmpc.rewards.register_actor_features and pass its name, or use a module-level function"
                ) from error
        save_policy_file(self, path)

    @classmethod
    def load(  # type: ignore[override]
        cls, path: str | os.PathLike[str] | io.IOBase, device: th.device | str = "auto"
    ) -> ActorPolicy:
        """SB3's ``load``; a model file (``PSMPC.save``), another policy's file or a broken file is named as such,
        not a bare torch error."""
        return load_policy_file(cls, path, device)  # type: ignore[return-value]

    def _feature_dim(self, obs_dim: int) -> int:
        if self._features_fn is None:
            return 0
        probe = self._features_fn(th.zeros(2, obs_dim))
        if not isinstance(probe, th.Tensor) or probe.ndim != 2 or probe.shape[0] != 2:
            shape = tuple(probe.shape) if isinstance(probe, th.Tensor) else type(probe).__name__
            raise ValueError(f"obs_features must map (N, {obs_dim}) observations to (N, k) features; got {shape} for N=2")
        return int(probe.shape[1])

    def _inputs(self, obs: th.Tensor) -> th.Tensor:
        if self._features_fn is None:
            return obs
        return th.cat([obs, self._features_fn(obs).to(obs.dtype)], dim=-1)

    def _mean_log_std(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self._mean_log_std_of_inputs(self._inputs(obs))

    def _mean_log_std_of_inputs(self, inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        hidden = self.body((inputs - self.obs_mean) / self.obs_std)
        raw_mean, log_std = self.head(hidden).split(self.action_dim, dim=-1)
        return th.tanh(raw_mean), log_std.clamp(*self.log_std_bounds)

    def distribution(self, obs: th.Tensor) -> th.distributions.Normal:
        """Gaussian over actions scaled to ``[-1, 1]``."""
        mean, log_std = self._mean_log_std(obs)
        return th.distributions.Normal(mean, log_std.exp())

    def _to_unit(self, action: th.Tensor) -> th.Tensor:
        return 2.0 * (action - self.action_low) / (self.action_high - self.action_low) - 1.0

    def _from_unit(self, unit: th.Tensor) -> th.Tensor:
        action = self.action_low + (unit.clamp(-1.0, 1.0) + 1.0) * (self.action_high - self.action_low) / 2.0
        # Rounded, a saturated unit action landed one float32 step beyond high (0.70000005 for 0.7): clamped again,
        # in ops that ONNX export takes, so forward (what is exported) keeps the bounds predict keeps.
        return th.minimum(th.maximum(action, self.action_low), self.action_high)

    def log_prob(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """``log p(u | x)`` of env-scale actions ``u``, summed over action dims, shape ``(N,)``: the density of the
        Gaussian in actions rescaled to ``[-1, 1]``, so it differs from a density over env-scale actions by the
        constant ``sum(log((high - low) / 2))`` (the Eq. 7 NLL logged as ``train/actor_nll`` too; gradients agree)."""
        obs = th.as_tensor(obs, dtype=th.float32, device=self.device)  # as the action (and fit) are taken
        if tuple(obs.shape) == (self.obs_dim,):  # one observation, as forward takes it (a batch of one is (1, obs_dim))
            one_action = th.as_tensor(action, dtype=th.float32, device=self.device).reshape(1, -1)
            return self._log_prob_of_inputs(self._inputs(obs[None]), self._action_batch(one_action, 1, "action"))[0]
        if obs.ndim != 2:
            raise ValueError(
                f"log_prob takes (N, {self.obs_dim}) observations (or one of shape ({self.obs_dim},)), got {tuple(obs.shape)}"
            )
        return self._log_prob_of_inputs(self._inputs(obs), self._action_batch(action, len(obs), "action"))

    def _action_batch(self, actions: Any, n: int, what: str) -> th.Tensor:
        """``(n, act_dim)`` float32 actions; ``(n,)`` for a 1-D action space too, which would otherwise broadcast
        against the ``(n, 1)`` means to ``(n, n)`` and fit every state to its batch's average label."""
        act = th.as_tensor(actions, dtype=th.float32, device=self.device)
        if act.shape == (n, self.action_dim) or (self.action_dim == 1 and act.shape == (n,)):
            return act.reshape(n, self.action_dim)
        raise ValueError(f"{what} must have shape ({n}, {self.action_dim}) for {n} states, got {tuple(act.shape)}")

    def _log_prob_of_inputs(self, inputs: th.Tensor, action: th.Tensor) -> th.Tensor:
        mean, log_std = self._mean_log_std_of_inputs(inputs)
        return th.distributions.Normal(mean, log_std.exp()).log_prob(self._to_unit(action)).sum(dim=-1)

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        if deterministic:
            # No distribution object: keeps the graph export-friendly (ONNX, torch.export).
            return self._from_unit(self._mean_log_std(obs)[0])
        return self._from_unit(self.distribution(obs).sample())

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        return self(observation.float().reshape(observation.shape[0], -1), deterministic)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``; deterministic actions on CPU take a NumPy path of the same float32 arithmetic.

        Acting without planning is the point of the actor (a robot's computer), and SB3's generic ``predict``
        spends ~10x the MLP's own time on tensor conversion and checks for one observation. The weights are
        copied to NumPy once and again only after they change (``fit``, ``load_state_dict``).
        """
        if not isinstance(observation, (dict, th.Tensor)):
            observation = np.asarray(observation)  # a list too: checked and on the NumPy path like an array
        if isinstance(observation, np.ndarray) and not np.isfinite(observation).all():
            raise ValueError(f"The observation given to the actor holds NaN or inf: {observation}")
        obs_shape = self.observation_space.shape
        if (
            deterministic
            and self.device.type == "cpu"
            and isinstance(observation, np.ndarray)
            and obs_shape is not None
            and (observation.shape == obs_shape or observation.shape[1:] == obs_shape)
        ):
            return _in_action_space(self._numpy_action(observation), self.action_space), state
        return super().predict(observation, state, episode_start, deterministic)

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        self._numpy_tensors = None  # .to()/.double() may swap tensors without a version bump: rebuild
        return super()._apply(fn, recurse)

    def _numpy_weights(self) -> list[np.ndarray]:
        """The deterministic MLP as NumPy arrays, with the observation normaliser folded into the first layer (where
        that is exact to float32 rounding, see :data:`~sb3_psmpc.dynamics.MAX_FOLDED_INPUT_OFFSET`; otherwise it is
        applied first, :attr:`_numpy_standardise`) and the action rescaling into the output; rebuilt when a weight
        changes."""
        # Keyed on the tensors the module holds now (a load_state_dict(assign=True) or a new submodule replaces
        # them), each one's version counter (bumped by optimizer steps, copy_, load_state_dict) and storage (swapped
        # by ``.data =`` assignment, vector_to_parameters). In-place edits through ``.data`` bump no counter and are
        # not seen: edit weights under th.no_grad() instead.
        key = tuple((id(t), t._version, t.data_ptr()) for t in (*self.parameters(), *self.buffers()))
        if getattr(self, "_numpy_tensors", None) is None or getattr(self, "_numpy_cache_versions", None) != key:
            linears = [m for m in self.body if isinstance(m, th.nn.Linear)] + [self.head]
            weights = []
            for linear in linears:
                weights += [linear.weight.detach().double().numpy().T.copy(), linear.bias.detach().double().numpy().copy()]
            obs_mean, obs_std = self.obs_mean.double().numpy(), self.obs_std.double().numpy()
            input_offset = obs_mean / obs_std
            if np.abs(input_offset).max(initial=0.0) <= MAX_FOLDED_INPUT_OFFSET:
                # ((x - m) / s) W + b = x (W / s^T) + (b - (m / s) W)
                weights[1] = weights[1] - input_offset @ weights[0]
                weights[0] = weights[0] / obs_std[:, None]
                self._numpy_standardise: tuple[np.ndarray, np.ndarray] | None = None
            else:  # the fold's two terms would cancel in float32 (an input far from its mean in units of its spread)
                self._numpy_standardise = (obs_mean.astype(np.float32), (1.0 / obs_std).astype(np.float32))
            # Only the mean half of the head is needed for deterministic actions.
            weights[-2], weights[-1] = weights[-2][:, : self.action_dim].copy(), weights[-1][: self.action_dim].copy()
            low, high = self.action_low.double().numpy(), self.action_high.double().numpy()
            half_range = (high - low) / 2.0
            self._numpy_cache = [w.astype(np.float32) for w in weights] + [
                half_range.astype(np.float32),
                (low + half_range).astype(np.float32),
            ]
            self._numpy_low, self._numpy_high = low.astype(np.float32), high.astype(np.float32)
            self._numpy_tensors = [*self.parameters(), *self.buffers()]  # kept alive: their ids stay theirs
            self._numpy_cache_versions = key
        return self._numpy_cache

    def _numpy_action(self, observation: np.ndarray) -> np.ndarray:
        *weights, half_range, middle = self._numpy_weights()
        hidden = observation.reshape(-1, self.obs_dim).astype(np.float32, copy=False)
        if self._features_numpy is not None:
            hidden = np.concatenate([hidden, self._features_numpy(hidden).astype(np.float32)], axis=-1)
        elif self._features_fn is not None:
            with th.no_grad():  # torch takes no negative strides (obs[::-1])
                hidden = self._inputs(th.from_numpy(np.ascontiguousarray(hidden))).numpy()
        if self._numpy_standardise is not None:
            mean, inv_std = self._numpy_standardise
            hidden = (hidden - mean) * inv_std
        for layer in range(0, len(weights) - 2, 2):
            hidden = hidden @ weights[layer] + weights[layer + 1]
            if self.activation == "relu":
                np.maximum(hidden, 0.0, out=hidden)
            elif self.activation == "tanh":
                np.tanh(hidden, out=hidden)
            elif self.activation == "silu":
                hidden = hidden / (1.0 + np.exp(-hidden))
            else:  # elu
                hidden = np.where(hidden > 0, hidden, np.expm1(np.minimum(hidden, 0.0)))
        unit = np.tanh(hidden @ weights[-2] + weights[-1])  # in [-1, 1]: the torch path's clamp is a no-op here
        # Clipped as SB3's predict clips: a saturated tanh (exactly +-1) lands a float32 step past low or high.
        action = np.clip(unit * half_range + middle, self._numpy_low, self._numpy_high)
        return action[0] if observation.shape == self.observation_space.shape else action

    def _refit_normaliser(self, new_mean: th.Tensor, new_std: th.Tensor) -> None:
        """Fit the input normaliser on a fit's inputs, re-expressing layer 0 so that the actor computes what it did.

        Algorithm 2 refits the actor on a D' that grows every iteration, so the normaliser moves; left alone, the
        first layer would read every input on the new scale and the warm-started actor would begin each refit from
        another (worse) function. With ``z = (x - m) / s``: ``z_old = z_new (s_new / s_old) + (m_new - m_old) /
        s_old``, folded into layer 0 exactly, for the dims whose scale changed by less than 10x and whose mean moved
        by less than 3 of its old scales (as the dynamics model's refit does, and for its reason: larger changes give
        weights that saturate the hidden units). A first fit (the normaliser still the identity it starts as) has
        only random weights, with no function to keep.
        """
        with th.no_grad():
            first_fit = bool((self.obs_mean == 0).all() and (self.obs_std == 1).all())
            if not first_fit:
                first_layer = self.body[0] if len(self.body) else self.head
                assert isinstance(first_layer, th.nn.Linear)
                ratio = new_std / self.obs_std
                shift = (new_mean - self.obs_mean) / self.obs_std
                kept = moderate_change(ratio, shift)
                first_layer.bias.add_(first_layer.weight @ th.where(kept, shift, 0.0))
                first_layer.weight.mul_(th.where(kept, ratio, 1.0))
            self.obs_mean.copy_(new_mean)
            self.obs_std.copy_(new_std)

    def fit(self, states: np.ndarray, labels: np.ndarray, epochs: int = 20, batch_size: int = 256) -> float:
        """Maximum likelihood of the planner's actions (Eq. 7): minimise their mean NLL; returns the last epoch's.

        :param states: ``(N, obs_dim)`` states of ``D'``
        :param labels: ``(N, act_dim)`` planner actions at those states
        :param epochs: passes over the data; 0 only refits the input normaliser to ``states``, re-expressing the
            weights so the actor computes the same function (and returns NaN: no epoch was run)
        """
        if len(states) != len(labels) or len(states) == 0:
            raise ValueError(f"fit() needs as many labels as states, and some: got {len(states)} and {len(labels)}")
        if not (is_count(epochs, 0) and is_count(batch_size, 1)):  # batch_size -1 trained nothing and returned NLL 0
            raise ValueError(
                f"fit() needs epochs an int >= 0 and batch_size an int >= 1, got epochs={epochs!r}, batch_size={batch_size!r}"
            )
        obs = th.as_tensor(states, dtype=th.float32, device=self.device)
        act = self._action_batch(labels, len(states), "labels")
        for name, values in (("states", obs), ("labels", act)):
            finite = th.isfinite(values.reshape(len(values), -1)).all(dim=1)
            if not bool(finite.all()):
                # Before anything changes: an inf state made the normaliser (then every action) NaN, and a NaN label
                # failed in torch's Normal only after earlier minibatches had moved the weights.
                bad_rows = th.nonzero(~finite).flatten()[:10].tolist()
                raise ValueError(f"NaN or inf in the actor's {name} at rows {bad_rows}: refusing to fit on them")
        with th.no_grad():
            inputs = self._inputs(obs)
        std = inputs.std(dim=0) if len(inputs) > 1 else th.ones_like(inputs[0])
        self._refit_normaliser(inputs.mean(dim=0), th.where(std < 1e-6, th.ones_like(std), std))
        self.set_training_mode(True)
        epoch_nll = float("nan")
        for _ in range(epochs):
            order = th.randperm(len(obs), device=self.device)
            total = 0.0
            for start in range(0, len(obs), batch_size):
                rows = order[start : start + batch_size]
                # On the inputs computed once above: the features are not recomputed every epoch.
                loss = -self._log_prob_of_inputs(inputs[rows], act[rows]).mean()
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                total += float(loss.detach()) * len(rows)
            epoch_nll = total / len(obs)
        self.set_training_mode(False)
        return epoch_nll
