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
- The estimator also says when it resets: ODOMETRY's ``reset_counter`` (PX4 counts EKF2's
  resets there). A change of the counter makes the same path take a smaller jump (beyond
  RESET_FLOOR_M) as the reset: ODOMETRY and LOCAL_POSITION_NED are separate streams, so the
  jump may have come up to RESET_WINDOW_S before the counter (it is then taken back from the
  samples kept, its velocity-bias step undone, and :attr:`EstimateConditioner.jump_age_s` says
  how long it was flown) or come after it (the next RESET_WINDOW_S watch for it).

Plain floats: this runs on the state-to-setpoint path.
"""
from __future__ import annotations

import math
from collections import deque

# s: how far apart the counter and the jump it names may arrive (ODOMETRY is streamed slower
# than LOCAL_POSITION_NED: at 10 Hz it trails the position by up to 0.1 s, plus the link).
RESET_WINDOW_S = 0.3
# m: after a counter change, a sample this far from its prediction is the reset's jump. At
# 125 Hz the estimate's own sample-to-sample surprise is millimetres (EKF2's velocity against
# d(position)/dt: 0.3 m/s x 8 ms).
RESET_FLOOR_M = 0.02


class EstimateConditioner:
    """Per-step velocity bias removal and reset detection on NED position/velocity (m, m/s)."""

    def __init__(self, velocity_bias_tau_s: float = 0.0, jump_m: float = 0.0):
        if not (velocity_bias_tau_s >= 0.0 and jump_m >= 0.0):
            raise ValueError(f"velocity_bias_tau_s and jump_m must be >= 0, got {velocity_bias_tau_s}, {jump_m}")
        self.tau_s = float(velocity_bias_tau_s)
        self.jump_m = float(jump_m) if jump_m > 0.0 else math.inf
        self.resets = 0
        self.jump_age_s = 0.0       # how long the last jump returned was flown before it was known
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new flight phase, a new link)."""
        self._last: tuple[float, float, float, float, float, float] | None = None
        self.bias = [0.0, 0.0, 0.0]
        self._counter: int | None = None
        self._watch_s = 0.0         # s left watching for the jump of a counter change
        # The samples of the last RESET_WINDOW_S that moved beyond RESET_FLOOR_M from their
        # prediction: [time since (s), jump (m), what is left of its bias step (m/s)].
        self._recent: deque[list] = deque()

    def update(self, x: float, y: float, z: float, vx: float, vy: float, vz: float, dt_s: float,
               reset_counter: int = 0) -> tuple[float, float, float, tuple[float, float, float] | None]:
        """The velocity to feed back (m/s NED) and the position jump (m NED) when this sample
        is an estimator reset, else None. ``dt_s`` (s) since the previous sample;
        ``reset_counter`` the estimator's own count of its resets (ODOMETRY's; 0 when not sent)."""
        last, b = self._last, self.bias
        jump = None
        changed = self._counter is not None and reset_counter != self._counter
        self._counter = reset_counter
        self.jump_age_s = 0.0
        if last is not None and dt_s > 0.0:
            lx, ly, lz, lvx, lvy, lvz = last
            # Where the last sample says the vehicle is now (mean of the two velocities).
            jx = x - lx - 0.5 * (vx + lvx) * dt_s
            jy = y - ly - 0.5 * (vy + lvy) * dt_s
            jz = z - lz - 0.5 * (vz + lvz) * dt_s
            d2 = jx * jx + jy * jy + jz * jz
            floor2 = RESET_FLOOR_M * RESET_FLOOR_M
            if d2 > self.jump_m * self.jump_m or ((changed or self._watch_s > 0.0) and d2 > floor2):
                jump = (jx, jy, jz)
                self.resets += 1
                self._watch_s = 0.0
                self._recent.clear()
            else:
                step = (0.0, 0.0, 0.0)
                k = min(1.0, dt_s / self.tau_s) if self.tau_s > 0.0 else 0.0
                if k:
                    step = (k * ((vx - (x - lx) / dt_s) - b[0]), k * ((vy - (y - ly) / dt_s) - b[1]),
                            k * ((vz - (z - lz) / dt_s) - b[2]))
                    b[0] += step[0]
                    b[1] += step[1]
                    b[2] += step[2]
                recent = self._recent
                for r in recent:
                    # What is left in the bias of that sample's step: the filter forgets it.
                    r[0] += dt_s
                    r[2] = (r[2][0] * (1.0 - k), r[2][1] * (1.0 - k), r[2][2] * (1.0 - k))
                while recent and recent[0][0] > RESET_WINDOW_S:
                    recent.popleft()
                if d2 > floor2:
                    recent.append([0.0, (jx, jy, jz), step])
                self._watch_s = max(0.0, self._watch_s - dt_s)
                if changed:
                    jump = self._jump_before()
                    if jump is None:
                        self._watch_s = RESET_WINDOW_S      # the jump is still to come
        self._last = (x, y, z, vx, vy, vz)
        return vx - b[0], vy - b[1], vz - b[2], jump

    def _jump_before(self) -> tuple[float, float, float] | None:
        """The reset's jump among the recent samples (the largest), its velocity-bias step taken
        back; None when there was none."""
        if not self._recent:
            return None
        age, jump, step = max(self._recent, key=lambda r: r[1][0] ** 2 + r[1][1] ** 2 + r[1][2] ** 2)
        b = self.bias
        b[0] -= step[0]
        b[1] -= step[1]
        b[2] -= step[2]
        self._recent.clear()
        self.resets += 1
        self.jump_age_s = age
        return jump
