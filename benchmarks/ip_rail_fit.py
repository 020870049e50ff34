"""How much InvertedPendulum's rail impacts cost the model's fit, and what a better fit does to the planner.

    python benchmarks/ip_rail_fit.py --seeds 1 2 --out results/ip_rail_fit

For each seed, trains PSMPC as the sample-efficiency harness does (``sb3_psmpc.compare``'s env seeding and YAML
config, plus ``--overrides``; no evaluations, which do not change training) unless ``--out`` already holds the
model and its replay buffer, then prints:
- how many stored transitions touch the rail (``sb3_psmpc.rewards.inverted_pendulum_off_rail`` drops them);
- the one-step error of the trained model and of fresh fits of its buffer, with and without those transitions,
  against the simulator: relative RMSE per observation dim (error RMSE / std of the true deltas) on 1,000
  off-rail buffer states with their actions plus noise, each stepped from its exact state in MuJoCo.
"""

from __future__ import annotations

import argparse
import json
import os

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_psmpc import PSMPC
from sb3_psmpc.buffers import Transitions
from sb3_psmpc.compare import RunSpec, _make_model, overrides_tag
from sb3_psmpc.dynamics import ProbabilisticEnsemble
from sb3_psmpc.rewards import inverted_pendulum_off_rail

ENV_ID = "InvertedPendulum-v5"
BUDGET = 3000


def trained(seed: int, overrides: dict, out: str) -> PSMPC:
    # Named by the overrides too: a cached model was loaded whatever --overrides said.
    path = os.path.join(out, f"psmpc_s{seed}_{overrides_tag(overrides)}")
    if not os.path.exists(path + ".zip"):
        spec = RunSpec("psmpc", ENV_ID, seed, BUDGET, BUDGET, overrides=overrides)
        model = _make_model(spec, make_vec_env(ENV_ID, n_envs=1, seed=seed))
        model.learn(BUDGET)
        model.save(path)
        model.save_replay_buffer(path + "_buffer")
    model = PSMPC.load(path)
    model.load_replay_buffer(path + "_buffer")
    return model


def true_deltas(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """One env step from each exact state (InvertedPendulum's observation is its qpos and qvel)."""
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    deltas = []
    for o, u in zip(obs, actions):
        env.set_state(o[:2].astype(np.float64), o[2:].astype(np.float64))  # type: ignore[attr-defined]
        next_obs, *_ = env.step(u)
        deltas.append(next_obs - o)
    return np.array(deltas)


def relative_rmse(ensemble: ProbabilisticEnsemble, obs: np.ndarray, actions: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    with th.no_grad():
        mean, _ = ensemble.predict(th.as_tensor(obs), th.as_tensor(actions))
    predicted = mean[:, :, : obs.shape[1]].mean(dim=0).numpy()
    return np.sqrt(((predicted - deltas) ** 2).mean(axis=0)) / deltas.std(axis=0)


def fresh_fit(model: PSMPC, data: Transitions, epochs: int) -> tuple[ProbabilisticEnsemble, int]:
    """A new ensemble of the model's shape (seeded: both fits start from the same weights) fitted once on ``data``
    with the run's fit options.

    Until the thirty-third session this deep-copied the trained ensemble and called ``reset_parameters`` on its
    submodules, of which it has none (its weights are ``ParameterList`` s): every "fresh fit" went on from the
    trained weights.
    """
    trained_ensemble = model.policy.ensemble
    th.manual_seed(0)
    ensemble = ProbabilisticEnsemble(
        trained_ensemble.obs_dim,
        trained_ensemble.action_dim,
        trained_ensemble.ensemble_size,
        trained_ensemble.hidden_sizes,
        trained_ensemble.activation,
        learn_reward=trained_ensemble.learn_reward,
    )
    learning_rate = float(model.policy.model_learning_rate)
    optimizer = th.optim.Adam(ensemble.parameters(), lr=learning_rate, weight_decay=model.weight_decay)
    report = ensemble.fit(
        data.obs,
        data.actions,
        data.next_obs,
        data.rewards,
        optimizer=optimizer,
        epochs=epochs,
        batch_size=model.batch_size,
        learning_rate=learning_rate,
        holdout_ratio=model.holdout_ratio,
        patience=20,
        loss_type=model.model_loss,
        bootstrap=model.bootstrap,
        selection=model.model_selection,
        standardize_targets=model.standardize_targets,
        rng=np.random.default_rng(1),
    )
    return ensemble, report.epochs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--overrides", default='{"policy_kwargs": {"net_arch": [128, 128, 128], "warm_start": false}}')
    parser.add_argument("--epochs", type=int, default=200, help="most epochs of each fresh fit (patience 20)")
    parser.add_argument("--out", default="results/ip_rail_fit")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    for seed in args.seeds:
        model = trained(seed, json.loads(args.overrides), args.out)
        data = model.replay_buffer.all_transitions()
        keep = inverted_pendulum_off_rail(data.obs, data.actions, data.next_obs)
        deltas = data.next_obs - data.obs
        print(
            f"seed {seed}: {len(keep)} transitions, {int((~keep).sum())} at the rail; largest |delta| (x, th, xd, thd) "
            f"{np.abs(deltas[~keep]).max(axis=0).round(3)} at the rail, {np.abs(deltas[keep]).max(axis=0).round(3)} off it, "
            f"std off it {deltas[keep].std(axis=0).round(3)}"
        )
        rng = np.random.default_rng(0)
        rows = rng.choice(np.flatnonzero(keep & (np.abs(data.obs[:, 1]) < 0.15)), 1000)
        obs = data.obs[rows]
        actions = np.clip(data.actions[rows] + rng.normal(0.0, 0.3, data.actions[rows].shape), -3, 3).astype(np.float32)
        deltas = true_deltas(obs, actions)
        error = relative_rmse(model.policy.ensemble, obs, actions, deltas)
        print(f"  trained model:              relative RMSE {error.round(4)}")
        for name, subset in (("every transition", data), ("rail dropped", data.select(keep))):
            ensemble, epochs = fresh_fit(model, subset, args.epochs)
            error = relative_rmse(ensemble, obs, actions, deltas)
            print(f"  fresh fit, {name:16s} relative RMSE {error.round(4)} ({epochs} epochs)")


if __name__ == "__main__":
    main()
