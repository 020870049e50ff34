"""Linear system identification (paper Sec. III-A): least-squares fit of ``x_{t+1} = A' x_t + B' u_t``.

Also holds the exact zero-order-hold discretisation of a continuous-time linear system, which
gives the ground-truth ``A', B'`` the identified matrices are compared against.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["expm", "fit_linear_dynamics", "zoh_discretize"]


def fit_linear_dynamics(
    states: ArrayLike,
    actions: ArrayLike,
    next_states: ArrayLike,
    ridge: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Estimate ``A', B'`` of ``x_{t+1} = A' x_t + B' u_t`` by (optionally ridge-regularised) least squares.

    Solves ``min_W sum_t ||x_{t+1} - W [x_t; u_t]||^2 + ridge ||W||^2`` with ``W = [A' B']``.

    :param states: ``x_t``, shape (N, n).
    :param actions: ``u_t``, shape (N, m).
    :param next_states: ``x_{t+1}``, shape (N, n).
    :param ridge: Tikhonov weight; 0 gives ordinary least squares (which needs persistently exciting
        data, i.e. ``[x; u]`` spanning all n + m directions).
    :return: ``(A', B')`` of shapes (n, n) and (n, m).
    """
    x = np.asarray(states, dtype=np.float64)
    u = np.asarray(actions, dtype=np.float64)
    y = np.asarray(next_states, dtype=np.float64)
    if x.ndim != 2 or u.ndim != 2 or y.shape != x.shape or u.shape[0] != x.shape[0]:
        raise ValueError(f"expected states (N, n), actions (N, m), next_states (N, n); got {x.shape}, {u.shape}, {y.shape}")
    for name, array in (("states", x), ("actions", u), ("next_states", y)):
        if not np.isfinite(array).all():
            rows = np.flatnonzero(~np.isfinite(array).all(axis=1))
            raise ValueError(f"NaN or inf in {name} at rows {rows[:10].tolist()}: drop those transitions before fitting")
    if not (np.isfinite(ridge) and ridge >= 0.0):  # NaN passed "ridge < 0" and returned NaN matrices
        raise ValueError(f"ridge must be finite and >= 0, got {ridge}")
    n = x.shape[1]
    z = np.concatenate([x, u], axis=1)
    if ridge > 0.0:
        # Ridge as ordinary least squares on data augmented with sqrt(ridge) * I rows: no normal
        # equations, so conditioning is not squared.
        k = z.shape[1]
        z = np.concatenate([z, np.sqrt(ridge) * np.eye(k)], axis=0)
        y = np.concatenate([y, np.zeros((k, n))], axis=0)
    else:
        # matrix_rank's default tolerance (~1e-13 relative) passed data logged under feedback u = -K x, whose [x, u]
        # is rank deficient up to the float32 rounding of the stored actions, and least squares then returned
        # entries of ~1e4 for a B' of ~0.1. With unit-norm columns (so units do not matter), a singular value
        # below sqrt(eps) of the largest leaves half the digits of the fit to noise: refused as well.
        # Fewer rows than unknowns, or a column of zeros, is rank deficient outright (the SVD of a short matrix has
        # no zero among its min(N, n + m) values).
        norms = np.linalg.norm(z, axis=0)
        ratio = 0.0
        if z.shape[0] >= z.shape[1] and norms.all():
            singular = np.linalg.svd(z / norms, compute_uv=False)
            ratio = singular[-1] / singular[0]
        if ratio < np.sqrt(np.finfo(np.float64).eps):
            raise ValueError(
                "data is not persistently exciting: [x, u] is rank deficient or nearly so "
                f"(smallest / largest singular value of its unit-norm columns {ratio:.1e}); "
                "use ridge > 0 or more varied data (e.g. exploration noise added to the actions)"
            )
    w, *_ = np.linalg.lstsq(z, y, rcond=None)  # z @ w ~ y, so w = [A' B']^T
    return w[:n].T.copy(), w[n:].T.copy()


def expm(matrix: ArrayLike) -> NDArray[np.float64]:
    """Matrix exponential by scaling and squaring with a truncated Taylor series.

    After scaling, the 1-norm is at most 0.5, where 20 Taylor terms leave a truncation error far
    below double precision.

    :param matrix: square matrix, shape (k, k).
    :return: ``exp(matrix)``, shape (k, k).
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"expected a square matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("expm: the matrix holds NaN or inf")
    norm = float(np.abs(m).sum(axis=0).max()) if m.size else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    scaled = m / (2.0**squarings)
    result = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for i in range(1, 21):
        term = term @ scaled / i
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def zoh_discretize(a: ArrayLike, b: ArrayLike, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact discretisation of ``dx/dt = A x + B u`` with the input held constant over each step.

    Uses ``exp([[A, B], [0, 0]] dt) = [[A', B'], [0, I]]``.

    :param a: continuous-time state matrix, shape (n, n).
    :param b: continuous-time input matrix, shape (n, m).
    :param dt: step length in seconds.
    :return: ``(A', B')`` of shapes (n, n) and (n, m).
    """
    if not (np.isfinite(dt) and dt > 0.0):  # NaN gave NaN matrices and a negative dt ran the system backwards
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    a_arr = np.asarray(a, dtype=np.float64)
    b_arr = np.asarray(b, dtype=np.float64)
    if b_arr.ndim == 1:
        b_arr = b_arr[:, None]
    n, m = b_arr.shape
    if a_arr.shape != (n, n):
        raise ValueError(f"A must be ({n}, {n}) to match B {b_arr.shape}, got {a_arr.shape}")
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a_arr
    block[:n, n:] = b_arr
    e = expm(block * dt)
    return e[:n, :n].copy(), e[:n, n:].copy()
