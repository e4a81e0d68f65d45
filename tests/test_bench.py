"""Each benchmark's smoke form runs and writes well-formed JSON (never a timing threshold)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# Time limits are hang guards, not speed checks: a smoke run that takes 45 s on a quiet 2-core
# machine took over 60 s with a compile and the rest of the suite beside it.
SMOKE_TIMEOUT_S = 170.0
HANG_GUARD_S = 180


def smoke(name: str, tmp_path: Path, *extra: str, timeout_s: float = SMOKE_TIMEOUT_S) -> dict:
    out = tmp_path / f"{name}.json"
    run = subprocess.run([sys.executable, "-m", f"bench.{name}", "--smoke", "--out", str(out), *extra],
                         cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    assert run.returncode == 0, run.stderr[-3000:]
    assert f"wrote {out}" in run.stdout
    doc = json.loads(out.read_text())       # strict JSON: write_result refuses NaN
    assert doc["benchmark"] == name
    m = doc["machine"]
    assert m["cpu"] and m["cores"] >= 1 and m["python"].count(".") == 2
    assert m["packages"]["numpy"] and m["packages"]["pymavlink"]
    return doc


def finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.timeout(HANG_GUARD_S)
def test_loop_latency_smoke(tmp_path):
    png = tmp_path / "latency.png"
    doc = smoke("loop_latency", tmp_path, "--plot", str(png))
    assert doc["smoke"] is True
    got = {r["contender"] for r in doc["rows"]}
    assert got == {"floor", "lean-busy", "offboard", "offboard-busy", "offboard-mavsdk", "mavsdk-echo"}
    for r in doc["rows"]:
        run = r["per_run"][0]
        assert run["time_source"] in ("kernel", "recvmsg")
        assert run["vehicle_wake_us"]["n"] > 0
        assert run["host_steal_percent"] is None or 0.0 <= run["host_steal_percent"] <= 100.0
        assert run["cpu_cores"] is None or 0.0 <= run["cpu_cores"] <= doc["machine"]["cores"] + 0.1
        lat = r["latency_us"]
        assert lat["n"] > 0, r
        assert 0 < lat["min"] <= lat["p50"] <= lat["p99"] <= lat["p99_9"] <= lat["max"]
        assert 0 < r["answered_fraction"] <= 1
        assert r["per_run"] and "_samples" not in r["per_run"][0]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.timeout(HANG_GUARD_S)
def test_loop_latency_runs_a_before_tree_beside_this_one(tmp_path):
    """``--before TREE`` runs the offboard contenders from another checkout in the same run (here
    this tree itself, which stands for any checkout); a path that is no checkout is refused."""
    doc = smoke("loop_latency", tmp_path, "--contenders", "offboard", "--before", str(ROOT))
    rows = {r["contender"]: r for r in doc["rows"]}
    assert set(rows) == {"offboard", "offboard@before"}
    assert rows["offboard@before"]["latency_us"]["n"] > 0
    assert doc["before"]["tree"] == str(ROOT)
    bad = subprocess.run([sys.executable, "-m", "bench.loop_latency", "--smoke", "--before", str(tmp_path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--before" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.timeout(HANG_GUARD_S)
def test_hot_path_steps_smoke(tmp_path):
    doc = smoke("hot_path_steps", tmp_path)
    assert doc["smoke"] is True and doc["states"] > 0
    steps = {s["step"]: s for s in doc["steps"]}
    assert set(steps) == {"empty poll", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "snapshot", "controller", "send"}
    for s in steps.values():      # every state was measured on both sides
        assert s["offboard_us"]["n"] == s["lean_us"]["n"] == doc["states"]
        assert finite_positive(s["offboard_us"]["p50"]) and finite_positive(s["lean_us"]["p50"])


@pytest.mark.timeout(HANG_GUARD_S)
def test_loop_steadiness_smoke(tmp_path):
    doc = smoke("loop_steadiness", tmp_path)
    assert doc["duration_s"] == 2.0 and doc["rate_hz"] == 1000.0
    assert doc["setpoints"] > 0 and finite_positive(doc["setpoints_per_s"])
    assert doc["jitter_us"]["n"] == doc["setpoints"] - 1
    assert len(doc["machine_cpu_busy_percent_per_core"]) == doc["machine"]["cores"]
    assert doc["flight_exit"] == "INTERRUPTED"          # SIGINT: landed and disarmed on its own
    assert doc["flight_timing"]["steps"] > 0


@pytest.mark.timeout(HANG_GUARD_S)
def test_sim_speed_smoke(tmp_path):
    doc = smoke("sim_speed", tmp_path)
    assert finite_positive(doc["plant_steps_per_s"]["p50"])
    assert finite_positive(doc["first_heartbeat_s"]["p50"])
    assert doc["armable_s"]["p50"] >= doc["first_heartbeat_s"]["p50"]
    assert doc["lockstep"]["exit_code"] == 0, doc["lockstep"]
    assert finite_positive(doc["lockstep"]["realtime_factor_in_air"]["p50"])


@pytest.mark.timeout(HANG_GUARD_S)
def test_closed_loop_smoke(tmp_path):
    doc = smoke("closed_loop", tmp_path)
    assert finite_positive(doc["ratio"]["p50"])
    d = doc["max_difference"]
    assert set(d) == {"position_m", "angle_rad", "velocity_m_s", "rate_rad_s"}
    # The two simulations are of the same loop: they agree to well under the start offset.
    assert d["position_m"] < 0.05 and d["angle_rad"] < 0.05
    a, b = doc["final_state"]["project"], doc["final_state"]["python_control"]
    assert len(a) == len(b) == 12


@pytest.mark.timeout(HANG_GUARD_S)
def test_design_speed_smoke(tmp_path):
    doc = smoke("design_speed", tmp_path)
    kinds = [r["design"] for r in doc["rows"]]
    assert len(kinds) == len(set(kinds)) >= 6
    assert finite_positive(doc["rows"][0]["process_p50_s"])
    assert all(finite_positive(r["design_p50_ms"]) for r in doc["rows"])


@pytest.mark.timeout(240)
def test_batch_sim_smoke(tmp_path):
    doc = smoke("batch_sim", tmp_path, timeout_s=220)
    assert finite_positive(doc["vehicle_steps_per_s"]) and finite_positive(doc["scalar_steps_per_s"])
    assert [s["workers"] for s in doc["sweeps"]] == [1, 2]
    assert {b["backend"] for b in doc["batch"]} == {"fused", "numba", "numpy"}
    assert all(b["vehicle_steps"] > 0 for b in doc["batch"])


@pytest.mark.timeout(HANG_GUARD_S)
def test_swarm_scale_smoke(tmp_path):
    doc = smoke("swarm_scale", tmp_path)
    assert doc["smoke"] is True
    assert {r["contender"] for r in doc["rows"]} == {"swarm", "run-per-drone", "mavsdk-per-drone"}
    for r in doc["rows"]:
        assert r["vehicles"] == len(r["per_vehicle"]) == 2
        lat = r["latency_us"]
        assert lat["n"] > 0, r
        assert 0 < lat["min"] <= lat["p50"] <= lat["p99"] <= lat["max"]
        assert r["cpu_cores"] is None or 0.0 <= r["cpu_cores"] <= doc["machine"]["cores"] + 0.1
        for v in r["per_vehicle"]:
            assert v["answered"] > 0 and 0 <= v["deadline_misses"] <= v["states"]
    assert 0 <= doc["swarm_most_vehicles_without_misses"] <= 2


def test_params_sync_smoke(tmp_path):
    # offboard's parameter service beside PX4's own, on PX4 SITL (skips without it, as px4_sitl does)
    from offboard.pytest_plugin import _require
    from offboard.sitl import PX4
    _require(PX4)
    doc = smoke("params_sync", tmp_path)
    assert doc["smoke"] is True
    for who in ("offboard", "px4"):
        r = doc[who]
        assert r["params"] > 0 and r["list_s"]["n"] == 2 and r["set_ms"]["n"] == 4
        assert 0 < r["list_s"]["min"] <= r["list_s"]["max"] and finite_positive(r["set_ms"]["p50"])
    assert doc["offboard"]["in_force_ms"]["n"] >= 1
    assert finite_positive(doc["latency_p99_ms"]["quiet"]) and finite_positive(doc["latency_p99_ms"]["flood"])
