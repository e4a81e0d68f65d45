"""Tracking on the real ArduCopter (SITL, its built-in "+" quad): the same figure-8 three ways, on
one booted vehicle (it needs 24-41 s before it arms), flights interleaved.

- ``ardupilot``: ArduCopter's own position controller, in GUIDED, the path streamed as
  SET_POSITION_TARGET_LOCAL_NED with position + velocity + acceleration + yaw at 50 Hz after its
  own NAV_TAKEOFF to the take-off altitude (GUIDED does not lift off on position targets);
- ``rates``: ``offboard run --mode rates`` in GUIDED_NOGPS (configs/ardupilot_quad.toml);
- ``attitude``: ``offboard run --mode attitude``.

Track phase only (the trajectory and the settle after it), against ArduCopter's estimate
(LOCAL_POSITION_NED, what any controller sees): RMS and max of |position - reference|, the max
tilt; median and spread over ``--runs`` flights each. ArduCopter SITL writes no ground truth
beside its estimate over MAVLink, so there is no truth column here (see px4_tracking for one).

    python -m bench.ardupilot_tracking             # 3 runs each, bench/results/ardupilot_tracking.json
    python -m bench.ardupilot_tracking --smoke     # one run each, writes nothing committed

Needs ``OFFBOARD_ARDUPILOT_SITL`` (ArduPilot's ``run-copter``).
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import summarize, table
from bench.px4_tracking import (POS_VEL_ACC_YAW_MASK, chosen_controllers, finish, flight_plan, fly_interleaved,
                                offboard_run, summarise_runs, summary_rows, tilt_deg, times_below, track_figures, track_metrics,
                                tracking_parser)
from offboard import trajectory as traj_mod
from offboard.envelope import FlightConfig
from offboard.link.ardupilot import GUIDED, LAND
from offboard.sitl import ARDUPILOT, SitlInstance

CONFIG = Path("configs/ardupilot_quad.toml")
CONTROLLERS = ("ardupilot", "rates", "attitude")
SETPOINT_HZ = 50.0
FLIGHT_TIMEOUT_S = 180.0
ARM_TIMEOUT_S = 90.0             # GUIDED arms once its GPS checks pass (~41 s after boot)
TAKEOFF_TOLERANCE_M = 0.1


def fly_guided(connection: str, sysid: int, fc: FlightConfig, spec: str, opts: dict[str, Any]) -> dict[str, Any]:
    """ArduCopter's GUIDED position control along the track phase offboard flies: arm in GUIDED,
    NAV_TAKEOFF, hold the start point settle_s, then the trajectory and settle_s more, fed as
    SET_POSITION_TARGET_LOCAL_NED (position, velocity, acceleration, yaw) at 50 Hz; then LAND
    until it disarms. Error against LOCAL_POSITION_NED at each sample of the track phase."""
    from pymavlink import mavutil
    mav = mavutil.mavlink
    m = mavutil.mavlink_connection(connection, source_system=255, source_component=191)
    try:
        if m.wait_heartbeat(timeout=30) is None:
            return {"ok": False, "error": "no HEARTBEAT"}
        for msg_id in (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE):
            m.mav.command_long_send(sysid, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / 100.0, 0, 0, 0, 0, 0)
        lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10)
        att = m.recv_match(type="ATTITUDE", blocking=True, timeout=5)
        if lp is None or att is None:
            return {"ok": False, "error": "no LOCAL_POSITION_NED / ATTITUDE"}
        home, yaw0 = np.array([lp.x, lp.y, lp.z]), float(att.yaw)
        path = traj_mod.load_trajectory(spec, home, fc.takeoff_altitude_m, yaw_rad=yaw0, **opts)
        start = path.sample(0.0)
        state = {"pos": home.copy(), "phi": 0.0, "theta": 0.0, "boot_s": lp.time_boot_ms * 1e-3, "armed": False}

        def pump(seconds: float, on_sample=None, ref=None) -> None:
            end = time.monotonic() + seconds
            last_send = 0.0
            while time.monotonic() < end:
                now = time.monotonic()
                if ref is not None and now - last_send >= 1.0 / SETPOINT_HZ:
                    r = ref(state["boot_s"])
                    m.mav.set_position_target_local_ned_send(
                        int(state["boot_s"] * 1000) & 0xFFFFFFFF, sysid, 1, mav.MAV_FRAME_LOCAL_NED,
                        POS_VEL_ACC_YAW_MASK, *r.position_ned_m, *r.velocity_ned_m_s, *r.accel_ned_m_s2,
                        r.yaw_rad, 0.0)
                    last_send = now
                msg = m.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT"], blocking=True, timeout=0.005)
                if msg is None or msg.get_srcComponent() != 1:
                    continue
                if msg.get_type() == "HEARTBEAT":
                    state["armed"] = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                    continue
                state["boot_s"] = msg.time_boot_ms * 1e-3
                if msg.get_type() == "ATTITUDE":
                    state["phi"], state["theta"] = msg.roll, msg.pitch
                else:
                    state["pos"] = np.array([msg.x, msg.y, msg.z])
                    if on_sample is not None:
                        on_sample(msg)

        m.mav.command_long_send(sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                GUIDED.number, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + ARM_TIMEOUT_S
        while time.monotonic() < deadline and not state["armed"]:
            m.mav.command_long_send(sysid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            pump(1.0)
        if not state["armed"]:
            return {"ok": False, "error": "ArduCopter did not arm in GUIDED"}
        m.mav.command_long_send(sysid, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, fc.takeoff_altitude_m)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and (home[2] - state["pos"][2]) < fc.takeoff_altitude_m - TAKEOFF_TOLERANCE_M:
            pump(0.2)
        pump(fc.settle_s + 1.0, ref=lambda t: traj_mod.Hover(start.position_ned_m, start.yaw_rad, 1.0).sample(0.0))
        t0 = state["boot_s"]
        t_end = path.duration_s + fc.settle_s
        rows, tilts = [], []

        def sample(msg) -> None:
            t_rel = msg.time_boot_ms * 1e-3 - t0
            if 0.0 <= t_rel <= t_end:
                rows.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, *path.sample(t_rel).position_ned_m))
                tilts.append(float(tilt_deg(np.array(state["phi"]), np.array(state["theta"]))))

        deadline = time.monotonic() + FLIGHT_TIMEOUT_S
        while state["boot_s"] - t0 < t_end and time.monotonic() < deadline:
            pump(0.5, sample, ref=lambda t: path.sample(max(t - t0, 0.0)))
        m.mav.command_long_send(sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                LAND.number, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and state["armed"]:
            pump(0.5)
        if not rows:
            return {"ok": False, "error": "no track samples"}
        a = np.array(rows)
        t = a[:, 0]
        return {"ok": True, "estimate": track_metrics(t, a[:, 1:4], a[:, 4:7]), "max_tilt_deg": float(max(tilts)),
                "state_rate_hz": float((len(t) - 1) / (t[-1] - t[0])), "disarmed_after": not state["armed"]}
    finally:
        m.close()


def main(argv: list[str] | None = None) -> int:
    p = tracking_parser(__doc__, CONTROLLERS)
    args = p.parse_args(argv)
    controllers = chosen_controllers("ardupilot_tracking", args, CONTROLLERS)
    if controllers is None:
        return 2
    if not os.environ.get(ARDUPILOT.env_var):
        print(f"ardupilot_tracking: {ARDUPILOT.env_var} is not set (ArduPilot's run-copter)", file=sys.stderr)
        return 2
    fc, spec, opts, runs = flight_plan(args)
    with SitlInstance(ARDUPILOT, params={"GUID_OPTIONS": 8}) as sitl, \
            tempfile.TemporaryDirectory(prefix="ardupilot-tracking-") as tmp:
        def fly(c: str, i: int) -> dict[str, Any]:
            if c == "ardupilot":
                return fly_guided(sitl.connection, sitl.system_id, fc, spec, opts)
            res, track = offboard_run(c, args.config, sitl.connection, Path(tmp) / f"{c}-{i}")
            return track_figures(res, track)

        results, loads = fly_interleaved("ardupilot_tracking", runs, controllers, fly)
    summary = {c: summarise_runs(results[c]) for c in controllers}
    times_below(summary, controllers, "ardupilot")
    doc = {"config": str(args.config), "trajectory": spec, "trajectory_options": opts, "runs_per_controller": runs,
           "load_1min": summarize(loads), "summary": summary, "flights": results}
    rows = summary_rows(summary, controllers, ("estimate_rms_m", "estimate_max_m"))
    for row in rows:
        s = summary[row["controller"]]
        row.update(max_tilt_deg=s.get("max_tilt_deg"), times_below=s.get("times_below_ardupilot"))
    print(table(rows, [("controller", "controller", "s"), ("complete", "ok", "s"),
                       ("estimate_rms_m", "RMS est m", ".3f"), ("estimate_rms_m_spread", "range", "s"),
                       ("estimate_max_m", "max est m", ".3f"), ("max_tilt_deg", "tilt deg", ".1f"),
                       ("times_below", "x below ArduPilot", ".1f")]), file=sys.stderr)
    return finish("ardupilot_tracking", doc, summary, args.out, args.smoke, args.json)


if __name__ == "__main__":
    sys.exit(main())
