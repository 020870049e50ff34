"""Speed benchmarks of the planner and of model training (issue #4).

    python -m sb3_psmpc.benchmark planner [--configs pets-halfcheetah ...] [--dtype float32|bfloat16|auto]
                                          [--threads N] [--n-envs 1 4 16] [--json out.json]
    python -m sb3_psmpc.benchmark refit [--threads N] [--json out.json]

``planner`` times :meth:`Planner.plan` (median per action), the model evaluations per second it achieves
(:attr:`TrajectoryEvaluator.model_evaluations`: rows x horizon per call), the peak memory of planning, and a
*roofline*: the same batched ensemble MLP forward alone (one ``torch.baddbmm`` per layer plus the activation,
on the very row shapes the planner's model calls used, under ``torch.inference_mode``). The planner and the
roofline are timed interleaved, repetition by repetition, so that a machine shared with other jobs slows both
alike and their ratio stays meaningful.

``refit`` times one refit of the batched ensemble against five single-member ensembles trained one after the
other on the same data, with the same epochs and batch size.

The ensembles are randomly initialised, with a normaliser that looks fitted (non-trivial means and scales),
so the numbers measure speed, not control quality.
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import json
import math
import resource
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F

from sb3_psmpc.dynamics import FitReport, PlanningWeights, ProbabilisticEnsemble
from sb3_psmpc.hyperparams import load_hyperparams
from sb3_psmpc.planning import Planner, TrajectoryEvaluator, auto_planning_dtype, make_optimizer
from sb3_psmpc.rewards import half_cheetah_reward

__all__ = [
    "PlannerConfig",
    "PLANNER_CONFIGS",
    "make_ensemble",
    "with_realistic_deltas",
    "ranking_agreement",
    "bench_planner",
    "plan_peak_memory",
    "bench_refit",
    "main",
]

_DTYPES = {"float32": th.float32, "bfloat16": th.bfloat16}
_ACT_INPLACE: dict[str, Callable[[th.Tensor], th.Tensor]] = {
    "silu": lambda x: F.silu(x, inplace=True),
    "relu": lambda x: F.relu(x, inplace=True),
    "tanh": lambda x: x.tanh_(),
    "elu": lambda x: F.elu(x, inplace=True),
}


@dataclass(frozen=True)
class PlannerConfig:
    """One planner size to time; ``thompson`` sends all particles of an env through one member."""

    name: str
    obs_dim: int = 17
    act_dim: int = 6
    ensemble_size: int = 5
    hidden_sizes: tuple[int, ...] = (200, 200, 200, 200)
    activation: str = "silu"
    population_size: int = 500
    num_elites: int = 50
    iterations: int = 5
    horizon: int = 30
    num_particles: int = 20
    propagation: str = "tsinf"
    thompson: bool = False
    optimizer: str = "cem"


def _yaml_config(env_id: str, name: str, thompson: bool, optimizer: str | None = None) -> PlannerConfig:
    hp = load_hyperparams(env_id)
    net_arch = tuple(hp.get("policy_kwargs", {}).get("net_arch", (200, 200, 200, 200)))
    return PlannerConfig(
        name=name,
        ensemble_size=int(hp.get("ensemble_size", 5)),
        hidden_sizes=net_arch,
        population_size=int(hp.get("population_size", 500)),
        num_elites=int(hp.get("num_elites", 50)),
        iterations=int(hp.get("cem_iterations", 5)),
        horizon=int(hp.get("horizon", 30)),
        num_particles=int(hp.get("num_particles", 20)),
        propagation=str(hp.get("propagation", "tsinf")),
        thompson=thompson,
        optimizer=optimizer or str(hp.get("optimizer", "cem")),
    )


def planner_configs() -> dict[str, PlannerConfig]:
    """The named configs: PETS' HalfCheetah planner, its Thompson variant, the fast YAML config, and a tiny one."""
    configs = [
        PlannerConfig("pets-halfcheetah"),
        PlannerConfig("pets-halfcheetah-thompson", thompson=True),
        _yaml_config("HalfCheetah-v5", "yaml-halfcheetah", thompson=False),
        _yaml_config("HalfCheetah-v5", "yaml-halfcheetah-thompson", thompson=True),
        # The YAML's sizes with iCEM (its defaults otherwise), whose perfect-model ceiling is 3x CEM's there.
        _yaml_config("HalfCheetah-v5", "yaml-halfcheetah-icem", thompson=False, optimizer="icem"),
        # For tests and smoke runs: seconds, not minutes.
        PlannerConfig(
            "tiny",
            ensemble_size=2,
            hidden_sizes=(16, 16),
            population_size=16,
            num_elites=4,
            iterations=2,
            horizon=4,
            num_particles=4,
        ),
    ]
    return {c.name: c for c in configs}


