"""Simulator speed: physics steps per second, real-time factor in lockstep with offboard's link,
and time from launch to the first HEARTBEAT and to armable.

- steps/s: ``sim_bridge.plant.Plant.step`` for one x500 hovering in the air (rotor commands set
  each step as the simulator does), no link, no flight stack;
- lockstep: ``sim-bridge --lockstep`` flown by ``offboard run --sync state --mode rates``
  (take-off, hover, landing); the simulator's own realtime_factor status while in the air;
- launch: ``python -m sim_bridge`` started, the wall time to its first HEARTBEAT on a UDP port
  we listen on, then to the first COMMAND_ACK accepting ARM (asked every 50 ms), as PX4 SITL
  refuses arming until its estimator settles (about 1.2 s and 3 s there).

    python -m bench.sim_speed [--smoke]
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import tomlkit  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from offboard.config import load_config  # noqa: E402
from offboard.model import Mixer  # noqa: E402

from offboard.cli.demo import free_udp_port

from .common import parser, progress, summarize, table, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "x500.toml"


def plant_steps_per_s(n_steps: int) -> float:
    from sim_bridge.plant import Plant, plant_params_from_vehicle

    cfg = load_config(CONFIG)
    v = cfg.vehicle
    plant = Plant(plant_params_from_vehicle(v))
    hover = Mixer.for_vehicle(v).mix([v.mass_kg * v.gravity_m_s2, 0.0, 0.0, 0.0])
    rotors = [float(u) for u in hover]
    plant.set_state(down_m=-5.0, rotors_n=rotors)
    step, command = plant.step, plant.set_rotor_commands
    t0 = time.perf_counter()
    for _ in range(n_steps):
        command(rotors)
        step()
    return n_steps / (time.perf_counter() - t0)


def launch_times(timeout_s: float = 20.0) -> dict:
    """Seconds from Popen to the first HEARTBEAT and to ARM accepted."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    port = sock.getsockname()[1]
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--config", str(CONFIG), "--mavlink",
                             f"udpout:127.0.0.1:{port}"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    out = {"first_heartbeat_s": None, "armable_s": None}
    addr = None
    next_arm = 0.0
    try:
        while time.perf_counter() - t0 < timeout_s and out["armable_s"] is None:
            now = time.perf_counter()
            if addr is not None and now >= next_arm:
                sock.sendto(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav), addr)
                next_arm = now + 0.05
            try:
                data, addr_ = sock.recvfrom(4096)
            except socket.timeout:
                continue
            t = time.perf_counter() - t0
            for m in mav.parse_buffer(data) or ():
                kind = m.get_type()
                if kind == "HEARTBEAT" and out["first_heartbeat_s"] is None:
                    out["first_heartbeat_s"], addr = t, addr_
                elif kind == "COMMAND_ACK" and m.command == 400 and m.result == 0:
                    out["armable_s"] = t
                    sock.sendto(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
                                addr)
    finally:
        proc.kill()
        proc.wait(10)
        sock.close()
    return out


