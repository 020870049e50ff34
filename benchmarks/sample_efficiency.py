"""Sample-efficiency benchmark of issue #2: PSMPC, MPC and SAC in one harness, at the issue's budgets.

    python benchmarks/sample_efficiency.py --envs Pendulum-v1 InvertedPendulum-v5 --seeds 0 1 2 --out results/se

Each run: the env's YAML config (PSMPC/MPC) or SB3's SAC defaults, the same seeds, ``EvalCallback``-style
evaluation of 10 deterministic episodes on a separately seeded env at half the budget and at the budget.
Writes ``results.csv`` (every evaluation), ``summary.md`` (final returns, targets, wall-clock per env step) and
``curves.png``.
"""

from __future__ import annotations

import argparse
import os
import sys

from sb3_psmpc.compare import RunSpec, plot, read_csv, run_many, summarize

# env id: (budget in env steps, PSMPC target mean return over seeds, each seed meeting it)
TARGETS = {
    "Pendulum-v1": (2_000, -200.0),
    "InvertedPendulum-v5": (3_000, 950.0),
    "Reacher-v5": (5_000, -5.0),
    "Pusher-v5": (10_000, None),  # target: SAC's return after 100,000 steps in the same harness
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(TARGETS))
    parser.add_argument("--algos", nargs="+", default=["psmpc", "sac", "mpc"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--out", default="results/sample_efficiency")
    parser.add_argument("--summarize-only", action="store_true", help="rebuild summary.md and the plot from results.csv")
    args = parser.parse_args(argv)

    csv_path = os.path.join(args.out, "results.csv")
    if args.summarize_only:
        rows = read_csv(csv_path)
    else:
        # Jobs in priority order: every env's PSMPC first, then the baselines, so a cut-short sweep has them.
        specs = [
            RunSpec(algo, env_id, seed, TARGETS[env_id][0], TARGETS[env_id][0] // 2, args.n_eval_episodes)
            for algo in args.algos
            for env_id in args.envs
            for seed in args.seeds
        ]
        os.makedirs(args.out, exist_ok=True)
        rows = run_many(specs, args.workers, csv_path=csv_path)

    lines = [summarize(rows), "", "| env | PSMPC target | PSMPC seeds meeting it |", "| --- | --- | --- |"]
    for env_id, (budget, target) in TARGETS.items():
        finals = {r.seed: r.eval_mean for r in rows if r.env_id == env_id and r.algo == "psmpc" and r.timesteps >= budget}
        if not finals or target is None:
            continue
        met = sum(v >= target for v in finals.values())
        lines.append(f"| {env_id} | >= {target} | {met}/{len(finals)} |")
    text = "\n".join(lines)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(f"Command: {' '.join(sys.argv)}\n\n{text}\n")
    try:
        plot(rows, os.path.join(args.out, "curves.png"))
    except ImportError:
        pass
    print(text)


if __name__ == "__main__":
    main()
