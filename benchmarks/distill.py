"""Distillation benchmark of issue #3 (the paper's Fig. 5): planner vs distilled actor, same runs.

    python benchmarks/distill.py --envs Pendulum-v1 InvertedPendulum-v5 Reacher-v5 --seeds 0 1 2 --out results/distill

Each run is PSMPC with ``distill=True`` and the env's YAML config at the sample-efficiency budget; every
``budget / --eval-points`` steps both the planner and the actor are evaluated on 10 deterministic episodes (same harness as
``benchmarks/sample_efficiency.py``). Then the action latency of each (one observation, CPU, median of 1,000
actor calls and of 20 planner calls) is measured on the final model in the same process, and printed as a ratio.
Writes ``results.csv``, ``latency.csv``, ``summary.md`` and ``planner_vs_actor.png``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_psmpc.compare import (
    EVAL_SEED_OFFSET,
    RunSpec,
    check_sweep_arguments,
    check_sweep_settings,
    read_earlier_results,
    run_many,
    seeded_evaluation,
    write_csv,
)

BUDGETS = {"Pendulum-v1": 2_000, "InvertedPendulum-v5": 3_000, "Reacher-v5": 5_000, "sb3_psmpc/Arm7DoFReach-v0": 15_000}


class UniformActions:
    """Acts like an SB3 model for :func:`~sb3_psmpc.compare.seeded_evaluation` (a VecEnv: one action per env's
    observation), with uniformly random actions drawn from (and seeded through) the action space."""

    def __init__(self, action_space: Any) -> None:
        self.action_space = action_space

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> tuple[Any, Any]:
        return np.stack([self.action_space.sample() for _ in range(len(obs))]), state


def random_return(env_id: str, episodes: int = 10, seed: int = 0) -> float:
    """Mean return of uniformly random actions (the baseline of "90% from random") in the harness's evaluation of
    run seed ``seed``, so from the same start states as every evaluation of that run."""
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_psmpc.envs  # noqa: F401

    eval_env = make_vec_env(env_id, n_envs=1)
    eval_env.action_space.seed(seed + EVAL_SEED_OFFSET)
    return float(np.mean(seeded_evaluation(UniformActions(eval_env.action_space), eval_env, seed, episodes)))


def fraction_from_random(actor: float, planner: float, random: float) -> float:
    """The actor's share of the planner's return, both measured from the random policy's (issue #3's target)."""
    return (actor - random) / (planner - random) if planner != random else float("nan")


def refit_again(model: Any) -> Callable[[Any, str], None]:
    """Snapshot, before a relabelling, of what every refit of that relabelling must start from: the actor, its
    optimiser, D' and the actor-fit clock (the clock ages D' under ``label_max_age``). The returned function puts
    them back, adds the given final labels to D' and refits the actor (``fit_on`` as in ``PSMPC.refit_actor``)."""
    weights, optimizer = copy.deepcopy(model.actor.state_dict()), copy.deepcopy(model.actor.optimizer.state_dict())
    chunks, fits = list(model.replay_buffer.label_chunks), model._actor_fits

    def refit(final_labels: Any, fit_on: str) -> None:
        model.actor.load_state_dict(weights)
        model.actor.optimizer.load_state_dict(optimizer)
        model._actor_fits = fits
        model.replay_buffer.label_chunks = chunks + [final_labels]
        model.refit_actor(fit_on)

    return refit


def latency(model_path: str, env_id: str, n_actor: int = 1000, n_planner: int = 20) -> tuple[float, float]:
    """Median seconds per single-observation action of the actor and of the planner of a saved model."""
    from sb3_psmpc import PSMPC

    return latency_of(PSMPC.load(model_path, device="cpu"), env_id, n_actor, n_planner)


def latency_of(model: Any, env_id: str, n_actor: int = 1000, n_planner: int = 20) -> tuple[float, float]:
    """Median seconds per single-observation action of ``model``'s actor and of its planner."""
    import gymnasium as gym

    import sb3_psmpc.envs  # noqa: F401

    obs, _ = gym.make(env_id).reset(seed=0)
    assert model.actor is not None

    def median_time(fn, n: int) -> float:
        times = []
        for _ in range(n):
            began = time.perf_counter()
            fn()
            times.append(time.perf_counter() - began)
        return float(np.median(times))

    for _ in range(10):
        model.actor.predict(obs, deterministic=True)
    actor_s = median_time(lambda: model.actor.predict(obs, deterministic=True), n_actor)
    model.policy.predict(obs, deterministic=True)
    planner_s = median_time(lambda: model.policy.predict(obs, deterministic=True), n_planner)
    return actor_s, planner_s


