"""``python -m sb3_psmpc``: the quickstart job. Trains PSMPC (the YAML config) and SAC side by side.

Defaults: Pendulum-v1, seed 0, the YAML budget (2,000 env steps), 10 deterministic evaluation episodes;
writes ``runs/quickstart/{results.csv,summary.md,curves.png}``, the saved models and TensorBoard logs.
Any option of ``python -m sb3_psmpc.compare`` can be passed to change that.
"""

from __future__ import annotations

import sys

from sb3_psmpc.compare import main

if __name__ == "__main__":
    defaults = [
        "--algos",
        "psmpc",
        "sac",
        "--envs",
        "Pendulum-v1",
        "--seeds",
        "0",
        "--out",
        "runs/quickstart",
        "--log-dir",
        "runs/quickstart",
    ]
    main(defaults + sys.argv[1:])
