"""The planner's ceiling: our CEM/iCEM optimizer with the MuJoCo simulator itself as the model.

    python benchmarks/oracle_planner.py --env Pusher-v5 --configs cem:300:30:3:20 cem:500:50:5:25 --episodes 3

Each config ``optimizer:population:elites:iterations:horizon`` plans every action of a few deterministic episodes
(env seeded ``--seed``, as the sample-efficiency harness seeds its eval env) with the same optimizer and the same
planning reward as PSMPC (``sb3_psmpc.rewards``, looked up by env id), but scores each candidate by rolling it
out in an exact copy of the env's simulator (``mujoco.rollout``, the env's frame skip) instead of the learned
ensemble. What it tells: if a config fails here, no model can make it succeed, and a bigger planner is needed; if it
succeeds here and PSMPC with that config does not, the learned model is what falls short. Prints each config's
returns and the env's reward parts (``reward_*`` of ``info``), summed over the episode.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch as th
from mujoco import rollout

from sb3_psmpc.compare import deterministic_episode
from sb3_psmpc.planning import Planner, make_optimizer
from sb3_psmpc.rewards import get_reward_spec, resolve_reward_fn


class SimulatorPlanner:
    """``predict`` like an SB3 policy, planning with the env's own simulator (one env, no vectorisation)."""

    def __init__(
        self,
        env: gym.Env,
        optimizer_name: str,
        population: int,
        elites: int,
        iterations: int,
        horizon: int,
        reward: str | None = None,
        optimizer_kwargs: dict[str, float] | None = None,
    ):
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"the oracle planner needs a Box action space, got {env.action_space}")
        mujoco_env: Any = env.unwrapped  # a MuJoCo env: model, data, frame_skip, _get_obs
        self.env = mujoco_env
        spec = get_reward_spec(env.spec.id if env.spec is not None else None)
        if spec is None:
            raise ValueError(f"no reward function for {env.spec}")
        self.reward_fn, self.termination_fn = resolve_reward_fn(reward) or spec.reward_fn, spec.termination_fn
        low = th.as_tensor(env.action_space.low, dtype=th.float32)
        high = th.as_tensor(env.action_space.high, dtype=th.float32)
        # PSMPC's planner for its warm start (initial mean, shift); the simulator replaces its evaluator.
        optimizer = make_optimizer(optimizer_name, population, elites, iterations, **(optimizer_kwargs or {}))
        self.planner = Planner(None, optimizer, low, high, horizon)  # type: ignore[arg-type]
        self.model = self.env.model
        self.scratch = mujoco.MjData(self.model)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.frame_skip = self.env.frame_skip
        self.mean: th.Tensor | None = None
        self.kept: th.Tensor | None = None  # iCEM's elites carried from one call to the next, as PSMPC does
        self.generator = th.Generator().manual_seed(0)
        self.obs_now: th.Tensor | None = None  # set by predict: what the env observes now

    def _observations(self, states: np.ndarray, before_last_substep: np.ndarray) -> np.ndarray:
        """The env's observation after each env step, from its full-physics state and the state one substep earlier.

        After ``mj_step`` the joint state is the new one, but body positions (``xpos``, which ``get_body_com``
        reads) were computed at the start of the last substep: the env observes that mix, and so must this.
        """
        real_data = self.env.data
        out = []
        try:
            self.env.data = self.scratch  # _get_obs reads self.data
            for state, earlier in zip(states, before_last_substep):
                mujoco.mj_setState(self.model, self.scratch, earlier, self.spec)
                mujoco.mj_kinematics(self.model, self.scratch)  # body positions, as of the last substep's start
                mujoco.mj_setState(self.model, self.scratch, state, self.spec)  # qpos, qvel; xpos left as it is
                out.append(self.env._get_obs())
        finally:
            self.env.data = real_data
        return np.asarray(out, dtype=np.float32)

    def rollout_observations(self, samples: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``(obs, next_obs)`` of each step of each candidate ``samples[0]`` (``(P, H, A)``), simulated from now."""
        _, population, horizon, _ = samples.shape
        start = np.empty(mujoco.mj_stateSize(self.model, self.spec))
        mujoco.mj_getState(self.model, self.env.data, start, self.spec)
        controls = np.repeat(samples[0].numpy().astype(np.float64), self.frame_skip, axis=1)
        states, _ = rollout.rollout(self.model, self.scratch, start[None], controls)
        # Every substep's state, the start first: env step t ends at substep (t + 1) * frame_skip.
        substeps = np.concatenate([np.broadcast_to(start, (population, 1, start.size)), states], axis=1)
        after = substeps[:, self.frame_skip :: self.frame_skip]
        before_last = substeps[:, self.frame_skip - 1 : horizon * self.frame_skip : self.frame_skip]
        flat = population * horizon
        next_obs = th.as_tensor(self._observations(after.reshape(flat, -1), before_last.reshape(flat, -1)))
        next_obs = next_obs.view(population, horizon, -1)
        assert self.obs_now is not None
        obs = th.cat([self.obs_now.expand(population, 1, -1), next_obs[:, :-1]], dim=1)
        return obs, next_obs

    def _objective(self, samples: th.Tensor) -> th.Tensor:
        _, population, horizon, _ = samples.shape
        obs, next_obs = self.rollout_observations(samples)
        total = th.zeros(population)
        alive = th.ones(population, dtype=th.bool)
        for t in range(horizon):
            reward = self.reward_fn(obs[:, t], samples[0, :, t], next_obs[:, t])
            total += th.where(alive, reward, th.zeros_like(reward))
            if self.termination_fn is not None:
                alive &= ~self.termination_fn(obs[:, t], samples[0, :, t], next_obs[:, t])
        return total[None]

    def predict(self, obs, state=None, episode_start=None, deterministic=True):  # type: ignore[no-untyped-def]
        self.obs_now = th.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, -1)  # the env's own observation
        planner = self.planner
        if self.mean is None or (episode_start is not None and bool(episode_start[0])):
            self.mean, self.kept = planner.initial_mean(1), None
        result = planner.optimizer.optimize(
            self._objective, self.mean, planner.action_low, planner.action_high, self.kept, self.generator
        )
        self.mean, self.kept = planner.shift(result.next_mean), result.kept_elites
        return result.solution[0, 0].numpy(), None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pusher-v5")
    parser.add_argument(
        "--configs", nargs="+", default=["cem:300:30:3:20"], help="optimizer:population:elites:iterations:horizon"
    )
    parser.add_argument("--reward", default=None, help="plan with this named planning reward (sb3_psmpc.rewards)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--optimizer-kwargs", type=json.loads, default=None, help="JSON for the optimizer, e.g. '{\"beta\": 0.0}'"
    )
    parser.add_argument("--max-episode-steps", type=int, default=None, help="cut each episode here (default: the env's)")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    for config in args.configs:
        name, population, elites, iterations, horizon = config.split(":")
        env = gym.make(args.env, max_episode_steps=args.max_episode_steps)
        planner = SimulatorPlanner(
            env, name, int(population), int(elites), int(iterations), int(horizon), args.reward, args.optimizer_kwargs
        )
        began = time.perf_counter()
        seeds = [args.seed] + [None] * (args.episodes - 1)  # the harness's start states, first one seeded
        results = [deterministic_episode(planner, env, seed=seed) for seed in seeds]
        returns = [round(r.episode_return, 2) for r in results]
        parts = {k: round(float(np.mean([r.reward_parts.get(k, 0.0) for r in results])), 2) for k in results[0].reward_parts}
        seconds = (time.perf_counter() - began) / sum(r.steps for r in results)
        print(
            f"{args.env} {config} {json.dumps(args.optimizer_kwargs or {})} (planning reward {args.reward or 'env'}): "
            f"returns {returns}, "
            f"mean {np.mean(returns):.2f} +- {np.std(returns):.2f}; "
            f"mean parts {parts}; {seconds:.2f} s per step",
            flush=True,
        )


if __name__ == "__main__":
    main()
