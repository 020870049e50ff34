"""Uncertainty-directed exploration in a continuous-armed bandit (paper Sec. IV-A, Fig. 2).

* Fig. 2: an ensemble of 5 small MLPs is fitted to 6 noisy samples of a 1-D reward function, then
  to 7 after querying the action where the ensemble disagrees most; the spread (epistemic
  uncertainty, the std of the members' predictions) collapses around the new point.
* Bandit comparison: at every round the ensemble is refitted to all data so far and an action is
  chosen by UCB (``mu + kappa * sigma``), Thompson sampling (argmax of one randomly picked member, i.e.
  a sample from the approximate posterior), greedy (argmax ``mu``) or uniformly at random;
  cumulative regret is averaged over seeds.

Run: ``python examples/bandit.py --out bandit_ensemble.png --regret-out bandit_regret.png`` (about a minute).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: figures are only written to files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

ACTION_LOW, ACTION_HIGH = 0.0, 10.0
REWARD_NOISE = 0.1
STRATEGIES = ("UCB", "Thompson", "greedy", "random")


def reward_function(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unknown mean reward: a broad local optimum at ``a = 2`` and the global one, twice as high, at ``a = 7.5``.

    A greedy learner that first samples near ``a = 2`` can settle there; finding the better arm needs exploration.

    :param a: actions in ``[0, 10]``.
    :return: mean rewards, same shape.
    """
    return 0.5 * np.exp(-0.5 * ((a - 2.0) / 1.0) ** 2) + 1.0 * np.exp(-0.5 * ((a - 7.5) / 0.7) ** 2)


