"""Where does a plan call spend its time? ``torch.profiler`` over planner calls of one benchmark config.

    python benchmarks/planner_profile.py --config yaml-halfcheetah --threads 1 --calls 3

Prints the operators by self CPU time, grouped by input shape, and the share of the time spent in what the
roofline of ``python -m sb3_psmpc.benchmark planner`` also does (the batched matmuls, the in-place activation
and the bias broadcast that ``baddbmm`` copies into its output) against everything else (the planner's tail:
log-variance bounds, noise, reward, CEM sampling and refits, weight preparation).
"""

from __future__ import annotations

import argparse

import torch as th
from torch.profiler import ProfilerActivity, profile

from sb3_psmpc.benchmark import build_planner, make_ensemble, planner_configs, with_realistic_deltas


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="yaml-halfcheetah", choices=sorted(planner_configs()))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--rows", type=int, default=25, help="operators listed")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    cfg = planner_configs()[args.config]
    ens = with_realistic_deltas(make_ensemble(cfg))
    planner = build_planner(cfg, ens, th.float32)
    obs = th.randn(1, cfg.obs_dim)
    members = th.zeros(1, dtype=th.long) if cfg.thompson else None
    for _ in range(2):  # warm-up: buffers, oneDNN/MKL handles
        planner.plan(obs, planner.initial_mean(1), None, members)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(args.calls):
            planner.plan(obs, planner.initial_mean(1), None, members)
    events = prof.key_averages(group_by_input_shape=True)
    print(events.table(sort_by="self_cpu_time_total", row_limit=args.rows))
    total = sum(e.self_cpu_time_total for e in events)
    widths = {*cfg.hidden_sizes, ens.weights[-1].shape[-1]}  # hidden layers and the output head

    def in_roofline(e) -> bool:
        if e.key in ("aten::baddbmm", "aten::addmm", "aten::silu_", "aten::relu_", "aten::tanh_", "aten::elu_"):
            return True
        # baddbmm/addmm first copy the broadcast bias into their output: a (.., rows, out) copy the roofline makes too.
        shapes = e.input_shapes
        return e.key == "aten::copy_" and bool(shapes) and len(shapes[0]) >= 2 and shapes[0][-1] in widths

    share = sum(e.self_cpu_time_total for e in events if in_roofline(e)) / total
    print(f"{args.config}: {100 * share:.1f}% of self CPU time in roofline work, {100 * (1 - share):.1f}% in the tail")


if __name__ == "__main__":
    main()
