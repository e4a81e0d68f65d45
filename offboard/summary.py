"""One summary line for a flight, in the same words wherever it is printed (`offboard run`,
`offboard demo`, `offboard plot`): tracking over the phases that track a reference, tilt and loop
timing over the airborne phases, each figure saying which phases it covers. Ground phases
(prestream, arm, touchdown, disarm) are left out: a vehicle idle on the ground tracks nothing, and
a tilt after touchdown is the ground's, not the controller's (FlightResult.touchdown has it).
"""
from __future__ import annotations

import math

from .flight import AIRBORNE, Phase

TRACK_PHASES: tuple[str, ...] = (Phase.TRACK.value,)
AIRBORNE_PHASES: tuple[str, ...] = tuple(p.value for p in AIRBORNE)


def _m(x) -> str:
    return f"{x:.3f}" if x is not None and math.isfinite(x) else "n/a"


def _ms(x) -> str:
    return f"{x:.2f} ms" if x is not None and math.isfinite(x) else "n/a"


def tracking_line(rms_m, max_m, max_tilt_deg, latency_p50_ms, latency_p99_ms, deadline_misses: int,
                  steps: int, track_phases=TRACK_PHASES, airborne_phases=AIRBORNE_PHASES) -> str:
    """``position error RMS .. m max .. m (track), max tilt .. deg, loop latency (state arrival to
    setpoint sent) p50 .. p99 .., N deadline misses, S steps (takeoff+track+land)``."""
    tilt = f"{max_tilt_deg:.1f}" if max_tilt_deg is not None and math.isfinite(max_tilt_deg) else "n/a"
    return (f"position error RMS {_m(rms_m)} m max {_m(max_m)} m ({'+'.join(track_phases)}), "
            f"max tilt {tilt} deg, loop latency p50 {_ms(latency_p50_ms)} p99 {_ms(latency_p99_ms)}, "
            f"{deadline_misses} deadline misses, {steps} steps ({'+'.join(airborne_phases)})")


def result_line(result) -> str:
    """The summary of a :class:`offboard.flight.FlightResult` and why it ended."""
    t = result.timing
    if not t.get("steps"):
        return f"never airborne; {result.reason.text} (exit {result.exit_code})"
    line = tracking_line(result.track_rms_m, result.track_max_m, result.max_tilt_deg, t.get("latency_ms_p50"),
                         t.get("latency_ms_p99"), t.get("deadline_misses", 0), t.get("steps", 0))
    rate = result.state_rate
    if rate.get("received_hz") and rate.get("loop") == "state" and rate["received_hz"] < rate["asked_hz"]:
        line += f"; state {rate['received_hz']:.0f} Hz of {rate['asked_hz']:g} Hz asked, loop on each state"
    return f"{line}; {result.reason.text} (exit {result.exit_code})"