class Ensemble:
    """``members`` independent 1-16-16-1 tanh MLPs stored as batched weight tensors and trained together.

    Batching all members into one set of tensors makes a fit a few hundred tiny batched matmuls instead
    of five separate training loops; each member still has its own random initialisation and its own
    gradient, so they are statistically independent (the init acts as the prior sample).

    :param members: ensemble size.
    :param hidden: hidden width.
    :param generator: torch random generator for the initialisation.
    """

    def __init__(self, members: int, hidden: int, generator: torch.Generator) -> None:
        def uniform(*shape: int, fan_in: int, gain: float = 1.0) -> torch.Tensor:
            bound = gain / np.sqrt(fan_in)
            return ((torch.rand(*shape, generator=generator) * 2 - 1) * bound).requires_grad_()

        # Larger-than-default init (steep first-layer features, large output weights) is a wide prior over
        # functions: members agree where data pins them down and disagree clearly in the gaps between.
        self.params = [
            uniform(members, 1, hidden, fan_in=1, gain=10.0),
            uniform(members, 1, hidden, fan_in=1, gain=10.0),
            uniform(members, hidden, hidden, fan_in=hidden, gain=3.0),
            uniform(members, 1, hidden, fan_in=hidden),
            uniform(members, hidden, 1, fan_in=hidden, gain=3.0),
            uniform(members, 1, 1, fan_in=hidden),
        ]

    @staticmethod
    def _scale(a: torch.Tensor) -> torch.Tensor:
        # Map the action range to [-1, 1] so the init scale is meaningful whatever the range.
        return (2.0 * (a - ACTION_LOW) / (ACTION_HIGH - ACTION_LOW) - 1.0)[None, :, None]

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        """Predictions of every member.

        :param a: actions, shape (N,).
        :return: predictions, shape (members, N).
        """
        w1, b1, w2, b2, w3, b3 = self.params
        h = torch.tanh(self._scale(a) @ w1 + b1)
        h = torch.tanh(h @ w2 + b2)
        return (h @ w3 + b3)[..., 0]

    def fit(self, a: NDArray[np.float64], r: NDArray[np.float64], steps: int, lr: float = 0.01) -> float:
        """Full-batch Adam on the mean squared error of each member.

        :param a: observed actions, shape (N,).
        :param r: observed rewards, shape (N,).
        :param steps: optimisation steps.
        :param lr: learning rate.
        :return: final training MSE averaged over members.
        """
        x = torch.as_tensor(a, dtype=torch.float32)
        y = torch.as_tensor(r, dtype=torch.float32)[None, :]
        opt = torch.optim.Adam(self.params, lr=lr)
        loss = torch.zeros(())
        for _ in range(steps):
            opt.zero_grad()
            # Sum over members of each member's MSE: the members' gradients do not interact.
            loss = ((self.forward(x) - y) ** 2).mean(dim=1).sum()
            loss.backward()
            opt.step()
        return float(loss.detach()) / len(self.params[0])

    def predict(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        """Member predictions as numpy.

        :param a: actions, shape (N,).
        :return: shape (members, N).
        """
        with torch.no_grad():
            return self.forward(torch.as_tensor(a, dtype=torch.float32)).double().numpy()


def fit_ensemble(
    a: NDArray[np.float64], r: NDArray[np.float64], members: int, steps: int, generator: torch.Generator
) -> Ensemble:
    """Freshly initialised ensemble fitted to the data (re-initialising each time re-draws the prior).

    :param a: actions, shape (N,).
    :param r: rewards, shape (N,).
    :param members: ensemble size.
    :param steps: training steps.
    :param generator: torch generator.
    :return: the trained ensemble.
    """
    ens = Ensemble(members, 16, generator)
    ens.fit(a, r, steps)
    return ens


def choose(
    strategy: str, preds: NDArray[np.float64] | None, grid: NDArray[np.float64], kappa: float, rng: np.random.Generator
) -> float:
    """Pick the next action.

    :param strategy: one of ``STRATEGIES``.
    :param preds: ensemble predictions on ``grid``, shape (members, G) (unused by ``random``).
    :param grid: candidate actions, shape (G,).
    :param kappa: UCB exploration weight.
    :param rng: generator for the random choices.
    :return: the chosen action.
    """
    if strategy == "random":
        return float(rng.choice(grid))
    assert preds is not None
    if strategy == "UCB":
        score = preds.mean(axis=0) + kappa * preds.std(axis=0)
    elif strategy == "Thompson":
        score = preds[rng.integers(len(preds))]
    elif strategy == "greedy":
        score = preds.mean(axis=0)
    else:
        raise ValueError(f"unknown strategy {strategy!r}")
    return float(grid[int(np.argmax(score))])


def run_bandit(
    strategy: str,
    seed: int,
    rounds: int,
    n_init: int,
    members: int,
    steps: int,
    kappa: float,
    grid: NDArray[np.float64],
) -> NDArray[np.float64]:
    """One bandit run.

    :param strategy: one of ``STRATEGIES``.
    :param seed: seed; the initial actions depend only on it, so all strategies start from the same data.
    :param rounds: number of decisions.
    :param n_init: random actions observed before the first decision.
    :param members: ensemble size.
    :param steps: training steps per refit.
    :param kappa: UCB weight.
    :param grid: candidate actions: the bandit's arms, the only actions a strategy can choose.
    :return: per-round (noise-free) regret against the best arm of ``grid``, shape (rounds,). That is the optimum
        of this arm set; with a grid that misses ``a = 7.5`` (the default 201 points hold it) it is below the
        reward function's own optimum, by 0.01 at ``--grid 51``.
    """
    init_rng = np.random.default_rng(seed)
    a = init_rng.uniform(ACTION_LOW, ACTION_HIGH, size=n_init)
    r = reward_function(a) + REWARD_NOISE * init_rng.standard_normal(n_init)
    rng = np.random.default_rng([seed, STRATEGIES.index(strategy)])
    generator = torch.Generator().manual_seed(1000 * seed + STRATEGIES.index(strategy))
    best = float(reward_function(grid).max())
    regret = np.zeros(rounds)
    for t in range(rounds):
        preds = None if strategy == "random" else fit_ensemble(a, r, members, steps, generator).predict(grid)
        action = choose(strategy, preds, grid, kappa, rng)
        reward = float(reward_function(np.array(action))) + REWARD_NOISE * float(rng.standard_normal())
        regret[t] = best - float(reward_function(np.array(action)))
        a = np.append(a, action)
        r = np.append(r, reward)
    return regret


def plot_ensemble_figure(members: int, steps: int, seed: int, out: str) -> dict[str, float]:
    """Fig. 2: the ensemble on 6 points, then on 7 after querying its most uncertain action.

    :param members: ensemble size.
    :param steps: training steps.
    :param seed: seed.
    :param out: PNG path.
    :return: uncertainty at the queried action before/after and the domain-average std before/after.
    """
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    grid = np.linspace(ACTION_LOW, ACTION_HIGH, 201)
    # Six points that leave the middle of the range unexplored, as in the paper's figure.
    a6 = np.array([0.5, 1.5, 2.5, 7.0, 8.5, 9.5])
    r6 = reward_function(a6) + REWARD_NOISE * rng.standard_normal(6)
    ens6 = fit_ensemble(a6, r6, members, steps, generator)
    p6 = ens6.predict(grid)
    query = float(grid[int(np.argmax(p6.std(axis=0)))])
    a7 = np.append(a6, query)
    r7 = np.append(r6, reward_function(np.array(query)) + REWARD_NOISE * rng.standard_normal())
    p7 = fit_ensemble(a7, r7, members, steps, generator).predict(grid)
    i_query = int(np.argmin(np.abs(grid - query)))

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for ax, preds, (xs, ys), title in ((axes[0], p6, (a6, r6), "6 data points"), (axes[1], p7, (a7, r7), "7 data points")):
        mu, sd = preds.mean(axis=0), preds.std(axis=0)
        for member in preds:
            ax.plot(grid, member, color="tab:blue", lw=0.6, alpha=0.5)
        ax.fill_between(grid, mu - sd, mu + sd, color="tab:blue", alpha=0.25, label="mean ± std")
        ax.plot(grid, mu, color="tab:blue", lw=2.5, label="ensemble mean")
        ax.plot(grid, reward_function(grid), "k--", lw=1, label="true reward")
        ax.scatter(xs, ys, color="tab:red", zorder=5, label="data")
        ax.set_title(title)
        ax.set_xlabel("action")
        ax.grid(alpha=0.3)
    axes[0].axvline(query, color="tab:green", ls=":", label="most uncertain action")
    axes[0].set_ylabel("reward")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return {
        "query": query,
        "std_at_query_before": float(p6.std(axis=0)[i_query]),
        "std_at_query_after": float(p7.std(axis=0)[i_query]),
        "mean_std_before": float(p6.std(axis=0).mean()),
        "mean_std_after": float(p7.std(axis=0).mean()),
    }


def plot_regret(regrets: dict[str, NDArray[np.float64]], out: str) -> None:
    """Mean ± std (over seeds) cumulative regret per strategy.

    :param regrets: per-strategy regret arrays of shape (seeds, rounds).
    :param out: PNG path.
    """
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, reg in regrets.items():
        cum = np.cumsum(reg, axis=1)
        mu, sd = cum.mean(axis=0), cum.std(axis=0)
        rounds = np.arange(1, cum.shape[1] + 1)
        ax.plot(rounds, mu, lw=2, label=name)
        ax.fill_between(rounds, mu - sd, mu + sd, alpha=0.2)
    ax.set_xlabel("round")
    ax.set_ylabel("cumulative regret")
    ax.set_title(f"Ensemble bandit, {next(iter(regrets.values())).shape[0]} seeds")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point.

    :param argv: arguments (``sys.argv[1:]`` when ``None``).
    :return: Fig. 2 statistics and the per-strategy regrets of shape (seeds, rounds).
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="bandit_ensemble.png", help="PNG for the ensemble figure (Fig. 2)")
    parser.add_argument("--regret-out", default="bandit_regret.png", help="PNG for the cumulative regret plot")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--n-init", type=int, default=2, help="random actions observed before the first decision")
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--train-steps", type=int, default=300, help="Adam steps per ensemble fit")
    parser.add_argument("--kappa", type=float, default=2.0, help="UCB weight on the ensemble std")
    parser.add_argument("--grid", type=int, default=201, help="number of candidate actions")
    parser.add_argument("--seed", type=int, default=0, help="seed of the Fig. 2 panel")
    args = parser.parse_args(argv)
    # --rounds 0 crashed on the empty regret arrays after every run, and --n-init 0 fitted the first round on no data.
    for flag, value in (
        ("--seeds", args.seeds),
        ("--rounds", args.rounds),
        ("--n-init", args.n_init),
        ("--members", args.members),
        ("--train-steps", args.train_steps),
        ("--grid", args.grid),
    ):
        if value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")
    if args.members < 2:  # one member has no disagreement: std 0 everywhere, so UCB and Thompson stop exploring
        parser.error(f"--members must be >= 2 (the ensemble's std is its epistemic uncertainty), got {args.members}")
    if not np.isfinite(args.kappa):
        parser.error(f"--kappa must be finite, got {args.kappa}")

    threads = torch.get_num_threads()
    # Tiny networks: thread start-up costs more than it saves.
    torch.set_num_threads(1)
    try:
        start = time.perf_counter()
        fig_stats = plot_ensemble_figure(args.members, args.train_steps, args.seed, args.out)
        print(
            f"Fig. 2: most uncertain action {fig_stats['query']:.2f}: ensemble std there "
            f"{fig_stats['std_at_query_before']:.3f} -> {fig_stats['std_at_query_after']:.3f} after querying it; "
            f"mean std over actions {fig_stats['mean_std_before']:.3f} -> {fig_stats['mean_std_after']:.3f}"
        )
        print(f"saved ensemble figure to {args.out}")

        grid = np.linspace(ACTION_LOW, ACTION_HIGH, args.grid)
        regrets: dict[str, NDArray[np.float64]] = {}
        run: Callable[[str, int], NDArray[np.float64]] = lambda s, seed: run_bandit(  # noqa: E731
            s, seed, args.rounds, args.n_init, args.members, args.train_steps, args.kappa, grid
        )
        for strategy in STRATEGIES:
            regrets[strategy] = np.stack([run(strategy, seed) for seed in range(args.seeds)])

        best_arm = grid[np.argmax(reward_function(grid))]
        print(f"\n{args.rounds} rounds, {args.seeds} seeds, best arm of the grid {best_arm:.2f} (regret against it)")
        print(f"{'strategy':<10} {'cumulative regret':>20} {'final-round regret':>19}")
        for name, reg in regrets.items():
            cum = reg.sum(axis=1)
            print(f"{name:<10} {cum.mean():>12.2f} ± {cum.std():<5.2f} {reg[:, -1].mean():>19.3f}")
        plot_regret(regrets, args.regret_out)
        print(f"saved regret plot to {args.regret_out} ({time.perf_counter() - start:.1f} s)")
    finally:
        torch.set_num_threads(threads)
    return {"figure": fig_stats, "regrets": regrets, "out": args.out, "regret_out": args.regret_out}


if __name__ == "__main__":
    main()
