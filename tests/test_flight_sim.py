"""Whole flights over real UDP against the real simulator (sim-bridge as a subprocess).

Helpers here (quick configs, the simulator process, an in-process flight) are shared by the
test_run* and test_demo* files. Flights run in lockstep (one simulator step per setpoint) at
100 Hz with short trajectories, so each takes a few seconds of wall time; the failsafe tests that
must watch the vehicle act on its own after we stop commanding run at --speed instead.

Bounds below are the figures measured on these flights (see the report) with margin.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import tomlkit

from offboard.flight import ExitReason
from offboard.cli.demo import SimProcess, free_udp_port
from offboard.logs import read_log
from scenarios import InBackground, result_of, run_concurrently
from waiting import until

REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 100.0


SIM_DEFAULT = {"estimator_settle": 0.3, "mass_scale": 1.05, "position_noise": 0.002,
               "velocity_noise": 0.005}


def quick_config(directory: Path, base: str = "x500", controller: dict | None = None,
                 options: dict | None = None, sim: dict | None = None, **flight) -> Path:
    """A copy of configs/BASE.toml with a short flight: 1 m take-off, short settles, 100 Hz, and a
    simulated vehicle 5 % heavier than the design model with a little estimate noise."""
    doc = tomlkit.parse((REPO / "configs" / f"{base}.toml").read_text(encoding="utf-8"))
    f = doc["flight"]
    # state_max_age_s: several flights run at once on a shared 2-core test machine and a process
    # can wait for a core for a quarter second or more (seen: "no fresh state for 252 ms" during
    # take-off; 524 ms in a lockstep flight while the machine compiled beside the suite); 1 s
    # keeps the stale-state failsafe meaningful (the cut tests cut for 3 s and more) without flaking.
    quick = {"takeoff_altitude_m": 1.0, "settle_s": 0.5, "pre_stream_s": 0.3, "land_speed_m_s": 1.0,
             "takeoff_speed_m_s": 1.0, "state_max_age_s": 1.0}
    quick.update(flight)
    for k, v in quick.items():
        f[k] = v
    opts = f["trajectory_options"]
    opts["hover"]["duration_s"] = 2.0
    opts["figure8"]["period_s"] = 8.0
    opts["figure8"]["ramp_s"] = 1.5
    for shape, o in (options or {}).items():
        for k, v in o.items():
            opts[shape][k] = v
    doc["controller"]["rate_hz"] = RATE_HZ
    for k, v in (controller or {}).items():
        doc["controller"][k] = v
    table = tomlkit.table()
    for k, v in {**SIM_DEFAULT, **(sim or {})}.items():
        if isinstance(v, dict):
            sub = tomlkit.table()
            for kk, vv in v.items():
                sub[kk] = vv
            v = sub
        table[k] = v
    doc["sim"] = table
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{base}-quick.toml"
    path.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return path


class Sim(SimProcess):
    """sim-bridge in a subprocess sending to 127.0.0.1:port (the demo's SimProcess: its
    --json-status lines are kept), with the waits the tests need."""

    def __init__(self, config: Path, port: int, lockstep: bool = True, speed: float | None = None,
                 wind: str | None = None, log_path: Path | None = None, extra: tuple[str, ...] = ()):
        argv = [sys.executable, "-m", "sim_bridge", "--config", str(config), "--json-status",
                "--mavlink", f"udpout:127.0.0.1:{port}", *extra]
        if lockstep:
            argv += ["--lockstep", "--step-ms", f"{1000.0 / RATE_HZ:g}"]
        elif speed:
            argv += ["--speed", f"{speed:g}"]
        if wind:
            argv += ["--wind", wind]
        super().__init__(argv, log_path or Path(os.devnull))

    @property
    def last(self) -> dict:
        return self.lines[-1] if self.lines else {}

    def wait_status(self, pred, timeout_s: float) -> dict | None:
        """The first status line from now on that satisfies ``pred`` (None at the deadline, or
        once the simulator has exited and every line it printed was looked at)."""
        seen = 0

        def look() -> dict | None:
            nonlocal seen
            lines = self.lines[seen:]
            seen += len(lines)
            return next((d for d in lines if pred(d)), None)

        return until(look, timeout_s, every_s=0.05,
                     give_up=lambda: self.proc.poll() is not None and seen == len(self.lines))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)


def fly(config: Path, port: int, log_dir: Path, mode: str | None = None, trajectory: str | None = None,
        link: str = "pymavlink", sync_state: bool = True, feedforward: bool = True):
    """One flight in this process (offboard.cli.run's code path, without signal handlers)."""
    from offboard.cli.run import fly as run_fly, setup_flight
    args = argparse.Namespace(config=str(config), mode=mode, trajectory=trajectory, rate_hz=None,
                              no_feedforward=not feedforward)
    setup = setup_flight(args)
    return run_fly(setup, f"udpin:127.0.0.1:{port}", link, log_dir, sync_state, install_signals=False,
                   echo=lambda s: None)


@pytest.fixture
def sim_factory(tmp_path):
    sims: list[Sim] = []

    def start(config: Path, **kw) -> tuple[Sim, int]:
        port = free_udp_port()
        sim = Sim(config, port, log_path=tmp_path / f"sim{len(sims)}.log", **kw)
        sims.append(sim)
        return sim, port

    yield start
    for s in sims:
        s.stop()


def check_logs(log_dir: Path) -> "object":
    """The logs parse: the CSV with rows, the tlog with our setpoints and the vehicle's state."""
    from pymavlink import mavutil
    data = read_log(log_dir)
    assert len(data) > 50
    types: dict[str, int] = {}
    mlog = mavutil.mavlink_connection(str(log_dir / "flight.tlog"), dialect="common")
    while (m := mlog.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    mlog.close()
    assert types.get("HEARTBEAT", 0) >= 2 and types.get("ATTITUDE_QUATERNION", 0) > 50
    assert types.get("SET_ATTITUDE_TARGET", 0) + types.get("SET_ACTUATOR_CONTROL_TARGET", 0) > 50
    assert types.get("COMMAND_ACK", 0) >= 3
    assert json.loads((log_dir / "result.json").read_text())["reason"]
    return data


def wait_phase(log_dir: Path, phase: str, timeout_s: float) -> bool:
    """Wait until the flight's events.csv says it entered ``phase``."""
    path = log_dir / "events.csv"
    return until(lambda: path.exists() and f",phase,{phase}\n" in path.read_text(encoding="utf-8"), timeout_s)


def measured(what: str, result) -> None:
    """The figures the bounds come from (pytest -s shows them)."""
    print(f"\nmeasured {what}: rms {result.track_rms_m:.4f} m max {result.track_max_m:.4f} m "
          f"tilt {result.max_tilt_deg:.1f} deg latency p50 {result.timing.get('latency_ms_p50')} "
          f"p99 {result.timing.get('latency_ms_p99')} ms misses {result.timing.get('deadline_misses')}")


def phases_of(result) -> list[str]:
    return [p for p, _ in result.phases]


FULL_SEQUENCE = ["prestream", "arm", "offboard", "takeoff", "track", "land", "touchdown", "disarm", "done"]
# The vehicle lands the last metre itself (AUTO.LAND) and may have disarmed before we ask.
SELF_DISARMED = [p for p in FULL_SEQUENCE if p != "disarm"]


# --- the whole sequence in each output mode -------------------------------------------------------


def test_whole_sequence_rates_hover(sim_factory, tmp_path):
    cfg = quick_config(tmp_path)
    sim, port = sim_factory(cfg)
    r = fly(cfg, port, tmp_path / "log", mode="rates", trajectory="hover")
    assert r.reason is ExitReason.COMPLETE, r.detail
    measured("rates hover", r)
    assert phases_of(r) in (FULL_SEQUENCE, SELF_DISARMED)
    # No integrator in the rates design: the 5 % heavier vehicle hangs about 2 cm low.
    assert r.track_rms_m < 0.04 and r.track_max_m < 0.06
    data = check_logs(tmp_path / "log")
    assert data.meta["mode"] == "rates" and set(data.phase) >= {"takeoff", "track", "land"}
    assert sim.wait_status(lambda d: not d["armed"] and d["landed"], 5.0), sim.last


def test_whole_sequence_attitude_waypoints_from_a_file(sim_factory, tmp_path):
    wp = tmp_path / "square.toml"
    wp.write_text('speed_m_s = 1.0\n'
                  '[[waypoints]]\nnorth_m = 1.0\neast_m = 0.0\n'
                  '[[waypoints]]\nnorth_m = 1.0\neast_m = 1.0\nhold_s = 0.5\n'
                  '[[waypoints]]\nnorth_m = 0.0\neast_m = 0.0\naltitude_m = 1.5\n')
    cfg = quick_config(tmp_path)
    sim, port = sim_factory(cfg)
    r = fly(cfg, port, tmp_path / "log", mode="attitude", trajectory=str(wp))
    assert r.reason is ExitReason.COMPLETE, r.detail
    measured("attitude waypoints", r)
    assert phases_of(r) in (FULL_SEQUENCE, SELF_DISARMED)
    assert r.track_rms_m < 0.10 and r.track_max_m < 0.20
    data = check_logs(tmp_path / "log")
    assert data.meta["mode"] == "attitude"
    track = data.phase == "track"
    assert data.col("x_m")[track].max() > 0.9 and data.col("y_m")[track].max() > 0.9
    assert -data.col("z_m")[track].min() > 1.4
    assert sim.wait_status(lambda d: not d["armed"] and d["landed"], 5.0), sim.last


def test_wind_is_rejected_by_the_integral_design(sim_factory, tmp_path):
    """A steady 3 m/s wind: lqi brings the hover back onto the point, lqr keeps an offset."""
    offsets = {}

    def one(design: str) -> None:
        cfg = quick_config(tmp_path / design, controller={"design": design},
                           options={"hover": {"duration_s": 4.0}}, sim={"drag_linear": 0.5})
        sim, port = sim_factory(cfg, wind="3,0,0")
        r = fly(cfg, port, tmp_path / design / "log", mode="thrust-torque", trajectory="hover")
        assert r.reason is ExitReason.COMPLETE, r.detail
        data = read_log(tmp_path / design / "log")
        t, track = data.col("t_s"), data.phase == "track"
        last = track & (t > t[track].max() - 1.5)
        err = np.hypot(data.col("x_m")[last] - data.col("ref_x_m")[last],
                       data.col("y_m")[last] - data.col("ref_y_m")[last])
        offsets[design] = float(err.mean())

    # The two flights are independent (own simulator, own port): fly them side by side.
    th = threading.Thread(target=one, args=("lqr",))
    th.start()
    one("lqi")
    th.join(60)
    print(f"\nmeasured hover offset in 3 m/s wind, last 1.5 s: {offsets}")
    assert offsets["lqi"] < 0.02, offsets
    assert offsets["lqr"] > 3 * offsets["lqi"], offsets


def test_mavsdk_backend_flies_the_same_sequence(sim_factory, tmp_path):
    """Rates (MAVSDK's set_attitude_rate) on a figure-8 and, side by side, thrust-torque (our own
    SET_ACTUATOR_CONTROL_TARGET beside MAVSDK's offboard plugin) on a hover."""
    results = {}

    def one(mode: str, trajectory: str) -> None:
        # Two MAVSDK flights in one process beside the other test workers: MAVSDK's own threads
        # can hold this process off for a quarter second on a busy 2-core machine. The lockstep
        # simulator only waits for us, so a longer bound costs nothing; this test is about the
        # sequence through MAVSDK, not about timing.
        cfg = quick_config(tmp_path / mode, state_max_age_s=1.0)
        sim, port = sim_factory(cfg)
        results[mode] = (fly(cfg, port, tmp_path / mode / "log", mode=mode, trajectory=trajectory,
                             link="mavsdk"), sim)

    th = threading.Thread(target=one, args=("thrust-torque", "hover"))
    th.start()
    one("rates", "figure8")
    th.join(60)
    for mode, (r, sim) in results.items():
        assert r.reason is ExitReason.COMPLETE, (mode, r.detail)
        measured(f"mavsdk {mode}", r)
        print(f"measured MAVSDK re-sends kept off the wire ({mode}): {r.counters['backend_resends_suppressed']}")
        assert phases_of(r) in (FULL_SEQUENCE, SELF_DISARMED)
        assert r.counters["setpoints_sent"] > 300
        check_logs(tmp_path / mode / "log")
        assert sim.wait_status(lambda d: not d["armed"] and d["landed"], 5.0), sim.last
    assert results["rates"][0].track_rms_m < 0.10 and results["rates"][0].track_max_m < 0.20
    assert results["thrust-torque"][0].track_rms_m < 0.02


# --- failsafes: each ends safe, with logs that parse ---------------------------------------------------
#
# The vehicle must act on its own after we stop commanding, so these simulators run in real time
# (lockstep would freeze with our stream), with its failsafe timers shortened. The three flights
# are independent (own simulator, own ports, own log) and light at real time, so one fixture flies
# them side by side and each test checks one; the vehicle is watched in its status lines.
FAST_FAILSAFE = {"params": {"COM_OF_LOSS_T": 0.5, "SIM_OBL_HOLD_T": 0.5, "COM_DISARM_LAND": 0.5,
                            "MPC_LAND_SPEED": 1.5}}


def _geofence(tmp: Path) -> dict:
    # A hover the fence holds (a path that leaves it is refused before arming: test_waypoints_cli),
    # and a steady 8 N push north once airborne that carries the vehicle over the fence 0.1 m away.
    cfg = quick_config(tmp, geofence_north_m=[-10.0, 0.1], sim={**FAST_FAILSAFE, "external_force": [8.0, 0.0, 0.0]})
    port = free_udp_port()
    sim = Sim(cfg, port, lockstep=False, log_path=tmp / "sim.log")
    try:
        r = fly(cfg, port, tmp / "log", mode="thrust-torque", trajectory="hover")
        land = sim.wait_status(lambda d: d["mode"] == "AUTO.LAND", 5.0)
        down = sim.wait_status(lambda d: d["landed"] and not d["armed"], 20.0)
        return {"r": r, "land": land, "down": down, "last": sim.last, "log": tmp / "log"}
    finally:
        sim.stop()


def _stale(tmp: Path) -> dict:
    """The link goes silent mid-flight (a relay cuts it both ways)."""
    from fault_relay import FaultRelay
    cfg = quick_config(tmp, options={"hover": {"duration_s": 30.0}}, sim=FAST_FAILSAFE)
    client_port = free_udp_port()
    relay = FaultRelay(client_port).start()
    sim = Sim(cfg, relay.vehicle_port, lockstep=False, log_path=tmp / "sim.log")
    try:
        flight = InBackground(fly, cfg, client_port, tmp / "log", mode="rates", trajectory="hover")
        tracking = wait_phase(tmp / "log", "track", 30.0)
        relay.cut(60.0)
        flight.join(20.0)
        took_over = sim.wait_status(lambda d: d["failsafe"] or d["mode"] in ("AUTO.LAND", "AUTO.LOITER"), 10.0)
        down = sim.wait_status(lambda d: d["landed"] and not d["armed"], 30.0)
        return {"r": flight.result, "tracking": tracking, "alive": flight.alive, "took_over": took_over,
                "down": down, "last": sim.last, "log": tmp / "log"}
    finally:
        sim.stop()
        relay.close()


def _killed(tmp: Path) -> dict:
    cfg = quick_config(tmp, options={"hover": {"duration_s": 30.0}})
    port = free_udp_port()
    sim = Sim(cfg, port, lockstep=False, log_path=tmp / "sim.log")
    try:
        flight = InBackground(fly, cfg, port, tmp / "log", mode="thrust-torque", trajectory="hover")
        tracking = wait_phase(tmp / "log", "track", 30.0)
        sim.kill()
        flight.join(20.0)
        return {"r": flight.result, "tracking": tracking, "alive": flight.alive, "log": tmp / "log"}
    finally:
        sim.stop()


@pytest.fixture(scope="module")
def failsafes(tmp_path_factory):
    return run_concurrently({"geofence": _geofence, "stale": _stale, "killed": _killed},
                            tmp_path_factory, join_s=90.0)


def test_geofence_breach_stops_commanding_and_lands(failsafes):
    d = result_of(failsafes, "geofence")
    r = d["r"]
    assert r.reason is ExitReason.ENVELOPE and "geofence_north_m" in r.detail, r.detail
    assert r.exit_code == 7 and not r.in_envelope
    assert r.failsafe_action.startswith("land: ") and "accepted" in r.failsafe_action
    assert d["land"], d["last"]
    assert d["down"], d["last"]
    assert not d["last"]["crashed"]
    data = check_logs(d["log"])
    assert any(kind == "failsafe" for _, kind, _ in data.events)


def test_stale_state_stops_the_stream_and_the_vehicle_takes_over(failsafes):
    """We stop at once; our land request cannot cross the cut: the vehicle's own offboard-loss
    failsafe brings it down."""
    d = result_of(failsafes, "stale")
    assert d["tracking"] and not d["alive"]
    r = d["r"]
    assert r.reason is ExitReason.STALE_STATE and r.exit_code == 5, r.detail
    assert d["took_over"], d["last"]
    assert d["down"], d["last"]
    check_logs(d["log"])


def test_vehicle_killed_mid_flight_ends_the_run(failsafes):
    d = result_of(failsafes, "killed")
    assert d["tracking"] and not d["alive"]
    r = d["r"]
    assert r.reason in (ExitReason.STALE_STATE, ExitReason.VEHICLE_LOST) and r.exit_code != 0
    data = check_logs(d["log"])
    assert data.events[-1][1] in ("result", "exit")
