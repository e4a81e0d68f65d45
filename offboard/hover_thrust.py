"""The normalised thrust that hovers, estimated in flight (as PX4's mc_hover_thrust_estimator).

Why: the wire's thrust is normalised (0..1), the law works in newtons. The vehicle file's rotor
curve (``T / (4 u_max)``) is only as good as the file; the flight stack's own figure
(PX4's MPC_THR_HOVER) is a setting, and its hover-thrust estimate is not sent over MAVLink. So we
estimate it the way PX4 does: one state h (the hover thrust), constant but for process noise,
and one measurement per step, the vertical acceleration (up positive, m/s^2), predicted from the
vertical part of the normalised thrust that was sent, ``t_z``:

    a_up = g t_z / h - g - (k_v / m) v_up,        H = d a_up / d h = -g t_z / h^2,

a scalar Kalman filter. The acceleration comes from the estimate's vertical velocity, differenced
(noisy: the measurement noise is set for that). Scalars only; it runs once per control step.
"""
from __future__ import annotations

import math

# Process noise (normalised thrust)^2 per second: the hover thrust drifts slowly (battery sag;
# PX4's HTE_HT_NOISE is 0.0036). 0.03 let the estimate wander by +-15 % on PX4 SITL (EKF2's
# vertical velocity, differenced, is noisier than the filter's measurement noise says); a wrong
# start is still learnt within a second from the initial 0.1 sigma.
PROCESS_NOISE = 0.005 ** 2
# Measurement noise (m/s^2)^2: a velocity differenced at 125 Hz, EKF2's velocity jitter ~5 mm/s.
MEASUREMENT_NOISE = 1.5 ** 2
# Innovations beyond this many sigmas (a manoeuvre, a bump) are not fused.
GATE_SIGMA = 3.0
HOVER_BOUNDS = (0.05, 0.95)


class HoverThrustEstimator:
    """Scalar Kalman filter on the hover thrust ``h`` (normalised, 0..1)."""

    def __init__(self, initial: float, gravity_m_s2: float, drag_per_kg: float = 0.0,
                 initial_sigma: float = 0.1):
        if not HOVER_BOUNDS[0] < initial < HOVER_BOUNDS[1]:
            raise ValueError(f"initial hover thrust must be in {HOVER_BOUNDS}, got {initial}")
        self.g = float(gravity_m_s2)
        self.kv = float(drag_per_kg)
        self.initial = float(initial)
        self.initial_var = initial_sigma ** 2
        self.reset()

    def reset(self) -> None:
        self.h = self.initial
        self.var = self.initial_var
        self.fused = 0
        self._vz_last: float | None = None

    @property
    def sigma(self) -> float:
        return math.sqrt(self.var)

    def update(self, thrust_z: float, vz_ned_m_s: float, dt_s: float) -> float:
        """One step: ``thrust_z`` the vertical part of the normalised thrust sent over the last
        ``dt_s`` seconds, ``vz_ned_m_s`` the vertical velocity now (NED, down positive). Returns h."""
        last, self._vz_last = self._vz_last, vz_ned_m_s
        if last is None or dt_s <= 0.0 or thrust_z <= 0.0:
            return self.h
        self.var += PROCESS_NOISE * dt_s
        a_up = -(vz_ned_m_s - last) / dt_s
        h, g = self.h, self.g
        predicted = g * thrust_z / h - g + self.kv * vz_ned_m_s
        H = -g * thrust_z / (h * h)
        s = H * self.var * H + MEASUREMENT_NOISE / max(dt_s * 125.0, 1e-3)
        innov = a_up - predicted
        if innov * innov > GATE_SIGMA * GATE_SIGMA * s:
            return h
        k = self.var * H / s
        self.h = min(max(h + k * innov, HOVER_BOUNDS[0]), HOVER_BOUNDS[1])
        self.var = (1.0 - k * H) * self.var
        self.fused += 1
        return self.h
