"""Tracking on the real flight stack: PX4 SITL (SIH) flies the same figure-8 three ways, in one run.

- ``px4``: PX4's own position controller, the path streamed as SET_POSITION_TARGET_LOCAL_NED with
  position + velocity + acceleration at 50 Hz in OFFBOARD (what a MAVSDK user does);
- ``rates``: ``offboard run --mode rates`` (the file's design: LQI with drag for sih_quadx);
- ``attitude``: ``offboard run --mode attitude``;
- ``sim-rates``, ``sim-attitude``: the same two against ``sim_bridge`` (the file's ``[sim]``
  table, real time): what our simulator predicts for PX4 (``sim_vs_px4`` in the result).

Each flight gets a fresh PX4 (``offboard.sitl.SitlInstance``; parameters with ``--param``, e.g.
``--heavy`` = ``SIH_MASS=1.25 SIH_KDV=2.0``: 25 % heavier, twice the drag, the file unchanged).
Track phase only (from the end of the take-off settle to the end of the trajectory's settle):
RMS and max of |position - reference| against PX4's estimate (what any controller sees, from
LOCAL_POSITION_NED) and against SIH's truth (``vehicle_local_position_groundtruth`` in the
ULog, pyulog), and the max tilt. Median and spread over ``--runs`` flights per controller.

    python -m bench.px4_tracking                 # 3 runs each, bench/results/px4_tracking.json
    python -m bench.px4_tracking --heavy         # bench/results/px4_tracking_heavy.json
    python -m bench.px4_tracking --smoke         # one short run each, writes nothing committed

Needs ``OFFBOARD_PX4_SITL`` (the PX4 ``run-sih`` command).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import parser, summarize, table, write_result
from offboard import trajectory as traj_mod
from offboard.config import load_config
from offboard.envelope import FlightConfig
from offboard.sitl import SitlInstance

CONFIG = Path("configs/sih_quadx.toml")
CONTROLLERS = ("px4", "rates", "attitude", "sim-rates", "sim-attitude")
HEAVY_PARAMS = {"SIH_MASS": 1.25, "SIH_KDV": 2.0}
PX4_SETPOINT_HZ = 50.0
# SET_POSITION_TARGET_LOCAL_NED type_mask: position, velocity, acceleration and yaw used; yaw
# rate and force ignored (bits 11, 9 of MAV_FRAME_LOCAL_NED's mask).
POS_VEL_ACC_YAW_MASK = 0b0000_1000_0000_0000
PX4_MAIN_OFFBOARD, PX4_MAIN_AUTO, PX4_SUB_LAND = 6, 4, 6
FLIGHT_TIMEOUT_S = 180.0


# --- what one flight measured --------------------------------------------------------------------


def track_metrics(t_s: np.ndarray, pos_ned_m: np.ndarray, ref_ned_m: np.ndarray) -> dict[str, float]:
    """RMS and max (m) of the distance between ``pos_ned_m`` and ``ref_ned_m`` (rows, same times)."""
    e = np.linalg.norm(pos_ned_m - ref_ned_m, axis=1)
    return {"rms_m": float(np.sqrt(np.mean(e * e))), "max_m": float(e.max()), "n": int(e.size),
            "duration_s": float(t_s[-1] - t_s[0]) if len(t_s) else 0.0}


def ulog_topic(path: Path, topic: str) -> dict[str, np.ndarray]:
    """One topic of a ULog as arrays: t_s (s since boot) and its fields."""
    from pyulog import ULog

    ulog = ULog(str(path), [topic])
    data = ulog.get_dataset(topic).data
    out = {k: np.asarray(v, dtype=float) for k, v in data.items()}
    out["t_s"] = out["timestamp"] * 1e-6
    return out


def truth_at(ulog_path: Path, t_s: np.ndarray) -> np.ndarray:
    """SIH's true position (NED m) at vehicle times ``t_s``, linearly interpolated.

    The ground-truth topic is in the same local frame as the estimate (both origin at EKF2's
    reference), so the difference is the estimate's error."""
    gt = ulog_topic(ulog_path, "vehicle_local_position_groundtruth")
    return np.column_stack([np.interp(t_s, gt["t_s"], gt[k]) for k in ("x", "y", "z")])


