"""Discrete-time infinite-horizon LQR (paper Sec. III-A, Fig. 1).

Minimises ``sum_t x_t^T Q x_t + u_t^T R u_t`` subject to ``x_{t+1} = A x_t + B u_t``; the optimal
policy is ``u_t = -K x_t`` with ``K = (R + B^T P B)^{-1} B^T P A`` and ``P`` the stabilising solution
of the discrete algebraic Riccati equation (DARE)

    ``P = Q + A^T P A - A^T P B (R + B^T P B)^{-1} B^T P A``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["dlqr", "riccati_residual", "solve_discrete_are"]


def _check(
    a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    a_arr = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b_arr = np.asarray(b, dtype=np.float64)
    n_states = a_arr.shape[0]
    # Only a vector of length n is reshaped (one input); any other shape that merely has n * m entries (B^T, a
    # flattened B) would silently be another system.
    if b_arr.ndim == 1 and b_arr.shape[0] == n_states:
        b_arr = b_arr.reshape(n_states, 1)
    elif b_arr.ndim != 2 or b_arr.shape[0] != n_states:
        raise ValueError(f"B must have shape (n, m) = ({n_states}, m) for A of shape {a_arr.shape}, got shape {b_arr.shape}")
    q_arr = np.atleast_2d(np.asarray(q, dtype=np.float64))
    r_arr = np.atleast_2d(np.asarray(r, dtype=np.float64))
    n, m = b_arr.shape
    if a_arr.shape != (n, n) or q_arr.shape != (n, n) or r_arr.shape != (m, m):
        raise ValueError(f"inconsistent shapes: A {a_arr.shape}, B {b_arr.shape}, Q {q_arr.shape}, R {r_arr.shape}")
    # Both tests relative to Q's size, as the Riccati stop is: (c Q, c R) is the same problem at any scale c, and the
    # zero eigenvalues of a Q = C^T C of entries ~30 come out near -1e-12 in round-off.
    for name, matrix in (("Q", q_arr), ("R", r_arr)):
        if not np.isfinite(matrix).all():
            raise ValueError(f"{name} holds NaN or inf")
    if not _symmetric(q_arr):
        raise ValueError("Q must be symmetric positive semi-definite (it is not symmetric)")
    q_arr = 0.5 * (q_arr + q_arr.T)
    eigenvalues = np.linalg.eigvalsh(q_arr)
    if eigenvalues.min() < -1e-10 * float(np.abs(eigenvalues).max()):
        raise ValueError(f"Q must be symmetric positive semi-definite (its smallest eigenvalue is {eigenvalues.min():.3g})")
    try:
        np.linalg.cholesky(r_arr)
    except np.linalg.LinAlgError as exc:
        raise ValueError("R must be symmetric positive definite") from exc
    if not _symmetric(r_arr):
        raise ValueError("R must be symmetric positive definite (it is not symmetric)")
    return a_arr, b_arr, q_arr, 0.5 * (r_arr + r_arr.T)


def _symmetric(matrix: NDArray[np.float64]) -> bool:
    # Relative, and loose enough for a matrix built in float32 (M D M^T is symmetric to ~4e-8 of its size there).
    return float(np.abs(matrix - matrix.T).max()) <= 1e-6 * float(np.abs(matrix).max())


def _diverged(p: NDArray[np.float64]) -> bool:
    # Stop well before overflow: a cost-to-go this large means (A, B) is not stabilisable.
    return not bool(np.all(np.isfinite(p))) or float(np.abs(p).max()) > 1e100


def riccati_residual(a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike, p: ArrayLike) -> float:
    """Max-abs residual of the DARE for a candidate ``P`` (0 for an exact solution).

    :param a: state matrix, shape (n, n).
    :param b: input matrix, shape (n, m).
    :param q: state cost, shape (n, n).
    :param r: input cost, shape (m, m).
    :param p: candidate solution, shape (n, n).
    :return: ``max |Q + A^T P A - A^T P B (R + B^T P B)^{-1} B^T P A - P|``.
    """
    a_arr, b_arr, q_arr, r_arr = _check(a, b, q, r)
    p_arr = np.asarray(p, dtype=np.float64)
    bpa = b_arr.T @ p_arr @ a_arr
    rhs = q_arr + a_arr.T @ p_arr @ a_arr - bpa.T @ np.linalg.solve(r_arr + b_arr.T @ p_arr @ b_arr, bpa)
    return float(np.abs(rhs - p_arr).max())


def solve_discrete_are(
    a: ArrayLike,
    b: ArrayLike,
    q: ArrayLike,
    r: ArrayLike,
    method: Literal["doubling", "fixed_point"] = "doubling",
    tol: float = 1e-12,
    max_iter: int | None = None,
) -> NDArray[np.float64]:
    """Stabilising solution of the DARE, computed iteratively.

    * ``"fixed_point"`` iterates the Riccati recursion ``P <- Q + A^T P A - ...`` from ``P = Q`` (value
      iteration on the infinite-horizon cost); converges linearly at the rate of the closed-loop spectral
      radius squared, so slow for lightly damped systems.
    * ``"doubling"`` (structure-preserving doubling) computes the ``2^k``-step Riccati iterate at
      iteration ``k``, so it converges quadratically, typically in under 30 iterations.

    Requires ``(A, B)`` stabilisable and ``(Q^{1/2}, A)`` detectable, as any LQR does.

    :param a: state matrix, shape (n, n).
    :param b: input matrix, shape (n, m) (a vector is treated as one input).
    :param q: state cost, symmetric PSD, shape (n, n).
    :param r: input cost, symmetric PD, shape (m, m).
    :param method: ``"doubling"`` or ``"fixed_point"``.
    :param tol: stop when the relative change of ``P`` between iterations drops below this.
    :param max_iter: iteration cap (default 100 for doubling, 100000 for the fixed point).
    :return: ``P``, shape (n, n), symmetric.
    :raises RuntimeError: if the iteration diverges, does not converge within ``max_iter``, or converges to a
        solution whose gain does not stabilise the system (``(Q^{1/2}, A)`` not detectable).
    """
    a_arr, b_arr, q_arr, r_arr = _check(a, b, q, r)
    if method not in ("doubling", "fixed_point"):
        raise ValueError(f"unknown method {method!r}")
    # Divergence is detected explicitly (_diverged), so overflow on the way there is not worth a warning.
    with np.errstate(over="ignore", invalid="ignore"):
        if method == "fixed_point":
            p = _fixed_point(a_arr, b_arr, q_arr, r_arr, tol, 100_000 if max_iter is None else max_iter)
        else:
            p = _doubling(a_arr, b_arr, q_arr, r_arr, tol, 100 if max_iter is None else max_iter)
    if p is None:
        raise RuntimeError(f"Riccati {method} iteration did not converge; is (A, B) stabilisable and (Q, A) detectable?")
    # Without detectability the iteration can converge to a non-stabilising solution (A = 1.5, Q = 0: P = 0, K = 0).
    gain = np.linalg.solve(r_arr + b_arr.T @ p @ b_arr, b_arr.T @ p @ a_arr)
    radius = float(np.abs(np.linalg.eigvals(a_arr - b_arr @ gain)).max())
    if radius >= 1.0:
        raise RuntimeError(
            f"The Riccati solution found does not stabilise the system (closed-loop spectral radius {radius:.4g} >= 1): "
            "(Q^1/2, A) is probably not detectable; give Q weight on the unstable modes"
        )
    return p


def _converged(p_new: NDArray[np.float64], p_old: NDArray[np.float64], tol: float) -> bool:
    # Relative, whatever the scale of P: an absolute floor (max(1, |P|)) stopped a (1e-12 Q, 1e-12 R) problem, whose
    # gain is that of (Q, R), at a gain 3% off (fixed point) or its first iterate (90% off at 1e-14).
    return float(np.abs(p_new - p_old).max()) <= tol * float(np.abs(p_new).max())


def _fixed_point(
    a: NDArray[np.float64], b: NDArray[np.float64], q: NDArray[np.float64], r: NDArray[np.float64], tol: float, iters: int
) -> NDArray[np.float64] | None:
    p = q.copy()
    for _ in range(iters):
        bpa = b.T @ p @ a
        p_next = q + a.T @ p @ a - bpa.T @ np.linalg.solve(r + b.T @ p @ b, bpa)
        p_next = 0.5 * (p_next + p_next.T)  # keep symmetric against round-off drift
        if _diverged(p_next):
            return None
        if _converged(p_next, p, tol):
            return p_next
        p = p_next
    return None


def _doubling(
    a: NDArray[np.float64], b: NDArray[np.float64], q: NDArray[np.float64], r: NDArray[np.float64], tol: float, iters: int
) -> NDArray[np.float64] | None:
    # Structure-preserving doubling: A_0 = A, G_0 = B R^{-1} B^T, H_0 = Q, and with W = I + G_k H_k
    #   A_{k+1} = A_k W^{-1} A_k,  G_{k+1} = G_k + A_k W^{-1} G_k A_k^T,  H_{k+1} = H_k + A_k^T H_k W^{-1} A_k;
    # H_k equals the 2^k-step Riccati iterate from P = Q and converges to the stabilising solution.
    eye = np.eye(a.shape[0])
    a_k = a.copy()
    g_k = b @ np.linalg.solve(r, b.T)
    h_k = q.copy()
    for _ in range(iters):
        w = eye + g_k @ h_k
        w_inv_a = np.linalg.solve(w, a_k)
        w_inv_g = np.linalg.solve(w, g_k)
        h_next = h_k + a_k.T @ h_k @ w_inv_a
        h_next = 0.5 * (h_next + h_next.T)
        if _diverged(h_next):
            return None
        if _converged(h_next, h_k, tol):
            return h_next
        g_k = g_k + a_k @ w_inv_g @ a_k.T
        g_k = 0.5 * (g_k + g_k.T)
        a_k = a_k @ w_inv_a
        h_k = h_next
    return None


def dlqr(
    a: ArrayLike,
    b: ArrayLike,
    q: ArrayLike,
    r: ArrayLike,
    method: Literal["doubling", "fixed_point"] = "doubling",
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Discrete-time LQR gain.

    :param a: state matrix, shape (n, n).
    :param b: input matrix, shape (n, m).
    :param q: state cost, shape (n, n).
    :param r: input cost, shape (m, m).
    :param method: DARE solver, see :func:`solve_discrete_are`.
    :return: ``(K, P)``: gain of shape (m, n) for ``u = -K x`` and the Riccati solution of shape (n, n)
        (``x^T P x`` is the optimal cost-to-go).
    """
    a_arr, b_arr, q_arr, r_arr = _check(a, b, q, r)
    p = solve_discrete_are(a_arr, b_arr, q_arr, r_arr, method=method)
    k = np.asarray(np.linalg.solve(r_arr + b_arr.T @ p @ b_arr, b_arr.T @ p @ a_arr), dtype=np.float64)
    return k, p
