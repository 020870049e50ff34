"""Re-score saved distillation runs under the harness's current protocol: planner and actor of one saved model on
the same start states (the run's eval seeding, ``seed + EVAL_SEED_OFFSET``), against the random return there.

    python benchmarks/rescore_distill.py results/s3/distill_reacher/models/psmpc-actor_Reacher-v5_0.zip ...

The env id and seed come from the file name that ``benchmarks/distill.py`` gives its models
(``psmpc-actor_<env id with / as _>_<seed>.zip``); pass ``--env`` when the id itself holds an underscore.
"""

from __future__ import annotations

import argparse
import os
import re

import numpy as np
from distill import fraction_from_random, random_return
from stable_baselines3.common.env_util import make_vec_env

from sb3_psmpc.compare import EVAL_SEED_OFFSET, seeded_evaluation


def parse_name(path: str) -> tuple[str, int]:
    match = re.fullmatch(r"psmpc-actor_(.+)_(\d+)\.zip", os.path.basename(path))
    if match is None:
        raise ValueError(f"{path!r} is not named psmpc-actor_<env>_<seed>.zip; pass --env and --seed")
    return match.group(1), int(match.group(2))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+")
    parser.add_argument("--env", default=None, help="env id of every model (default: from the file name)")
    parser.add_argument("--seed", type=int, default=None, help="seed of every model (default: from the file name)")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    args = parser.parse_args(argv)

    import sb3_psmpc.envs  # noqa: F401
    from sb3_psmpc import PSMPC

    print("| model | env | seed | planner | actor | random | actor/planner (from random) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path in args.models:
        if args.env is not None and args.seed is not None:
            env_id, seed = args.env, args.seed
        else:
            env_id, seed = parse_name(path)
            env_id, seed = args.env or env_id, seed if args.seed is None else args.seed
        model = PSMPC.load(path, device="cpu")
        if model.actor is None:
            raise ValueError(f"{path} holds no distilled actor")
        eval_env = make_vec_env(env_id, n_envs=1, seed=seed + EVAL_SEED_OFFSET)
        planner, actor = (
            float(np.mean(seeded_evaluation(policy, eval_env, seed, args.n_eval_episodes)))
            for policy in (model.policy, model.actor)
        )
        base = random_return(env_id, args.n_eval_episodes, seed)
        frac = fraction_from_random(actor, planner, base)
        print(f"| {path} | {env_id} | {seed} | {planner:.2f} | {actor:.2f} | {base:.2f} | {frac:.2f} |", flush=True)


if __name__ == "__main__":
    main()
