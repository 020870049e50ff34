"""Refit the actor of a saved PSMPC run in other ways, without retraining (issue #3's distillation target).

Loads a model and its replay buffer (with D') as ``benchmarks/final_relabel.py --save`` writes them, scores the
loaded actor and the planner, then has the final planner label the buffer's most recent ``--states`` states along
their episodes (:meth:`~sb3_psmpc.PSMPC.relabel_with_final_planner`; the labelling is done once) and scores one
actor per ``--refits`` entry, each refitted from the loaded actor and optimiser: ``final:E`` on the final labels
alone, ``kept:E`` on them plus every label D' kept, both for E epochs. ``--states`` of the buffer's size relabels
all of D with the final planner. Fractions are from the random policy's return on the same start states. The
last refit's actor and the planner are timed at the end (one observation, median of 1,000 and 20 calls).

The labelling is the slow part (about an hour for the arm's 15,000 states at one thread): ``--save-labels PATH``
writes the final labels to an ``.npz`` (``states``, ``labels``), and ``--labels PATH`` refits from such a file
instead of labelling again (every ``--refits`` entry then starts from the loaded actor; ``--states`` is unused).
Such a refit draws its minibatches afresh, so it repeats a refit of the labelling run in distribution, not bit for
bit; an entry given twice is fitted twice (its second columns end in ``_r2``), which measures that spread.

``--fresh-actor`` refits a newly initialised actor of the loaded one's size instead (its own optimiser), and
``--actor-features NAME`` does so with those extra inputs (``ActorPolicy(obs_features=NAME)``, e.g.
``arm_fingertip_to_goal``), whose input layer the loaded actor lacks.

    python benchmarks/refit_saved.py --model results/final_relabel/models/sb3_psmpc_Arm7DoFReach-v0_1 --seed 1 \
        --states 15000 --refits final:100 kept:100 final:300 --out results/refit_saved/s1.csv \
        --save-labels results/refit_saved/s1.npz
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from distill import fraction_from_random, latency_of, random_return, refit_again  # noqa: E402


def parse_refit(text: str) -> tuple[str, int]:
    fit_on, _, epochs = text.partition(":")
    if fit_on not in ("final", "kept") or not epochs.isdigit():
        raise argparse.ArgumentTypeError(f"a refit is final:EPOCHS or kept:EPOCHS, got {text!r}")
    return fit_on, int(epochs)


def read_labels(path: str, actor: Any) -> tuple[np.ndarray, np.ndarray]:
    """States and labels that ``--save-labels`` wrote, checked against the actor's spaces."""
    with np.load(path) as saved:
        if "states" not in saved or "labels" not in saved:
            raise ValueError(f"{path} holds {sorted(saved.files)}, not the 'states' and 'labels' that --save-labels writes")
        states, labels = saved["states"].astype(np.float32), saved["labels"].astype(np.float32)
    obs_dim, act_dim = actor.observation_space.shape[0], actor.action_space.shape[0]
    if states.ndim != 2 or labels.ndim != 2 or states.shape != (len(labels), obs_dim) or labels.shape[1] != act_dim:
        raise ValueError(
            f"{path}: states {states.shape} and labels {labels.shape} do not fit the model's actor "
            f"(observations of {obs_dim}, actions of {act_dim}, one label per state)"
        )
    return states, labels