def tilt_deg(phi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.cos(phi) * np.cos(theta), -1.0, 1.0)))


# --- the offboard flights ----------------------------------------------------------------------


def read_controller_csv(path: Path) -> dict[str, np.ndarray]:
    """The track phase of offboard's controller.csv: t_s and the columns as float arrays."""
    import csv

    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "track"]
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0] if k != "phase"}


def offboard_run(mode: str, config: Path, connection: str, log_dir: Path,
                 sync: str = "timer") -> tuple[dict[str, Any], dict]:
    """``offboard run --json`` against ``connection``: its JSON result and the track phase of its log.
    ``sync``: offboard run's --sync (``state`` against a lockstep simulator)."""
    cmd = [sys.executable, "-m", "offboard", "run", "--config", str(config), "--connect", connection,
           "--mode", mode, "--json", "--log-dir", str(log_dir), "--sync", sync]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=FLIGHT_TIMEOUT_S)
    try:
        res = json.loads(proc.stdout)
    except json.JSONDecodeError:
        res = {"reason": None, "detail": f"offboard run printed no JSON (exit {proc.returncode}): "
                                         f"{proc.stderr.strip().splitlines()[-1:]}"}
    csv_path = log_dir / "controller.csv"
    return res, (read_controller_csv(csv_path) if csv_path.exists() else {})


def track_figures(res: dict[str, Any], track: dict, weight_n: float | None = None) -> dict[str, Any]:
    """One offboard flight's figures from its JSON result and the track phase of its log;
    ``weight_n`` (the file's m g, N) adds the hover thrust newtons were mapped through (median
    over the track: the normalised thrust sent per newton commanded, times m g) and the flight
    stack's own figure read before arming."""
    out: dict[str, Any] = {"ok": bool(track), "reason": res.get("reason"), "exit_code": res.get("exit_code")}
    params = (res.get("vehicle") or {}).get("params") or {}
    if params.get("MPC_THR_HOVER") is not None:
        out["mpc_thr_hover"] = params["MPC_THR_HOVER"]
    if not track:
        out["error"] = f"no track phase ({res.get('reason')}: {res.get('detail')})"
        return out
    t = track["t_s"]
    pos = np.column_stack([track["x_m"], track["y_m"], track["z_m"]])
    ref = np.column_stack([track["ref_x_m"], track["ref_y_m"], track["ref_z_m"]])
    out["estimate"] = track_metrics(t, pos, ref)
    out["max_tilt_deg"] = float(tilt_deg(track["phi_rad"], track["theta_rad"]).max())
    out["state_rate_hz"] = float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 else math.nan
    lifting = track["cmd_T_n"] > 1.0
    if weight_n and lifting.any():
        out["hover_thrust"] = float(np.median(track["sp_thrust"][lifting] / track["cmd_T_n"][lifting]) * weight_n)
    return out


def fly_offboard(mode: str, params: dict[str, float], config: Path = CONFIG) -> dict[str, Any]:
    """One ``offboard run`` on a fresh PX4; its own figures and the truth from the ULog."""
    with tempfile.TemporaryDirectory(prefix="px4-tracking-") as tmp, SitlInstance(params=params) as sitl:
        res, track = offboard_run(mode, config, sitl.connection, Path(tmp) / "log")
        sitl.stop()
        out = track_figures(res, track, load_config(config).vehicle.hover_thrust_n)
        ulogs = sitl.ulogs()
        if out["ok"] and ulogs:
            t = track["t_s"]
            pos = np.column_stack([track["x_m"], track["y_m"], track["z_m"]])
            ref = np.column_stack([track["ref_x_m"], track["ref_y_m"], track["ref_z_m"]])
            truth = truth_at(ulogs[-1], t)
            out["truth"] = track_metrics(t, truth, ref)
            out["estimate_error_rms_m"] = float(np.sqrt(np.mean(np.sum((truth - pos) ** 2, 1))))
        return out


