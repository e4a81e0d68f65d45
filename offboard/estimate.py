"""What the controller does to a flight stack's estimate before it feeds it back.

Two things seen on PX4 (SIH, EKF2) that a state-feedback law must not take at face value:

- The reported velocity is not the derivative of the reported position: once SIH adds sensor
  noise, LOCAL_POSITION_NED's vx/vy drift from d(x, y)/dt by 0.1-0.35 m/s RMS (slowly, seconds).
  The controller is judged on (and integrates) the position, so velocity feedback on a velocity
  that disagrees with it holds a standing position error. The complementary filter here keeps
  the reported velocity's fast part and takes its slow part from the position:
  ``v = v_reported - b``, ``b' = ((v_reported - dp/dt) - b) / tau`` (``tau`` =
  ``velocity_bias_tau_s``; 0 turns it off).
- Estimator resets: EKF2 re-anchors its position (a GPS jump, a new origin) and the reported
  position jumps while the vehicle did not move. A jump beyond ``jump_m`` from where the last
  position and velocity say the vehicle is now is taken as a reset, and returned, so the
  controller shifts its reference with the estimate instead of kicking the vehicle back
  (``jump_m`` = 0: off, every jump is flown).

Plain floats: this runs on the state-to-setpoint path.
"""
from __future__ import annotations

import math


class EstimateConditioner:
    """Per-step velocity bias removal and reset detection on NED position/velocity (m, m/s)."""

    def __init__(self, velocity_bias_tau_s: float = 0.0, jump_m: float = 0.0):
        if not (velocity_bias_tau_s >= 0.0 and jump_m >= 0.0):
            raise ValueError(f"velocity_bias_tau_s and jump_m must be >= 0, got {velocity_bias_tau_s}, {jump_m}")
        self.tau_s = float(velocity_bias_tau_s)
        self.jump_m = float(jump_m) if jump_m > 0.0 else math.inf
        self.resets = 0
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new flight phase, a new link)."""
        self._last: tuple[float, float, float, float, float, float] | None = None
        self.bias = [0.0, 0.0, 0.0]

    def update(self, x: float, y: float, z: float, vx: float, vy: float, vz: float, dt_s: float
               ) -> tuple[float, float, float, tuple[float, float, float] | None]:
        """The velocity to feed back (m/s NED) and the position jump (m NED) when this sample
        is an estimator reset, else None. ``dt_s`` (s) since the previous sample."""
        last, b = self._last, self.bias
        jump = None
        if last is not None and dt_s > 0.0:
            lx, ly, lz, lvx, lvy, lvz = last
            # Where the last sample says the vehicle is now (mean of the two velocities).
            jx = x - lx - 0.5 * (vx + lvx) * dt_s
            jy = y - ly - 0.5 * (vy + lvy) * dt_s
            jz = z - lz - 0.5 * (vz + lvz) * dt_s
            if jx * jx + jy * jy + jz * jz > self.jump_m * self.jump_m:
                jump = (jx, jy, jz)
                self.resets += 1
            elif self.tau_s > 0.0:
                k = min(1.0, dt_s / self.tau_s)
                b[0] += k * ((vx - (x - lx) / dt_s) - b[0])
                b[1] += k * ((vy - (y - ly) / dt_s) - b[1])
                b[2] += k * ((vz - (z - lz) / dt_s) - b[2])
        self._last = (x, y, z, vx, vy, vz)
        return vx - b[0], vy - b[1], vz - b[2], jump
