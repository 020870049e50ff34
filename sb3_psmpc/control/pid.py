"""A discrete PID controller (the model-free baseline of the paper's Fig. 1)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["PID"]


class PID:
    """Discrete PID controller ``u = kp e + ki sum(e) dt + kd de/dt`` with ``e = setpoint - measurement``.

    Works element-wise on scalars or vectors (one independent loop per component).

    Two details make it usable on real plants without tuning tricks:

    * the derivative acts on the *measurement* (``-d(measurement)/dt``) rather than on the error, so a
      setpoint jump does not produce a derivative kick; if the rate is measured (e.g. a velocity
      sensor) it can be passed directly instead of finite-differencing a noisy signal;
    * anti-windup by conditional integration: while the output is saturated, error that would push it
      further into saturation is not integrated.

    :param kp: proportional gain(s).
    :param ki: integral gain(s).
    :param kd: derivative gain(s).
    :param dt: sampling period in seconds (> 0).
    :param output_limits: ``(low, high)`` clamp of the output; ``None`` for unbounded on that side.
    """

    def __init__(
        self,
        kp: ArrayLike,
        ki: ArrayLike = 0.0,
        kd: ArrayLike = 0.0,
        dt: float = 1.0,
        output_limits: tuple[ArrayLike | None, ArrayLike | None] = (None, None),
    ) -> None:
        if not (np.isfinite(dt) and dt > 0.0):  # NaN passed "dt <= 0" and made every output NaN
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        self.kp = np.asarray(kp, dtype=np.float64)
        self.ki = np.asarray(ki, dtype=np.float64)
        self.kd = np.asarray(kd, dtype=np.float64)
        self.dt = float(dt)
        low, high = output_limits
        self.low = -np.inf if low is None else np.asarray(low, dtype=np.float64)
        self.high = np.inf if high is None else np.asarray(high, dtype=np.float64)
        if np.any(np.asarray(self.low) > np.asarray(self.high)):
            raise ValueError("output_limits must satisfy low <= high")
        self._integral: NDArray[np.float64] | float = 0.0
        self._last_measurement: NDArray[np.float64] | None = None

    def reset(self) -> None:
        """Forget the integral and the previous measurement (call at the start of every episode)."""
        self._integral = 0.0
        self._last_measurement = None

    def __call__(
        self,
        setpoint: ArrayLike,
        measurement: ArrayLike,
        measurement_rate: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """Compute the control for one sampling period.

        :param setpoint: desired value(s).
        :param measurement: measured value(s).
        :param measurement_rate: measured time derivative of ``measurement``; if ``None`` it is
            finite-differenced from the previous call (0 on the first call after :meth:`reset`).
        :return: the (clamped) control, broadcast to the shape of the inputs.
        """
        y = np.asarray(measurement, dtype=np.float64)
        error = np.asarray(setpoint, dtype=np.float64) - y
        if measurement_rate is not None:
            rate = np.asarray(measurement_rate, dtype=np.float64)
        elif self._last_measurement is None:
            rate = np.zeros_like(y)
        else:
            rate = (y - self._last_measurement) / self.dt
        self._last_measurement = y.copy()

        candidate_integral = self._integral + error * self.dt
        unclamped = self.kp * error + self.ki * candidate_integral - self.kd * rate
        output = np.clip(unclamped, self.low, self.high)
        # Integrate only where the output is unsaturated, or where the error would pull it back.
        saturated_high = (unclamped > self.high) & (error * self.ki > 0)
        saturated_low = (unclamped < self.low) & (error * self.ki < 0)
        keep_old = saturated_high | saturated_low
        self._integral = np.where(keep_old, self._integral, candidate_integral)
        return np.asarray(output, dtype=np.float64)