def sim_config_for(config: Path, params: dict[str, float], directory: Path) -> Path:
    """The vehicle file sim_bridge flies: ``config`` itself, or a copy whose [sim] table applies
    the PX4 parameters the bench changes (SIH_MASS, SIH_KDV) as sim_bridge deviations."""
    if not params:
        return config
    import tomlkit

    doc = tomlkit.parse(config.read_text(encoding="utf-8"))
    sim = doc.setdefault("sim", tomlkit.table())
    vehicle = doc["vehicle"]
    if "SIH_MASS" in params:
        sim["mass_scale"] = float(params["SIH_MASS"]) / float(vehicle["mass"])
    if "SIH_KDV" in params:
        sim["drag_linear"] = float(params["SIH_KDV"])
    path = directory / config.name
    path.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return path


def fly_sim_bridge(mode: str, params: dict[str, float], config: Path = CONFIG, seed: int = 0) -> dict[str, Any]:
    """The same ``offboard run`` against sim_bridge in real time (the file's [sim] table): what our
    simulator predicts for PX4."""
    from offboard.cli.demo import SimProcess, free_udp_port

    with tempfile.TemporaryDirectory(prefix="sim-tracking-") as tmp:
        port = free_udp_port()
        cfg = sim_config_for(config, params, Path(tmp))
        sim = SimProcess([sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--seed", str(seed),
                          "--mavlink", f"udpout:127.0.0.1:{port}"], Path(tmp) / "sim.log")
        try:
            res, track = offboard_run(mode, cfg, f"udpin:127.0.0.1:{port}", Path(tmp) / "log")
        finally:
            sim.stop()
        return track_figures(res, track, load_config(cfg).vehicle.hover_thrust_n)


# --- PX4's own position controller ------------------------------------------------------------


