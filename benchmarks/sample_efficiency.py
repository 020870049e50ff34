"""Sample-efficiency benchmark of issue #2: PSMPC, MPC and SAC in one harness, at the issue's budgets.

    python benchmarks/sample_efficiency.py --envs Pendulum-v1 InvertedPendulum-v5 --seeds 0 1 2 --out results/se

Each run: the env's YAML config (PSMPC/MPC) or SB3's SAC defaults, the same seeds, ``EvalCallback``-style
evaluation of 10 deterministic episodes on a separately seeded env at half the budget and at the budget.
Writes ``results.csv`` (every evaluation), ``summary.md`` (final returns, targets, wall-clock per env step) and
``curves.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from sb3_psmpc.compare import (
    ALGOS,
    EvalRow,
    RunSpec,
    check_sweep_arguments,
    check_sweep_settings,
    plot,
    read_earlier_results,
    run_many,
    summarize,
    write_csv,
)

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
    parser.add_argument("--algos", nargs="+", default=["psmpc", "sac", "mpc"], choices=ALGOS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument(
        "--overrides", type=json.loads, default={}, help='JSON kwargs for PSMPC/MPC, e.g. \'{"optimizer": "icem"}\''
    )
    parser.add_argument("--out", default="results/sample_efficiency")
    parser.add_argument("--log-dir", default=None, help="TensorBoard logs and each run's final model go here")
    parser.add_argument("--summarize-only", action="store_true", help="rebuild summary.md and the plot from results.csv")
    parser.add_argument(
        "--order",
        choices=["algo", "env"],
        default="algo",
        help="job order: every env of an algo first ('algo'), or every algo of an env first ('env')",
    )
    parser.add_argument(
        "--budget",
        type=int,
        default=None,
        help="env steps per run instead of the env's budget (e.g. SAC at 100,000 on Pusher-v5, the issue's bar)",
    )
    parser.add_argument(
        "--eval-points",
        type=int,
        default=2,
        help="evaluations per run: the first multiples of budget // eval_points, the last at the budget",
    )
    args = parser.parse_args(argv)
    check_sweep_arguments(parser, args, list(TARGETS), needs_budgets=not args.summarize_only)

    csv_path = os.path.join(args.out, "results.csv")
    # Rows of an earlier (cut-short) sweep into the same folder are kept; finished runs are not repeated, so the
    # folder's runs must have been made with these settings (a finished CEM run would stand for an iCEM one).
    previous = read_earlier_results(args.out)
    if not args.summarize_only:
        check_sweep_settings(parser, args, previous, {env_id: budget for env_id, (budget, _) in TARGETS.items()})
    elif not previous:  # it reads results.csv (and a cut-short sweep's results_new.csv), not progress.csv
        parser.error(f"--summarize-only: {args.out} holds no results.csv or results_new.csv rows to summarise")

    def budget_of(env_id: str) -> int | None:
        return args.budget if args.budget is not None else TARGETS.get(env_id, (None, None))[0]

    def run_budget(env_id: str) -> int:  # an env of this sweep: checked above to have one
        budget = budget_of(env_id)
        assert budget is not None
        return budget

    def reached_budget(row: EvalRow) -> bool:
        budget = budget_of(row.env_id)
        return budget is not None and row.timesteps >= budget

    finished = {(r.algo, r.env_id, r.seed) for r in previous if reached_budget(r)}
    if args.summarize_only:
        rows = previous
    else:
        # Jobs in priority order, so a cut-short sweep has the first ones complete.
        if args.order == "algo":
            keys = [(a, e, s) for a in args.algos for e in args.envs for s in args.seeds]
        else:
            keys = [(a, e, s) for e in args.envs for a in args.algos for s in args.seeds]
        specs = [
            RunSpec(
                algo,
                env_id,
                seed,
                run_budget(env_id),
                run_budget(env_id) // args.eval_points,
                args.n_eval_episodes,
                dict(args.overrides) if algo != "sac" else {},
                log_dir=args.log_dir,
                progress_csv=os.path.join(args.out, "progress.csv"),
                eval_points=args.eval_points,
            )
            for algo, env_id, seed in keys
            if (algo, env_id, seed) not in finished
        ]
        kept = [r for r in previous if (r.algo, r.env_id, r.seed) in finished]
        os.makedirs(args.out, exist_ok=True)
        new_path = os.path.join(args.out, "results_new.csv")
        rows = run_many(specs, args.workers, csv_path=new_path, initial_rows=kept)
        write_csv(rows, csv_path)

    lines = [summarize(rows), "", "| env | PSMPC target | PSMPC seeds meeting it |", "| --- | --- | --- |"]
    for env_id, (budget, target) in TARGETS.items():
        # At the target's budget: a sweep run with a larger --budget has its last rows later, where no target is set.
        ran = [r for r in rows if r.env_id == env_id and r.algo == "psmpc"]
        finals = {r.seed: r.eval_mean for r in ran if r.timesteps == budget}
        if not ran or target is None:
            continue
        if not finals:  # said, not left out: a missing line read as if the env had not been run
            evaluated = sorted({r.timesteps for r in ran})
            verdict = f"not evaluated at its budget of {budget} steps (evaluated at {evaluated})"
            lines.append(f"| {env_id} | >= {target} | {verdict} |")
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
