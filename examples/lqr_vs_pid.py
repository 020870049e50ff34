"""Reproduce the paper's Fig. 1: PID vs LQR with a *learned* linear model on the MuJoCo point mass.

1. Drive ``sb3_psmpc/PointMass-v0`` with random forces and record noisy ``(x_t, u_t, x_{t+1})``
   (Gaussian measurement noise on the state, actuator noise on the applied force).
2. Fit ``x_{t+1} = A' x_t + B' u_t`` by least squares and compare with the exact discretisation
   of the physics the simulator implements.
3. Move the mass from the origin to a fixed target with a hand-set PID and with LQR designed on the
   identified ``A', B'``; plot position vs time and report settling time and final error.

Run: ``python examples/lqr_vs_pid.py --out lqr_vs_pid.png`` (a few seconds).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")  # headless: the figure is only written to a file
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

import sb3_psmpc.envs  # noqa: E402,F401  (registers the environments)
from sb3_psmpc.control import PID, dlqr, fit_linear_dynamics  # noqa: E402
from sb3_psmpc.envs import POINT_MASS_ID, PointMassEnv  # noqa: E402


@dataclass
class Rollout:
    """Closed-loop trajectory of one controller."""

    name: str
    times: NDArray[np.float64]
    positions: NDArray[np.float64]
    forces: NDArray[np.float64]
    settling_time: float | None
    final_error: float


def collect_data(
    env: gym.Env, n_steps: int, state_noise: float, force_noise: float, rng: np.random.Generator, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Random-force excitation with noisy measurements.

    :param env: the point-mass environment (with its time limit).
    :param n_steps: number of transitions to record.
    :param state_noise: std of the Gaussian noise on each measured state entry.
    :param force_noise: std of the Gaussian noise added to the *applied* force (the recorded one is the command).
    :param rng: noise / command generator.
    :param seed: environment seed of the first reset.
    :return: measured states, commanded forces, measured next states; shapes (N, 4), (N, 2), (N, 4).
    """
    states, actions, next_states = [], [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(n_steps):
        command = rng.uniform(-1.0, 1.0, size=2)
        applied = np.clip(command + force_noise * rng.standard_normal(2), -1.0, 1.0)
        next_obs, _, terminated, truncated, _ = env.step(applied.astype(np.float32))
        states.append(obs[:4])
        actions.append(command)
        next_states.append(next_obs[:4])
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    x = np.array(states)
    # Each measured state gets its own noise draw, as a sensor would give.
    x_noisy = x + state_noise * rng.standard_normal(x.shape)
    xn_noisy = np.array(next_states) + state_noise * rng.standard_normal(x.shape)
    return x_noisy, np.array(actions), xn_noisy


def settling_time(times: NDArray[np.float64], errors: NDArray[np.float64], tolerance: float) -> float | None:
    """First time after which the error stays within ``tolerance`` for the rest of the run.

    :param times: sample times, shape (T,).
    :param errors: distances to the target, shape (T,).
    :param tolerance: settling band.
    :return: the settling time, or ``None`` if the error is still outside the band at the end.
    """
    outside = np.nonzero(errors > tolerance)[0]
    if outside.size == 0:
        return float(times[0])
    if outside[-1] == len(errors) - 1:
        return None
    return float(times[outside[-1] + 1])


def run_controller(
    env: gym.Env, name: str, policy: Any, target: NDArray[np.float64], horizon: int, tolerance: float, seed: int
) -> Rollout:
    """Run ``policy(obs) -> force`` from rest at the origin towards ``target``.

    :param env: the point-mass environment.
    :param name: label.
    :param policy: callable mapping the observation to a force.
    :param target: target position, shape (2,).
    :param horizon: number of control steps.
    :param tolerance: settling band for :func:`settling_time`.
    :param seed: reset seed.
    :return: the rollout.
    """
    obs, _ = env.reset(seed=seed, options={"target": target, "position": (0.0, 0.0)})
    dt = cast(PointMassEnv, env.unwrapped).dt
    positions, forces = [obs[:2].copy()], []
    for _ in range(horizon):
        force = np.clip(policy(obs), -1.0, 1.0)
        obs, _, terminated, truncated, _ = env.step(force.astype(np.float32))
        positions.append(obs[:2].copy())
        forces.append(force)
        if terminated or truncated:
            break
    pos = np.array(positions)
    times = dt * np.arange(len(pos), dtype=np.float64)
    errors = np.linalg.norm(pos - target, axis=1)
    return Rollout(name, times, pos, np.array(forces), settling_time(times, errors, tolerance), float(errors[-1]))


def plot(rollouts: list[Rollout], target: NDArray[np.float64], out: str) -> None:
    """Position vs time of each controller, one panel per axis.

    :param rollouts: trajectories to draw.
    :param target: target position.
    :param out: PNG path.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=False)
    for axis, ax in enumerate(axes):
        for rollout, style in zip(rollouts, ("-", "--")):
            ax.plot(rollout.times, rollout.positions[:, axis], style, lw=2, label=rollout.name)
        ax.axhline(target[axis], color="k", lw=1, ls=":", label="target")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{'xy'[axis]} position [m]")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("Point mass position control: PID vs LQR with learned linear dynamics")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point.

    :param argv: arguments (``sys.argv[1:]`` when ``None``).
    :return: identification errors and per-controller results, for scripted use.
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="lqr_vs_pid.png", help="PNG file for the position plot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-steps", type=int, default=2000, help="random-force transitions for identification")
    parser.add_argument("--state-noise", type=float, default=0.005, help="std of the state measurement noise")
    parser.add_argument("--force-noise", type=float, default=0.05, help="std of the actuator noise")
    parser.add_argument("--horizon", type=int, default=200, help="control steps of the comparison (0.05 s each)")
    parser.add_argument("--target", type=float, nargs=2, default=(0.8, -0.5))
    args = parser.parse_args(argv)
    for name, least in (("data_steps", 10), ("horizon", 1)):  # 0 failed deep in the fit, or plotted nothing
        if getattr(args, name) < least:
            parser.error(f"--{name.replace('_', '-')} must be >= {least}, got {getattr(args, name)}")
    for name in ("state_noise", "force_noise"):  # a negative std acted as its magnitude
        if not getattr(args, name) >= 0.0:
            parser.error(f"--{name.replace('_', '-')} must be a std >= 0, got {getattr(args, name)}")

    rng = np.random.default_rng(args.seed)
    # The registered env truncates at 200 steps: a longer --horizon needs a longer episode to run at all.
    env = gym.make(POINT_MASS_ID, max_episode_steps=max(200, args.horizon))
    point_mass = cast(PointMassEnv, env.unwrapped)
    true_a, true_b = point_mass.discrete_system()

    x, u, xn = collect_data(env, args.data_steps, args.state_noise, args.force_noise, rng, args.seed)
    est_a, est_b = fit_linear_dynamics(x, u, xn)
    err_a = float(np.abs(est_a - true_a).max())
    err_b = float(np.abs(est_b - true_b).max())
    rel_a = float(np.linalg.norm(est_a - true_a) / np.linalg.norm(true_a))
    rel_b = float(np.linalg.norm(est_b - true_b) / np.linalg.norm(true_b))
    np.set_printoptions(precision=5, suppress=True)
    print(f"identified from {len(x)} noisy transitions (state noise {args.state_noise}, force noise {args.force_noise})")
    print("A' (identified):\n", est_a, "\nA' (true):\n", true_a)
    print("B' (identified):\n", est_b, "\nB' (true):\n", true_b)
    print(f"max |A' - A| = {err_a:.2e} (relative Frobenius {rel_a:.2e});  max |B' - B| = {err_b:.2e} (relative {rel_b:.2e})")

    target = np.asarray(args.target, dtype=np.float64)
    dt = point_mass.dt
    # LQR on the *identified* model; the regulated state is the error to the rest state at the target,
    # which is an equilibrium with zero force because the plant has no spring.
    q = np.diag([10.0, 10.0, 1.0, 1.0])
    r = 0.1 * np.eye(2)
    gain, _ = dlqr(est_a, est_b, q, r)
    true_gain, _ = dlqr(true_a, true_b, q, r)
    print(f"LQR gain from identified model differs from the true-model gain by max {np.abs(gain - true_gain).max():.2e}")
    rest = np.concatenate([target, np.zeros(2)])

    def lqr_policy(obs: NDArray[np.float64]) -> NDArray[np.float64]:
        return -gain @ (obs[:4] - rest)

    # PID gains picked by a rule of thumb (no search), the "without extensive tuning" baseline.
    pid = PID(kp=1.0, ki=0.1, kd=0.5, dt=dt, output_limits=(-1.0, 1.0))

    def pid_policy(obs: NDArray[np.float64]) -> NDArray[np.float64]:
        return pid(target, obs[:2], measurement_rate=obs[2:4])

    tolerance = 0.02 * float(np.linalg.norm(target))  # 2 % settling band
    rollouts = []
    for name, policy in (("PID", pid_policy), ("LQR (learned A', B')", lqr_policy)):
        pid.reset()
        rollouts.append(run_controller(env, name, policy, target, args.horizon, tolerance, args.seed))
    env.close()

    print(f"{'controller':<22} {'settling time (2%)':>19} {'final error [m]':>16}")
    for rollout in rollouts:
        settle = "not settled" if rollout.settling_time is None else f"{rollout.settling_time:.2f} s"
        print(f"{rollout.name:<22} {settle:>19} {rollout.final_error:>16.2e}")
    plot(rollouts, target, args.out)
    print(f"saved plot to {args.out}")
    return {
        "error_a": err_a,
        "error_b": err_b,
        "relative_error_a": rel_a,
        "relative_error_b": rel_b,
        "results": {
            ro.name: {"settling_time": ro.settling_time, "final_error": ro.final_error, "steps": len(ro.forces)}
            for ro in rollouts
        },
        "out": args.out,
    }


if __name__ == "__main__":
    main()
