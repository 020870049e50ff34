"""bf16 against fp32 planning on *trained* models: is the faster dtype accurate enough to be the default?

    python benchmarks/bf16_trained.py --models Pendulum-v1=results/.../model.zip InvertedPendulum-v5=... --states 8

The planner benchmark's accuracy check (``sb3_psmpc.benchmark.return_accuracy``, same metrics:
``ranking_agreement``) runs on a synthetic ensemble;
this one loads saved PSMPC models, collects real states along one deterministic fp32 episode (env seeded
``--seed``), and at each state plans with the model's own planner config in two ways:

* **per CEM iteration**: every candidate population the fp32 planner scores is also scored in bf16 with the same
  particle noise; reported: relative error of the returns, RMS error over the candidates' spread (what CEM ranks
  on), and the shared fraction of the top-``num_elites`` sets. Both modes: the whole ensemble (``propagation``,
  evaluation) and one fixed member (Thompson sampling, training).
* **per decision**: the first action of a full bf16 plan against the fp32 plan from the same warm start and seed,
  next to the fp32 plan with a different seed (the planner's own sampling noise, the yardstick); distances are
  RMS over action dims, in units of the action range.
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np
import torch as th

import sb3_psmpc.envs  # noqa: F401  (registers the arm)
from sb3_psmpc import PSMPC
from sb3_psmpc.benchmark import ranking_agreement
from sb3_psmpc.planning import Planner, TrajectoryEvaluator


class TwinEvaluator:
    """Scores with fp32 for the optimizer, and records how bf16 scores the same candidates with the same noise."""

    def __init__(self, fp32: TrajectoryEvaluator, low: TrajectoryEvaluator, num_elites: int) -> None:
        self.fp32, self.low, self.num_elites = fp32, low, num_elites
        self.records: list[tuple[float, float, float]] = []

    def prepare_weights(self, members: th.Tensor | None, device: th.device):  # type: ignore[no-untyped-def]
        return self.fp32.prepare_weights(members, device)

    def evaluate(self, obs, samples, members=None, generator=None, weights=None):  # type: ignore[no-untyped-def]
        state = generator.get_state()
        ref = self.fp32.evaluate(obs, samples, members, generator, weights)
        got = self.low.evaluate(obs, samples, members, th.Generator().set_state(state))
        for r, g in zip(ref, got):
            agreement = ranking_agreement(r, g, self.num_elites)
            self.records.append((agreement["rel_error"], agreement["error_over_spread"], agreement["elite_overlap"]))
        return ref


def collect_states(model: PSMPC, env_id: str, seed: int, n_states: int, max_steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(obs, warm-start mean)`` at ``n_states`` evenly spaced steps of one deterministic fp32 episode."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    visited, state, start = [], None, True
    for _ in range(max_steps):
        mean = model.policy.initial_state(1)[0] if state is None else state[0]
        visited.append((np.asarray(obs, dtype=np.float32)[None], mean))
        action, state = model.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
        start = False
        if terminated or truncated:
            break
    picks = np.linspace(0, len(visited) - 1, min(n_states, len(visited))).round().astype(int)
    return [visited[i] for i in picks]


def check_model(env_id: str, path: str, seed: int, n_states: int, max_steps: int) -> dict[str, float]:
    # fp32 whatever the model was saved with: a model saved with planning_dtype="auto" plans in bf16 on this CPU,
    # and the reference (and the episode the states come from) must not be.
    model = PSMPC.load(path, env=gym.make(env_id), device="cpu", planning_dtype="float32")
    policy = model.policy
    ev32 = policy.evaluator
    if ev32.prepare_weights(None, th.device("cpu")).dtype != th.float32:
        raise RuntimeError(f"{path}: the reference evaluator does not plan in float32")
    ev16 = TrajectoryEvaluator(  # the reference's every setting but the dtype (the terminal cost and risk too)
        ev32.ensemble,
        ev32.reward_fn,
        ev32.termination_fn,
        ev32.num_particles,
        ev32.propagation,
        th.bfloat16,
        ev32.frozen_dims,
        ev32.risk_aversion,
        ev32.terminal_cost,
    )
    twin = TwinEvaluator(ev32, ev16, policy.num_elites)
    base = policy.planner

    def planner(evaluator) -> Planner:  # type: ignore[no-untyped-def]
        return Planner(evaluator, base.optimizer, base.action_low, base.action_high, base.horizon)

    states = collect_states(model, env_id, seed, n_states, max_steps)
    act_range = (base.action_high - base.action_low).clamp_min(1e-8)
    d_low, d_seed = [], []
    records: dict[str, list] = {"ensemble": [], "member": []}
    for obs_np, mean_np in states:
        obs, mean = th.as_tensor(obs_np), th.as_tensor(mean_np)
        for mode, members in (("ensemble", None), ("member", th.tensor([0]))):
            twin.records = []
            planner(twin).plan(obs, mean.clone(), None, members, th.Generator().manual_seed(0))  # type: ignore[arg-type]
            records[mode] += twin.records
        first = {}
        for name, ev, s in (("fp32", ev32, 0), ("fp32_seed1", ev32, 1), ("bf16", ev16, 0)):
            result = planner(ev).plan(obs, mean.clone(), None, None, th.Generator().manual_seed(s))
            first[name] = result.solution[0, 0]
        d_low.append(float((((first["bf16"] - first["fp32"]) / act_range) ** 2).mean().sqrt()))
        d_seed.append(float((((first["fp32_seed1"] - first["fp32"]) / act_range) ** 2).mean().sqrt()))
    out: dict[str, float] = {"states": len(states)}
    for mode, recs in records.items():
        arr = np.asarray(recs)
        out[f"{mode}_rel_error_mean"] = float(arr[:, 0].mean())
        out[f"{mode}_rel_error_max"] = float(arr[:, 0].max())
        out[f"{mode}_err_over_spread_mean"] = float(arr[:, 1].mean())
        out[f"{mode}_elite_overlap_mean"] = float(arr[:, 2].mean())
        out[f"{mode}_elite_overlap_min"] = float(arr[:, 2].min())
    out["first_action_bf16_vs_fp32"] = float(np.mean(d_low))
    out["first_action_seed1_vs_seed0"] = float(np.mean(d_seed))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", required=True, help="ENV_ID=path/to/model.zip")
    parser.add_argument("--states", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--json")
    args = parser.parse_args()
    th.set_num_threads(1)
    results = {}
    header = (
        "| env | states | ensemble: rel. err. (mean / max) | err/spread | elite overlap (mean / min) "
        "| member: rel. err. (mean / max) | err/spread | elite overlap (mean / min) "
        "| first action: bf16 vs fp32 | fp32 seed 1 vs seed 0 |"
    )
    print(header)
    print("|" + "---|" * 10)
    for item in args.models:
        env_id, path = item.split("=", 1)
        r = check_model(env_id, path, args.seed, args.states, args.max_steps)
        results[env_id] = {"path": path, **r}
        cells = [env_id, str(r["states"])]
        for mode in ("ensemble", "member"):
            cells += [
                f"{100 * r[f'{mode}_rel_error_mean']:.2f}% / {100 * r[f'{mode}_rel_error_max']:.2f}%",
                f"{r[f'{mode}_err_over_spread_mean']:.3f}",
                f"{r[f'{mode}_elite_overlap_mean']:.2f} / {r[f'{mode}_elite_overlap_min']:.2f}",
            ]
        cells += [f"{r['first_action_bf16_vs_fp32']:.3f}", f"{r['first_action_seed1_vs_seed0']:.3f}"]
        print("| " + " | ".join(cells) + " |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