def plot(rows, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r.env_id for r in rows})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, env_id in zip(axes[0], envs):
        for algo, label in (("psmpc-actor/planner", "PSMPC planner"), ("psmpc-actor", "distilled actor")):
            runs = [r for r in rows if r.env_id == env_id and r.algo == algo]
            steps = sorted({r.timesteps for r in runs})
            mean = np.array([np.mean([r.eval_mean for r in runs if r.timesteps == s]) for s in steps])
            std = np.array([np.std([r.eval_mean for r in runs if r.timesteps == s]) for s in steps])
            ax.plot(steps, mean, marker="o", label=label)
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set(title=env_id, xlabel="env steps", ylabel="eval return")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["Pendulum-v1", "InvertedPendulum-v5", "Reacher-v5"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--budget", type=int, default=None, help="override every env's budget (smoke runs)")
    parser.add_argument("--eval-points", type=int, default=2, help="evaluations per run, the last at the budget")
    parser.add_argument(
        "--overrides", type=json.loads, default={}, help='JSON kwargs for PSMPC, e.g. \'{"relabel": "executed+member"}\''
    )
    parser.add_argument("--out", default="results/distill")
    args = parser.parse_args(argv)
    check_sweep_arguments(parser, args, list(BUDGETS))

    os.makedirs(args.out, exist_ok=True)
    csv_path = os.path.join(args.out, "results.csv")
    # Earlier runs in --out are kept and summarised with these (their random baseline with this --n-eval-episodes):
    # they must have been made with the same settings.
    earlier = read_earlier_results(args.out)
    check_sweep_settings(parser, args, earlier, BUDGETS)
    specs = []
    for env_id in args.envs:
        budget = args.budget if args.budget is not None else BUDGETS[env_id]
        for seed in args.seeds:
            specs.append(
                RunSpec(
                    "psmpc-actor",
                    env_id,
                    seed,
                    budget,
                    max(budget // args.eval_points, 1),
                    args.n_eval_episodes,
                    dict(args.overrides),
                    log_dir=os.path.join(args.out, "models"),
                    progress_csv=os.path.join(args.out, "progress.csv"),
                    eval_points=args.eval_points,
                )
            )
    # Runs of an earlier call into the same folder (other envs or seeds) are kept, not overwritten.
    this_call = {(spec.env_id, spec.seed) for spec in specs}
    kept = [r for r in earlier if (r.env_id, r.seed) not in this_call]
    new_path = os.path.join(args.out, "results_new.csv")
    rows = run_many(specs, args.workers, csv_path=new_path, initial_rows=kept)
    write_csv(rows, csv_path)

    lat_path = os.path.join(args.out, "latency.csv")
    lat_rows = []
    if os.path.exists(lat_path):
        with open(lat_path) as f:
            for r in csv.DictReader(f):
                if (r["env_id"], int(r["seed"])) not in this_call:
                    lat_rows.append(
                        (
                            r["env_id"],
                            int(r["seed"]),
                            float(r["actor_s"]),
                            float(r["planner_s"]),
                            float(r["planner_over_actor"]),
                        )
                    )
    for spec in specs:
        path = os.path.join(args.out, "models", f"psmpc-actor_{spec.env_id.replace('/', '_')}_{spec.seed}.zip")
        actor_s, planner_s = latency(path, spec.env_id)
        lat_rows.append((spec.env_id, spec.seed, actor_s, planner_s, planner_s / actor_s))
    lat_rows.sort(key=lambda r: (r[0], r[1]))
    with open(lat_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["env_id", "seed", "actor_s", "planner_s", "planner_over_actor"])
        writer.writerows(lat_rows)

    lines = [
        "| env | seed | planner return | actor return | random return | actor/planner (from random) | actor s | planner s "
        "| ratio |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    # Per run: the harness re-seeds each run's eval env (seed + EVAL_SEED_OFFSET) at every evaluation.
    random_returns = {(env_id, seed): random_return(env_id, args.n_eval_episodes, seed) for env_id, seed, *_ in lat_rows}
    for env_id, seed, actor_s, planner_s, ratio in lat_rows:
        final = max(r.timesteps for r in rows if r.env_id == env_id and r.seed == seed)
        planner = next(
            r.eval_mean
            for r in rows
            if (r.env_id, r.seed, r.timesteps, r.algo) == (env_id, seed, final, "psmpc-actor/planner")
        )
        actor = next(
            r.eval_mean for r in rows if (r.env_id, r.seed, r.timesteps, r.algo) == (env_id, seed, final, "psmpc-actor")
        )
        base = random_returns[(env_id, seed)]
        frac = fraction_from_random(actor, planner, base)
        lines.append(
            f"| {env_id} | {seed} | {planner:.1f} | {actor:.1f} | {base:.1f} | {frac:.2f} | {actor_s:.2e} | {planner_s:.3f} | "
            f"{ratio:.0f}x |"
        )
    text = "\n".join(lines)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(f"Command: {' '.join(sys.argv)}\n\n{text}\n")
    try:
        plot(rows, os.path.join(args.out, "planner_vs_actor.png"))
    except ImportError:
        pass
    print(text)


if __name__ == "__main__":
    main()
