"""One-step accuracy and predicted noise of the ensemble on InvertedPendulum-v5, per model-training option.

    python benchmarks/model_calibration.py --seed 0

Collects 1,500 training and 600 test transitions with a noisy balancing controller on the true env, fits the
InvertedPendulum YAML's ensemble (5 x 3x128, 40 epochs, batch 128) with raw or standardised delta targets and MSE or
NLL holdout selection, and prints per observation dim the mean absolute one-step error of the members' means on
the test set, the mean predicted standard deviation and the mean |true delta|. For a calibrated Gaussian the
predicted std is about 1.25x the mean absolute error.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch as th

from sb3_psmpc.dynamics import ProbabilisticEnsemble


def collect(env: gym.Env, n: int, seed: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs_list: list[np.ndarray] = []
    act_list: list[np.ndarray] = []
    next_list: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    while len(obs_list) < n:
        balance = 3.0 * (2.0 * obs[1] + 0.5 * obs[3] + 0.3 * obs[0])
        action = np.clip(np.array([balance]) + rng.normal(0, 1.0, 1), -3, 3).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        obs_list.append(obs)
        act_list.append(action)
        next_list.append(next_obs)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return (
        np.array(obs_list, dtype=np.float32),
        np.array(act_list, dtype=np.float32),
        np.array(next_list, dtype=np.float32),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    env = gym.make("InvertedPendulum-v5")
    rng = np.random.default_rng(args.seed)
    obs, act, nxt = collect(env, 1500, args.seed, rng)
    test_obs, test_act, test_next = collect(env, 600, args.seed + 1, rng)
    true_delta = np.abs(test_next - test_obs).mean(axis=0)
    print("mean |true delta| per dim: " + ", ".join(f"{v:.4g}" for v in true_delta))
    print("| targets | selection | abs. error per dim | predicted std per dim | std / error |")
    print("| --- | --- | --- | --- | --- |")
    for standardize in (False, True):
        for selection in ("mse", "nll"):
            th.manual_seed(args.seed)
            ens = ProbabilisticEnsemble(4, 1, ensemble_size=5, hidden_sizes=(128, 128, 128))
            ens.fit(
                obs, act, nxt, epochs=40, batch_size=128, rng=np.random.default_rng(args.seed),
                selection=selection, standardize_targets=standardize,
            )  # fmt: skip
            with th.no_grad():
                pw = ens.planning_weights(th.arange(5))
                rows = th.as_tensor(np.concatenate([test_obs, test_act], axis=1))[None].expand(5, -1, -1).contiguous()
                mean, logvar = ens.rollout_step(pw, rows)
                pred = th.as_tensor(test_obs)[None] + mean[..., :4]
                err = (pred - th.as_tensor(test_next)[None]).abs().mean(dim=(0, 1)).numpy()
                std = logvar[..., :4].mul(0.5).exp().mean(dim=(0, 1)).numpy()
            name = "standardised" if standardize else "raw"
            cells = [name, selection, *(", ".join(f"{v:.4g}" for v in x) for x in (err, std, std / err))]
            print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