def fly_px4_position(params: dict[str, float], fc: FlightConfig, trajectory_spec: str,
                     trajectory_opts: dict[str, Any]) -> dict[str, Any]:
    """PX4's position controller along the same take-off, settle, trajectory and settle, fed as a
    MAVSDK user feeds it: SET_POSITION_TARGET_LOCAL_NED (position, velocity, acceleration, yaw) at
    50 Hz in OFFBOARD. Error against LOCAL_POSITION_NED (the estimate) at each sample."""
    from pymavlink import mavutil

    with SitlInstance(params=params) as sitl:
        m = mavutil.mavlink_connection(sitl.connection, source_system=255, source_component=191)
        hb = m.wait_heartbeat(timeout=30)
        if hb is None:
            return {"ok": False, "error": "no HEARTBEAT"}
        sysid = m.target_system
        for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE):
            m.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                    1e6 / 100.0, 0, 0, 0, 0, 0)
        lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10)
        if lp is None:
            return {"ok": False, "error": "no LOCAL_POSITION_NED"}
        home = np.array([lp.x, lp.y, lp.z])
        att = m.recv_match(type="ATTITUDE", blocking=True, timeout=5)
        yaw0 = float(att.yaw) if att is not None else 0.0
        takeoff = traj_mod.takeoff(home, fc.takeoff_altitude_m, fc.takeoff_speed_m_s, yaw0)
        path = traj_mod.load_trajectory(trajectory_spec, home, fc.takeoff_altitude_m, yaw_rad=yaw0,
                                        **trajectory_opts)
        t_track0 = takeoff.duration_s + fc.settle_s
        t_end = t_track0 + path.duration_s + fc.settle_s

        def ref_at(t: float):
            return takeoff.sample(t) if t < t_track0 else path.sample(t - t_track0)

        state = {"t0": None, "last_send": 0.0, "boot_s": lp.time_boot_ms * 1e-3}
        rows, tilts = [], []
        phi = theta = 0.0

        def send(t_rel: float) -> None:
            r = ref_at(max(t_rel, 0.0)) if state["t0"] is not None else traj_mod.Hover(home, yaw0, 1.0).sample(0)
            p, v, a = r.position_ned_m, r.velocity_ned_m_s, r.accel_ned_m_s2
            m.mav.set_position_target_local_ned_send(
                int(state["boot_s"] * 1000) & 0xFFFFFFFF, sysid, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED,
                POS_VEL_ACC_YAW_MASK, *p, *v, *a, r.yaw_rad, 0.0)

        def pump(seconds: float, on_sample=None) -> None:
            end = time.monotonic() + seconds
            nonlocal phi, theta
            while time.monotonic() < end:
                now = time.monotonic()
                if now - state["last_send"] >= 1.0 / PX4_SETPOINT_HZ:
                    t_rel = state["boot_s"] - state["t0"] if state["t0"] is not None else 0.0
                    send(t_rel)
                    state["last_send"] = now
                msg = m.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE"], blocking=True, timeout=0.005)
                if msg is None:
                    continue
                state["boot_s"] = msg.time_boot_ms * 1e-3
                if msg.get_type() == "ATTITUDE":
                    phi, theta = msg.roll, msg.pitch
                elif on_sample is not None:
                    on_sample(msg)

        pump(1.0)                                   # PX4 needs setpoints before OFFBOARD
        m.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
        pump(0.5)
        deadline = time.monotonic() + 20.0
        armed = False
        while time.monotonic() < deadline and not armed:
            m.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            pump(0.5)
            hb = m.messages.get("HEARTBEAT")
            armed = hb is not None and bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if not armed:
            return {"ok": False, "error": "PX4 did not arm in OFFBOARD"}
        state["t0"] = state["boot_s"]

        def sample(msg) -> None:
            t_rel = msg.time_boot_ms * 1e-3 - state["t0"]
            if t_track0 <= t_rel <= t_end:
                r = ref_at(t_rel)
                rows.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, *r.position_ned_m))
                tilts.append(tilt_deg(np.array(phi), np.array(theta)))

        pump_deadline = time.monotonic() + FLIGHT_TIMEOUT_S
        while (state["boot_s"] - state["t0"]) < t_end and time.monotonic() < pump_deadline:
            pump(0.5, sample)
        m.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO, PX4_SUB_LAND, 0, 0, 0, 0)
        m.close()
        sitl.stop()
        ulogs = sitl.ulogs()
        if not rows:
            return {"ok": False, "error": "no track samples"}
        a = np.array(rows)
        t, pos, ref = a[:, 0], a[:, 1:4], a[:, 4:7]
        out = {"ok": True, "estimate": track_metrics(t, pos, ref), "max_tilt_deg": float(np.max(tilts)),
               "state_rate_hz": float((len(t) - 1) / (t[-1] - t[0]))}
        if ulogs:
            truth = truth_at(ulogs[-1], t)
            out["truth"] = track_metrics(t, truth, ref)
            out["estimate_error_rms_m"] = float(np.sqrt(np.mean(np.sum((truth - pos) ** 2, 1))))
        return out


# --- the run ---------------------------------------------------------------------------------------


def load_average() -> float:
    return os.getloadavg()[0]


def summarise_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in runs if r.get("ok")]
    out: dict[str, Any] = {"runs": len(runs), "complete": len(ok)}
    for key in ("estimate", "truth"):
        for metric in ("rms_m", "max_m"):
            vals = [r[key][metric] for r in ok if key in r]
            if vals:
                s = summarize(vals)
                out[f"{key}_{metric}"] = {"median": s["p50"], "min": s["min"], "max": s["max"]}
    tilts = [r["max_tilt_deg"] for r in ok]
    if tilts:
        out["max_tilt_deg"] = float(max(tilts))
    hover = [r["hover_thrust"] for r in ok if "hover_thrust" in r]
    if hover:
        out["hover_thrust"] = float(np.median(hover))
    return out


