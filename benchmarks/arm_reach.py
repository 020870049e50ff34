"""The 7-DoF arm experiment of issue #5 (paper Sec. V-A): final distance to goal of PSMPC, MPC and SAC.

    python benchmarks/arm_reach.py --algos psmpc mpc sac --seeds 0 1 2 --budget 15000 --out results/arm

Each run trains on ``sb3_psmpc/Arm7DoFReach-v0`` (150-step episodes, a random reachable goal each) with the YAML
config (PSMPC/MPC) or SB3's SAC defaults, and every ``--eval-freq`` steps runs ``--n-eval-episodes``
deterministic episodes on a separately seeded env (``seed + 1000``), recording the mean *final* distance of the
fingertip to the goal (the paper's measure) and the mean return. Rows are appended to ``results.csv`` as they
are made (a cut-short sweep keeps them); ``summary.md`` lists the last evaluation of each run.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import numpy as np

from sb3_psmpc.compare import deterministic_episode

ENV_ID = "sb3_psmpc/Arm7DoFReach-v0"
FIELDS = ["algo", "seed", "timesteps", "train_seconds", "final_distance", "final_distance_std", "eval_return"]


def evaluate_final_distance(model: Any, env: Any, n_episodes: int, seed: int) -> tuple[float, float, float]:
    """Mean and std of the last step's ``info["distance"]`` over deterministic episodes, and the mean return.

    Every evaluation plays the same goals: its first reset is seeded with ``seed``. (Until the thirty-third session
    the env was seeded once, so each evaluation point played the next episodes' goals of one stream.)
    """
    episodes = [deterministic_episode(model, env, seed=seed if i == 0 else None) for i in range(n_episodes)]
    distances = [float(e.last_info["distance"]) for e in episodes]
    return float(np.mean(distances)), float(np.std(distances)), float(np.mean([e.episode_return for e in episodes]))


def run(algo: str, seed: int, budget: int, eval_freq: int, n_eval_episodes: int, overrides: dict, out: str) -> None:
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_psmpc.envs  # noqa: F401  (registers the arm)
    from sb3_psmpc import MPC, PSMPC, load_hyperparams

    th.set_num_threads(int(os.environ.get("SB3_PSMPC_THREADS", "1")))
    env = make_vec_env(ENV_ID, n_envs=1, seed=seed)
    eval_env = gym.make(ENV_ID)
    if algo == "sac":
        model: Any = SAC("MlpPolicy", env, seed=seed, **overrides)
    else:
        kwargs = {**load_hyperparams(ENV_ID), **overrides}
        if algo == "mpc":
            kwargs.pop("exploration", None)
        model = (MPC if algo == "mpc" else PSMPC)("MlpPolicy", env, seed=seed, **kwargs)

    class FinalDistanceEval(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.start, self.eval_seconds = time.perf_counter(), 0.0

        def evaluate(self) -> None:
            began = time.perf_counter()
            dist, dist_std, ret = evaluate_final_distance(self.model, eval_env, n_eval_episodes, seed + 1000)
            row = [algo, seed, self.model.num_timesteps, round(began - self.start - self.eval_seconds, 1), dist, dist_std, ret]
            self.eval_seconds += time.perf_counter() - began
            new = not os.path.exists(os.path.join(out, "results.csv"))
            with open(os.path.join(out, "results.csv"), "a", newline="") as f:
                writer = csv.writer(f)
                if new:
                    writer.writerow(FIELDS)
                writer.writerow(row)
            print(dict(zip(FIELDS, row)), flush=True)

        def _on_step(self) -> bool:
            if self.n_calls % eval_freq == 0:
                self.evaluate()
            return True

    callback = FinalDistanceEval()
    model.learn(budget, callback=callback)
    if model.num_timesteps % eval_freq:
        callback.evaluate()


def summarize(out: str) -> str:
    with open(os.path.join(out, "results.csv")) as f:
        rows = list(csv.DictReader(f))
    last: dict[tuple[str, str], dict[str, str]] = {}
    for r in rows:
        key = (r["algo"], r["seed"])
        if key not in last or int(r["timesteps"]) >= int(last[key]["timesteps"]):
            last[key] = r
    lines = ["| algo | seed | steps | train s | final distance (m) | return |", "| --- | --- | --- | --- | --- | --- |"]
    for (algo, seed), r in sorted(last.items()):
        lines.append(
            f"| {algo} | {seed} | {r['timesteps']} | {float(r['train_seconds']):.0f} | "
            f"{float(r['final_distance']):.3f} ± {float(r['final_distance_std']):.3f} | {float(r['eval_return']):.1f} |"
        )
    for algo in sorted({a for a, _ in last}):
        finals = [float(r["final_distance"]) for (a, _), r in last.items() if a == algo]
        lines.append(f"| {algo} | mean of {len(finals)} | | | {np.mean(finals):.3f} ± {np.std(finals):.3f} | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["psmpc", "mpc", "sac"], choices=["psmpc", "mpc", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--budget", type=int, default=15_000)
    parser.add_argument("--eval-freq", type=int, default=3_000)
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--overrides", type=json.loads, default={}, help="JSON kwargs for PSMPC/MPC")
    parser.add_argument("--out", default="results/arm")
    parser.add_argument("--summarize-only", action="store_true")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if not args.summarize_only:
        jobs = [
            (algo, seed, args.budget, args.eval_freq, args.n_eval_episodes, args.overrides if algo != "sac" else {}, args.out)
            for algo in args.algos
            for seed in args.seeds
        ]
        if args.workers <= 1:
            for job in jobs:
                run(*job)
        else:
            with ProcessPoolExecutor(max_workers=args.workers) as pool:
                for future in as_completed([pool.submit(run, *job) for job in jobs]):
                    future.result()
    text = summarize(args.out)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(f"Command: {' '.join(sys.argv)}\n\n{text}\n")
    print(text)


if __name__ == "__main__":
    main()
