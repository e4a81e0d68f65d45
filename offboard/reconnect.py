"""Fly again after the link failed, without restarting anything (`offboard run --reconnect N`).

After a link failsafe (the state went stale or the vehicle's HEARTBEAT stopped: a cut link, a
simulator killed and restarted on the same port) the flight has already stopped commanding and
asked the vehicle to hold or land; the vehicle's own offboard-loss failsafe brings it down. A
session then waits, commanding nothing, until the vehicle is back *and* safe on the ground:

1. its HEARTBEAT arrives again (younger than :data:`HEARTBEAT_FRESH_S`),
2. a state newer than the last one we used arrives,
3. it says it is disarmed, and on the ground when it reports a landed state (it landed and
   disarmed by itself). Not its mode: PX4, disarmed after its failsafe's landing, shows OFFBOARD
   again (the last mode asked for; UserModeIntention::onDisarm),

and then runs the whole sequence again from the ground (streams re-requested, pre-stream, arm,
OFFBOARD, take-off...). At most ``attempts`` flights more, each wait at most ``wait_s`` (s,
wall clock). Any other ending (complete, envelope, refusal, NaN, pilot took over, Ctrl-C) ends
the session: only a broken link is worth another try.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Callable

from .flight import LANDED_STATE_ON_GROUND, ExitReason, Flight, FlightResult, Interrupt
from .link import Link

RETRY_REASONS = frozenset({ExitReason.STALE_STATE, ExitReason.VEHICLE_LOST})
HEARTBEAT_FRESH_S = 1.5      # the vehicle sends HEARTBEAT at 1 Hz
POLL_S = 0.05


def summary_of(result: FlightResult, t_s: float) -> dict:
    """The short record of one ended flight kept in the final result's ``attempts``."""
    return {"reason": result.reason.name, "detail": result.detail, "failsafe_action": result.failsafe_action,
            "phases": [p for p, _ in result.phases], "ended_at_s": round(t_s, 3),
            "track_rms_position_error_m": (result.track_rms_m if math.isfinite(result.track_rms_m) else None)}


class Session:
    """Flights over one link until one ends for a reason other than a broken link."""

    def __init__(self, link: Link, make_flight: Callable[[bool], Flight], attempts: int, wait_s: float,
                 say: Callable[[str, str], None]):
        self.link, self.make_flight = link, make_flight
        self.attempts, self.wait_s = int(attempts), float(wait_s)
        self.say = say
        self.flight: Flight | None = None
        self._stop = threading.Event()
        self._t0 = time.monotonic()

    def request_stop(self) -> None:
        """Ctrl-C / SIGTERM: to the flight in the air, or end the wait."""
        self._stop.set()
        if self.flight is not None and not self.flight.finished:
            self.flight.request_stop()

    def run(self) -> FlightResult:
        history: list[dict] = []
        connected = False
        while True:
            self.flight = self.make_flight(connected)
            try:
                result = self.flight.run()
            except Interrupt:
                result = self.flight.result
                result.reason, result.detail = ExitReason.INTERRUPTED, result.detail or "interrupted"
            connected = True
            retries_left = self.attempts - len(history)
            if result.reason not in RETRY_REASONS or retries_left <= 0 or self._stop.is_set():
                if result.reason in RETRY_REASONS and self.attempts:
                    result.detail += f" (no reconnect left after {len(history)} reconnect(s))"
                result.attempts = history
                return result
            history.append(summary_of(result, time.monotonic() - self._t0))
            self.say("reconnect", f"link lost ({result.reason.name}); waiting up to {self.wait_s:g} s for the "
                     f"vehicle to come back landed and disarmed (reconnect {len(history)} of {self.attempts})")
            why_not = self.wait_for_vehicle()
            if why_not:
                result.detail += f"; reconnect {len(history)}: {why_not}"
                result.attempts = history[:-1]
                return result
            self.say("reconnect", "vehicle back, on the ground and disarmed: flying again")

    def wait_for_vehicle(self) -> str:
        """Block until the vehicle is back, fresh and safe on the ground; '' then, else why not."""
        deadline = time.monotonic() + self.wait_s
        link = self.link
        last = link.latest()
        mark = last.mark if last is not None else None
        fresh_state = False
        while time.monotonic() < deadline:
            if self._stop.is_set():
                return "interrupted while waiting for the vehicle"
            if not fresh_state:
                s = link.wait_fresh(mark, POLL_S)
                fresh_state = s is not None
            else:
                self._stop.wait(POLL_S)
            st = link.status()
            hb_ok = st is not None and st.heartbeat_age_s < HEARTBEAT_FRESH_S
            if fresh_state and hb_ok and not st.armed and st.landed_state in (None, LANDED_STATE_ON_GROUND):
                return ""
        st = link.status()
        if st is None or st.heartbeat_age_s >= HEARTBEAT_FRESH_S:
            return f"no vehicle HEARTBEAT within {self.wait_s:g} s"
        if not fresh_state:
            return f"HEARTBEAT back but no fresh state within {self.wait_s:g} s"
        return (f"the vehicle did not come back disarmed on the ground within {self.wait_s:g} s "
                f"(it is {st.mode.name}, {'armed' if st.armed else 'disarmed'})")
