"""Probabilistic ensemble dynamics model (paper Sec. III-B, III-C; Eq. 1, 2, 4, 5).

All ``M`` members live in one module whose weights are stacked tensors of shape ``(M, in, out)``, so a single
``torch.baddbmm`` per layer evaluates every member on its own batch of rows. A member-index tensor picks which
member serves which group of rows; that is how the planner runs TS1, TSinf, expectation and the single member
that Thompson sampling plans with, without a Python loop over members.

This module knows nothing of gymnasium, SB3 or the planner: it maps ``(obs, action)`` to a Gaussian over
``next_obs - obs`` (and optionally the reward) and fits itself to arrays.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

__all__ = ["ProbabilisticEnsemble", "FitReport", "PlanningWeights"]

#: The fit's loss (Eq. 5 or Eq. 2) and its holdout score for early stopping, as named by ``fit`` and ``PSMPC``.
LOSS_TYPES = ("nll", "mse")
HOLDOUT_SELECTIONS = ("mse", "nll")
MIN_FIT_TRANSITIONS = 2  # a fit needs a spread to normalise by
# A refit keeps the mean function of the dims whose scale changed by less than this factor and whose mean moved by
# less than this many scales; beyond, the re-expressed weights or biases grow large enough to saturate the hidden units.
MAX_REEXPRESSED_RATIO = 10.0
MAX_REEXPRESSED_SHIFT = 3.0
# A normaliser dim whose std is below this counts as constant: inputs keep scale 1, targets take it as their scale.
CONSTANT_STD = 1e-6
#: Largest ``|input_mean / input_std|`` whose normaliser fp32 planning folds into the first layer (see
#: :meth:`ProbabilisticEnsemble.planning_weights`): up to it the fold's rounding stays below ~1e-4 of an input's std.
MAX_FOLDED_INPUT_OFFSET = 1e3

_ACTIVATIONS: dict[str, Callable[[th.Tensor], th.Tensor]] = {"silu": F.silu, "relu": F.relu, "tanh": th.tanh, "elu": F.elu}
# In place, for the rollout buffers: no new hidden-sized tensor per layer and step.
_ACTIVATIONS_INPLACE = {
    "silu": lambda x: F.silu(x, inplace=True),
    "relu": lambda x: F.relu(x, inplace=True),
    "tanh": lambda x: x.tanh_(),
    "elu": lambda x: F.elu(x, inplace=True),
}


@dataclass
class FitReport:
    """What one call of :meth:`ProbabilisticEnsemble.fit` did, for logging."""

    train_loss: float
    holdout_mse: float
    holdout_nll: float
    epistemic_std: float
    aleatoric_std: float
    epochs: int
    n_train: int
    n_holdout: int
    seconds: float
    best_epoch_per_member: list[int] = field(default_factory=list)
    #: Members whose kept epoch scores better on the holdout than the weights they came in with.
    members_improved: int = 0


def moderate_change(ratio: th.Tensor, shift: th.Tensor) -> th.Tensor:
    """Where a normaliser's scale changed by less than :data:`MAX_REEXPRESSED_RATIO` either way and its mean by
    less than :data:`MAX_REEXPRESSED_SHIFT` of its old (input) or new (target) scale."""
    scale_kept = (ratio < MAX_REEXPRESSED_RATIO) & (ratio > 1.0 / MAX_REEXPRESSED_RATIO)
    return scale_kept & (shift.abs() < MAX_REEXPRESSED_SHIFT)


@dataclass
class PlanningWeights:
    """Weights prepared for fast rollouts: input normaliser folded into layer 0 (fp32), members already selected.

    ``weights[i]`` has shape ``(G, in, out)`` and ``biases[i]`` ``(G, 1, out)``, where ``G`` is the number of
    row groups of the rollout (one per member in ensemble modes, one per env in Thompson mode).
    """

    weights: list[th.Tensor]
    biases: list[th.Tensor]
    min_logvar: th.Tensor
    max_logvar: th.Tensor
    activation: str
    dtype: th.dtype
    #: Output buffers of the rollout model calls (hidden layers; the planner's head and std), keyed by name and
    #: input shape: a rollout makes one call per horizon step on the same shape, so allocating (and
    #: page-faulting) them once is enough.
    workspace: dict[tuple[object, ...], list[th.Tensor]] = field(default_factory=dict, repr=False)
    #: Set for weights in a low-precision dtype, where layer 0 is not folded: the raw inputs are standardised
    #: in fp32 first, because rounding a raw input to bf16 can wipe out its spread (bf16's spacing at 5.0 is
    #: 0.03, three standard deviations of an input with std 0.01).
    input_mean: th.Tensor | None = None
    input_inv_std: th.Tensor | None = None
    #: Set for weights in a low-precision dtype, where the head is not folded either: its standardised output is
    #: turned into raw units in fp32, ``mean * target_std + target_mean`` and ``logvar + 2 log target_std``. Folded,
    #: the head would output raw units in bf16: a delta of 5.0 +- 0.01 rounds to one value (spacing 0.03 there).
    target_mean: th.Tensor | None = None
    target_std: th.Tensor | None = None
    logvar_shift: th.Tensor | None = None
    #: The model predicts no variance (fitted by MSE, Eq. 2): rollouts follow the mean, with no sampled noise.
    deterministic: bool = False
    #: ``exp`` of the two soft bounds, for :meth:`ProbabilisticEnsemble.rollout_mean_std`'s closed form.
    min_var: th.Tensor = field(init=False, repr=False)
    max_var: th.Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.min_var = self.min_logvar.exp()
        self.max_var = self.max_logvar.exp()

    def to_raw_units_(self, mean: th.Tensor, raw_logvar: th.Tensor) -> None:
        """De-standardise the head's fp32 output in place where the head was not folded (see :attr:`target_mean`)."""
        if self.target_mean is not None and self.target_std is not None and self.logvar_shift is not None:
            mean.mul_(self.target_std).add_(self.target_mean)
            raw_logvar.add_(self.logvar_shift)


