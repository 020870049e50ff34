"""Why InvertedPendulum's planner lost the pole under distillation: the planning reward, not the model.

    python benchmarks/ip_planning_reward.py --out results/ip_planning_reward --max-steps 1000

Trains PSMPC on InvertedPendulum-v5 with ``benchmarks/distill.py``'s settings (seed 0, YAML config, the tuned
distillation options; not the same model as the harness's, since there are no interleaved evaluations here) unless
``--out`` already holds the saved model, then plans with that one model under several centring terms
``-w_x x_cart^2 - w_v v_cart^2`` (``0.1,0`` is the YAML's ``inverted_pendulum_centered``) added to the env's reward,
and prints each variant's returns on the same deterministic episodes (env seeded 1000), with the largest one-step
error of the model's cart prediction (x and its velocity, away from the rail at |x| = 1) along the first episode:
is the model wrong, or the plan?
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

import gymnasium as gym
import numpy as np
import torch as th

from sb3_psmpc import PSMPC, load_hyperparams
from sb3_psmpc.compare import deterministic_episode
from sb3_psmpc.planning import make_optimizer
from sb3_psmpc.rewards import inverted_pendulum_reward, inverted_pendulum_termination

ENV_ID = "InvertedPendulum-v5"
DISTILL = {
    "distill": True,
    "relabel": "executed+member",
    "actor_epochs": 100,
    "label_max_age": 2,
    "label_states_per_iter": 400,
}


def centring_reward(w_x: float, w_v: float):  # type: ignore[no-untyped-def]
    def reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return inverted_pendulum_reward(obs, action, next_obs) - w_x * next_obs[:, 0] ** 2 - w_v * next_obs[:, 2] ** 2

    return reward


def rail_termination(rail: float):  # type: ignore[no-untyped-def]
    """The env's termination, plus the cart beyond ``|x| > rail`` (the model never learns the rail's contact)."""

    def termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return inverted_pendulum_termination(obs, action, next_obs) | (next_obs[:, 0].abs() > rail)

    return termination


def run_episode(model: PSMPC, env: gym.Env, seed: int | None = None) -> tuple[float, float]:
    """One deterministic episode: its return and the largest one-step error of the predicted cart x and velocity."""
    worst = [0.0]

    def check(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, terminated: bool) -> None:
        if max(abs(obs[0]), abs(next_obs[0])) >= 0.95:
            return  # the rail's contact at |x| = 1 is no fault of the plan
        with th.no_grad():
            mean, _ = model.policy.ensemble.predict(
                th.as_tensor(obs[None], dtype=th.float32), th.as_tensor(np.atleast_2d(action), dtype=th.float32)
            )
        predicted = mean[:, 0, : len(obs)].mean(dim=0).numpy()
        worst[0] = max(worst[0], float(np.abs(predicted - (next_obs - obs))[[0, 2]].max()))

    result = deterministic_episode(model, env, on_step=check, seed=seed)
    return result.episode_return, worst[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/ip_planning_reward")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights", nargs="+", default=["0.1,0", "0.1,0.1"], help="w_x,w_v pairs")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=None, help="plan with this horizon instead of the trained model's")
    parser.add_argument(
        "--rails", nargs="+", type=float, default=[0.0], help="plan as if |x_cart| > rail ended the episode (0: off)"
    )
    parser.add_argument("--optimizer", default=None, help="plan with optimizer:population:elites:iterations instead")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"model_s{args.seed}")
    if not os.path.exists(path + ".zip"):
        kwargs = {**load_hyperparams(ENV_ID), **DISTILL, "seed": args.seed}
        print("training:", json.dumps(kwargs))
        PSMPC("MlpPolicy", ENV_ID, **kwargs).learn(3000).save(path)
    model = PSMPC.load(path, env=gym.make(ENV_ID))
    if args.horizon is not None:
        model.policy.planner.horizon = args.horizon
    if args.optimizer is not None:
        name, population, elites, iterations = args.optimizer.split(":")
        model.policy.planner.optimizer = make_optimizer(name, int(population), int(elites), int(iterations))
    for pair, rail in itertools.product(args.weights, args.rails):
        w_x, w_v = (float(w) for w in pair.split(","))
        model.policy.evaluator.reward_fn = centring_reward(w_x, w_v)
        model.policy.evaluator.termination_fn = rail_termination(rail) if rail > 0 else inverted_pendulum_termination
        env = gym.make(ENV_ID, max_episode_steps=args.max_steps)
        # The harness's start states (seeded first reset); a reset(seed=) before it shifted them by one episode.
        results = [run_episode(model, env, seed=1000 if i == 0 else None) for i in range(args.episodes)]
        returns = [r for r, _ in results]
        horizon = model.policy.planner.horizon
        print(
            f"horizon {horizon}, w_x {w_x:g}, w_v {w_v:g}, rail {rail:g}: returns {returns}, "
            f"largest one-step cart error {results[0][1]:.4f}"
        )


if __name__ == "__main__":
    main()