def run(
    model_stem: str,
    env_id: str,
    seed: int,
    states: int,
    refits: list[tuple[str, int]],
    n_eval: int,
    labels_path: str | None = None,
    save_labels: str | None = None,
    fresh_actor: bool = False,
    actor_features: str | None = None,
) -> dict[str, Any]:
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_psmpc.envs  # noqa: F401  (our own env ids)
    from sb3_psmpc import PSMPC, ActorPolicy
    from sb3_psmpc.buffers import LabelChunk
    from sb3_psmpc.compare import EVAL_SEED_OFFSET, seeded_evaluation

    th.set_num_threads(int(os.environ.get("SB3_PSMPC_THREADS", "1")))
    model = PSMPC.load(model_stem + ".zip", device="cpu")
    model.load_replay_buffer(model_stem + "_buffer.pkl")
    assert model.actor is not None
    eval_env = make_vec_env(env_id, n_envs=1, seed=seed + EVAL_SEED_OFFSET)
    base = random_return(env_id, n_eval, seed)
    planner = float(np.mean(seeded_evaluation(model.policy, eval_env, seed, n_eval)))

    def actor_return() -> float:
        return float(np.mean(seeded_evaluation(model.actor, eval_env, seed, n_eval)))

    row: dict[str, Any] = dict(env_id=env_id, seed=seed, states=states, planner=planner, random=base)
    row["actor_loaded"] = actor_return()
    fresh = fresh_actor or actor_features is not None  # the loaded actor has no input layer for the features
    row["refit_from"] = "fresh" if fresh else "loaded"
    row["actor_features"] = actor_features or ""
    if fresh:
        params = {**model.actor._get_constructor_parameters(), "obs_features": actor_features}
        model.policy.actor = ActorPolicy(**params).to(model.device)
    epochs = model.actor_epochs
    refit = refit_again(model)  # every refit starts from the loaded actor, its optimiser and D'
    if labels_path is None:
        began = time.perf_counter()
        model.actor_epochs = refits[0][1]
        model.relabel_with_final_planner(states, fit_on=refits[0][0])  # labels once, and runs the first refit
        row["relabel_s"] = time.perf_counter() - began
        final_labels = model.replay_buffer.label_chunks[-1]
    else:
        final_labels = LabelChunk(model._actor_fits, *read_labels(labels_path, model.actor), final=True)
        row["relabel_s"], row["states"] = float("nan"), len(final_labels.states)  # labelled by an earlier run
    if save_labels is not None:
        np.savez(save_labels, states=final_labels.states, labels=final_labels.labels)
    row["final_states"] = len(final_labels.states)
    for index, (fit_on, refit_epochs) in enumerate(refits):
        if index > 0 or labels_path is not None:
            model.actor_epochs = refit_epochs
            refit(final_labels, fit_on)
        actor = actor_return()
        entry = name = f"{fit_on}_{refit_epochs}"
        repeat = 1
        while f"actor_{name}" in row:  # the same entry again: its own columns
            repeat += 1
            name = f"{entry}_r{repeat}"
        row[f"actor_{name}"] = actor
        row[f"fraction_{name}"] = fraction_from_random(actor, planner, base)
    row["fraction_loaded"] = fraction_from_random(row["actor_loaded"], planner, base)
    # Of the last refit's actor (its features included) and the planner, one observation each, in this run.
    row["actor_s"], row["planner_s"] = latency_of(model, env_id)
    row["planner_over_actor"] = row["planner_s"] / row["actor_s"]
    model.actor_epochs = epochs
    print(json.dumps(row), flush=True)
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="path stem of the saved model: STEM.zip and STEM_buffer.pkl")
    parser.add_argument("--env", default="sb3_psmpc/Arm7DoFReach-v0")
    parser.add_argument("--seed", type=int, required=True, help="the run's seed (picks the evaluation start states)")
    parser.add_argument("--states", type=int, default=3000, help="most recent buffer states the final planner labels")
    parser.add_argument("--refits", nargs="+", type=parse_refit, default=[("final", 100), ("kept", 100)])
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--out", default="results/refit_saved/results.csv")
    parser.add_argument("--labels", default=None, help="refit from the final labels an earlier --save-labels wrote")
    parser.add_argument("--save-labels", default=None, help="write the final labels to this .npz")
    parser.add_argument("--fresh-actor", action="store_true", help="refit a newly initialised actor, not the loaded one")
    parser.add_argument("--actor-features", default=None, help="refit a fresh actor with these obs_features")
    args = parser.parse_args(argv)
    if args.save_labels is not None:  # made before the hour of labelling, not after it
        os.makedirs(os.path.dirname(os.path.abspath(args.save_labels)), exist_ok=True)
    row = run(
        args.model,
        args.env,
        args.seed,
        args.states,
        args.refits,
        args.n_eval_episodes,
        args.labels,
        args.save_labels,
        args.fresh_actor,
        args.actor_features,
    )
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        writer.writeheader()
        writer.writerow(row)


if __name__ == "__main__":
    main()