def lockstep_flight(hover_s: float, takeoff_m: float, workdir: Path) -> dict:
    """A lockstep flight: the simulator's realtime_factor while armed, and the flight's result."""
    doc = tomlkit.parse(CONFIG.read_text())
    doc["flight"]["trajectory_options"]["hover"] = {"duration_s": hover_s}
    doc["flight"]["pre_stream_s"] = 0.2
    doc["flight"]["takeoff_altitude_m"] = takeoff_m
    doc["flight"]["settle_s"] = 0.5
    doc["sim"] = {"estimator_settle": 0.3}
    cfg = workdir / "x500_lockstep.toml"
    cfg.write_text(tomlkit.dumps(doc))
    port = free_udp_port()
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--lockstep", "--step-ms", "4",
                            "--json-status", "--mavlink", f"udpout:127.0.0.1:{port}"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    t0 = time.perf_counter()
    try:
        run = subprocess.run([sys.executable, "-m", "offboard", "run", "--config", str(cfg), "--connect",
                              f"udpin:127.0.0.1:{port}", "--mode", "rates", "--sync", "state", "--rate-hz", "250",
                              "--trajectory", "hover", "--log-dir", str(workdir / "log"), "--json"],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
        wall = time.perf_counter() - t0
    finally:
        sim.terminate()
        try:
            lines, _ = sim.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            lines, _ = sim.communicate()
    status = [json.loads(s) for s in lines.splitlines() if s.startswith("{")]
    # In the air only: on the ground the flight sequence paces itself on the wall clock (ACKs).
    rtf = [s["realtime_factor"] for s in status if s.get("armed") and not s.get("landed") and s.get("realtime_factor")]
    rtf_over = "in air"
    if not rtf:      # a flight shorter than the status period (the smoke form): while armed
        rtf = [s["realtime_factor"] for s in status if s.get("armed") and s.get("realtime_factor")]
        rtf_over = "armed"
    try:
        result = json.loads(run.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        raise RuntimeError(f"offboard run gave no JSON (exit {run.returncode}): {run.stderr[-1500:]}") from None
    sim_s = max((s["t_sim_s"] for s in status), default=0.0)
    return {"exit_code": result.get("exit_code"), "reason": result.get("reason"), "wall_s": wall,
            "sim_s": sim_s, "realtime_factor_in_air": summarize(rtf), "realtime_factor_over": rtf_over,
            "loop_latency_ms_p50": result.get("timing", {}).get("latency_ms_p50")}


def main(argv: list[str] | None = None) -> int:
    args = parser(__doc__).parse_args(argv)
    n_steps, runs, launches, hover_s, takeoff_m = ((5_000, 2, 1, 0.5, 0.5) if args.smoke
                                                   else (50_000, 7, 5, 10.0, 2.0))
    plant_steps_per_s(1000)   # warm the imports
    progress(f"sim_speed: {runs} x {n_steps} plant steps")
    steps = summarize(plant_steps_per_s(n_steps) for _ in range(runs))
    progress(f"sim_speed: {launches} simulator launch(es), then a hover flight")
    launch = [launch_times() for _ in range(launches)]
    hb = summarize(x["first_heartbeat_s"] for x in launch if x["first_heartbeat_s"] is not None)
    arm = summarize(x["armable_s"] for x in launch if x["armable_s"] is not None)
    workdir = Path(tempfile.mkdtemp(prefix="bench-sim-"))
    try:
        lock = lockstep_flight(hover_s, takeoff_m, workdir)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    rows = [{"what": "plant steps/s (no link)", "p50": steps["p50"], "min": steps["min"], "max": steps["max"],
             "target": ">= 50000"},
            {"what": "launch -> first HEARTBEAT (s)", "p50": hb.get("p50"), "min": hb.get("min"),
             "max": hb.get("max"), "target": "<= 0.3 (PX4 SITL ~1.2)"},
            {"what": "launch -> armable (s)", "p50": arm.get("p50"), "min": arm.get("min"), "max": arm.get("max"),
             "target": "(PX4 SITL ~3)"},
            {"what": "lockstep real-time factor (in air)", "p50": lock["realtime_factor_in_air"].get("p50"),
             "min": lock["realtime_factor_in_air"].get("min"), "max": lock["realtime_factor_in_air"].get("max"),
             "target": "4 ms steps, offboard --sync state"}]
    print(table(rows, [("what", "figure", "s"), ("p50", "median", ".3f"), ("min", "min", ".3f"),
                       ("max", "max", ".3f"), ("target", "target / reference", "s")]))
    result = {"config": CONFIG.name, "smoke": args.smoke, "plant_steps": n_steps, "hover_s": hover_s,
              "takeoff_altitude_m": takeoff_m,
              "plant_steps_per_s": steps, "first_heartbeat_s": hb, "armable_s": arm, "launches": launch,
              "lockstep": lock}
    path = write_result("sim_speed", result, args.out, args.smoke)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
