"""Classical control utilities for the linear point-mass experiment (paper Sec. III-A, Fig. 1): numpy only."""

from __future__ import annotations

from sb3_psmpc.control.linear_sysid import expm, fit_linear_dynamics, zoh_discretize
from sb3_psmpc.control.lqr import dlqr, riccati_residual, solve_discrete_are
from sb3_psmpc.control.pid import PID

__all__ = [
    "PID",
    "dlqr",
    "expm",
    "fit_linear_dynamics",
    "riccati_residual",
    "solve_discrete_are",
    "zoh_discretize",
]