PLANNER_CONFIGS = planner_configs()
DEFAULT_CONFIGS = ["pets-halfcheetah", "pets-halfcheetah-thompson", "yaml-halfcheetah"]


def _buffers(ens: ProbabilisticEnsemble) -> tuple[th.Tensor, th.Tensor]:
    """The input normaliser's mean and std (``get_buffer`` is typed as a tensor, attribute access is not)."""
    return ens.get_buffer("input_mean"), ens.get_buffer("input_std")


def _random_obs(ens: ProbabilisticEnsemble, n: int, obs_dim: int, gen: th.Generator) -> th.Tensor:
    """Observations drawn from the normaliser's distribution, so that they look like buffer data."""
    mean, std = _buffers(ens)
    return th.randn(n, obs_dim, generator=gen) * std[:, :obs_dim] + mean[:, :obs_dim]


def make_ensemble(cfg: PlannerConfig, seed: int = 0) -> ProbabilisticEnsemble:
    """A randomly initialised ensemble whose normaliser looks fitted: per-input means and scales of 0.1 to 3.

    :param cfg: sizes of the ensemble
    :param seed: seeds the weights and the normaliser
    """
    th.manual_seed(seed)
    ens = ProbabilisticEnsemble(
        cfg.obs_dim, cfg.act_dim, ensemble_size=cfg.ensemble_size, hidden_sizes=cfg.hidden_sizes, activation=cfg.activation
    )
    gen = th.Generator().manual_seed(seed + 1)
    in_dim = cfg.obs_dim + cfg.act_dim
    input_mean, input_std = _buffers(ens)
    with th.no_grad():
        input_mean.copy_(0.5 * th.randn(1, in_dim, generator=gen))
        input_std.copy_(th.exp(th.empty(1, in_dim).uniform_(math.log(0.1), math.log(3.0), generator=gen)))
        # Actions in [-1, 1] have a std near 0.58 once a buffer is full of uniform exploration.
        input_mean[:, cfg.obs_dim :] = 0.0
        input_std[:, cfg.obs_dim :] = 0.58
        ens.get_buffer("fitted").fill_(True)
    ens.eval()
    return ens


# ------------------------------------------------------------------------------------------- memory
def _read_status(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])  # kB
    except OSError:
        return None
    return None


class PeakMemory:
    """Peak resident memory of a block above the resident memory at its start, in MiB.

    On Linux the kernel's high-water mark (``VmHWM``) is reset through ``/proc/self/clear_refs`` first, so each
    block gets its own peak, and glibc's mmap threshold is pinned at 128 KiB (and the heap trimmed) so that
    freed tensors go back to the OS instead of being reused unseen from the heap; elsewhere it falls back to the
    ``ru_maxrss`` delta, which reads 0 for a block whose peak stays under an earlier one. ``method`` says which
    was used. tracemalloc is not used: it sees only Python's allocator, not the tensors torch allocates.
    Pinning the threshold changes allocation speed, so :func:`main` measures memory after all timings.
    """

    def __enter__(self) -> PeakMemory:
        self.method = "ru_maxrss delta"
        try:
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD
            libc.malloc_trim(0)
        except (OSError, AttributeError):
            pass
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            rss = _read_status("VmRSS")
            if rss is not None:
                self.method = "VmHWM after clear_refs, minus VmRSS at start"
                self._start = rss
        except OSError:
            pass
        if self.method == "ru_maxrss delta":
            self._start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.peak_mib = float("nan")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.method == "ru_maxrss delta":
            end = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        else:
            end = _read_status("VmHWM") or 0
        self.peak_mib = max(end - self._start, 0) / 1024.0


