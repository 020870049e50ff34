"""Planner and model-training speed benchmark of issue #4; a thin wrapper of ``python -m sb3_psmpc.benchmark``.

    python benchmarks/planner_speed.py planner --threads 1 --dtype float32 bfloat16 --json planner.json
    python benchmarks/planner_speed.py planner --threads 1 --n-envs 1 4 16
    python benchmarks/planner_speed.py refit --threads 1

See ``sb3_psmpc/benchmark.py`` for what is timed and ``docs/benchmarks.md`` for measured numbers.
"""

from __future__ import annotations

from sb3_psmpc.benchmark import main

if __name__ == "__main__":
    main()