def fly_interleaved(name: str, runs: int, controllers: list[str], fly, truth: bool = False):
    """``runs`` flights of each controller, interleaved so a busy spell hits every controller
    alike; ``fly(controller, i)`` returns one flight's figures. Returns (results per controller,
    the load average before each flight)."""
    results: dict[str, list[dict[str, Any]]] = {c: [] for c in controllers}
    loads = []
    for i in range(runs):
        for c in controllers:
            load = load_average()
            t0 = time.monotonic()
            r = fly(c, i)
            r["load_1min"], r["wall_s"] = load, time.monotonic() - t0
            loads.append(load)
            results[c].append(r)
            if r.get("ok"):
                line = f"RMS {r['estimate']['rms_m']:.3f} m (estimate), "
                line += (f"truth {r.get('truth', {}).get('rms_m', math.nan):.3f} m, " if truth
                         else f"max {r['estimate']['max_m']:.3f} m, ")
                line += f"tilt {r['max_tilt_deg']:.1f} deg"
                if "hover_thrust" in r:
                    line += f", hover thrust {r['hover_thrust']:.3f}"
            else:
                line = f"FAILED: {r.get('error')}"
            print(f"{name}: run {i + 1}/{runs} {c}: {line}, load {load:.1f}", file=sys.stderr, flush=True)
    return results, loads


def times_below(summary: dict[str, Any], controllers: list[str], own: str) -> None:
    """Each controller's ``times_below_OWN``: the median estimate RMS of ``own`` (the flight
    stack's own controller) over its own."""
    ref = summary.get(own, {}).get("estimate_rms_m")
    if not ref:
        return
    for c in controllers:
        if c != own and summary[c].get("estimate_rms_m"):
            summary[c][f"times_below_{own}"] = ref["median"] / summary[c]["estimate_rms_m"]["median"]


def summary_rows(summary: dict[str, Any], controllers: list[str], keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """One table row per controller: complete of runs, and the median and range of each of ``keys``."""
    rows = []
    for c in controllers:
        s = summary[c]
        row = {"controller": c, "complete": f"{s['complete']}/{s['runs']}"}
        for key in keys:
            if key in s:
                row[key] = s[key]["median"]
                row[key + "_spread"] = f"{s[key]['min']:.3f}-{s[key]['max']:.3f}"
        rows.append(row)
    return rows


def finish(name: str, doc: dict[str, Any], summary: dict[str, Any], out: Path | None, smoke: bool,
           as_json: bool) -> int:
    """Write the result file, print it as JSON when asked; 0 when every flight completed."""
    path = write_result(name, doc, out, smoke)
    print(f"{name.removesuffix('_heavy')}: wrote {path}", file=sys.stderr)
    if as_json:
        print(json.dumps(doc, allow_nan=False, default=float))
    return 0 if all(s["complete"] == s["runs"] for s in summary.values()) else 1


def tracking_parser(doc: str, controllers: tuple[str, ...]) -> argparse.ArgumentParser:
    """The tracking benchmarks' parser (this one, bench.ardupilot_tracking): every benchmark's
    --smoke and --out (bench.common.parser), help from the module docstring ``doc``; --config,
    --runs, --controllers (a subset of ``controllers``) and --json."""
    p = parser(doc.split("\n\n")[0], smoke_help="one flight per controller (minutes) that checks the benchmark works")
    p.formatter_class, p.epilog = argparse.RawDescriptionHelpFormatter, doc.split("\n\n", 1)[1]
    p.add_argument("--config", type=Path, default=CONFIG, help=f"vehicle file offboard flies (default {CONFIG})")
    p.add_argument("--runs", type=int, default=3, help="flights per controller (default 3)")
    p.add_argument("--controllers", default=",".join(controllers),
                   help=f"comma-separated subset of {', '.join(controllers)} (default all)")
    p.add_argument("--json", action="store_true", help="print the result JSON on stdout")
    return p


def chosen_controllers(name: str, args: argparse.Namespace, controllers: tuple[str, ...]) -> list[str] | None:
    """--controllers as a list, or None after one line on stderr when a name or --runs is wrong."""
    chosen = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in chosen if c not in controllers]
    if bad or args.runs < 1:
        print(f"{name}: --controllers takes {', '.join(controllers)} (got {', '.join(bad)}); --runs >= 1",
              file=sys.stderr)
        return None
    return chosen