# ------------------------------------------------------------------------------------------- roofline
def _record_model_calls(ens: ProbabilisticEnsemble, fn: Callable[[], object]) -> list[tuple[int, ...]]:
    """Input shapes of every model call (``rollout_mean_std``) the planner makes during ``fn()`` (instance
    attribute patch)."""
    shapes: list[tuple[int, ...]] = []
    original = ens.rollout_mean_std

    def recording(pw: PlanningWeights, raw_inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        shapes.append(tuple(raw_inputs.shape))
        return original(pw, raw_inputs)

    ens.rollout_mean_std = recording  # type: ignore[method-assign]
    try:
        fn()
    finally:
        del ens.rollout_mean_std
    return shapes


class Roofline:
    """The planner's model calls alone: one ``baddbmm`` per layer into a preallocated buffer, activation in place.

    Inputs are prepared once, so what is timed is only what any rollout must compute: the MLP forward.

    :param ens: the ensemble whose weights are used (``G`` groups picked from it, cycling over members)
    :param shapes: ``(G, R, in)`` of each model call of one planning call
    :param dtype: compute dtype of the matmuls
    """

    def __init__(self, ens: ProbabilisticEnsemble, shapes: list[tuple[int, ...]], dtype: th.dtype) -> None:
        self.act = _ACT_INPLACE[ens.activation]
        self.calls: list[tuple[th.Tensor, list[tuple[th.Tensor, th.Tensor, th.Tensor]]]] = []
        cache: dict[tuple[int, ...], tuple[th.Tensor, list[tuple[th.Tensor, th.Tensor, th.Tensor]]]] = {}
        for shape in shapes:
            if shape not in cache:
                groups = shape[0]
                pw = ens.planning_weights(th.arange(groups) % ens.ensemble_size, dtype)
                x = th.randn(*shape).to(dtype)
                layers = [(w, b, th.empty(groups, shape[1], w.shape[-1], dtype=dtype)) for w, b in zip(pw.weights, pw.biases)]
                cache[shape] = (x, layers)
            self.calls.append(cache[shape])
        self.rows = sum(s[0] * s[1] for s in shapes)

    @th.inference_mode()
    def run(self) -> None:
        for x, layers in self.calls:
            hidden = x
            for i, (w, b, out) in enumerate(layers):
                th.baddbmm(b, hidden, w, out=out)
                hidden = out if i == len(layers) - 1 else self.act(out)


# ------------------------------------------------------------------------------------------- planner
def _time(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def build_planner(cfg: PlannerConfig, ens: ProbabilisticEnsemble, dtype: th.dtype, propagation: str | None = None) -> Planner:
    """The planner of ``cfg`` over ``ens`` with HalfCheetah's reward and bounds ``[-1, 1]``."""
    evaluator = TrajectoryEvaluator(
        ens, half_cheetah_reward, None, cfg.num_particles, propagation or cfg.propagation, dtype=dtype
    )
    optimizer = make_optimizer(cfg.optimizer, cfg.population_size, cfg.num_elites, cfg.iterations)
    return Planner(evaluator, optimizer, -th.ones(cfg.act_dim), th.ones(cfg.act_dim), cfg.horizon)


def with_realistic_deltas(ens: ProbabilisticEnsemble, scale: float = 0.3, seed: int = 0) -> ProbabilisticEnsemble:
    """A copy of ``ens`` whose predicted state deltas have a std of ``scale`` x the observation scale.

    A freshly initialised ensemble predicts deltas near 0.01, so the returns would hardly depend on the model
    and a precision check on them would be flattering; a fitted HalfCheetah model moves the state by a good
    fraction of its spread each step, which is what this rescaling of the head's mean columns imitates.
    """
    ens = copy.deepcopy(ens)
    gen = th.Generator().manual_seed(seed)
    with th.no_grad():
        input_mean, input_std = _buffers(ens)
        x = th.randn(2000, ens.in_dim, generator=gen) * input_std + input_mean
        mean, _ = ens.predict(x[:, : ens.obs_dim], x[:, ens.obs_dim :])
        factor = scale * input_std[0, : ens.obs_dim] / mean[..., : ens.obs_dim].std(dim=(0, 1)).clamp_min(1e-8)
        ens.weights[-1][..., : ens.obs_dim] *= factor
        ens.biases[-1][..., : ens.obs_dim] *= factor
    return ens


def return_accuracy(cfg: PlannerConfig, ens: ProbabilisticEnsemble, dtype: th.dtype, seed: int = 0) -> dict[str, float]:
    """Predicted returns of the same candidates (and the same noise) in ``dtype`` against float32.

    Run on :func:`with_realistic_deltas` of ``ens``, so that the model, not the exact reward terms, dominates.

    :return: ``rel_error`` = ||r - r32|| / ||r32||, ``error_over_spread`` = RMS error over the std of the fp32
        returns across candidates (what CEM ranks on), ``elite_overlap`` = shared fraction of the top-K sets
    """
    ens = with_realistic_deltas(ens, seed=seed)
    gen = th.Generator().manual_seed(seed)
    obs = _random_obs(ens, 1, cfg.obs_dim, gen)
    cand = th.rand(1, cfg.population_size, cfg.horizon, cfg.act_dim, generator=gen) * 2 - 1
    members = th.tensor([0]) if cfg.thompson else None
    results = {}
    for dt in (th.float32, dtype):
        ev = TrajectoryEvaluator(ens, half_cheetah_reward, None, cfg.num_particles, cfg.propagation, dtype=dt)
        with th.inference_mode():
            results[dt] = ev.evaluate(obs, cand, members, th.Generator().manual_seed(seed + 7))[0]
    return ranking_agreement(results[th.float32], results[dtype], cfg.num_elites)


def ranking_agreement(ref: th.Tensor, got: th.Tensor, num_elites: int) -> dict[str, float]:
    """How far returns ``got`` of N candidates are from the reference ``ref`` (both ``(N,)``), as CEM sees them.

    :return: ``rel_error`` = ||got - ref|| / ||ref||, ``error_over_spread`` = RMS error over the std of ``ref``
        across candidates (what CEM ranks on), ``elite_overlap`` = shared fraction of the top-``num_elites`` sets
    """
    k = min(num_elites, ref.numel())
    top_ref = set(ref.topk(k).indices.tolist())
    top_got = set(got.topk(k).indices.tolist())
    return {
        "rel_error": float((got - ref).norm() / ref.norm().clamp_min(1e-12)),
        "error_over_spread": float((got - ref).pow(2).mean().sqrt() / ref.std().clamp_min(1e-12)),
        "elite_overlap": len(top_ref & top_got) / k,
    }


def bench_planner(
    cfg: PlannerConfig, dtype: th.dtype = th.float32, n_envs: int = 1, repeats: int = 5, warmup: int = 2, seed: int = 0
) -> dict[str, Any]:
    """Time ``Planner.plan`` and the roofline of its model calls, interleaved.

    :param cfg: planner size
    :param dtype: compute dtype of the rollout matmuls (the roofline is timed in float32 and, if different, in it)
    :param n_envs: envs planned at once (observations ``(E, obs_dim)``; Thompson: one member per env)
    :param repeats: timed planning calls (the median is reported)
    :param warmup: untimed planning calls first
    :return: one JSON-able row
    """
    ens = make_ensemble(cfg, seed)
    planner = build_planner(cfg, ens, dtype)
    gen = th.Generator().manual_seed(seed)
    obs = _random_obs(ens, n_envs, cfg.obs_dim, gen)
    members = th.arange(n_envs) % cfg.ensemble_size if cfg.thompson else None
    mean = planner.initial_mean(n_envs)

    def plan() -> None:
        planner.plan(obs, mean, None, members, gen)

    shapes = _record_model_calls(ens, plan)
    for _ in range(max(warmup - 1, 0)):
        plan()
    roofs = {"float32": Roofline(ens, shapes, th.float32)}
    if dtype != th.float32:
        roofs[str(dtype).removeprefix("torch.")] = Roofline(ens, shapes, dtype)
    for roof in roofs.values():
        roof.run()  # warm-up: first-touch of buffers, oneDNN primitive creation

    plan_times: list[float] = []
    roof_times: dict[str, list[float]] = {k: [] for k in roofs}
    evals: list[int] = []
    for _ in range(repeats):
        before = planner.evaluator.model_evaluations
        plan_times.append(_time(plan))
        evals.append(planner.evaluator.model_evaluations - before)
        for key, roof in roofs.items():
            roof_times[key].append(_time(roof.run))

    t_plan = statistics.median(plan_times)
    evals_per_call = statistics.median(evals)
    row: dict[str, Any] = {
        "config": cfg.name,
        "dtype": str(dtype).removeprefix("torch."),
        "n_envs": n_envs,
        "threads": th.get_num_threads(),
        "plan_s": t_plan,
        "plan_s_per_env": t_plan / n_envs,
        "plan_s_all": plan_times,
        "model_calls_per_plan": len(shapes),
        "rows_per_call": sorted({s[0] * s[1] for s in shapes}),
        "call_shape": list(shapes[-1]),  # the later steps' calls (the first predicts each candidate once)
        "evals_per_plan": evals_per_call,
        "evals_per_s": evals_per_call / t_plan,
        "peak_mem_mib": float("nan"),  # filled in by plan_peak_memory after all timings
        "peak_mem_method": "",
    }
    for key, times in roof_times.items():
        t_roof = statistics.median(times)
        row[f"roofline_{key}_s"] = t_roof
        row[f"roofline_{key}_evals_per_s"] = roofs[key].rows / t_roof
        # Same rows computed in both (model_evaluations counts them as the roofline does): the time ratio is the
        # throughput ratio.
        row[f"fraction_of_{key}_roofline"] = t_roof / t_plan
    if dtype != th.float32:
        row.update({f"accuracy_{k}": v for k, v in return_accuracy(cfg, ens, dtype, seed).items()})
    return row


def plan_peak_memory(cfg: PlannerConfig, dtype: th.dtype = th.float32, n_envs: int = 1, seed: int = 0) -> tuple[float, str]:
    """Peak resident memory of one ``Planner.plan`` call above the memory before it (MiB), and how it was measured."""
    ens = make_ensemble(cfg, seed)
    planner = build_planner(cfg, ens, dtype)
    gen = th.Generator().manual_seed(seed)
    obs = th.randn(n_envs, cfg.obs_dim, generator=gen)
    members = th.arange(n_envs) % cfg.ensemble_size if cfg.thompson else None
    mean = planner.initial_mean(n_envs)
    planner.plan(obs, mean, None, members, gen)  # one-off costs (oneDNN primitives, lazy inits) outside the peak
    with PeakMemory() as mem:
        planner.plan(obs, mean, None, members, gen)
    return mem.peak_mib, mem.method


# ------------------------------------------------------------------------------------------- refit
def synthetic_transitions(
    n: int, obs_dim: int, act_dim: int, seed: int, obs_scales: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random but learnable transitions for refit timings: ``next = obs + tanh([obs, act] A) + noise``.

    :param obs_scales: give each observation dim its own scale in [0.1, 3] (as real states have)
    :return: ``obs``, ``actions``, ``next_obs`` as float32 arrays
    """
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    if obs_scales:
        obs = obs * rng.uniform(0.1, 3.0, size=obs_dim).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
    mix = rng.normal(scale=0.1, size=(obs_dim + act_dim, obs_dim)).astype(np.float32)
    next_obs = obs + np.tanh(np.concatenate([obs, actions], axis=1) @ mix)
    next_obs = next_obs + 0.01 * rng.normal(size=(n, obs_dim)).astype(np.float32)
    return obs, actions, next_obs


def fit_member_loop(
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    ensemble_size: int,
    hidden_sizes: tuple[int, ...],
    seed: int,
    **fit_kwargs: Any,
) -> list[FitReport]:
    """The baseline the batched refit is measured against: ``ensemble_size`` single-member fits, one after another."""
    reports = []
    for m in range(ensemble_size):
        th.manual_seed(seed + 1 + m)
        single = ProbabilisticEnsemble(obs.shape[1], actions.shape[1], ensemble_size=1, hidden_sizes=hidden_sizes)
        reports.append(single.fit(obs, actions, next_obs, rng=np.random.default_rng(seed + 1 + m), **fit_kwargs))
    return reports


def bench_refit(
    n_transitions: int = 10_000,
    epochs: int | None = None,
    batch_size: int | None = None,
    ensemble_size: int = 5,
    hidden_sizes: tuple[int, ...] = (200, 200, 200, 200),
    obs_dim: int = 17,
    act_dim: int = 6,
    seed: int = 0,
) -> dict[str, Any]:
    """One batched refit of ``ensemble_size`` members against as many single-member ensembles, one after another.

    Epochs and batch size default to the HalfCheetah-v5 YAML's ``model_epochs`` and ``batch_size``; patience is
    set above the epochs so that every epoch runs in both.
    """
    hp = load_hyperparams("HalfCheetah-v5")
    epochs = int(hp.get("model_epochs", 20)) if epochs is None else epochs
    batch_size = int(hp.get("batch_size", 256)) if batch_size is None else batch_size
    obs, actions, next_obs = synthetic_transitions(n_transitions, obs_dim, act_dim, seed)
    fit_kwargs = dict(epochs=epochs, batch_size=batch_size, patience=epochs + 1)

    # Warm-up of both paths (Adam's first step, allocator, oneDNN/MKL handles) so neither pays one-off costs.
    for size in (ensemble_size, 1):
        ProbabilisticEnsemble(obs_dim, act_dim, ensemble_size=size, hidden_sizes=hidden_sizes).fit(
            obs[:600], actions[:600], next_obs[:600], epochs=1, batch_size=batch_size
        )

    th.manual_seed(seed)
    batched = ProbabilisticEnsemble(obs_dim, act_dim, ensemble_size=ensemble_size, hidden_sizes=hidden_sizes)
    start = time.perf_counter()
    report = batched.fit(obs, actions, next_obs, rng=np.random.default_rng(seed), **fit_kwargs)  # type: ignore[arg-type]
    t_batched = time.perf_counter() - start

    start = time.perf_counter()
    loop_epochs = [r.epochs for r in fit_member_loop(obs, actions, next_obs, ensemble_size, hidden_sizes, seed, **fit_kwargs)]
    t_loop = time.perf_counter() - start
    return {
        "n_transitions": n_transitions,
        "ensemble_size": ensemble_size,
        "hidden_sizes": list(hidden_sizes),
        "epochs": epochs,
        "epochs_run_batched": report.epochs,
        "epochs_run_loop": loop_epochs,
        "batch_size": batch_size,
        "threads": th.get_num_threads(),
        "batched_s": t_batched,
        "loop_s": t_loop,
        "speedup": t_loop / t_batched,
        "batched_holdout_mse": report.holdout_mse,
    }


# ------------------------------------------------------------------------------------------- CLI
def _fmt_planner(rows: list[dict[str, Any]]) -> str:
    has_low = any("roofline_bfloat16_s" in r for r in rows)
    head = ["config", "dtype", "E", "s/action", "s/action/env", "M evals/s", "roofline fp32 M evals/s", "% of fp32 roofline"]
    if has_low:
        head += ["% of bf16 roofline", "bf16 rel. err.", "err/spread", "elite overlap"]
    head += ["peak MiB"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["config"],
            r["dtype"] + (" (default)" if r.get("is_default_dtype") else ""),
            str(r["n_envs"]),
            f"{r['plan_s']:.3f}",
            f"{r['plan_s_per_env']:.3f}",
            f"{r['evals_per_s'] / 1e6:.3f}",
            f"{r['roofline_float32_evals_per_s'] / 1e6:.3f}",
            f"{100 * r['fraction_of_float32_roofline']:.0f}%",
        ]
        if has_low:
            if "roofline_bfloat16_s" in r:
                cells += [
                    f"{100 * r['fraction_of_bfloat16_roofline']:.0f}%",
                    f"{100 * r['accuracy_rel_error']:.2f}%",
                    f"{r['accuracy_error_over_spread']:.3f}",
                    f"{r['accuracy_elite_overlap']:.2f}",
                ]
            else:
                cells += ["", "", "", ""]
        cells += [f"{r['peak_mem_mib']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _fmt_refit(r: dict[str, Any]) -> str:
    return "\n".join(
        [
            "| members | hidden | transitions | epochs | batch | batched fit s | loop of 1-member fits s | speed-up |",
            "|---|---|---|---|---|---|---|---|",
            f"| {r['ensemble_size']} | {'x'.join(map(str, r['hidden_sizes']))} | {r['n_transitions']} | {r['epochs']} | "
            f"{r['batch_size']} | {r['batched_s']:.2f} | {r['loop_s']:.2f} | {r['speedup']:.2f}x |",
        ]
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command line: ``planner`` or ``refit``; prints a markdown table and optionally writes JSON.

    :param argv: arguments (``sys.argv[1:]`` when ``None``)
    :return: what was written to JSON
    """
    parser = argparse.ArgumentParser(prog="python -m sb3_psmpc.benchmark", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("planner", help="planning time, evaluations/s and fraction of the roofline")
    p.add_argument("--configs", nargs="+", default=None, choices=sorted(PLANNER_CONFIGS))
    p.add_argument(
        "--dtype",
        nargs="+",
        default=["float32", "auto"],
        choices=[*sorted(_DTYPES), "auto"],
        help="auto: what PSMPC plans in by default on this machine (planning_dtype='auto')",
    )
    p.add_argument("--n-envs", nargs="+", type=int, default=None, help="per-env timing of the YAML config (and Thompson)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--tiny", action="store_true", help="only the tiny config (smoke test)")
    r = sub.add_parser("refit", help="batched ensemble fit vs a loop of single-member fits")
    r.add_argument("--transitions", type=int, default=None, help="default: 10,000 (300 with --tiny)")
    r.add_argument("--epochs", type=int, default=None, help="default: HalfCheetah-v5 model_epochs")
    r.add_argument("--tiny", action="store_true", help="small model and at most 300 transitions (smoke test)")
    for sp in (p, r):
        sp.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
        sp.add_argument("--json", default=None, help="write the results here")
        sp.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    at_least = {"threads": 1, "repeats": 1, "warmup": 0, "transitions": 2, "epochs": 1}
    for name, least in at_least.items():
        value = getattr(args, name, None)
        if value is not None and value < least:
            parser.error(f"--{name} must be >= {least}, got {value}")
    if any(n < 1 for n in getattr(args, "n_envs", None) or []):
        parser.error(f"--n-envs must be >= 1, got {args.n_envs}")
    if args.threads is not None:
        th.set_num_threads(args.threads)
    meta = {
        "torch": th.__version__,
        "threads": th.get_num_threads(),
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "mkldnn": th.backends.mkldnn.is_available(),
        "argv": sys.argv if argv is None else ["python", "-m", "sb3_psmpc.benchmark", *argv],
    }
    out: dict[str, Any] = {"meta": meta}
    if args.command == "planner":
        if args.tiny:
            if args.configs is not None:  # it ran the tiny row alone, without a word
                parser.error("--tiny runs the tiny config alone: pass --tiny or --configs, not both")
            configs = ["tiny"]
        elif args.configs is not None:
            configs = args.configs
        elif args.n_envs is not None:
            configs = ["yaml-halfcheetah", "yaml-halfcheetah-thompson"]
        else:
            configs = DEFAULT_CONFIGS
        default_dtype = str(auto_planning_dtype(th.device("cpu"))).removeprefix("torch.")
        meta["default_planning_dtype"] = default_dtype
        dtypes = list(dict.fromkeys(default_dtype if d == "auto" else d for d in args.dtype))
        rows = []
        for name in configs:
            for dt in dtypes:
                for n_envs in args.n_envs or [1]:
                    row = bench_planner(PLANNER_CONFIGS[name], _DTYPES[dt], n_envs, args.repeats, args.warmup, args.seed)
                    row["is_default_dtype"] = dt == default_dtype
                    rows.append(row)
                    print(_fmt_planner([row]).splitlines()[-1].replace("| nan |", "| (later) |"), flush=True)
        for row in rows:
            cfg = PLANNER_CONFIGS[row["config"]]
            peak = plan_peak_memory(cfg, _DTYPES[row["dtype"]], row["n_envs"], args.seed)
            row["peak_mem_mib"], row["peak_mem_method"] = peak
        out["planner"] = rows
        print()
        print(_fmt_planner(rows))
    else:
        if args.tiny and args.transitions is not None and args.transitions > 300:  # it was capped without a word
            parser.error(f"--tiny fits at most 300 transitions, got --transitions {args.transitions}")
        n_transitions = args.transitions if args.transitions is not None else 300 if args.tiny else 10_000
        kwargs: dict[str, Any] = {"n_transitions": n_transitions, "epochs": args.epochs, "seed": args.seed}
        if args.tiny:
            kwargs.update(epochs=args.epochs or 2, hidden_sizes=(16, 16))
        out["refit"] = bench_refit(**kwargs)
        print(_fmt_refit(out["refit"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