def is_count(value: Any, least: int) -> bool:
    """Whether ``value`` is an int (not a bool; numpy ints too) of at least ``least``."""
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and bool(value >= least)


def check_fit_options(
    loss_type: str,
    selection: str,
    holdout_ratio: float,
    patience: int,
    loss_name: str = "loss_type",
    selection_name: str = "selection",
) -> None:
    """The refit's settings, checked where a user gives them (``PSMPC``, with its argument names) and in ``fit``."""
    if loss_type not in LOSS_TYPES:
        raise ValueError(f"{loss_name} must be 'nll' or 'mse', got {loss_type!r}")
    if selection not in HOLDOUT_SELECTIONS:
        raise ValueError(f"{selection_name} must be 'mse' or 'nll', got {selection!r}")
    if selection == "nll" and loss_type != "nll":
        raise ValueError(f"{selection_name}='nll' needs {loss_name}='nll': an MSE fit trains no variance to score with")
    if not 0.0 <= holdout_ratio < 1.0:
        raise ValueError(f"holdout_ratio must be in [0, 1) (transitions must be left to train on), got {holdout_ratio}")
    if not is_count(patience, 1):
        raise ValueError(f"patience must be an int >= 1 (epochs without improvement before stopping), got {patience!r}")


_FLOAT32_HALF_MAX = float(np.finfo(np.float32).max) / 2
# Rows of the training split that early stopping scores when a fit has no holdout.
SCORED_TRAIN_ROWS = 5000


def hidden_widths(widths: Any, default: list[int], name: str) -> list[int]:
    """``widths`` as a list of positive int layer widths (``default`` for ``None``): ``"64"`` iterated into
    [6, 4], ``[16.7]`` failed deep in a matmul and ``[0]`` built a net that always predicts its bias."""
    if widths is None:
        return list(default)
    listed = list(widths) if isinstance(widths, (list, tuple)) else None
    if listed is None or not all(is_count(w, 1) for w in listed):
        raise ValueError(f"{name} must be a list of positive int layer widths (e.g. [200, 200]), got {widths!r}")
    return [int(w) for w in listed]


def _float_array(array: np.ndarray) -> np.ndarray:
    """``array`` as it is when float32 or float64 (the buffer's own, not copied), else as float64."""
    array = np.asarray(array)
    return array if array.dtype in (np.float32, np.float64) else array.astype(np.float64)


