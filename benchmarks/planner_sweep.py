"""Is the planner or the model the limit? One trained model, evaluated under several optimizer settings.

    python benchmarks/planner_sweep.py --env Reacher-v5 --train-steps 2500 --seed 0 \
        --train-overrides '{"population_size": 200, "num_elites": 20}' \
        --configs cem:200:20:3 cem:400:40:5 icem:200:20:3 icem:400:40:5 cem:200:20:5 cem:400:40:3 cem:300:30:4

Trains PSMPC with the env's YAML config for ``--train-steps`` (or loads ``--model``), then, for each
``optimizer:population:elites:iterations[:key=value,...]`` (the optional part: the optimizer's own arguments, e.g.
``icem:150:15:3:beta=1.0,population_decay=1.0``), runs ``--episodes`` deterministic episodes on an env seeded
``seed + 1000`` (the same episodes for every config) and prints the mean return, its ``reward_*`` parts from the
env's info (Reacher: distance and control), and the planning time per step.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium as gym
import numpy as np
import torch as th

import sb3_psmpc.envs  # noqa: F401  (our env ids)
from sb3_psmpc import PSMPC, load_hyperparams
from sb3_psmpc.compare import deterministic_episode, overrides_tag
from sb3_psmpc.planning import make_optimizer


def evaluate(model: PSMPC, env: gym.Env, episodes: int, seed: int) -> dict[str, float]:
    began, evals_before = time.perf_counter(), model.policy.planner.evaluator.model_evaluations
    # The harness's start states: the first reset seeded. (A reset(seed=) before it, until the thirty-third session,
    # made the episodes start states 2 to N + 1 of that seeding.)
    results = [deterministic_episode(model, env, seed=seed if i == 0 else None) for i in range(episodes)]
    steps = sum(r.steps for r in results)
    summary = {"return": float(np.mean([r.episode_return for r in results]))}
    for key in results[0].reward_parts:
        summary[key] = float(np.mean([r.reward_parts[key] for r in results]))
    summary["ms_per_step"] = 1e3 * (time.perf_counter() - began) / steps
    summary["evals_per_step"] = (model.policy.planner.evaluator.model_evaluations - evals_before) / steps
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Reacher-v5")
    parser.add_argument("--train-steps", type=int, default=2500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-overrides", type=json.loads, default={}, help="JSON kwargs replacing the YAML's in training")
    parser.add_argument("--model", default=None, help="a saved PSMPC model to evaluate instead of training one")
    parser.add_argument("--configs", nargs="+", default=["cem:200:20:3", "cem:400:40:5"])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorter evaluation episodes (cheap checks)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="results/planner_sweep")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    # Named by the training overrides too: a model cached under the same env, seed and steps was loaded whatever
    # --train-overrides said.
    tag = f"_{overrides_tag(args.train_overrides)}" if args.train_overrides else ""
    path = args.model or os.path.join(args.out, f"{args.env.replace('/', '_')}_s{args.seed}_{args.train_steps}{tag}")
    if args.model is None and not os.path.exists(path + ".zip"):
        model = PSMPC("MlpPolicy", args.env, seed=args.seed, **{**load_hyperparams(args.env), **args.train_overrides})
        model.learn(args.train_steps)
        model.save(path)
    model = PSMPC.load(path, device="cpu")
    env = gym.make(args.env, max_episode_steps=args.max_episode_steps) if args.max_episode_steps else gym.make(args.env)
    print("| optimizer | population | elites | iterations | options | return | parts | ms/step | model evals/step |")
    print("|---|---|---|---|---|---|---|---|---|")
    for config in args.configs:
        name, population, elites, iterations, *extra = config.split(":")
        options = {key: float(value) for key, value in (item.split("=") for item in extra[0].split(","))} if extra else {}
        model.policy.planner.optimizer = make_optimizer(name, int(population), int(elites), int(iterations), **options)
        result = evaluate(model, env, args.episodes, args.seed + 1000)
        parts = ", ".join(f"{k.removeprefix('reward_')} {v:.2f}" for k, v in result.items() if k.startswith("reward_"))
        print(
            f"| {name} | {population} | {elites} | {iterations} | {extra[0] if extra else ''} | {result['return']:.2f} | "
            f"{parts} | "
            f"{result['ms_per_step']:.0f} | {result['evals_per_step']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
