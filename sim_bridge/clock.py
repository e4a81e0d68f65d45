"""How simulation time relates to the wall clock.

- Real time (``speed`` 1) or N times faster (``speed`` N): simulation time follows the wall
  clock times N. When the machine cannot keep up, the backlog beyond ``max_lag_s`` of simulation
  time is dropped (the clock is re-based), so the achieved real-time factor is simply lower;
  it is measured and reported, never faked.
- Lockstep: simulation time moves only when the bridge is told to step (one ``step_s`` per
  setpoint message); the wall clock still drives heartbeats and slow streams.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass
class Clock:
    speed: float = 1.0
    lockstep: bool = False
    step_s: float = 0.004
    # A stalled simulator catches up at tens of times real time with the controller's last
    # setpoint held: 250 ms of that flew a vehicle into a 45 deg tilt on a loaded test machine;
    # 50 ms (a few control periods) keeps a stall a hiccup.
    max_lag_s: float = 0.05
    wall0: float = field(default_factory=time.monotonic)

    def __post_init__(self):
        self._base_wall = 0.0
        self._base_sim = 0.0
        self._rate_wall = 0.0
        self._rate_sim = 0.0
        self.realtime_factor = 0.0

    def wall_s(self) -> float:
        """Seconds since launch on the monotonic wall clock."""
        return time.monotonic() - self.wall0

    def rebase(self, wall_s: float, sim_s: float) -> None:
        """Make ``sim_s`` the simulation time due at ``wall_s`` (start of the run, after a pause)."""
        self._base_wall, self._base_sim = wall_s, sim_s
        self._rate_wall, self._rate_sim = wall_s, sim_s

    def target_sim_s(self, wall_s: float, sim_s: float) -> float:
        """Where simulation time should be now (real-time modes); re-bases if far behind."""
        target = self._base_sim + (wall_s - self._base_wall) * self.speed
        if target - sim_s > self.max_lag_s:
            self._base_wall, self._base_sim = wall_s, sim_s
            target = sim_s
        return target

    def wall_until_sim(self, wall_s: float, sim_s: float) -> float:
        """Wall seconds until simulation time ``sim_s`` is due (real-time modes)."""
        return (sim_s - self._base_sim) / self.speed + self._base_wall - wall_s

    def sample_rate(self, wall_s: float, sim_s: float) -> float:
        """Real-time factor since the previous call (sim seconds per wall second)."""
        dw = wall_s - self._rate_wall
        if dw > 0:
            self.realtime_factor = (sim_s - self._rate_sim) / dw
        self._rate_wall, self._rate_sim = wall_s, sim_s
        return self.realtime_factor
