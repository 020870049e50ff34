"""The actor before and after its final relabelling, in the same run (issue #3's distillation target).

Each run trains PSMPC with ``distill=True`` (the env's YAML plus ``--overrides``) to the env's budget with Algorithm
2's own last fit, evaluates the planner and the actor (the harness's seeded deterministic episodes), then calls
``relabel_with_final_planner(--states)``: the buffer's most recent states labelled by the final planner along
their episodes, and the actor refitted on them alone. The actor is evaluated again from the same start states.
Then the actor is put back as it was before that refit and refitted on the same final labels together with every
label the run kept (``refit_actor("kept")``, what ``final_relabel_fit="kept"`` does), and evaluated a third time:
two refits of one labelling. Fractions are from the random policy's return on those start states, as in
``benchmarks/distill.py``.

    python benchmarks/final_relabel.py --env InvertedPendulum-v5 --seeds 0 1 2 --states 3000 --out results/final_relabel
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from distill import BUDGETS, fraction_from_random, latency_of, random_return, refit_again  # noqa: E402


def run(
    env_id: str, seed: int, budget: int, states: int, n_eval: int, overrides: dict[str, Any], save_dir: str | None = None
) -> dict[str, Any]:
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_psmpc.envs  # noqa: F401  (our own env ids)
    from sb3_psmpc.compare import EVAL_SEED_OFFSET, RunSpec, _make_model, seeded_evaluation

    th.set_num_threads(int(os.environ.get("SB3_PSMPC_THREADS", "1")))
    # The harness's own construction (the YAML, the overrides, distill=True); the relabelling is called below,
    # after the "before" scores.
    spec = RunSpec("psmpc-actor", env_id, seed, budget, budget, n_eval, {**overrides, "final_relabel_states": 0})
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    eval_env = make_vec_env(env_id, n_envs=1, seed=seed + EVAL_SEED_OFFSET)
    model = _make_model(spec, env)
    began = time.perf_counter()
    model.learn(budget)
    train_s = time.perf_counter() - began
    if save_dir is not None:  # the trained model and its D (with D'), to refit the actor again without retraining
        stem = os.path.join(save_dir, f"{env_id.replace('/', '_')}_{seed}")
        model.save(stem + ".zip")
        model.save_replay_buffer(stem + "_buffer.pkl")
    planner = float(np.mean(seeded_evaluation(model.policy, eval_env, seed, n_eval)))
    actor_before = float(np.mean(seeded_evaluation(model.actor, eval_env, seed, n_eval)))
    refit = refit_again(model)  # the "kept" refit starts from the actor as it is before the first refit
    began = time.perf_counter()
    model.relabel_with_final_planner(states, fit_on="final")
    relabel_s = time.perf_counter() - began
    actor_after = float(np.mean(seeded_evaluation(model.actor, eval_env, seed, n_eval)))
    refit(model.replay_buffer.label_chunks[-1], "kept")
    actor_after_kept = float(np.mean(seeded_evaluation(model.actor, eval_env, seed, n_eval)))
    base = random_return(env_id, n_eval, seed)
    actor_s, planner_s = latency_of(model, env_id)  # issue #3's ratio, in the same run
    row = dict(
        env_id=env_id,
        seed=seed,
        budget=budget,
        states=states,
        planner=planner,
        actor_before=actor_before,
        actor_after=actor_after,
        actor_after_kept=actor_after_kept,
        random=base,
        fraction_before=fraction_from_random(actor_before, planner, base),
        fraction_after=fraction_from_random(actor_after, planner, base),
        fraction_after_kept=fraction_from_random(actor_after_kept, planner, base),
        train_s=train_s,
        relabel_s=relabel_s,
        actor_s=actor_s,
        planner_s=planner_s,
        planner_over_actor=planner_s / actor_s,
    )
    print(json.dumps(row), flush=True)
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--budget", type=int, default=None, help="env steps (default: the distillation benchmark's)")
    parser.add_argument("--states", type=int, default=3000, help="most recent buffer states the final planner labels")
    parser.add_argument("--n-eval-episodes", type=int, default=5)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--overrides", type=json.loads, default={}, help="JSON kwargs for PSMPC")
    parser.add_argument("--out", default="results/final_relabel")
    parser.add_argument("--save", action="store_true", help="save each trained model and replay buffer in --out/models")
    args = parser.parse_args(argv)
    if args.overrides.get("final_fresh_actor"):  # "before" must be Algorithm 2's own last fit, not a fresh one
        parser.error("--overrides final_fresh_actor: this script scores the run's own actor first; use benchmarks/distill.py")
    budget = args.budget or BUDGETS[args.env]
    save_dir = os.path.join(args.out, "models") if args.save else None
    if save_dir is not None:
        os.makedirs(save_dir, exist_ok=True)
    jobs = [(args.env, seed, budget, args.states, args.n_eval_episodes, args.overrides, save_dir) for seed in args.seeds]
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            rows = list(pool.map(run, *zip(*jobs)))
    else:
        rows = [run(*job) for job in jobs]
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "results.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(
        "| seed | planner | actor before | after (final labels) | after (kept labels) | random | fraction before | "
        "final | kept | train s | relabel s | planner / actor latency |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['seed']} | {r['planner']:.1f} | {r['actor_before']:.1f} | {r['actor_after']:.1f} | "
            f"{r['actor_after_kept']:.1f} | {r['random']:.1f} | {r['fraction_before']:.2f} | {r['fraction_after']:.2f} | "
            f"{r['fraction_after_kept']:.2f} | {r['train_s']:.0f} | {r['relabel_s']:.0f} | {r['planner_over_actor']:.0f}x |"
        )


if __name__ == "__main__":
    main()