class ProbabilisticEnsemble(nn.Module):
    """``M`` Gaussian MLPs ``N(mu, sigma^2 | x, u)`` over the state delta, evaluated in one batched pass.

    :param obs_dim: size of the flat observation
    :param action_dim: size of the flat action
    :param ensemble_size: number of members ``M``
    :param hidden_sizes: widths of the hidden layers (PETS: four layers of 200)
    :param activation: ``"silu"`` (PETS' swish), ``"relu"``, ``"tanh"`` or ``"elu"``
    :param learn_reward: also predict the reward as one more output dimension
    :param init_max_logvar: initial upper soft bound of the log-variance (PETS: 0.5)
    :param init_min_logvar: initial lower soft bound of the log-variance (PETS: -10)
    """

    # Registered as buffers in __init__; declared here so type checkers see tensors, not ``Tensor | Module``.
    input_mean: th.Tensor
    input_std: th.Tensor
    target_mean: th.Tensor
    target_std: th.Tensor
    fitted: th.Tensor
    learns_variance: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        ensemble_size: int = 5,
        hidden_sizes: tuple[int, ...] | list[int] = (200, 200, 200, 200),
        activation: str = "silu",
        learn_reward: bool = False,
        init_max_logvar: float = 0.5,
        init_min_logvar: float = -10.0,
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"Unknown activation {activation!r}; choose one of {sorted(_ACTIVATIONS)}")
        if ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {ensemble_size}")
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.ensemble_size = ensemble_size
        self.hidden_sizes = tuple(hidden_widths(hidden_sizes, [], "hidden_sizes"))
        self.activation = activation
        self.learn_reward = learn_reward
        self.in_dim = obs_dim + action_dim
        # Targets: the state delta (Eq. 1), then optionally the reward.
        self.out_dim = obs_dim + (1 if learn_reward else 0)

        sizes = [self.in_dim, *self.hidden_sizes]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            self.weights.append(nn.Parameter(self._init_weight(fan_in, fan_out)))
            self.biases.append(nn.Parameter(th.zeros(ensemble_size, 1, fan_out)))
        # The head outputs mean and log-variance side by side.
        self.weights.append(nn.Parameter(self._init_weight(sizes[-1], 2 * self.out_dim)))
        self.biases.append(nn.Parameter(th.zeros(ensemble_size, 1, 2 * self.out_dim)))
        # Learnable soft bounds keep the variance away from 0 and infinity outside the data (PETS, App. A.1).
        self.max_logvar = nn.Parameter(th.full((1, 1, self.out_dim), float(init_max_logvar)))
        self.min_logvar = nn.Parameter(th.full((1, 1, self.out_dim), float(init_min_logvar)))
        # Input normaliser, fitted on the buffer; buffers so that save/load restores it with the weights.
        self.register_buffer("input_mean", th.zeros(1, self.in_dim))
        self.register_buffer("input_std", th.ones(1, self.in_dim))
        # Target normaliser: the networks predict standardised deltas. Raw deltas differ in scale by 100x and more
        # (HalfCheetah: 0.03 for the height, ~10 for joint velocities); unscaled, the log-variance bounds (PETS:
        # max 0.5) cap the large dims' std near 1.3 and a first fit on 1,000 random steps learned nothing of them.
        self.register_buffer("target_mean", th.zeros(1, self.out_dim))
        self.register_buffer("target_std", th.ones(1, self.out_dim))
        self.register_buffer("fitted", th.zeros((), dtype=th.bool))
        # False after an MSE fit (Eq. 2): the log-variance columns got no gradient, so there is no variance to use.
        self.register_buffer("learns_variance", th.ones((), dtype=th.bool))

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        # Saves made before the target normaliser existed trained on raw targets: mean 0 / std 1 is exactly that
        # model, so they load unchanged instead of failing as "corrupt" (every other key stays required). Only a dict
        # that holds this ensemble at all is such a save: a partial one (set_parameters(exact_match=False) with the
        # actor's weights alone) must leave the fitted normaliser as it is.
        # The weights must be in it too: a partial dict of the input normaliser alone reset a fitted target normaliser.
        if prefix + "input_mean" in state_dict and prefix + "weights.0" in state_dict:
            for name, value in (("target_mean", 0.0), ("target_std", 1.0), ("learns_variance", True)):
                state_dict.setdefault(prefix + name, th.full_like(getattr(self, name), value))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _init_weight(self, fan_in: int, fan_out: int) -> th.Tensor:
        # Truncated normal with std 1/(2 sqrt(fan_in)), as PETS initialises its ensemble layers.
        weight = th.empty(self.ensemble_size, fan_in, fan_out)
        nn.init.trunc_normal_(
            weight, std=1.0 / (2.0 * math.sqrt(fan_in)), a=-2.0 / math.sqrt(fan_in), b=2.0 / math.sqrt(fan_in)
        )
        return weight

    # ------------------------------------------------------------------ forward passes
    def _bound_logvar(self, raw_logvar: th.Tensor, max_logvar: th.Tensor, min_logvar: th.Tensor) -> th.Tensor:
        logvar = max_logvar - F.softplus(max_logvar - raw_logvar)
        return min_logvar + F.softplus(logvar - min_logvar)

    def forward(self, normalized_inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and bounded log-variance of the *standardised* target for normalised inputs ``(M, N, in)``."""
        act = _ACTIVATIONS[self.activation]
        hidden = normalized_inputs
        n_layers = len(self.weights)
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            hidden = th.baddbmm(bias, hidden, weight)
            if i < n_layers - 1:
                hidden = act(hidden)
        mean, raw_logvar = hidden.split(self.out_dim, dim=-1)
        return mean, self._bound_logvar(raw_logvar, self.max_logvar, self.min_logvar)

    def normalize(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        # In the weights' dtype: float64 inputs (as numpy gives them) would otherwise promote and fail in baddbmm.
        inputs = th.cat([obs, action], dim=-1).to(self.input_mean.dtype)
        return (inputs - self.input_mean) / self.input_std

    def predict(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Every member's Gaussian of the raw delta (and reward) for the same rows: ``(N, obs)``, ``(N, act)`` ->
        mean, logvar ``(M, N, out)``."""
        inputs = self.normalize(obs, action).unsqueeze(0).expand(self.ensemble_size, -1, -1)
        return self._destandardise(*self(inputs))

    def _destandardise(self, mean: th.Tensor, logvar: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Raw-unit Gaussian of the target from the networks' standardised one."""
        return mean * self.target_std + self.target_mean, logvar + 2.0 * th.log(self.target_std)

    def uncertainty(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Epistemic and aleatoric standard deviations per row and output, each ``(N, out)``.

        Epistemic: the spread of the members' means (their disagreement); aleatoric: the mean of the members'
        own predicted standard deviations (Sec. III-C).
        """
        mean, logvar = self.predict(obs, action)
        epistemic = mean.std(dim=0, unbiased=False) if self.ensemble_size > 1 else th.zeros_like(mean[0])
        aleatoric = th.exp(0.5 * logvar).mean(dim=0) if self.learns_variance else th.zeros_like(mean[0])
        return epistemic, aleatoric

    def planning_weights(self, member_index: th.Tensor, dtype: th.dtype = th.float32) -> PlanningWeights:
        """Weights for rollouts, one group per entry of ``member_index`` (shape ``(G,)``).

        In fp32 the input normaliser is folded into the first layer, which is exact:
        ``((x - m) / s) W + b = x (W / s^T) + (b - (m / s) W)``, unless an input's ``|m / s|`` exceeds
        :data:`MAX_FOLDED_INPUT_OFFSET`; otherwise (and in a lower precision) it is applied in fp32 before the first
        layer (see :attr:`PlanningWeights.input_mean`). In fp32 the target normaliser is folded into the head:
        the mean columns are scaled by ``s_t`` and shifted by ``m_t``, and ``2 log s_t`` is added to the
        log-variance columns' bias; in a lower precision the head's output is de-standardised in fp32 after it
        (see :attr:`PlanningWeights.target_mean`). Either way ``2 log s_t`` is added to both soft bounds, which
        shifts the bounded log-variance by exactly ``2 log s_t``.
        """
        with th.no_grad():
            w0 = self.weights[0][member_index]
            b0 = self.biases[0][member_index]
            # The fold's two terms grow with |m / s| and cancel: in fp32 their rounding is ~6e-8 |m / s| in
            # standardised units, so an input whose mean is far off in units of its tiny spread is standardised first.
            input_offset = self.input_mean / self.input_std
            offset = float(input_offset.abs().max()) if self.in_dim else 0.0
            fold_inputs = dtype == th.float32 and offset <= MAX_FOLDED_INPUT_OFFSET
            fold_head = dtype == th.float32
            if fold_inputs:  # b0 first: it needs the unfolded w0
                b0 = b0 - th.matmul(input_offset.unsqueeze(0), w0)
                w0 = w0 * (1.0 / self.input_std).reshape(1, -1, 1)
            weights = [w0] + [w[member_index] for w in list(self.weights)[1:]]
            biases = [b0] + [b[member_index] for b in list(self.biases)[1:]]
            scale, shift = self.target_std, self.target_mean
            log_var_shift = 2.0 * th.log(scale)
            if fold_head:
                head_w, head_b = weights[-1], biases[-1]
                weights[-1] = th.cat([head_w[..., : self.out_dim] * scale, head_w[..., self.out_dim :]], dim=-1)
                biases[-1] = th.cat(
                    [head_b[..., : self.out_dim] * scale + shift, head_b[..., self.out_dim :] + log_var_shift], dim=-1
                )
            weights = [w.to(dtype).contiguous() for w in weights]
            biases = [b.to(dtype).contiguous() for b in biases]
            return PlanningWeights(
                weights=weights,
                biases=biases,
                min_logvar=(self.min_logvar + log_var_shift).detach().clone(),
                max_logvar=(self.max_logvar + log_var_shift).detach().clone(),
                activation=self.activation,
                dtype=dtype,
                input_mean=None if fold_inputs else self.input_mean.detach().clone(),
                input_inv_std=None if fold_inputs else (1.0 / self.input_std).detach(),
                target_mean=None if fold_head else shift.detach().clone(),
                target_std=None if fold_head else scale.detach().clone(),
                logvar_shift=None if fold_head else log_var_shift.detach().clone(),
                deterministic=not bool(self.learns_variance),
            )

    def _prepared_forward(self, pw: PlanningWeights, raw_inputs: th.Tensor, head_out: th.Tensor | None) -> th.Tensor:
        """The MLP on raw ``(G, R, in)`` rows with prepared weights: hidden layers into ``pw.workspace`` buffers,
        activated in place; the head into ``head_out`` (a fresh tensor when ``None``)."""
        act = _ACTIVATIONS_INPLACE[pw.activation]
        groups, rows = raw_inputs.shape[0], raw_inputs.shape[1]
        if pw.input_mean is not None and pw.input_inv_std is not None:
            width = [raw_inputs.shape[-1]]
            (standardised,) = self._workspace(pw, "inputs", groups, rows, width, th.float32)
            (hidden,) = self._workspace(pw, "inputs_low", groups, rows, width, pw.dtype)
            th.sub(raw_inputs, pw.input_mean, out=standardised).mul_(pw.input_inv_std)
            hidden.copy_(standardised)
        else:
            hidden = raw_inputs.to(pw.dtype)
        n_layers = len(pw.weights)
        buffers = self._workspace(pw, "hidden", groups, rows, [w.shape[-1] for w in pw.weights[:-1]], pw.dtype)
        for i, (weight, bias) in enumerate(zip(pw.weights, pw.biases)):
            out = buffers[i] if i < n_layers - 1 else head_out
            if groups == 1:
                # One group (Thompson sampling with one env): a plain matrix product, no batch dimension.
                if out is None:
                    hidden = th.addmm(bias[0], hidden[0], weight[0]).unsqueeze(0)
                else:
                    th.addmm(bias[0], hidden[0], weight[0], out=out[0])
                    hidden = out
            elif out is None:
                hidden = th.baddbmm(bias, hidden, weight)
            else:
                hidden = th.baddbmm(bias, hidden, weight, out=out)
            if i < n_layers - 1:
                hidden = act(hidden)
        return hidden

    @staticmethod
    def _workspace(
        pw: PlanningWeights, name: str, groups: int, rows: int, widths: list[int], dtype: th.dtype
    ) -> list[th.Tensor]:
        """Buffers ``(groups, rows, width)`` kept in ``pw.workspace``: a rollout makes one call per horizon step
        on the same shape, so they are allocated (and page-faulted) once."""
        key = (name, groups, rows, th.is_inference_mode_enabled())
        buffers = pw.workspace.get(key)
        if buffers is None:
            buffers = [th.empty(groups, rows, w, dtype=dtype, device=pw.weights[0].device) for w in widths]
            pw.workspace[key] = buffers
        return buffers

    def rollout_step(self, pw: PlanningWeights, raw_inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """One model call on raw ``(obs, action)`` rows grouped ``(G, R, in)`` with prepared weights.

        :return: mean and bounded log-variance ``(G, R, out)``, fresh tensors that callers may keep
        """
        mean, raw_logvar = self._prepared_forward(pw, raw_inputs, None).float().split(self.out_dim, dim=-1)
        pw.to_raw_units_(mean, raw_logvar)  # only in a low precision, where .float() made a fresh copy
        return mean, self._bound_logvar(raw_logvar, pw.max_logvar, pw.min_logvar)

    def rollout_mean_std(self, pw: PlanningWeights, raw_inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The planner's model call: like :meth:`rollout_step`, but the standard deviation instead of the
        log-variance, and both results are views of buffers that the next call on the same shape overwrites.

        The soft bounds have a closed form in variance: with ``lv1 = max - softplus(max - x)`` and
        ``lv = min + softplus(lv1 - min)``, ``exp(lv1) = e^max sigmoid(x - max)`` and
        ``exp(lv) = e^min + exp(lv1)``, so ``std = sqrt(e^min + e^max sigmoid(x - max))``: one sigmoid and a
        square root per element instead of two softplus and an exp, on every row of every horizon step.
        """
        groups, rows = raw_inputs.shape[0], raw_inputs.shape[1]
        (head,) = self._workspace(pw, "head", groups, rows, [2 * self.out_dim], pw.dtype)
        head = self._prepared_forward(pw, raw_inputs, head)
        if pw.dtype != th.float32:
            (head32,) = self._workspace(pw, "head32", groups, rows, [2 * self.out_dim], th.float32)
            head = head32.copy_(head)
        mean, raw_logvar = head.split(self.out_dim, dim=-1)
        pw.to_raw_units_(mean, raw_logvar)  # in place on the fp32 copy
        (std,) = self._workspace(pw, "std", groups, rows, [self.out_dim], th.float32)
        th.sub(raw_logvar, pw.max_logvar, out=std)
        std.sigmoid_().mul_(pw.max_var).add_(pw.min_var).sqrt_()
        return mean, std

    # ------------------------------------------------------------------ training
    def fit_normalizer(self, obs: np.ndarray, actions: np.ndarray) -> None:
        inputs = np.concatenate([obs, actions], axis=-1).astype(np.float64)
        mean = inputs.mean(axis=0, keepdims=True)
        std = inputs.std(axis=0, keepdims=True)
        # Constant inputs (e.g. a fixed goal) would divide by zero: leave them unscaled.
        std = np.where(std < CONSTANT_STD, 1.0, std)
        self.input_mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.input_std.copy_(th.as_tensor(std, dtype=th.float32))

    def fit_target_normalizer(self, targets: np.ndarray) -> None:
        targets = targets.astype(np.float64)
        std = targets.std(axis=0, keepdims=True)
        self.target_mean.copy_(th.as_tensor(targets.mean(axis=0, keepdims=True), dtype=th.float32))
        # A dim whose delta never varies in the data (Pusher's object height, a fixed goal, Reacher's target) is
        # predicted as that constant: its scale is the floor, not 1. With 1, the networks' small errors and the
        # log-variance floor (std ~e^-5 in standardised units) came out in raw units, ~1 cm of drift and noise per
        # step in Pusher's object and goal. For an exactly constant dim training is unchanged (its standardised target is 0).
        self.target_std.copy_(th.as_tensor(np.maximum(std, CONSTANT_STD), dtype=th.float32))

    @staticmethod
    def _nll_terms(logvar: th.Tensor, sq_err: th.Tensor) -> th.Tensor:
        """Gaussian negative log-likelihood per element from the squared error, without ``log(2 pi) / 2`` (Eq. 5)."""
        return 0.5 * logvar + 0.5 * sq_err * th.exp(-logvar)

    def loss(self, normalized_inputs: th.Tensor, targets: th.Tensor, loss_type: str = "nll") -> tuple[th.Tensor, th.Tensor]:
        """Training loss summed over members, and the per-member MSE. Shapes ``(M, B, in)``, ``(M, B, out)``."""
        mean, logvar = self(normalized_inputs)
        sq_err = (mean - targets) ** 2
        mse_per_member = sq_err.mean(dim=(1, 2))
        if loss_type == "mse":
            # Eq. 2 (the 1/2 factor does not change the minimiser).
            return 0.5 * sq_err.mean(dim=(1, 2)).sum(), mse_per_member
        # Eq. 5: Gaussian NLL without constants, averaged over data and output dims, summed over members.
        nll = self._nll_terms(logvar, sq_err).mean(dim=(1, 2)).sum()
        # PETS' small pull of the soft bounds towards each other keeps them tight around the data.
        bound_reg = 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        return nll + bound_reg, mse_per_member

    def _keep_mean_function(
        self, input_mean: th.Tensor, input_std: th.Tensor, target_mean: th.Tensor, target_std: th.Tensor
    ) -> None:
        """Re-express the weights under the normalisers just fitted, so that the members predict the same raw mean
        as under the previous ones (``input_*``, ``target_*``).

        A refit fits the normalisers on its data first. Left as they were, the weights then computed another
        function: on a refit whose data differ from the last fit's (a model resumed without its buffer, a ring
        buffer that dropped its oldest rows) the weights the refit's epochs start from
        were up to 230x worse than the previous model before a step was taken. Both normalisers are affine, so
        layer 0 and the head's mean columns are rewritten exactly: with ``z = (x - m) / s``,
        ``z_old = z_new (s_new / s_old) + (m_new - m_old) / s_old``. Only dims whose scale changed by less than 10x
        and whose mean moved by less than 3 scales are: an input whose old spread was tiny (a resting velocity in
        the random phase) would get layer-0 weights in the thousands, which saturate the hidden units past what a
        refit's epochs undo (test MSE 80 against 0.002 at a 1e5 change), and a mean moved by 200 of its old scales
        biases of ~250 (MSE 3.2 against 0.0008); those dims stay in standardised units, as they did. A target dim
        that is constant in the new data is predicted as that constant (zero weights), as a first fit predicts it.
        The log-variance columns and bounds stay in standardised units: re-expressed, a dim constant until now
        (scale 1e-6) would get bounds near -27 that no fit could raise again.
        """
        with th.no_grad():
            first_weights, first_biases = self.weights[0], self.biases[0]
            input_ratio = self.input_std / input_std
            input_shift = (self.input_mean - input_mean) / input_std
            kept = moderate_change(input_ratio, input_shift)
            first_biases.add_(th.matmul(th.where(kept, input_shift, 0.0).unsqueeze(0), first_weights))
            first_weights.mul_(th.where(kept, input_ratio, 1.0).reshape(1, -1, 1))
            k = self.out_dim
            head_weights, head_biases = self.weights[-1], self.biases[-1]
            ratio = target_std / self.target_std
            head_shift = (target_mean - self.target_mean) / self.target_std
            kept = moderate_change(ratio, head_shift)
            ratio = th.where(kept, ratio, 1.0)
            head_biases[..., :k] = head_biases[..., :k] * ratio + th.where(kept, head_shift, 0.0)
            head_weights[..., :k] *= ratio
            constant = (self.target_std <= CONSTANT_STD).reshape(-1)
            head_biases[..., :k][..., constant] = 0.0
            head_weights[..., :k][..., constant] = 0.0

    def fit(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        rewards: np.ndarray | None = None,
        optimizer: th.optim.Optimizer | None = None,
        epochs: int = 50,
        batch_size: int = 256,
        learning_rate: float = 1e-3,
        weight_decay: float | None = None,
        holdout_ratio: float = 0.1,
        patience: int = 5,
        loss_type: str = "nll",
        bootstrap: bool = True,
        max_holdout: int = 5000,
        rng: np.random.Generator | None = None,
        selection: str = "mse",
        standardize_targets: bool = True,
        holdout_keys: np.ndarray | None = None,
    ) -> FitReport:
        """Fit all members on the transitions, with a held-out split and early stopping.

        With ``bootstrap`` (and M > 1) each member trains on its own bootstrap resample of the training split
        (epistemic diversity beyond random initialisation); all members step together, one batched forward/backward
        per minibatch. Early stopping keeps, per member, the weights of its best holdout epoch by ``selection``
        (MSE by default).

        :param obs: ``(N, obs_dim)`` raw observations
        :param actions: ``(N, action_dim)``
        :param next_obs: ``(N, obs_dim)``; the target is ``next_obs - obs`` (Eq. 1)
        :param rewards: ``(N,)``; required when the ensemble learns the reward
        :param optimizer: optimizer over this module's parameters, kept by the caller across refits
        :param weight_decay: Adam's L2 weight decay for this fit; ``None``: the given optimizer's own (5e-5 for a
            new one)
        :param epochs: maximum passes over the training split
        :param holdout_ratio: fraction of transitions held out for validation and early stopping
        :param patience: epochs without a >1% holdout improvement of any member before stopping
        :param loss_type: ``"nll"`` (Eq. 5) or ``"mse"`` (Eq. 2)
        :param selection: the per-member holdout score that picks the kept epoch and stops early: ``"mse"`` (PETS,
            mbrl-lib) or ``"nll"`` (the Gaussian NLL: it also judges the predicted variance). Each member keeps its
            best trained epoch, never the weights it came in with (``FitReport.members_improved`` counts the members
            whose kept epoch scores better than those)
        :param standardize_targets: train on per-dim standardised targets (folded back exactly for planning);
            ``False`` trains on raw deltas (mean 0 / std 1 in the target normaliser)
        :param holdout_keys: ``(N,)`` numbers in [0, 1), one per transition, that fix its split across refits: the
            rows whose key is below ``holdout_ratio`` are held out (the ``max_holdout`` smallest keys of them, and
            never every row), at any ``N``, the others trained on. ``None``: a fresh random split of this fit (none
            under 10 rows). A refit's fresh split scored the previous weights (then a candidate of early stopping) on
            rows most of which they had trained on (~90%), flattering them against every trained epoch.
            ``PSMPC`` passes the keys of its buffer's slots (:class:`~sb3_psmpc.buffers.Transitions`)
        """
        check_fit_options(loss_type, selection, holdout_ratio, patience)
        for name, count, least in (("epochs", epochs, 0), ("batch_size", batch_size, 1), ("max_holdout", max_holdout, 0)):
            if not is_count(count, least):  # batch_size=-1 or epochs=-1 trained on nothing
                raise ValueError(f"{name} must be an int >= {least}, got {count!r}")
        for name, value in (("learning_rate", learning_rate), ("weight_decay", weight_decay)):
            # Written into the optimizer's settings, which Adam checks only when built: NaN made the bounds NaN.
            if value is not None and not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.learn_reward and rewards is None:
            raise ValueError("This ensemble learns the reward, so fit() needs rewards")
        # Integer (uint8: 0 - 1 = 255) and half-precision arrays: deltas and statistics in float64.
        obs, actions, next_obs = (_float_array(array) for array in (obs, actions, next_obs))
        rewards = None if rewards is None else _float_array(rewards)
        n = len(obs)
        expected = {"obs": (n, self.obs_dim), "actions": (n, self.action_dim), "next_obs": (n, self.obs_dim)}
        for name, array in (("obs", obs), ("actions", actions), ("next_obs", next_obs)):
            if array.shape != expected[name]:  # next_obs of one row broadcast against every obs, silently
                raise ValueError(f"fit() expects {name} of shape (N, {expected[name][1]}) with N = {n}, got {array.shape}")
        if rewards is not None and rewards.shape not in ((n,), (n, 1)):
            raise ValueError(f"fit() expects rewards of shape ({n},), got {rewards.shape}")
        if n < MIN_FIT_TRANSITIONS:
            raise ValueError(f"fit() needs at least {MIN_FIT_TRANSITIONS} transitions, got {n}")
        named = {"obs": obs, "actions": actions, "next_obs": next_obs, **({"rewards": rewards} if rewards is not None else {})}
        for name, array in named.items():
            finite = np.isfinite(np.asarray(array)).reshape(len(array), -1).all(axis=1)
            if not finite.all():
                # One NaN would make the normaliser, then every weight, NaN; the data is at fault, so say where.
                rows = np.flatnonzero(~finite)[:10].tolist()
                raise ValueError(f"NaN or inf in {name} at rows {rows}: refusing to fit on it")
        start = time.perf_counter()
        rng = rng if rng is not None else np.random.default_rng()
        device = self.input_mean.device
        targets_np = next_obs - obs
        if self.learn_reward:
            assert rewards is not None
            targets_np = np.concatenate([targets_np, rewards.reshape(-1, 1)], axis=-1)
        target_name = "next_obs - obs" + (" or rewards" if self.learn_reward else "")
        for name, array in (("obs", obs), ("actions", actions), (target_name, targets_np)):
            # Finite in float64 but not in the model's float32 (every weight went NaN). Checked before anything is
            # refitted; half the range, so that the normalisers' differences stay finite too.
            if float(np.abs(array).max()) > _FLOAT32_HALF_MAX:
                raise ValueError(
                    f"{name} hold values beyond the model's float32 range (|x| up to {_FLOAT32_HALF_MAX:.1e}, half of "
                    "float32's maximum): refusing to fit on them"
                )
        keys = None if holdout_keys is None else np.asarray(holdout_keys, dtype=np.float64)
        if keys is not None:
            if keys.shape not in ((n,), (n, 1)) or not bool(((keys >= 0.0) & (keys < 1.0)).all()):
                raise ValueError(f"holdout_keys must be {n} numbers in [0, 1), one per transition, got shape {keys.shape}")
            keys = keys.reshape(-1)
        previous = [self.input_mean.clone(), self.input_std.clone(), self.target_mean.clone(), self.target_std.clone()]
        self.fit_normalizer(obs, actions)
        if standardize_targets:
            self.fit_target_normalizer(targets_np)
        else:
            self.target_mean.zero_()
            self.target_std.fill_(1.0)
        if self.fitted:
            self._keep_mean_function(*previous)

        if keys is None:
            permutation = rng.permutation(n)
            n_holdout = min(int(n * holdout_ratio), max_holdout) if n >= 10 else 0
            holdout_idx, train_idx = permutation[:n_holdout], permutation[n_holdout:]
        else:
            # At any n, not from 10 rows as the random split: rows a small first fit trained on held out later
            # flattered its weights. The smallest keys: as the buffer grows the cut only falls, so no row trained
            # on joins a later holdout. At least one row is trained on (a ratio near 1 left none, and crashed).
            held = np.flatnonzero(keys < holdout_ratio)
            held = held[np.argsort(keys[held], kind="stable")[: min(max_holdout, n - 1)]]
            is_held = np.zeros(n, dtype=bool)
            is_held[held] = True
            holdout_idx, train_idx = np.flatnonzero(is_held), rng.permutation(np.flatnonzero(~is_held))
            n_holdout = len(holdout_idx)
        inputs = self.normalize(
            th.as_tensor(obs, dtype=th.float32, device=device), th.as_tensor(actions, dtype=th.float32, device=device)
        )
        targets = (th.as_tensor(targets_np, dtype=th.float32, device=device) - self.target_mean) / self.target_std
        train_idx_t = th.as_tensor(train_idx, device=device)
        # Early stopping and the report score the holdout split, or, when there is none, at most SCORED_TRAIN_ROWS
        # random rows of the training split (all of a 1M-row buffer took ~9 GB and ~100 s per epoch).
        eval_idx = holdout_idx if n_holdout > 0 else train_idx[:SCORED_TRAIN_ROWS]
        eval_in = inputs[eval_idx].unsqueeze(0).expand(self.ensemble_size, -1, -1)
        eval_out = targets[eval_idx].unsqueeze(0).expand(self.ensemble_size, -1, -1)

        n_train = len(train_idx)
        if bootstrap and self.ensemble_size > 1:
            member_rows = th.as_tensor(rng.integers(0, n_train, size=(self.ensemble_size, n_train)), device=device)
        else:
            member_rows = th.arange(n_train, device=device).unsqueeze(0).repeat(self.ensemble_size, 1)

        if optimizer is None:
            optimizer = th.optim.Adam(
                self.parameters(), lr=learning_rate, weight_decay=5e-5 if weight_decay is None else weight_decay
            )
        for group in optimizer.param_groups:
            # A given optimizer (the policy's, with its Adam moments, restored on load) takes this fit's rate and
            # weight decay, not the ones it was built (or saved) with.
            group["lr"] = learning_rate
            if weight_decay is not None:
                group["weight_decay"] = weight_decay

        def holdout_scores() -> th.Tensor:
            """Per-member holdout score that early stopping and best-epoch selection minimise."""
            with th.no_grad():
                if selection == "mse":
                    return self.loss(eval_in, eval_out, loss_type)[1]
                mean, logvar = self(eval_in)
                return self._nll_terms(logvar, (mean - eval_out) ** 2).mean(dim=(1, 2))

        before_scores = holdout_scores()
        # Patience counts 1% improvements (PETS, mbrl-lib) on the scores before the refit; the kept epoch is each
        # member's lowest-scoring trained one. The weights a member came in with are no candidate: kept whenever no
        # epoch of a refit bettered them, refit after refit (Pusher-v5: all 5 members in every refit after ~2,900
        # steps), they froze the model on data it no longer took in: by 4,900 steps its holdout MSE was 1.5x that of a
        # run whose refits kept their trained epochs (thirty-fifth session). mbrl-lib never reverts either.
        patience_scores = before_scores.clone()
        best_scores = th.full_like(before_scores, math.inf)
        best_state = copy.deepcopy(self.state_dict())
        best_epoch = [0] * self.ensemble_size
        epochs_since_improvement = 0
        epoch_losses: list[float] = []
        epochs_run = 0
        for epoch in range(epochs):
            # From rng, as the split and the bootstrap are: fit(rng=...) alone fixes the result (torch's global RNG did).
            shuffled = member_rows[:, th.as_tensor(rng.permutation(n_train), device=device)]
            batch_losses = []
            for start_col in range(0, n_train, batch_size):
                rows = train_idx_t[shuffled[:, start_col : start_col + batch_size]]
                loss, _ = self.loss(inputs[rows], targets[rows], loss_type)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                batch_losses.append(loss.detach())
            epochs_run = epoch + 1
            epoch_losses.append(float(th.stack(batch_losses).mean()) / self.ensemble_size)
            scores = holdout_scores()
            better = scores < best_scores
            if bool(better.any()):
                state = self.state_dict()
                for m in th.nonzero(better).flatten().tolist():
                    best_epoch[m] = epochs_run
                    for key in best_state:
                        if key.startswith(("weights.", "biases.")):
                            best_state[key][m] = state[key][m].detach().clone()
                best_scores = th.where(better, scores, best_scores)
            # Relative improvement; the NLL may be negative, hence the magnitude in the denominator.
            improved = (patience_scores - scores) / patience_scores.abs().clamp_min(1e-12) > 0.01
            if bool(improved.any()):
                epochs_since_improvement = 0
                patience_scores = th.where(improved, scores, patience_scores)
            else:
                epochs_since_improvement += 1
            if epochs_since_improvement >= patience:
                break
        # Shared parameters (logvar bounds, normaliser) keep their last values; each member its best epoch.
        state = self.state_dict()
        for key in best_state:
            if key.startswith(("weights.", "biases.")):
                state[key].copy_(best_state[key])
        self.fitted.fill_(True)
        self.learns_variance.fill_(loss_type != "mse")

        with th.no_grad():
            # Reported in raw units (the standardised ones are only for training and early stopping).
            mean, logvar = self._destandardise(*self(eval_in))
            raw_out = eval_out * self.target_std + self.target_mean
            sq_err = (mean - raw_out) ** 2
            mse = float(sq_err.mean())
            nll = float((self._nll_terms(logvar, sq_err) + 0.5 * math.log(2 * math.pi)).mean())
            if loss_type == "mse":
                nll = math.nan  # the variance head was never trained: its NLL would describe random weights
            epistemic = float(mean.std(dim=0, unbiased=False).mean()) if self.ensemble_size > 1 else 0.0
            aleatoric = float(th.exp(0.5 * logvar).mean()) if self.learns_variance else 0.0
        return FitReport(
            train_loss=epoch_losses[-1] if epoch_losses else float("nan"),
            holdout_mse=mse,
            holdout_nll=nll,
            epistemic_std=epistemic,
            aleatoric_std=aleatoric,
            epochs=epochs_run,
            n_train=n_train,
            n_holdout=n_holdout,
            seconds=time.perf_counter() - start,
            best_epoch_per_member=best_epoch,
            members_improved=int((best_scores < before_scores).sum()),
        )
