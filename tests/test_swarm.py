"""Several vehicles: `sim-bridge --instances N` (PX4's multi-instance layout) flown by one
`offboard swarm` process, each vehicle failing safe on its own; two PX4 SITL instances together.

The simulated flights run in lockstep (the swarm steps each vehicle on its own states, and at most
at the loop rate on the ground), on the quick configuration of test_flight_sim (1 m take-off, an
8 s figure-8 at 100 Hz): 10-30 s each, longer on a loaded machine.
"""
from __future__ import annotations

import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from offboard.cli.demo import SimProcess
from offboard.config import ConfigError
from offboard.envelope import closest_pair, separation_breach
from offboard.swarm import default_connects, parse_formation
from test_flight_sim import RATE_HZ, quick_config
from waiting import until

REPO = Path(__file__).resolve().parents[1]
SWARM_TIMEOUT_S = 150.0
# Slots 4 m apart: in lockstep each vehicle's clock runs at its own pace, so the three are not in
# step along the figure-8 (1 m either side east), and never closer than 2 m.
SPACING_M = 4.0


def free_port_block(n: int) -> int:
    """A base port whose n consecutive UDP ports are free on loopback, away from PX4's 14540-14559."""
    rng = random.Random(os.getpid())
    for _ in range(200):
        base = rng.randrange(30000, 60000 - n)
        socks = []
        try:
            for p in range(base, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("0.0.0.0", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports")


def start_instances(cfg: Path, n: int, base: int, tmp_path: Path, spacing_m: float = SPACING_M) -> SimProcess:
    """``sim-bridge --instances n`` in lockstep (one step per setpoint: a busy machine slows the
    flights down but never starves a vehicle into a tilt), sending to base + i."""
    argv = [sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--instances", str(n), "--spacing",
            f"{spacing_m:g}", "--base-port", str(base), "--gcs-port", "0", "--json-status",
            "--log", str(tmp_path / "sim-log"), "--lockstep", "--step-ms", f"{1000.0 / RATE_HZ:g}"]
    sim = SimProcess(argv, tmp_path / "sim-bridge.log")
    sim.wait_running(60.0)
    return sim


def swarm_argv(cfg: Path, base: int, n: int, log_dir: Path, *extra: str) -> list[str]:
    argv = [sys.executable, "-m", "offboard", "swarm", "--config", str(cfg), "--log-dir", str(log_dir), "--json"]
    for i in range(n):
        argv += ["--connect", f"udpin:127.0.0.1:{base + i}"]
    return argv + list(extra)


def instance_pids(sim: SimProcess) -> dict[int, int]:
    """instance -> pid, from the supervisor's start lines."""
    text = Path(sim._err.name).read_text(encoding="utf-8")
    return {int(i): int(p) for i, p in re.findall(r"instance (\d+) sysid \d+ pid (\d+)", text)}


# --- pure parts ----------------------------------------------------------------------------------

def test_formation_line_and_slots_file(tmp_path):
    assert parse_formation("line:2.5", 3) == [(0.0, 0.0, 0.0), (0.0, 2.5, 0.0), (0.0, 5.0, 0.0)]
    f = tmp_path / "slots.toml"
    f.write_text("[[slot]]\nnorth_m = 0\neast_m = 0\n[[slot]]\nnorth_m = -2\neast_m = 1.5\ndown_m = -0.5\n")
    assert parse_formation(str(f), 2) == [(0.0, 0.0, 0.0), (-2.0, 1.5, -0.5)]
    c = tmp_path / "slots.csv"
    c.write_text("# two vehicles\nnorth_m,east_m\n0,0\n3,0\n")
    assert parse_formation(str(c), 2) == [(0.0, 0.0, 0.0), (3.0, 0.0, 0.0)]
    with pytest.raises(ConfigError, match="2 slots for 3 vehicles"):
        parse_formation(str(c), 3)
    with pytest.raises(ConfigError, match="--formation"):
        parse_formation("ring:2", 3)


def test_separation_rule_names_the_closest_pair():
    pos = {0: (0.0, 0.0, -1.0), 1: (0.0, 2.0, -1.0), 2: (0.0, 2.6, -1.0)}
    i, j, d = closest_pair(pos)
    assert (i, j) == (1, 2) and d == pytest.approx(0.6)
    assert separation_breach(closest_pair(pos), 0.5) is None
    why = separation_breach(closest_pair(pos), 1.0)
    assert "vehicles 1 and 2" in why and "0.60 m" in why
    assert closest_pair({0: (0.0, 0.0, 0.0)}) is None


def test_default_places_follow_px4_layout():
    assert default_connects(3) == ["udpin:0.0.0.0:14540", "udpin:0.0.0.0:14541", "udpin:0.0.0.0:14542"]
    # PX4 sends every instance above 9 to 14549: one listener per vehicle cannot share it.
    with pytest.raises(ConfigError, match="14549"):
        default_connects(11)


def test_sim_bridge_instances_bad_input_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(REPO / "configs" / "x500.toml"),
                        "--instances", "2", "--mavlink", "udpout:127.0.0.1:9"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--base-port" in r.stderr


# --- whole flights -------------------------------------------------------------------------------

def test_three_vehicles_fly_a_formation_figure8_and_land(tmp_path):
    cfg = quick_config(tmp_path, trajectory="figure8")
    base = free_port_block(3)
    sim = start_instances(cfg, 3, base, tmp_path)
    try:
        r = subprocess.run(swarm_argv(cfg, base, 3, tmp_path / "swarm", "--formation", f"line:{SPACING_M:g}"),
                           capture_output=True, text=True, timeout=SWARM_TIMEOUT_S)
    finally:
        sim.stop()
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["exit_code"] == 0
    assert [v["system_id"] for v in out["vehicles"]] == [1, 2, 3]
    for v in out["vehicles"]:
        assert v["reason"] == "COMPLETE", v
        assert v["track_rms_position_error_m"] < 0.1
        assert [p["phase"] for p in v["phases"]][-1] == "done"
        assert (Path(v["log_dir"]) / "controller.csv").is_file()
    # The same path from slots 4 m apart, not in step: never closer than 2 m, never far apart.
    assert 2.0 <= out["separation"]["closest_m"] < SPACING_M + 0.5
    assert Path(out["report"]).is_file()
    # Each simulated vehicle flew and ended landed and disarmed, on its own.
    last = {}
    for d in sim.lines:
        last[d["instance"]] = d
    assert sorted(last) == [0, 1, 2]
    assert all(d["landed"] and not d["armed"] and not d["crashed"] for d in last.values()), last


def test_one_vehicle_killed_mid_flight_only_it_fails_safe(tmp_path):
    cfg = quick_config(tmp_path, trajectory="figure8")
    base = free_port_block(3)
    sim = start_instances(cfg, 3, base, tmp_path)
    swarm = subprocess.Popen(swarm_argv(cfg, base, 3, tmp_path / "swarm", "--no-report", "--formation",
                                        f"line:{SPACING_M:g}"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Vehicle 2 airborne (0.6 m of its 1 m take-off): its simulator process dies.
        up = until(lambda: any(d.get("instance") == 2 and d["armed"] and d["position_ned_m"][2] < -0.6
                               for d in sim.lines[-6:]), 90.0, every_s=0.1)
        assert up, f"vehicle 2 never took off: {sim.lines[-3:]}"
        os.kill(instance_pids(sim)[2], signal.SIGKILL)
        out_text, err_text = swarm.communicate(timeout=SWARM_TIMEOUT_S)
    finally:
        if swarm.poll() is None:
            swarm.kill()
            swarm.wait(10)
        sim.stop()
    out = json.loads(out_text)
    by = {v["index"]: v for v in out["vehicles"]}
    assert by[2]["reason"] == "STALE_STATE", by[2]
    assert by[2]["failsafe_action"].startswith("land")
    for i in (0, 1):
        assert by[i]["reason"] == "COMPLETE", by[i]
        assert [p["phase"] for p in by[i]["phases"]][-1] == "done"
    # The status is that of the vehicle that did not complete.
    assert swarm.returncode == out["exit_code"] == 5
    assert "offboard: vehicle 2: asked the vehicle to land" in err_text
    assert "offboard: vehicle 0: asked the vehicle to" not in err_text
    assert "offboard: vehicle 1: asked the vehicle to" not in err_text


@pytest.mark.timeout(400)
def test_two_px4_sitl_instances_fly_together(px4_sitl_factory, tmp_path):
    a = px4_sitl_factory()
    b = px4_sitl_factory()
    cfg = tmp_path / "sih_quadx.toml"
    cfg.write_text((REPO / "configs" / "sih_quadx.toml").read_text(encoding="utf-8"), encoding="utf-8")
    argv = [sys.executable, "-m", "offboard", "swarm", "--config", str(cfg), "--mode", "rates",
            "--log-dir", str(tmp_path / "swarm"), "--json", "--formation", "line:3.0"]
    for inst in (a, b):
        argv += ["--connect", inst.connection, "--system-id", str(inst.system_id)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert [v["system_id"] for v in out["vehicles"]] == [a.system_id, b.system_id]
    for v in out["vehicles"]:
        assert v["reason"] == "COMPLETE", v
        assert v["vehicle"]["flight_sw_version"]          # PX4 said what it is (AUTOPILOT_VERSION)
        assert [p["phase"] for p in v["phases"]][-1] == "done"


def test_instance_files_space_the_homes_and_take_each_instance_table(tmp_path):
    import tomllib

    from sim_bridge.instances import instance_files
    from sim_bridge.sim_config import parse_sim_table

    import tomlkit

    doc = tomlkit.parse((REPO / "configs" / "x500.toml").read_text(encoding="utf-8"))
    doc["sim"] = {"mass_scale": 1.05}
    doc["sim"]["instance"] = tomlkit.aot()
    doc["sim"]["instance"].append(tomlkit.table())
    doc["sim"]["instance"].append({"mass_scale": 1.2, "params": {"COM_OF_LOSS_T": 0.5}})
    src = tmp_path / "v.toml"
    src.write_text(tomlkit.dumps(doc), encoding="utf-8")
    out = tmp_path / "out"
    out.mkdir()
    files = instance_files(str(src), 3, 4.0, out)
    sims = [parse_sim_table(f, tomllib.loads(f.read_text())["sim"]) for f in files]
    assert [s.mass_scale for s in sims] == [1.05, 1.2, 1.05]
    assert sims[1].params == {"COM_OF_LOSS_T": 0.5} and sims[0].params == {}
    lat0, lon0, _ = sims[0].home
    for i, s in enumerate(sims):
        # i x 4 m east: the same latitude, the longitude moved by 4 m / (R cos lat) each.
        assert s.home[0] == lat0
        east_m = math.radians(s.home[1] - lon0) * 6_378_137.0 * math.cos(math.radians(lat0))
        assert east_m == pytest.approx(4.0 * i, abs=1e-6)
    with pytest.raises(ConfigError, match="2 tables for 1 instances"):
        instance_files(str(src), 1, 4.0, out)
