"""Tests of the numpy control utilities and end-to-end runs of the two classical examples."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType
from typing import Literal

import numpy as np
import pytest

from sb3_psmpc.control import PID, dlqr, expm, fit_linear_dynamics, riccati_residual, solve_discrete_are, zoh_discretize

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _load_example(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"_example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(module)
    return module


# ----------------------------------------------------------------------------------------------- sysid


def _simulate(a: np.ndarray, b: np.ndarray, n: int, noise: float, rng: np.random.Generator):
    x = rng.standard_normal((n, a.shape[0]))
    u = rng.uniform(-1, 1, size=(n, b.shape[1]))
    x_next = x @ a.T + u @ b.T + noise * rng.standard_normal(x.shape)
    return x, u, x_next


def test_sysid_recovers_known_system() -> None:
    rng = np.random.default_rng(0)
    a = np.array([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.3], [0.05, 0.0, 0.95]])
    b = np.array([[0.0, 0.5], [1.0, 0.0], [0.2, -0.3]])
    # Exact data: least squares recovers the matrices to round-off.
    a_hat, b_hat = fit_linear_dynamics(*_simulate(a, b, 50, 0.0, rng))
    np.testing.assert_allclose(a_hat, a, atol=1e-10)
    np.testing.assert_allclose(b_hat, b, atol=1e-10)
    # Noisy data: error shrinks with the noise / sqrt(N) rate.
    a_hat, b_hat = fit_linear_dynamics(*_simulate(a, b, 4000, 0.05, rng))
    assert a_hat.shape == (3, 3) and b_hat.shape == (3, 2)
    err = max(np.abs(a_hat - a).max(), np.abs(b_hat - b).max())
    assert err < 0.01
    assert err > 0.0  # the noise really was there


def test_sysid_ridge_and_validation() -> None:
    rng = np.random.default_rng(1)
    a, b = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]])
    x, u, x_next = _simulate(a, b, 30, 0.0, rng)
    # A strong ridge shrinks the estimate towards zero.
    a_ridge, _ = fit_linear_dynamics(x, u, x_next, ridge=1e4)
    assert np.abs(a_ridge).max() < 0.1
    # Constant input (no excitation) cannot identify B: OLS refuses, ridge still returns an answer.
    u_const = np.ones_like(u)
    x_const = np.tile(x[:1], (30, 1))
    with pytest.raises(ValueError, match="persistently exciting"):
        fit_linear_dynamics(x_const, u_const, x_next)
    assert fit_linear_dynamics(x_const, u_const, x_next, ridge=1e-3)[1].shape == (2, 1)
    with pytest.raises(ValueError):
        fit_linear_dynamics(x, u, x_next[:, :1])
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        fit_linear_dynamics(bad, u, x_next)
    for ridge in (np.nan, np.inf, -1.0):
        with pytest.raises(ValueError, match="ridge must be finite and >= 0"):
            fit_linear_dynamics(x, u, x_next, ridge=ridge)


def test_sysid_refuses_closed_loop_data_that_is_rank_deficient_up_to_float32_rounding() -> None:
    # u = -K x logged as float32 passed matrix_rank's ~1e-13 tolerance, and least squares returned a B' off by
    # ~1e3 for a B' of ~0.1, without a word. Exploration noise on the actions makes the same data identifiable.
    a_c = np.zeros((4, 4))
    a_c[:2, 2:], a_c[2:, 2:] = np.eye(2), -np.eye(2)
    b_c = np.zeros((4, 2))
    b_c[2:] = 2.0 * np.eye(2)
    a, b = zoh_discretize(a_c, b_c, 0.05)
    gain, _ = dlqr(a, b, np.diag([10.0, 10.0, 1.0, 1.0]), 0.1 * np.eye(2))
    rng = np.random.default_rng(0)

    def closed_loop(action_noise: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xs, us, ys = [], [], []
        for _ in range(20):
            x = rng.uniform(-1.0, 1.0, 4)
            for _ in range(100):
                u = (-gain @ x + action_noise * rng.standard_normal(2)).astype(np.float32).astype(np.float64)
                y = a @ x + b @ u + 1e-3 * rng.standard_normal(4)
                xs.append(x)
                us.append(u)
                ys.append(y)
                x = y
        return np.array(xs), np.array(us), np.array(ys)

    with pytest.raises(ValueError, match="persistently exciting.*nearly so"):
        fit_linear_dynamics(*closed_loop(0.0))
    x, u, y = closed_loop(0.1)
    with pytest.raises(ValueError, match="persistently exciting"):  # an input never used: a column of zeros
        fit_linear_dynamics(x, np.concatenate([u[:, :1], np.zeros_like(u[:, 1:])], axis=1), y)
    with pytest.raises(ValueError, match="persistently exciting"):  # fewer transitions than unknowns
        fit_linear_dynamics(x[:5], u[:5], y[:5])
    a_fit, b_fit = fit_linear_dynamics(*closed_loop(0.1))
    assert np.abs(a_fit - a).max() < 0.05 and np.abs(b_fit - b).max() < 0.05


def test_zoh_and_expm_refuse_nan_and_a_step_that_is_not_positive() -> None:
    for dt in (np.nan, np.inf, 0.0, -0.05):
        with pytest.raises(ValueError, match="dt must be finite and > 0"):
            zoh_discretize([[0.0]], [[1.0]], dt)
    with pytest.raises(ValueError, match="NaN or inf"):
        expm([[np.inf]])


def test_expm_and_zoh_against_closed_forms() -> None:
    w, t = 2.0, 0.7
    np.testing.assert_allclose(
        expm(np.array([[0.0, -w], [w, 0.0]]) * t),
        [[math.cos(w * t), -math.sin(w * t)], [math.sin(w * t), math.cos(w * t)]],
        atol=1e-13,
    )
    np.testing.assert_allclose(expm(np.diag([1.0, -3.0, 10.0])), np.diag(np.exp([1.0, -3.0, 10.0])), rtol=1e-12)
    # Double integrator: A' = [[1, dt], [0, 1]], B' = [dt^2 / 2, dt].
    dt = 0.1
    a_d, b_d = zoh_discretize([[0.0, 1.0], [0.0, 0.0]], [0.0, 1.0], dt)
    np.testing.assert_allclose(a_d, [[1.0, dt], [0.0, 1.0]], atol=1e-14)
    np.testing.assert_allclose(b_d, [[dt**2 / 2], [dt]], atol=1e-14)
    # First-order lag dx/dt = -c x + g u: A' = exp(-c dt), B' = g (1 - exp(-c dt)) / c.
    c, g = 3.0, 2.0
    a_d, b_d = zoh_discretize([[-c]], [[g]], dt)
    assert a_d[0, 0] == pytest.approx(math.exp(-c * dt), rel=1e-13)
    assert b_d[0, 0] == pytest.approx(g * (1 - math.exp(-c * dt)) / c, rel=1e-13)


# ------------------------------------------------------------------------------------------------- LQR


def _scalar_dare(a: float, b: float, q: float, r: float) -> float:
    # Positive root of b^2 p^2 + (r (1 - a^2) - q b^2) p - q r = 0 (the scalar DARE, solved by hand).
    lin = r * (1.0 - a * a) - q * b * b
    return (-lin + math.sqrt(lin * lin + 4.0 * b * b * q * r)) / (2.0 * b * b)


@pytest.mark.parametrize("method", ["doubling", "fixed_point"])
@pytest.mark.parametrize(("a", "b", "q", "r"), [(1.2, 0.5, 1.0, 0.1), (0.5, 1.0, 2.0, 3.0), (1.0, 0.1, 1.0, 1.0)])
def test_lqr_scalar_closed_form(method: Literal["doubling", "fixed_point"], a: float, b: float, q: float, r: float) -> None:
    k, p = dlqr([[a]], [[b]], [[q]], [[r]], method=method)
    p_ref = _scalar_dare(a, b, q, r)
    assert p[0, 0] == pytest.approx(p_ref, rel=1e-8)
    assert k[0, 0] == pytest.approx(a * b * p_ref / (r + b * b * p_ref), rel=1e-8)
    assert abs(a - b * k[0, 0]) < 1.0  # closed loop is stable even for the unstable a = 1.2


def _naive_riccati(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, steps: int) -> np.ndarray:
    # Independent reference: textbook backward recursion of the finite-horizon LQR, run long enough to converge.
    p = np.zeros_like(q)
    for _ in range(steps):
        k = np.linalg.inv(r + b.T @ p @ b) @ (b.T @ p @ a)
        p = q + k.T @ r @ k + (a - b @ k).T @ p @ (a - b @ k)
    return p


def _closed_loop_cost(a, b, q, r, k, x0, steps: int = 3000) -> float:
    x, cost = x0.copy(), 0.0
    for _ in range(steps):
        u = -k @ x
        cost += float(x @ q @ x + u @ r @ u)
        x = a @ x + b @ u
    return cost


def test_lqr_matrix_case_against_reference() -> None:
    dt = 0.1
    a = np.array([[1.0, dt, 0.0], [0.0, 1.0, dt], [0.0, 0.0, 0.98]])
    b = np.array([[0.0, 0.0], [0.0, 0.1], [dt, 0.0]])
    q = np.diag([1.0, 0.5, 0.1])
    r = np.diag([0.2, 1.0])
    k, p = dlqr(a, b, q, r)
    p_ref = _naive_riccati(a, b, q, r, 5000)
    np.testing.assert_allclose(p, p_ref, rtol=1e-7, atol=1e-9)
    assert riccati_residual(a, b, q, r, p) < 1e-9
    np.testing.assert_allclose(solve_discrete_are(a, b, q, r, method="fixed_point"), p, rtol=1e-7)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0
    # x0^T P x0 is the cost the gain actually achieves, and perturbing the gain only makes it worse.
    x0 = np.array([1.0, -0.5, 0.3])
    cost = _closed_loop_cost(a, b, q, r, k, x0)
    assert cost == pytest.approx(float(x0 @ p @ x0), rel=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert _closed_loop_cost(a, b, q, r, k + 0.05 * rng.standard_normal(k.shape), x0) > cost


@pytest.mark.parametrize("method", ["doubling", "fixed_point"])
def test_lqr_gain_is_the_same_for_a_scaled_cost_and_an_output_weighted_psd_q(
    method: Literal["doubling", "fixed_point"],
) -> None:
    dt = 0.05
    a = np.eye(4) + dt * np.eye(4, k=2)  # the planar point mass
    b = np.vstack([0.5 * dt**2 * np.eye(2), dt * np.eye(2)])
    q, r = np.diag([10.0, 10.0, 1.0, 1.0]), 0.1 * np.eye(2)
    k_ref, p_ref = dlqr(a, b, q, r, method=method)
    # (c Q, c R) has the same gain and c P: the stopping test was absolute below |P| = 1 (3% off at 1e-12, 90% at 1e-14).
    for scale in (1e-6, 1e-12, 1e-14):
        k, p = dlqr(a, b, scale * q, scale * r, method=method)
        np.testing.assert_allclose(k, k_ref, rtol=1e-6, atol=1e-9 * np.abs(k_ref).max())
        np.testing.assert_allclose(p / scale, p_ref, rtol=1e-6, atol=1e-9 * np.abs(p_ref).max())
    # Q = C^T C weights two outputs: PSD by construction, with round-off eigenvalues near -1e-12 at entries ~30.
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = 30.0 * rng.normal(size=(2, 4))
        k, p = dlqr(a, b, c.T @ c, np.eye(2), method=method)
        assert np.abs(np.linalg.eigvals(a - b @ k)).max() < 1.0
    indefinite = np.diag([1.0, 1.0, 1.0, -1e-3])
    for scale in (1.0, 1e-12):  # a truly indefinite or asymmetric Q is refused at any scale, as the gain is the same
        with pytest.raises(ValueError, match=r"smallest eigenvalue is -(0.001|1e-15)\)"):
            dlqr(a, b, scale * indefinite, scale * np.eye(2), method=method)
        with pytest.raises(ValueError, match="it is not symmetric"):
            dlqr(a, b, scale * (q + np.eye(4, k=1)), scale * r, method=method)
    m = rng.normal(size=(4, 4)).astype(np.float32)  # built in float32: symmetric to its round-off (~4e-8), accepted
    dlqr(a, b, m @ np.diag([1.0, 2.0, 3.0, 4.0]).astype(np.float32) @ m.T, r, method=method)
    with pytest.raises(ValueError, match="Q holds NaN or inf"):
        dlqr(a, b, np.full((4, 4), np.nan), r, method=method)


def test_lqr_rejects_bad_problems() -> None:
    with pytest.raises(RuntimeError):
        solve_discrete_are([[2.0]], [[0.0]], [[1.0]], [[1.0]])  # unstable and uncontrollable
    with pytest.raises(ValueError):
        solve_discrete_are([[1.0]], [[1.0]], [[1.0]], [[0.0]])  # R not positive definite
    with pytest.raises(ValueError):
        solve_discrete_are(np.eye(2), np.ones((2, 1)), np.eye(3), np.eye(1))
    with pytest.raises(ValueError):
        solve_discrete_are([[1.0]], [[1.0]], [[1.0]], [[1.0]], method="newton")  # type: ignore[arg-type]


def test_lqr_refuses_a_wrongly_shaped_b_and_a_gain_that_does_not_stabilise() -> None:
    a, b = np.eye(4) + 0.1 * np.eye(4, k=2), np.vstack([np.zeros((2, 2)), 0.1 * np.eye(2)])
    k, _ = dlqr(a, b, np.eye(4), np.eye(2))
    assert k.shape == (2, 4)
    for wrong in (b.T, b.reshape(-1)):  # (2, 4) and (8,): reshaping them to (4, 2) would silently solve another system
        with pytest.raises(ValueError, match="shape"):
            dlqr(a, wrong, np.eye(4), np.eye(2))
    k_vector, _ = dlqr([[1.0, 0.1], [0.0, 1.0]], [0.0, 0.1], np.eye(2), [[1.0]])  # a 1-D B of length n: one input
    assert k_vector.shape == (1, 2)
    # Q = 0 on an unstable system: (Q^1/2, A) is not detectable and the iteration stays at P = 0, K = 0. The
    # stabilising solution (P = 1.25) exists but is not what the iteration finds; K = 0 must not come back as it.
    with pytest.raises(RuntimeError, match="stabilis"):
        dlqr([[1.5]], [[1.0]], [[0.0]], [[1.0]])


# ------------------------------------------------------------------------------------------------- PID


def _first_order_plant(controller: PID, setpoint: float, steps: int, dt: float = 0.05) -> np.ndarray:
    # dx/dt = -x + u, exactly discretised.
    a, b = math.exp(-dt), 1.0 - math.exp(-dt)
    x, xs = 0.0, []
    for _ in range(steps):
        x = a * x + b * float(controller(setpoint, x))
        xs.append(x)
    return np.array(xs)


def test_pid_integral_removes_steady_state_error() -> None:
    p_only = _first_order_plant(PID(kp=2.0, dt=0.05), 1.0, 400)
    pi = _first_order_plant(PID(kp=2.0, ki=2.0, dt=0.05), 1.0, 400)
    # P alone settles at kp / (1 + kp) = 2/3; the integral term removes the offset.
    assert p_only[-1] == pytest.approx(2.0 / 3.0, abs=1e-3)
    assert abs(pi[-1] - 1.0) < 1e-3


def test_pid_drives_point_mass_to_setpoint() -> None:
    dt, target = 0.05, np.array([0.8, -0.5])
    a_c = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), -np.eye(2)]])
    a_d, b_d = zoh_discretize(a_c, np.vstack([np.zeros((2, 2)), 2 * np.eye(2)]), dt)
    pid = PID(kp=[1.0, 1.0], ki=0.1, kd=0.5, dt=dt, output_limits=(-1.0, 1.0))
    x = np.zeros(4)
    for _ in range(2000):
        u = pid(target, x[:2], measurement_rate=x[2:])
        assert u.shape == (2,) and np.all(np.abs(u) <= 1.0)
        x = a_d @ x + b_d @ u
    np.testing.assert_allclose(x[:2], target, atol=1e-3)


def test_pid_anti_windup_and_no_derivative_kick() -> None:
    pid = PID(kp=0.5, ki=1.0, dt=0.1, output_limits=(-1.0, 1.0))
    outputs = [float(pid(1.0, 0.0)) for _ in range(1000)]  # stuck plant: the output saturates for a long time
    assert outputs[0] == pytest.approx(0.6) and outputs[-1] == 1.0
    # Without anti-windup the integral would be ~100 and the output would stay saturated at zero error.
    assert abs(float(pid(0.0, 0.0))) < 1.0
    kick = PID(kp=0.0, kd=1.0, dt=0.1)
    kick(0.0, 0.0)
    assert float(kick(5.0, 0.0)) == 0.0  # a setpoint jump with a still plant gives no derivative spike
    assert float(kick(5.0, 0.2)) == pytest.approx(-2.0)  # the measurement moving does
    kick.reset()
    assert float(kick(5.0, 3.0)) == 0.0  # after reset, no finite difference against stale data
    for dt in (0.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="dt must be finite and > 0"):
            PID(kp=1.0, dt=dt)


# -------------------------------------------------------------------------------------------- examples


def test_lqr_vs_pid_example_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = _load_example("lqr_vs_pid")
    out = tmp_path / "fig1.png"
    result = example.main(["--out", str(out), "--data-steps", "400", "--horizon", "80"])
    assert out.read_bytes()[:8] == PNG_MAGIC
    # Identification from noisy data is close to the true discretisation, and LQR on it reaches the target.
    assert result["error_a"] < 0.02 and result["error_b"] < 0.02
    lqr = result["results"]["LQR (learned A', B')"]
    assert lqr["final_error"] < 0.02 and lqr["settling_time"] is not None
    assert [r["steps"] for r in result["results"].values()] == [80, 80]
    # A horizon past the registered env's 200-step limit is run in full, not cut at 200 steps.
    longer = example.main(["--out", str(out), "--data-steps", "400", "--horizon", "260"])
    assert [r["steps"] for r in longer["results"].values()] == [260, 260]
    bad_flags = [
        (["--data-steps", "0"], "--data-steps must be >= 10"),
        (["--horizon", "0"], "--horizon must be >= 1"),
        (["--state-noise", "-1"], "--state-noise must be a std >= 0"),
    ]
    for flags, message in bad_flags:
        with pytest.raises(SystemExit):
            example.main(["--out", str(out), *flags])
        assert message in capsys.readouterr().err


def test_bandit_example_runs(tmp_path: Path) -> None:
    example = _load_example("bandit")
    out, regret_out = tmp_path / "fig2.png", tmp_path / "regret.png"
    result = example.main(
        [
            "--out",
            str(out),
            "--regret-out",
            str(regret_out),
            "--seeds",
            "1",
            "--rounds",
            "3",
            "--train-steps",
            "150",
            "--grid",
            "51",
        ]
    )
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert regret_out.read_bytes()[:8] == PNG_MAGIC
    # Querying the most uncertain action collapses the ensemble's disagreement there.
    fig = result["figure"]
    assert fig["std_at_query_after"] < 0.5 * fig["std_at_query_before"]
    assert set(result["regrets"]) == {"UCB", "Thompson", "greedy", "random"}
    for regret in result["regrets"].values():
        assert regret.shape == (1, 3) and np.all(regret >= -1e-12)


def test_bandit_example_refuses_empty_runs_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = _load_example("bandit")
    for flag in ("--rounds", "--seeds", "--n-init", "--members", "--train-steps", "--grid"):
        with pytest.raises(SystemExit):
            example.main(["--out", str(tmp_path / "fig2.png"), flag, "0"])
        assert f"{flag} must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        example.main(["--out", str(tmp_path / "fig2.png"), "--members", "1"])
    assert "--members must be >= 2" in capsys.readouterr().err
    assert not (tmp_path / "fig2.png").exists()  # refused before the figure's fits
