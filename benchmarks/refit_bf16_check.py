"""Is a bf16-autocast refit faster, and as accurate? One check beside the fp32 batched fit and the member loop.

    python benchmarks/refit_bf16_check.py --epochs 5 --repeats 2

The data and member loop of ``python -m sb3_psmpc.benchmark refit`` (10,000 transitions, obs 17, act 6, 5 members of
4x200, fixed random nonlinear dynamics; here without per-dim observation scales, as when the docs' figures were
made); prints seconds and the holdout MSE/NLL of each variant. bf16 is not an option of
``ProbabilisticEnsemble.fit``: this script wraps its loss in ``torch.autocast`` to measure what it would give.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th

from sb3_psmpc.benchmark import fit_member_loop, synthetic_transitions
from sb3_psmpc.dynamics import ProbabilisticEnsemble


class AutocastEnsemble(ProbabilisticEnsemble):
    def loss(self, normalized_inputs: th.Tensor, targets: th.Tensor, loss_type: str = "nll") -> tuple[th.Tensor, th.Tensor]:
        with th.autocast("cpu", dtype=th.bfloat16):
            return super().loss(normalized_inputs, targets, loss_type)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    n, obs_dim, act_dim, hidden = 10_000, 17, 6, (200, 200, 200, 200)
    obs, act, nxt = synthetic_transitions(n, obs_dim, act_dim, seed=0, obs_scales=False)
    fit_kwargs = dict(epochs=args.epochs, batch_size=256, patience=args.epochs + 1)
    for rep in range(args.repeats):
        for name, cls in (("batched fp32", ProbabilisticEnsemble), ("batched bf16 autocast", AutocastEnsemble)):
            th.manual_seed(0)
            ens = cls(obs_dim, act_dim, ensemble_size=5, hidden_sizes=hidden)
            began = time.perf_counter()
            report = ens.fit(obs, act, nxt, rng=np.random.default_rng(0), **fit_kwargs)  # type: ignore[arg-type]
            seconds = time.perf_counter() - began
            print(f"{rep} {name}: {seconds:.2f} s, holdout MSE {report.holdout_mse:.5f}, NLL {report.holdout_nll:.3f}")
        began = time.perf_counter()
        fit_member_loop(obs, act, nxt, 5, hidden, seed=0, **fit_kwargs)
        print(f"{rep} loop of 5 single-member fp32 fits: {time.perf_counter() - began:.2f} s")


if __name__ == "__main__":
    main()
