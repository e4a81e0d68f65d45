"""The default link: pymavlink, every message ours (see :mod:`offboard.link` for the interface).

State from ATTITUDE_QUATERNION (or ATTITUDE), LOCAL_POSITION_NED (or ODOMETRY); commands as
COMMAND_LONG, each waiting for its COMMAND_ACK; setpoints only when the flight code sends one
(nothing here re-sends on its own, so a hung controller stops the stream and the flight stack's
offboard-loss failsafe takes over).
"""
from __future__ import annotations

import math
import time

from ..state import Setpoint
from .arrival import POLL_BEFORE_S, ArrivalClock, PollBudget, spin_yield
from .assembler import StateSample
from .core import LinkCore
from .encode import encode_setpoint, setpoint_frame


class PymavlinkLink(LinkCore):
    name = "pymavlink"

    def __init__(self, url: str, on_frame=None, busy_poll_s: float = 0.0, **transport_kwargs):
        super().__init__(url, on_frame=on_frame, **transport_kwargs)
        # Busy polling (see wait_fresh): poll the socket without sleeping from this long (s)
        # before each state is due until a period after it; 0 sleeps in select until a datagram comes.
        if not (busy_poll_s >= 0.0 and math.isfinite(busy_poll_s)):
            raise ValueError(f"busy_poll_s must be finite and >= 0, got {busy_poll_s}")
        self.busy_poll_s = float(busy_poll_s)
        self.arrivals = ArrivalClock()
        # Without busy polling, the wait still polls around each state for what a quarter core
        # leaves after the loop's own work (None: never; it sleeps until a datagram comes).
        self.poll_budget: PollBudget | None = PollBudget()
        self._taken_s: float | None = None    # when the last state wait_fresh returned was taken
        self.transport.handlers.append(self._on_message)
        # The two state messages skip pymavlink's generic parser (offboard.link.fastpath) and go
        # from the receive path straight into the assembler.
        a = self.assembler
        self.transport.set_fast_handlers({31: a.attitude_quaternion, 32: a.local_position_ned})

    # --- receiving -----------------------------------------------------------------------

    def _on_message(self, msg) -> None:
        if not self.transport.from_vehicle(msg):
            return
        t = msg.get_type()
        a = self.assembler
        if t == "ATTITUDE_QUATERNION":
            a.attitude((msg.q1, msg.q2, msg.q3, msg.q4),
                       (msg.rollspeed, msg.pitchspeed, msg.yawspeed), msg.time_boot_ms / 1000.0)
        elif t == "ATTITUDE":
            a.attitude_euler(msg.roll, msg.pitch, msg.yaw,
                             (msg.rollspeed, msg.pitchspeed, msg.yawspeed), msg.time_boot_ms / 1000.0)
        elif t == "LOCAL_POSITION_NED":
            a.position((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), msg.time_boot_ms / 1000.0)
        elif t == "ODOMETRY":
            a.odometry((msg.x, msg.y, msg.z), tuple(msg.q), (msg.vx, msg.vy, msg.vz),
                       (msg.rollspeed, msg.pitchspeed, msg.yawspeed), msg.time_usec / 1e6,
                       int(msg.child_frame_id), int(msg.reset_counter))

    def wait_fresh(self, mark, timeout_s: float) -> StateSample | None:
        tr, a = self.transport, self.assembler
        if not tr.can_pump:
            return a.wait_fresh(mark, timeout_s)
        # Read the socket in this (the loop's) thread: see Transport.pump. Waking a process
        # that sleeps in select costs 50-150 µs on a VM (bench/loop_latency.py's
        # vehicle_wake_us measures it on the other end), more than the rest of the step; busy
        # polling from busy_poll_s before the state is due (ArrivalClock) takes that off the
        # path, for that share of a core. Without it, the wait polls from POLL_BEFORE_S before
        # the state is due for what the CPU budget leaves (PollBudget), then sleeps in select.
        # Each read takes every frame waiting, so the state used is the newest one there.
        arrivals = self.arrivals
        if self._taken_s is not None:
            # The last state's time, noted here rather than between it and its setpoint.
            arrivals.observe(self._taken_s)
            self._taken_s = None
        now = time.monotonic()
        deadline = now + timeout_s
        spin = self.busy_poll_s
        # The polling window only moves when a state is taken (observe): found once per wait.
        poll_from, poll_to = math.inf, -math.inf
        if spin:
            poll_from, poll_to = arrivals.window(spin)
        elif self.poll_budget is not None:
            w = self.poll_budget.update(arrivals.period_s)
            if w > POLL_BEFORE_S:
                spin = POLL_BEFORE_S
                poll_from, poll_to = arrivals.window(spin, w - spin)
        poll, fresh = tr.poll, a.is_fresh
        while not fresh(mark):
            if now >= deadline:
                return None
            if poll_from <= now <= poll_to:
                if not poll():
                    spin_yield()
            else:
                left = deadline - now
                alarm = arrivals.alarm_s(spin) if spin else -math.inf
                if alarm <= now or alarm - now >= left:
                    tr.pump(left)           # not polling: sleep until a datagram comes
                elif not tr.pump(alarm - now):
                    arrivals.woke(alarm, time.monotonic())
            now = time.monotonic()
        s = a.latest()
        self._taken_s = s.state.time_s
        return s

    # --- sending -------------------------------------------------------------------------

    def send_setpoint(self, sp: Setpoint, time_boot_ms: int) -> None:
        tr = self.transport
        v = tr.vehicle
        ts, tc = v.target_system or 1, v.target_component or 1
        if tr.signing:
            tr.send(encode_setpoint(sp, ts, tc, time_boot_ms))
        else:
            tr.send_built(setpoint_frame, sp, ts, tc, time_boot_ms)
        tr.counters.setpoints_sent += 1