def flight_plan(args: argparse.Namespace) -> tuple[FlightConfig, Any, dict[str, Any], int]:
    """What the tracking benchmarks fly: the file's [flight], its trajectory and the trajectory's
    options, and the flights per controller (one with --smoke)."""
    fc = FlightConfig.from_config(load_config(args.config))
    return fc, fc.trajectory, fc.options_for(fc.trajectory), 1 if args.smoke else args.runs


def main(argv: list[str] | None = None) -> int:
    p = tracking_parser(__doc__, CONTROLLERS)
    p.add_argument("--heavy", action="store_true",
                   help="PX4 with SIH_MASS=1.25 SIH_KDV=2.0 (25 %% heavier, twice the drag) against the same file")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="a PX4 parameter at boot")
    args = p.parse_args(argv)
    controllers = chosen_controllers("px4_tracking", args, CONTROLLERS)
    if controllers is None:
        return 2
    if any(not c.startswith("sim-") for c in controllers) and not os.environ.get("OFFBOARD_PX4_SITL"):
        print("px4_tracking: OFFBOARD_PX4_SITL is not set (the PX4 run-sih command)", file=sys.stderr)
        return 2
    params: dict[str, float] = dict(HEAVY_PARAMS) if args.heavy else {}
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            params[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            print(f"px4_tracking: --param {item!r}: must be NAME=NUMBER", file=sys.stderr)
            return 2
    fc, spec, opts, runs = flight_plan(args)

    def fly(c: str, i: int) -> dict[str, Any]:
        if c == "px4":
            return fly_px4_position(params, fc, spec, opts)
        if c.startswith("sim-"):
            return fly_sim_bridge(c[4:], params, args.config, seed=i)
        return fly_offboard(c, params, args.config)

    results, loads = fly_interleaved("px4_tracking", runs, controllers, fly, truth=True)
    summary = {c: summarise_runs(results[c]) for c in controllers}
    times_below(summary, controllers, "px4")
    for c in ("rates", "attitude"):
        sim, px4 = summary.get(f"sim-{c}", {}), summary.get(c, {})
        if sim.get("estimate_rms_m") and px4.get("estimate_rms_m"):
            summary[f"sim-{c}"]["sim_vs_px4"] = sim["estimate_rms_m"]["median"] / px4["estimate_rms_m"]["median"]
    doc = {"config": str(args.config), "trajectory": spec, "trajectory_options": opts, "px4_params": params,
           "runs_per_controller": runs, "load_1min": summarize(loads), "summary": summary, "flights": results}
    rows = summary_rows(summary, controllers, ("estimate_rms_m", "estimate_max_m", "truth_rms_m"))
    for row in rows:
        s = summary[row["controller"]]
        row.update(max_tilt_deg=s.get("max_tilt_deg"), times_below_px4=s.get("times_below_px4"),
                   sim_vs_px4=s.get("sim_vs_px4"))
    print(table(rows, [("controller", "controller", "s"), ("complete", "ok", "s"),
                       ("estimate_rms_m", "RMS est m", ".3f"), ("estimate_rms_m_spread", "range", "s"),
                       ("estimate_max_m", "max est m", ".3f"), ("truth_rms_m", "RMS truth m", ".3f"),
                       ("truth_rms_m_spread", "range", "s"), ("max_tilt_deg", "tilt deg", ".1f"),
                       ("times_below_px4", "x below PX4", ".1f"), ("sim_vs_px4", "sim/PX4", ".2f")]),
          file=sys.stderr)
    return finish("px4_tracking_heavy" if args.heavy else "px4_tracking", doc, summary, args.out, args.smoke,
                  args.json)


if __name__ == "__main__":
    sys.exit(main())
