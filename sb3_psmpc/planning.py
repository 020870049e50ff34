"""Model-predictive control over a learned ensemble (paper Sec. III-B, III-D; Algorithm 1, Eq. 3 and 6).

Two pieces behind small interfaces:

* :class:`TrajectoryEvaluator` scores candidate action sequences by propagating particles through the
  ensemble: one model call per horizon step for all envs x candidates x particles.
* Optimizers (:class:`CEMOptimizer`, :class:`ICEMOptimizer`, :class:`RandomShootingOptimizer`) search over
  action sequences given only an objective ``samples (E, N, H, A) -> returns (E, N)`` and the action bounds.

:class:`Planner` ties them together as a pure function of (weights, observation, plan state, rng): the warm-start
plan travels in the state, so the caller (SB3's ``predict``) owns all memory between steps.

This module knows nothing of SB3 or gymnasium: it gets bounds as arrays and rewards as callables.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_psmpc.control.lqr import dlqr
from sb3_psmpc.dynamics import PlanningWeights, ProbabilisticEnsemble, is_count
from sb3_psmpc.rewards import resolve_named

__all__ = [
    "PROPAGATIONS",
    "OPTIMIZERS",
    "TrajectoryEvaluator",
    "LQRTerminalCost",
    "TERMINAL_COSTS",
    "make_terminal_cost",
    "resolve_terminal_cost",
    "CEMOptimizer",
    "ICEMOptimizer",
    "RandomShootingOptimizer",
    "Planner",
    "PlanResult",
    "make_optimizer",
    "auto_planning_dtype",
    "cpu_has_native_bf16",
]

RewardFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
StateCostFn = Callable[[th.Tensor], th.Tensor]
Objective = Callable[[th.Tensor], th.Tensor]

#: ``ts1``: each particle re-draws its member every step; ``tsinf``: each particle keeps one member for the whole
#: horizon; ``expectation``: every member's mean, averaged (deterministic); ``fixed``: all particles through one
#: given member per env (what Thompson sampling plans with).
PROPAGATIONS = ("ts1", "tsinf", "expectation", "fixed")
OPTIMIZERS = ("cem", "icem", "random")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 natively: AMX tiles (Intel Sapphire Rapids on) or AVX512-BF16 dot
    products (AMD Zen 4, Intel Cooper Lake). Both accumulate bf16 products in fp32; torch's checks are private,
    so a torch without them counts as no."""
    checks = [getattr(th.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(check is not None and check() for check in checks)


def auto_planning_dtype(device: th.device) -> th.dtype:
    """The rollout dtype that ``planning_dtype="auto"`` picks on ``device``.

    bfloat16 on a CPU that multiplies bf16 natively (:func:`cpu_has_native_bf16`): with AMX oneDNN runs the
    planner's matmuls 1.8-2.5x faster than fp32, with AVX512-BF16 (an AMD EPYC) 1.6-1.9x per plan, and on trained
    models of five envs bf16 moved the planned action by far less than the planner's own sampling noise
    (docs/benchmarks.md, sixth and tenth sessions; InvertedPendulum-v5, the sensitive one, pins fp32 in the YAML);
    float32 everywhere else (a CPU that would emulate bf16, or a GPU: neither measured in bf16).
    """
    if device.type != "cpu":
        return th.float32
    return th.bfloat16 if cpu_has_native_bf16() else th.float32


class TrajectoryEvaluator:
    """Expected return of action sequences under the ensemble, estimated with particles (Sec. III-D).

    :param ensemble: the dynamics model
    :param reward_fn: batched ``(obs, action, next_obs) -> (rows,)``; ignored when the ensemble learns the reward
    :param termination_fn: batched ``(obs, action, next_obs) -> (rows,) bool``, or ``None`` for no termination
    :param num_particles: particles per candidate
    :param propagation: one of :data:`PROPAGATIONS` (``fixed`` is chosen per call by passing members)
    :param dtype: compute dtype of the rollout matmuls (``torch.float32`` or ``torch.bfloat16``); ``None``:
        :func:`auto_planning_dtype` of the device the weights are prepared on
    :param frozen_dims: observation dims that the dynamics cannot change (a GoalEnv's desired goal): copied from
        the state instead of predicted, so the goal does not drift with the model's noise over the horizon
    :param risk_aversion: score a candidate by the mean minus this many standard deviations of its particles'
        returns, not by the mean alone (0, the default, is PETS' Eq. 6). Under ``ts1``/``tsinf`` the spread holds the
        members' disagreement (epistemic) and the sampled noise (aleatoric); with a Thompson member (PSMPC's training
        episodes) only the sampled noise, which a model fitted by MSE does not have. Refused with ``expectation``,
        whose one path has no spread
    :param terminal_cost: batched ``(obs) -> (rows,)`` cost of a state (e.g. :class:`LQRTerminalCost`), or ``None``.
        Each particle is charged it once: for the state where ``termination_fn`` ends it, or else for its state
        at the horizon's end. Charging ended particles too keeps falling from being a way out of the cost
    """

    def __init__(
        self,
        ensemble: ProbabilisticEnsemble,
        reward_fn: RewardFn | None,
        termination_fn: RewardFn | None = None,
        num_particles: int = 20,
        propagation: str = "tsinf",
        dtype: th.dtype | None = th.float32,
        frozen_dims: list[int] | None = None,
        risk_aversion: float = 0.0,
        terminal_cost: StateCostFn | None = None,
    ) -> None:
        if propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}")
        if reward_fn is None and not ensemble.learn_reward:
            raise ValueError("A reward_fn is needed unless the ensemble learns the reward")
        if not is_count(num_particles, 1):
            # 0 divided by zero at plan time; -5 passed the multiple-of-members check and planned with 5 particles.
            raise ValueError(f"num_particles must be an int >= 1, got {num_particles!r}")
        if propagation in ("ts1", "tsinf") and num_particles % ensemble.ensemble_size != 0:
            raise ValueError(
                f"propagation={propagation!r} splits particles evenly over members: num_particles ({num_particles}) "
                f"must be a multiple of ensemble_size ({ensemble.ensemble_size})"
            )
        self.ensemble = ensemble
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.num_particles = int(num_particles)
        self.propagation = propagation
        self.dtype = dtype
        self.frozen_dims = list(frozen_dims) if frozen_dims else None
        self.risk_aversion = risk_aversion  # checked by its setter, here and wherever it is changed later
        self.terminal_cost = terminal_cost
        self.model_evaluations = 0

    @property
    def risk_aversion(self) -> float:
        return self._risk_aversion

    @risk_aversion.setter
    def risk_aversion(self, value: float) -> None:
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"risk_aversion must be a finite number >= 0, got {value!r}")
        if value > 0.0 and self.propagation == "expectation":
            raise ValueError("risk_aversion needs a spread of particles; propagation='expectation' follows one path")
        self._risk_aversion = float(value)

    def prepare_weights(self, members: th.Tensor | None, device: th.device) -> PlanningWeights:
        """The ensemble's weights gathered for ``members`` (or all members) and folded, for :meth:`evaluate`."""
        index = members.to(device) if members is not None else th.arange(self.ensemble.ensemble_size, device=device)
        dtype = self.dtype if self.dtype is not None else auto_planning_dtype(th.device(device))
        return self.ensemble.planning_weights(index, dtype)

    def _check_reward(self, reward: th.Tensor, rows: int, what: str) -> th.Tensor:
        if reward.shape != (rows,):
            raise ValueError(
                f"{what} must return a tensor of shape (batch,) = ({rows},) for inputs of shape ({rows}, dim); "
                f"got shape {tuple(reward.shape)}"
            )
        return reward

    def evaluate(
        self,
        obs: th.Tensor,
        action_sequences: th.Tensor,
        members: th.Tensor | None = None,
        generator: th.Generator | None = None,
        weights: PlanningWeights | None = None,
    ) -> th.Tensor:
        """Mean over particles of the summed rewards (Eq. 6), no reward after a predicted terminal state.

        :param obs: ``(E, obs_dim)`` current observations, one per env
        :param action_sequences: ``(E, N, H, A)`` candidates
        :param members: ``(E,)`` member index per env for Thompson sampling; ``None`` uses :attr:`propagation`
        :param weights: :meth:`prepare_weights` of the same ``members``, to reuse over several calls with one
            model (the optimizer's iterations); built here when ``None``
        :return: ``(E, N)`` estimated returns
        """
        n_envs, n_cand, horizon, act_dim = action_sequences.shape
        obs_dim = obs.shape[-1]
        ens = self.ensemble
        n_particles = self.num_particles
        mode = "fixed" if members is not None else self.propagation
        if mode == "expectation":
            n_particles = 1  # deterministic: more particles would all follow the same path
        device = obs.device

        # Rows are grouped (G, R): one group per member (ensemble modes) or per env (fixed member).
        if mode == "fixed":
            assert members is not None
            n_groups, per_group = n_envs, n_cand * n_particles
            state = obs[:, None, :].expand(n_envs, per_group, obs_dim)
        else:
            n_groups = ens.ensemble_size
            per_member = n_particles // n_groups if mode != "expectation" else n_particles
            per_group = n_envs * n_cand * per_member
            state = obs[None, :, None, None, :].expand(
                n_groups if mode != "expectation" else 1, n_envs, n_cand, per_member, obs_dim
            )
            state = state.reshape(state.shape[0], -1, obs_dim)
        # A copy, never a view of obs: with one row per group the expand above is obs itself, and the state buffers
        # are swapped and written in place every step (the caller's observation would move with the rollout).
        state = state.clone(memory_format=th.contiguous_format)
        pw = weights if weights is not None else self.prepare_weights(members, device)
        n_rows_groups, group_rows = state.shape[0], state.shape[1]
        rows = n_rows_groups * group_rows
        # Preallocated once per call, reused every step: the model input (obs and action written in place), the
        # next state, the noise. Allocating them per step costs page faults and cache misses, not just malloc.
        inputs = th.empty(n_rows_groups, group_rows, obs_dim + act_dim, device=device)
        obs_in, act_in = inputs[..., :obs_dim], inputs[..., obs_dim:]
        # Broadcasting views: one (E, N, A) action slice is copied straight into every particle's row, no
        # repeat_interleave/expand-reshape intermediate.
        if mode == "fixed":
            act_dst = act_in.view(n_envs, n_cand, n_particles, act_dim)
        else:
            act_dst = act_in.view(n_rows_groups, n_envs, n_cand, per_group // (n_envs * n_cand), act_dim)
        next_state = th.empty_like(state)
        noise = th.empty(n_rows_groups, group_rows, obs_dim, device=device)
        returns = th.zeros(n_rows_groups, group_rows, device=device)
        alive = th.ones(n_rows_groups, group_rows, dtype=th.bool, device=device)
        flat_act = act_in.reshape(rows, act_dim)  # a view: (G, R) merge over the row-major buffer
        # At t = 0 every particle of a candidate in one group starts from the same observation with the same
        # action, so their model inputs are identical: predict each (group, candidate) once and broadcast.
        copies = act_dst.shape[-2]  # a candidate's particles per group: the axis its action is broadcast over
        distinct = group_rows // copies

        computed_rows = 0
        for t in range(horizon):
            actions_t = action_sequences[:, :, t, :]
            if mode == "fixed":
                act_dst.copy_(actions_t[:, :, None, :])
            else:
                act_dst.copy_(actions_t[None, :, :, None, :])
            if mode == "ts1":
                shuffled, returns, alive = self._shuffle_members(state, returns, alive, n_envs, n_cand, generator)
                state.copy_(shuffled)
            obs_in.copy_(state)
            if mode == "expectation":
                mean, _ = ens.rollout_mean_std(pw, inputs.expand(n_groups, -1, -1))
                computed_rows += n_groups * rows
                mean = mean.mean(dim=0, keepdim=True)
                th.add(state, mean[..., :obs_dim], out=next_state)
            else:
                if t == 0 and copies > 1:
                    model_in = inputs.view(n_rows_groups, distinct, copies, -1)[:, :, 0].contiguous()
                    grouped = (n_rows_groups, distinct, copies, obs_dim)
                else:
                    model_in, grouped = inputs, (n_rows_groups, group_rows, 1, obs_dim)
                mean, std = ens.rollout_mean_std(pw, model_in)
                computed_rows += model_in.shape[0] * model_in.shape[1]
                # (G, rows predicted, 1, out): broadcast over the copies that were not predicted.
                mean, std = mean.unsqueeze(2).expand(*grouped[:3], -1), std.unsqueeze(2)
                # next = state + mean + std * noise (a model fitted by MSE has no variance: the mean alone)
                th.add(state.view(grouped), mean[..., :obs_dim], out=next_state.view(grouped))
                if not pw.deterministic:
                    th.randn(noise.shape, generator=generator, device=device, out=noise)
                    next_state.view(grouped).addcmul_(std[..., :obs_dim], noise.view(grouped))
            if self.frozen_dims is not None:
                next_state[..., self.frozen_dims] = state[..., self.frozen_dims]
            flat_obs, flat_next = state.view(rows, obs_dim), next_state.view(rows, obs_dim)
            if ens.learn_reward:
                reward = mean[..., obs_dim].reshape(rows)
            else:
                assert self.reward_fn is not None
                reward = self._check_reward(self.reward_fn(flat_obs, flat_act, flat_next), rows, "reward_fn")
            ends_here: th.Tensor | None = None  # particles charged the terminal cost at this step
            if self.termination_fn is None:
                returns.add_(reward.view(alive.shape))  # every particle stays alive: no mask needed
                if self.terminal_cost is not None and t == horizon - 1:
                    ends_here = alive
            else:
                returns = returns + th.where(alive, reward.reshape(alive.shape), th.zeros((), device=device))
                done = self._check_reward(self.termination_fn(flat_obs, flat_act, flat_next), rows, "termination_fn")
                done = done.reshape(alive.shape).bool()
                if self.terminal_cost is not None:
                    ends_here = alive if t == horizon - 1 else alive & done
                alive = alive & ~done
            if ends_here is not None and self.terminal_cost is not None:
                cost = self._check_reward(self.terminal_cost(flat_next), rows, "terminal_cost").reshape(alive.shape)
                returns = returns - th.where(ends_here, cost, th.zeros((), device=device))
            state, next_state = next_state, state
        # Rows the model computed (the first step's shared inputs once), as the planner benchmark's roofline counts them.
        self.model_evaluations += computed_rows

        # A non-finite return (+inf included) comes from a trajectory the model blew up on: ranked the worst, not
        # the best, so a diverging model cannot make the planner chase its overflow.
        returns = th.nan_to_num(returns, nan=-1e10, posinf=-1e10, neginf=-1e10)
        # A candidate's particles: (E, N, P) in fixed mode, (G, E, N, particles per group) otherwise.
        particle_dims: tuple[int, ...]
        if mode == "fixed":
            by_candidate, particle_dims = returns.reshape(n_envs, n_cand, n_particles), (2,)
        else:
            by_candidate, particle_dims = returns.reshape(returns.shape[0], n_envs, n_cand, -1), (0, 3)
        mean_return = by_candidate.mean(dim=particle_dims)
        if self.risk_aversion == 0.0:
            return mean_return
        return mean_return - self.risk_aversion * by_candidate.std(dim=particle_dims, correction=0)

    def _shuffle_members(
        self, state: th.Tensor, returns: th.Tensor, alive: th.Tensor, n_envs: int, n_cand: int, generator: th.Generator | None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """TS1: give every particle of a candidate a fresh random member by permuting it among member groups.

        Only the mean over a candidate's particles is used, so moving a particle (with its return so far)
        to another member's group is the same as re-drawing its member.
        """
        n_members = state.shape[0]
        obs_dim = state.shape[-1]
        per_member = state.shape[1] // (n_envs * n_cand)
        packed = th.cat([state, returns.unsqueeze(-1), alive.unsqueeze(-1).to(state.dtype)], dim=-1)
        # (M, E, N, K, D) -> (E, N, M*K, D): all particles of one candidate side by side.
        packed = packed.reshape(n_members, n_envs, n_cand, per_member, -1).permute(1, 2, 0, 3, 4)
        packed = packed.reshape(n_envs, n_cand, n_members * per_member, -1)
        keys = th.rand(n_envs, n_cand, n_members * per_member, generator=generator, device=state.device)
        perm = keys.argsort(dim=-1)
        packed = packed.gather(2, perm.unsqueeze(-1).expand_as(packed))
        packed = packed.reshape(n_envs, n_cand, n_members, per_member, -1).permute(2, 0, 1, 3, 4)
        packed = packed.reshape(n_members, -1, packed.shape[-1])
        return packed[..., :obs_dim].contiguous(), packed[..., obs_dim], packed[..., obs_dim + 1] > 0.5


class LQRTerminalCost(nn.Module):
    """A terminal cost ``weight * d^T P d`` of a state's deviation ``d`` from a set point, with ``P`` the LQR
    cost-to-go of the model's own linearisation there (MPC's classic terminal cost: the infinite-horizon cost of
    the state the horizon ends in, so a plan cannot leave the rest of the episode in a state it cannot recover).

    :meth:`fit` linearises the members' mean predicted delta about the set point, ``x' = A x + B u`` with
    ``A = I + d delta / dx`` and ``B = d delta / du``, and solves the discrete Riccati equation for the state and
    action costs (:func:`sb3_psmpc.control.lqr.dlqr`). ``P`` is a buffer, so it is saved and loaded with the
    policy's weights. Before the first fit, and after a fit whose Riccati equation has no stabilising solution
    (warned), ``P`` is the state cost itself.

    :param obs_dim: observation size
    :param action_dim: action size
    :param state_cost: the diagonal of LQR's ``Q`` (one weight per observation dim)
    :param action_cost: the diagonal of LQR's ``R``: one weight per action dim, or one for all
    :param weight: scale of the charged cost against the planning reward
    :param set_point_obs: the state linearised about (zeros when ``None``)
    :param set_point_action: the action linearised about (zeros when ``None``)
    """

    cost_matrix: th.Tensor
    set_point: th.Tensor
    set_point_action: th.Tensor
    solved: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        state_cost: Sequence[float],
        action_cost: Sequence[float] | float,
        weight: float = 1.0,
        set_point_obs: Sequence[float] | None = None,
        set_point_action: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        q = np.asarray(state_cost, dtype=np.float64)
        r = np.broadcast_to(np.asarray(action_cost, dtype=np.float64), (action_dim,)).copy()
        if q.shape != (obs_dim,) or (q < 0).any() or (r <= 0).any() or not math.isfinite(weight) or weight < 0:
            raise ValueError(
                f"LQRTerminalCost needs state_cost of {obs_dim} weights >= 0, action_cost > 0 (one or {action_dim}) and a "
                f"finite weight >= 0; got state_cost {q.tolist()}, action_cost {r.tolist()}, weight {weight}"
            )
        self.state_weights, self.action_weights, self.weight = q, r, float(weight)
        point = np.zeros(obs_dim) if set_point_obs is None else np.asarray(set_point_obs, dtype=np.float64)
        action = np.zeros(action_dim) if set_point_action is None else np.asarray(set_point_action, dtype=np.float64)
        if point.shape != (obs_dim,) or action.shape != (action_dim,):
            raise ValueError(
                f"set points must have shapes ({obs_dim},) and ({action_dim},), got {point.shape} and {action.shape}"
            )
        self.register_buffer("set_point", th.as_tensor(point, dtype=th.float32))
        self.register_buffer("set_point_action", th.as_tensor(action, dtype=th.float32))
        self.register_buffer("cost_matrix", th.as_tensor(np.diag(q) * self.weight, dtype=th.float32))
        self.register_buffer("solved", th.tensor(False))  # whether cost_matrix holds a Riccati solution

    def linearise(self, ensemble: ProbabilisticEnsemble) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` of the members' mean predicted next state about the set point."""
        obs_dim = self.set_point.shape[0]

        def mean_delta(obs: th.Tensor, action: th.Tensor) -> th.Tensor:
            mean, _ = ensemble.predict(obs[None], action[None])
            return mean[:, 0, :obs_dim].mean(dim=0)

        point = self.set_point.to(ensemble.input_mean.device)
        action = self.set_point_action.to(point.device)
        with th.enable_grad():
            d_obs, d_action = th.autograd.functional.jacobian(mean_delta, (point, action))
        return np.eye(obs_dim) + d_obs.double().cpu().numpy(), d_action.double().cpu().numpy()

    def fit(self, ensemble: ProbabilisticEnsemble) -> bool:
        """Solve for ``P`` on ``ensemble``'s linearisation; return whether the Riccati equation was solved."""
        a, b = self.linearise(ensemble)
        solved = True
        try:
            _, p = dlqr(a, b, np.diag(self.state_weights), np.diag(self.action_weights))
        except RuntimeError as error:
            warnings.warn(
                f"LQRTerminalCost: no LQR solution on this model's linearisation ({error}); charging the state cost "
                "itself until a later fit solves it",
                stacklevel=2,
            )
            p, solved = np.diag(self.state_weights), False
        self.cost_matrix.copy_(th.as_tensor(p * self.weight, dtype=th.float32))
        self.solved.fill_(solved)
        return solved

    def forward(self, obs: th.Tensor) -> th.Tensor:
        deviation = obs - self.set_point
        return ((deviation @ self.cost_matrix) * deviation).sum(dim=-1)


#: Named terminal costs (``terminal_cost=`` of :class:`~sb3_psmpc.MPCPolicy` and :class:`~sb3_psmpc.PSMPC`), each the
#: keyword arguments of :class:`LQRTerminalCost`. ``inverted_pendulum_lqr``: InvertedPendulum-v5 about the upright
#: cart at the centre; Q weighs cart position and pole angle 1, their velocities 0.1, R = 0.1. The weight 0.3 was
#: screened on two saved models that fell or hit the rail under every other planner variant tried: both kept 5 of 5
#: episodes to 500 steps with it. Trained with it (the YAML), seeds 0-5 scored 1000 at 3,000 steps, against 1-2 of 3
#: seeds above 950 without it (docs/benchmarks.md, "Sample efficiency", eighteenth session).
TERMINAL_COSTS: dict[str, dict[str, Any]] = {
    "inverted_pendulum_lqr": dict(state_cost=(1.0, 1.0, 0.1, 0.1), action_cost=0.1, weight=0.3),
}


def resolve_terminal_cost(spec: str | dict[str, Any] | None) -> dict[str, Any] | None:
    """The keyword arguments of :class:`LQRTerminalCost` that ``spec`` names (:data:`TERMINAL_COSTS`) or holds."""
    kwargs = resolve_named(spec, TERMINAL_COSTS, "terminal_cost") if isinstance(spec, str) else spec
    if kwargs is not None and not isinstance(kwargs, dict):
        names = sorted(TERMINAL_COSTS)
        raise ValueError(f"terminal_cost must be None, a name in {names} or a dict, got {type(spec).__name__}")
    return kwargs


def make_terminal_cost(spec: str | dict[str, Any] | None, obs_dim: int, action_dim: int) -> LQRTerminalCost | None:
    """An :class:`LQRTerminalCost` from a name in :data:`TERMINAL_COSTS` or a dict of its keyword arguments."""
    kwargs = resolve_terminal_cost(spec)
    return None if kwargs is None else LQRTerminalCost(obs_dim, action_dim, **kwargs)


@dataclass
class PlanResult:
    """What an optimizer hands back: the plan to act on and the state to warm-start the next call."""

    solution: th.Tensor  # (E, H, A): the first action is executed
    next_mean: th.Tensor  # (E, H, A): the distribution mean to shift into the next call
    kept_elites: th.Tensor  # (E, K, H, A): elites carried to the next call (iCEM); K may be 0


def _clip(x: th.Tensor, low: th.Tensor, high: th.Tensor) -> th.Tensor:
    return th.maximum(th.minimum(x, high), low)


def _rankable(values: th.Tensor) -> th.Tensor:
    """Returns with NaN ranked last: ``topk`` and ``argmax`` rank NaN above every number, so an objective that is NaN
    somewhere (one passed to ``optimize`` directly; ``TrajectoryEvaluator`` cleans its own) chose those candidates."""
    return values.masked_fill(values.isnan(), -math.inf)


def _check_alpha(alpha: float) -> None:
    # alpha < 0 makes the refitted variance negative (a NaN std, then NaN actions); alpha = 1 never moves the mean.
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha (the weight of the old mean and spread in each refit) must be in [0, 1), got {alpha}")


def _with_proposals(samples: th.Tensor, proposals: th.Tensor | None, low: th.Tensor, high: th.Tensor) -> th.Tensor:
    """The sampled candidates ``(E, N, H, A)`` followed by fixed ``proposals`` ``(E, P, H, A)`` (clipped to the
    bounds), which every iteration scores again: a policy's own plan competes with the samples for the elites."""
    if proposals is None or proposals.shape[1] == 0:
        return samples
    return th.cat([samples, _clip(proposals.to(samples.dtype), low, high)], dim=1)


class CEMOptimizer:
    """Cross-entropy method over action sequences (Algorithm 1), PETS-style.

    Samples from a Gaussian whose noise is clipped at two standard deviations (clipped, not truncated as in PETS:
    about 4.6% of the samples sit on the +-2 sigma edges), made feasible by the bounds; refits the Gaussian to the
    elites with smoothing ``alpha``; returns the mean of the last iteration's elites (unsmoothed: PETS returns the
    smoothed mean).

    :param population_size: candidates per iteration ``n``
    :param num_elites: elites refitted each iteration
    :param iterations: CEM iterations ``l``
    :param alpha: weight of the old mean/variance in the refit (PETS: 0.1)
    :param bound_handling: ``"clip"`` clips samples to the bounds, so a bang-bang optimum on a bound is reached;
        ``"shrink"`` is PETS' rule, shrinking the variance near a bound so that no sample leaves it (which makes
        the mean creep towards an optimum on the bound only slowly: ``tests/test_planning.py`` shows both)
    """

    kept_count = 0  # no elites carried between calls

    def __init__(
        self,
        population_size: int = 500,
        num_elites: int = 50,
        iterations: int = 5,
        alpha: float = 0.1,
        bound_handling: str = "clip",
    ) -> None:
        if not 0 < num_elites <= population_size:
            raise ValueError(f"num_elites must be in (0, population_size={population_size}], got {num_elites}")
        if bound_handling not in ("clip", "shrink"):
            raise ValueError(f"bound_handling must be 'clip' or 'shrink', got {bound_handling!r}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")  # 0 returned the initial mean unsearched
        _check_alpha(alpha)
        self.population_size = population_size
        self.num_elites = num_elites
        self.iterations = iterations
        self.alpha = alpha
        self.bound_handling = bound_handling

    def optimize(
        self,
        objective: Objective,
        init_mean: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        kept_elites: th.Tensor | None = None,
        generator: th.Generator | None = None,
        proposals: th.Tensor | None = None,
    ) -> PlanResult:
        mean = init_mean.clone()
        var = ((high - low) ** 2 / 16.0).expand_as(mean).clone()
        n_envs, horizon, act_dim = mean.shape
        elite_mean = mean
        for _ in range(self.iterations):
            if self.bound_handling == "shrink":
                # PETS: shrink the variance near a bound so that mean +- 2 std stays feasible.
                bound_var = th.minimum(((mean - low) / 2.0) ** 2, ((high - mean) / 2.0) ** 2)
                std = th.sqrt(th.minimum(bound_var, var))
            else:
                std = th.sqrt(var)
            noise = th.randn(n_envs, self.population_size, horizon, act_dim, generator=generator, device=mean.device)
            samples = _clip(mean[:, None] + std[:, None] * noise.clamp_(-2.0, 2.0), low, high)
            samples = _with_proposals(samples, proposals, low, high)
            values = _rankable(objective(samples))
            elite_idx = values.topk(self.num_elites, dim=1).indices
            elites = samples.gather(1, elite_idx[:, :, None, None].expand(-1, -1, horizon, act_dim))
            elite_mean = elites.mean(dim=1)
            elite_var = elites.var(dim=1, unbiased=False)
            mean = self.alpha * mean + (1.0 - self.alpha) * elite_mean
            var = self.alpha * var + (1.0 - self.alpha) * elite_var
        empty = mean.new_zeros(n_envs, 0, horizon, act_dim)
        return PlanResult(solution=elite_mean, next_mean=mean, kept_elites=empty)


def colored_noise(
    beta: float, shape: tuple[int, ...], horizon: int, generator: th.Generator | None = None, device: th.device | str = "cpu"
) -> th.Tensor:
    """Gaussian noise with power spectrum ``1/f^beta`` along a time axis of length ``horizon``, unit variance.

    Returns shape ``(*shape[:-1], horizon, shape[-1])``: time is the second-last axis. ``beta=0`` is white noise,
    ``beta=2`` red (Brownian-like) noise (iCEM, Pinneri et al. 2020, Sec. 3.1).
    """
    *lead, act_dim = shape
    if horizon == 1:
        # One time step has no spectrum, and its sample std (the normaliser below) would be NaN.
        return th.randn(*lead, 1, act_dim, generator=generator, device=device)
    freqs = th.fft.rfftfreq(horizon, device=device)
    freqs[0] = 1.0 / horizon  # the DC term gets the lowest non-zero frequency's weight instead of infinity
    scale = freqs ** (-beta / 2.0)
    n_freq = freqs.shape[0]
    real = th.randn(*lead, act_dim, n_freq, generator=generator, device=device)
    imag = th.randn(*lead, act_dim, n_freq, generator=generator, device=device)
    # irfft keeps only the real part of the DC term (and of the Nyquist term for an even horizon): that part gets
    # the power the dropped imaginary part would have carried, or those frequencies sit at half the 1/f^beta curve
    # (and beta=0 is anti-correlated across steps, not white). `colorednoise`, which iCEM uses, does the same.
    real_only = [0, n_freq - 1] if horizon % 2 == 0 else [0]
    real[..., real_only] *= math.sqrt(2.0)
    imag[..., real_only] = 0.0
    spectrum = (real + 1j * imag) * scale
    signal = th.fft.irfft(spectrum, n=horizon, dim=-1)
    # Divide by the process's own std, the same at every step (as `colorednoise` does), not by each sample's std
    # over its few steps: that ratio has heavy tails at short horizons (std 1.5 and 2.3% beyond 3 sigma for white
    # noise over 3 steps; Cauchy-like over 2). A real-only term enters the signal once with variance 2 scale^2,
    # every other frequency twice (Hermitian symmetry), 4 scale^2.
    weight = th.full((n_freq,), 4.0, device=device)
    weight[real_only] = 2.0
    signal = signal * (horizon / th.sqrt((weight * scale**2).sum()))
    return signal.transpose(-1, -2).contiguous()


class ICEMOptimizer:
    """Improved CEM (Pinneri et al. 2020): coloured noise, decaying population, elites kept and shifted.

    With a small budget, spend it on iterations: on Reacher-v5 5 iterations of 75 candidates (``population_decay=1.0``,
    ``beta=1.0``) matched the YAML's CEM 400 x 3 at 0.32 of its model evaluations, 3 of 150 did not
    (docs/benchmarks.md, seventh session).

    :param population_size: candidates in the first iteration
    :param num_elites: elites per iteration
    :param iterations: iterations per planning call
    :param beta: exponent of the noise spectrum ``1/f^beta`` along time (iCEM: 2-3 for most tasks)
    :param population_decay: the population of iteration ``i`` is ``population_size * decay^-i`` (at least ``2 * num_elites``)
    :param keep_elites_fraction: fraction of elites carried to the next iteration, and shifted to the next call
    :param alpha: momentum of the mean/std refit
    :param init_std: initial std as a fraction of the half-range of the action bounds
    :param act_on: ``"best"`` (iCEM's rule) acts on the best sequence scored in any iteration; ``"elite-mean"`` on
        the mean of the last iteration's elites, as CEM does, which is steadier when the model ranks nearby
        sequences poorly (docs/paper.md, HalfCheetah, fourteenth session)
    """

    def __init__(
        self,
        population_size: int = 500,
        num_elites: int = 50,
        iterations: int = 3,
        beta: float = 2.5,
        population_decay: float = 1.25,
        keep_elites_fraction: float = 0.3,
        alpha: float = 0.1,
        init_std: float = 0.5,
        act_on: str = "best",
    ) -> None:
        if not 0 < num_elites <= population_size:
            raise ValueError(f"num_elites must be in (0, population_size={population_size}], got {num_elites}")
        if act_on not in ("best", "elite-mean"):
            raise ValueError(f"act_on must be 'best' or 'elite-mean', got {act_on!r}")
        if not 0.0 <= keep_elites_fraction <= 1.0:
            # More than the elites would be carried: the plan state's K (kept_count) would not be what a plan returns.
            raise ValueError(f"keep_elites_fraction must be in [0, 1], got {keep_elites_fraction}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if not population_decay > 0.0:
            raise ValueError(f"population_decay must be > 0, got {population_decay}")  # 0 divided by zero when planning
        if not init_std > 0.0:
            raise ValueError(f"init_std must be > 0, got {init_std}")  # 0 never samples anything but the initial mean
        _check_alpha(alpha)
        self.act_on = act_on
        self.population_size = population_size
        self.num_elites = num_elites
        self.iterations = iterations
        self.beta = beta
        self.population_decay = population_decay
        self.keep_elites_fraction = keep_elites_fraction
        self.alpha = alpha
        self.init_std = init_std

    @property
    def kept_count(self) -> int:
        """Elites carried from one planning call to the next (the ``K`` of :attr:`PlanResult.kept_elites`)."""
        return int(round(self.keep_elites_fraction * self.num_elites))

    def population_at(self, iteration: int) -> int:
        return max(int(self.population_size * self.population_decay ** (-iteration)), 2 * self.num_elites)

    def optimize(
        self,
        objective: Objective,
        init_mean: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        kept_elites: th.Tensor | None = None,
        generator: th.Generator | None = None,
        proposals: th.Tensor | None = None,
    ) -> PlanResult:
        n_envs, horizon, act_dim = init_mean.shape
        device = init_mean.device
        mean = init_mean.clone()
        std = (self.init_std * (high - low) / 2.0).expand_as(mean).clone()
        n_keep = self.kept_count
        carried = kept_elites if kept_elites is not None and kept_elites.shape[1] > 0 else None
        best_value = th.full((n_envs,), -math.inf, device=device)
        best_seq = mean.clone()
        elites = mean.new_zeros(n_envs, 0, horizon, act_dim)
        for it in range(self.iterations):
            pop = self.population_at(it)
            noise = colored_noise(self.beta, (n_envs, pop, act_dim), horizon, generator, device)
            samples = _clip(mean[:, None] + std[:, None] * noise, low, high)
            extra = []
            if carried is not None:
                extra.append(carried[:, :n_keep])
            if it == self.iterations - 1:
                extra.append(mean[:, None])  # iCEM adds the mean itself on the last iteration
            if extra:
                samples = th.cat([samples, *extra], dim=1)
            samples = _with_proposals(samples, proposals, low, high)
            values = _rankable(objective(samples))
            k = min(self.num_elites, samples.shape[1])
            top = values.topk(k, dim=1)
            elites = samples.gather(1, top.indices[:, :, None, None].expand(-1, -1, horizon, act_dim))
            better = top.values[:, 0] > best_value
            best_value = th.where(better, top.values[:, 0], best_value)
            best_seq = th.where(better[:, None, None], elites[:, 0], best_seq)
            mean = self.alpha * mean + (1.0 - self.alpha) * elites.mean(dim=1)
            std = self.alpha * std + (1.0 - self.alpha) * elites.std(dim=1, unbiased=False)
            carried = elites
        # Shift the kept elites one step in time for the next call; their last step is a fresh random action.
        kept = elites[:, :n_keep]
        tail = low + (high - low) * th.rand(n_envs, kept.shape[1], 1, act_dim, generator=generator, device=device)
        shifted = th.cat([kept[:, :, 1:], tail], dim=2)
        solution = best_seq if self.act_on == "best" else elites.mean(dim=1)
        return PlanResult(solution=solution, next_mean=mean, kept_elites=shifted)


class RandomShootingOptimizer:
    """Random shooting: uniform candidates, the best one wins (the baseline of Nagabandi et al.)."""

    kept_count = 0  # no elites carried between calls

    def __init__(self, population_size: int = 1000) -> None:
        if population_size < 1:
            raise ValueError(f"population_size must be >= 1, got {population_size}")
        self.population_size = population_size

    def optimize(
        self,
        objective: Objective,
        init_mean: th.Tensor,
        low: th.Tensor,
        high: th.Tensor,
        kept_elites: th.Tensor | None = None,
        generator: th.Generator | None = None,
        proposals: th.Tensor | None = None,
    ) -> PlanResult:
        n_envs, horizon, act_dim = init_mean.shape
        uniform = th.rand(n_envs, self.population_size, horizon, act_dim, generator=generator, device=init_mean.device)
        samples = _with_proposals(low + (high - low) * uniform, proposals, low, high)
        values = _rankable(objective(samples))
        best = values.argmax(dim=1)
        solution = samples[th.arange(n_envs, device=init_mean.device), best]
        return PlanResult(solution=solution, next_mean=solution, kept_elites=init_mean.new_zeros(n_envs, 0, horizon, act_dim))


Optimizer = CEMOptimizer | ICEMOptimizer | RandomShootingOptimizer


def make_optimizer(
    name: str, population_size: int, num_elites: int, iterations: int, alpha: float = 0.1, **kwargs: float
) -> Optimizer:
    """Build an optimizer by name: ``"cem"``, ``"icem"`` or ``"random"``."""
    if name == "cem":
        return CEMOptimizer(population_size, num_elites, iterations, alpha, **kwargs)  # type: ignore[arg-type]
    if name == "icem":
        return ICEMOptimizer(population_size, num_elites, iterations, alpha=alpha, **kwargs)  # type: ignore[arg-type]
    if name == "random":
        if kwargs:  # as CEM and iCEM refuse an option they do not take (e.g. iCEM's beta left in optimizer_kwargs)
            raise TypeError(
                f"optimizer='random' takes no optimizer_kwargs, got {sorted(kwargs)}. A model saved with them loads as "
                "random shooting with PSMPC.load(path, optimizer='random', custom_objects={'policy_kwargs': {...the "
                "saved policy_kwargs without 'optimizer_kwargs'...}})"
            )
        return RandomShootingOptimizer(population_size)
    raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {name!r}")


class Planner:
    """MPC: plan a horizon of actions with an optimizer over the evaluator, act on the first (Algorithm 1).

    :param evaluator: scores action sequences under the model
    :param optimizer: searches over them
    :param action_low: lower action bounds ``(A,)``
    :param action_high: upper action bounds ``(A,)``
    :param horizon: planning horizon ``h``
    """

    def __init__(
        self,
        evaluator: TrajectoryEvaluator,
        optimizer: Optimizer,
        action_low: th.Tensor,
        action_high: th.Tensor,
        horizon: int,
    ) -> None:
        self.evaluator = evaluator
        self.optimizer = optimizer
        self.action_low = action_low
        self.action_high = action_high
        self.horizon = horizon

    def initial_mean(self, n_envs: int) -> th.Tensor:
        mid = (self.action_low + self.action_high) / 2.0
        return mid.expand(n_envs, self.horizon, -1).clone()

    def shift(self, mean: th.Tensor) -> th.Tensor:
        """Warm start: drop the executed step, append the middle of the bounds."""
        mid = ((self.action_low + self.action_high) / 2.0).expand(mean.shape[0], 1, -1)
        return th.cat([mean[:, 1:], mid], dim=1)

    @th.inference_mode()
    def plan(
        self,
        obs: th.Tensor,
        init_mean: th.Tensor,
        kept_elites: th.Tensor | None = None,
        members: th.Tensor | None = None,
        generator: th.Generator | None = None,
        proposals: th.Tensor | None = None,
    ) -> PlanResult:
        """Optimise action sequences for every env at once.

        :param obs: ``(E, obs_dim)``
        :param init_mean: ``(E, H, A)`` starting mean (already shifted by the caller)
        :param members: ``(E,)`` member per env for Thompson sampling, or ``None``
        :param proposals: ``(E, P, H, A)`` fixed sequences added to every iteration's candidates (the distilled
            actor's plan, TD-MPC2-style), or ``None``
        """
        low, high = self.action_low, self.action_high
        # The model does not change during one plan: gather and fold its weights once for all iterations (and
        # keep their preallocated hidden-layer buffers), not once per evaluate call (~4% of a plan call).
        weights = self.evaluator.prepare_weights(members, obs.device)

        def objective(samples: th.Tensor) -> th.Tensor:
            return self.evaluator.evaluate(obs, samples, members, generator, weights)

        return self.optimizer.optimize(objective, init_mean, low, high, kept_elites, generator, proposals)
