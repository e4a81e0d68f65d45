"""offboard against the real PX4 flight stack (SITL with SIH), through the px4_sitl fixture: each
test boots its own PX4 on its own instance (so they run side by side) and flies in real time, so
they are few and short (a 6 s figure-8). Claims about where the vehicle was come from SIH's ground
truth in PX4's ULog (offboard.ulog), not from the estimate PX4 sends."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from pymavlink import mavutil

from offboard.link import dialect  # noqa: F401  (PX4's messages decode)
from offboard.link.px4 import FORCE_ARM_MAGIC, MAIN_OFFBOARD, OFFBOARD, Px4Mode
from offboard.ulog import read_px4_log, tracking_against_truth
from waiting import until

ROOT = Path(__file__).resolve().parents[1]
OFFBOARD_CMD = [sys.executable, "-m", "offboard"]
SHORT = {"figure8": "{ period_s = 6.0, length_m = 3.0, width_m = 1.5, ramp_s = 1.0 }"}


def px4_config(tmp_path: Path, **flight) -> Path:
    """configs/sih_quadx.toml with a 6 s figure-8, 0.5 s settles, a 0.5 s state age bound and
    ``flight`` keys replaced."""
    text = (ROOT / "configs" / "sih_quadx.toml").read_text()
    text = re.sub(r"^figure8 = .*$", f"figure8 = {SHORT['figure8']}", text, flags=re.M)
    flight.setdefault("settle_s", 0.5)
    # PX4 SITL and the loop share two cores with the rest of the suite: the file's 0.1 s bound
    # ended a real-time flight STALE_STATE (a sender that waited 111 ms for a core) under a
    # compile load. These tests are about PX4's rules, not about our stale-state failsafe.
    flight.setdefault("state_max_age_s", 0.5)
    for key, value in flight.items():
        text, n = re.subn(rf"^{key} = [^#\n]*", f"{key} = {json.dumps(value)}  ", text, flags=re.M)
        if n == 0:           # a key the file leaves at its default
            text, n = re.subn(r"^\[flight\][^\n]*\n", lambda m: f"{m.group(0)}{key} = {json.dumps(value)}\n", text,
                              flags=re.M)
        assert n == 1, key
    p = tmp_path / "px4.toml"
    p.write_text(text)
    return p


def run(cfg: Path, sitl, tmp_path: Path, *args: str, name: str = "flight", timeout_s: float = 240.0):
    log_dir = tmp_path / name
    p = subprocess.run(OFFBOARD_CMD + ["run", "--config", str(cfg), "--connect", sitl.connection, "--json",
                                   "--log-dir", str(log_dir), *args],
                       cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    result = json.loads(p.stdout) if p.stdout.strip() else None
    print(f"\nPX4 flight {' '.join(args)}: exit {p.returncode}\n{p.stderr}")
    return p, result, log_dir


def commands_sent(log_dir: Path) -> list:
    m = mavutil.mavlink_connection(str(log_dir / "flight.tlog"), dialect=dialect.NAME)
    out = []
    while (msg := m.recv_match(type="COMMAND_LONG")) is not None:
        out.append(msg)
    return out


def check_landed_by_px4(result: dict, log_dir: Path, sitl) -> dict:
    """Complete, landed and disarmed by PX4's rules: no forced disarm on the wire, PX4's land
    detector said landed, no trust refusal, no undecoded message; truth figures for the report."""
    assert result["reason"] == "COMPLETE", result["detail"]
    assert [p["phase"] for p in result["phases"]][-4:] == ["land", "touchdown", "disarm", "done"]
    disarms = [c for c in commands_sent(log_dir) if c.command == 400 and c.param1 == 0.0]
    assert all(c.param2 != FORCE_ARM_MAGIC for c in disarms)        # asked (or PX4 disarmed itself), never forced
    c = result["counters"]
    assert all(v == 0 for v in c["refused"].values()), c["refused"]
    assert c["unknown"] == 0 and c["wrong_peer"] == 0
    ulg = until(lambda: sitl.ulogs(), 10.0)
    log = read_px4_log(ulg[-1])
    touchdown_t = next(p["vehicle_time_s"] for p in result["phases"] if p["phase"] == "touchdown")
    landed_t = log.first_landed_after(result["phases"][0]["vehicle_time_s"] + 1.0)
    assert landed_t is not None, "PX4's land detector never said landed"
    figures = tracking_against_truth(log, log_dir)
    figures["truth_tilt_after_touchdown_deg"] = log.tilt_after(touchdown_t)
    figures["px4_landed_after_touchdown_s"] = landed_t - touchdown_t
    figures["px4_messages"] = [m for _, m in log.messages if "commander" in m or "navigator" in m]
    print("measured", json.dumps(figures))
    # The truth tracks the path too (an estimate drifting off would show here): within the
    # figure-8's own size of the reference.
    assert figures["truth_max_m"] < 1.5
    return figures


def test_px4_rates_figure8_lands_and_disarms_by_px4s_rules(px4_sitl, tmp_path):
    p, result, log_dir = run(px4_config(tmp_path), px4_sitl, tmp_path, "--mode", "rates")
    assert p.returncode == 0, p.stderr
    check_landed_by_px4(result, log_dir, px4_sitl)
    assert result["vehicle"]["autopilot"] == 12
    events = (log_dir / "events.csv").read_text()
    assert "event texts from the vehicle over MAVLink FTP" in events            # the metadata PX4 serves
    assert "vehicle info: Armed by external command" in events and "Landing detected" in events
    assert "vehicle info: Armed by external command" in p.stderr
    rate = result["state_rate"]
    assert rate["received_hz"] > 0 and (rate["loop"] == "state" or rate["received_hz"] >= 0.9 * rate["asked_hz"])


def test_px4_attitude_waypoints_land_and_disarm_by_px4s_rules(px4_sitl, tmp_path):
    wp = tmp_path / "wp.toml"
    wp.write_text('speed_m_s = 1.0\n[[waypoints]]\nnorth_m = 1.5\neast_m = 0.0\n'
                  '[[waypoints]]\nnorth_m = 1.5\neast_m = 1.0\nhold_s = 0.5\n')
    p, result, log_dir = run(px4_config(tmp_path), px4_sitl, tmp_path, "--mode", "attitude",
                             "--trajectory", str(wp))
    assert p.returncode == 0, p.stderr
    check_landed_by_px4(result, log_dir, px4_sitl)


def test_px4_thrust_torque_is_refused_before_arming(px4_sitl, tmp_path):
    p, result, log_dir = run(px4_config(tmp_path), px4_sitl, tmp_path, "--mode", "thrust-torque")
    assert p.returncode == 4 and result["reason"] == "REFUSED"
    assert "thrust-torque" in result["detail"] and "--mode rates" in result["detail"]
    assert "SET_ACTUATOR_CONTROL_TARGET" in result["detail"]
    assert not [c for c in commands_sent(log_dir) if c.command in (400, 176)]      # never armed, no mode
    assert result["counters"]["setpoints_sent"] == 0


def test_px4_arming_refusal_reaches_us_in_words(px4_sitl):
    # OFFBOARD is taken on the ground without setpoints, arming in it is not (no offboard signal).
    from offboard.link import open_link
    link = open_link("pymavlink", px4_sitl.connection)
    texts = []
    link.events.on_text = texts.append
    try:
        link.connect(15.0)
        assert until(lambda: link.events._current_seq is not None, 10.0)
        assert "over MAVLink FTP" in link.events.load(5.0)
        assert link.set_mode(OFFBOARD, retries=2).ok
        res = link.arm(True, retries=1)
        assert not res.ok and res.result is not None
        assert until(lambda: any(t.text.startswith("Arming denied") for t in texts), 5.0), texts
        assert until(lambda: "error: No offboard signal" in link.events.checks(), 5.0), link.events.checks()
        assert link.status().last_text.startswith("Arming denied")
    finally:
        link.close()
    print(f"\nmeasured PX4 arming refusal: {[t.text for t in texts if t.level in ('critical', 'error')]}, "
          f"checks {link.events.checks()}")


def heartbeat_modes(sitl, seconds: float) -> list[Px4Mode]:
    """PX4's modes from its HEARTBEATs on the offboard port for ``seconds``."""
    m = mavutil.mavlink_connection(sitl.connection, source_system=1, source_component=191, dialect=dialect.NAME)
    modes = []
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and hb.get_srcComponent() == 1 and hb.autopilot == 12:
                modes.append((Px4Mode.from_custom_mode(hb.custom_mode), bool(hb.base_mode & 128)))
    finally:
        m.close()
    return modes


def test_px4_takes_over_when_the_controller_is_killed_mid_flight(px4_sitl, tmp_path):
    log_dir = tmp_path / "killed"
    proc = subprocess.Popen(OFFBOARD_CMD + ["run", "--config", str(px4_config(tmp_path)), "--connect",
                                        px4_sitl.connection, "--mode", "rates", "--log-dir", str(log_dir)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        events = log_dir / "events.csv"
        assert until(lambda: events.exists() and ",track," in events.read_text(), 90.0,
                     give_up=lambda: proc.poll() is not None), proc.stderr.read() if proc.poll() is not None else ""
        os.kill(proc.pid, signal.SIGKILL)     # no landing, no last word: the stream just stops
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    modes = heartbeat_modes(px4_sitl, 8.0)
    print(f"\nmeasured PX4 modes after the kill: {[(m.name, a) for m, a in modes]}")
    armed = [mode for mode, is_armed in modes if is_armed]
    assert armed and armed[-1].main != MAIN_OFFBOARD, "PX4 stayed in OFFBOARD without setpoints"
    assert armed[-1].name in ("AUTO.RTL", "AUTO.LAND", "AUTO.LOITER")       # its offboard-loss failsafe
    # When its RTL has landed it within the watch and it disarmed, PX4 shows OFFBOARD again, disarmed
    # (UserModeIntention::onDisarm: the last mode asked for that allows arming; seen here).
    assert modes[-1][0].main != MAIN_OFFBOARD or not modes[-1][1], "PX4 armed in OFFBOARD without setpoints"


def test_px4_geofence_breach_fails_safe(px4_sitl, tmp_path):
    # The figure-8 reaches 1.5 m north; the fence is 0.8 m north of the start. The path is
    # refused before arming unless the pre-flight path check is turned off by name.
    cfg = px4_config(tmp_path, geofence_north_m=[-10.0, 0.8], check_path_before_arming=False)
    p, result, log_dir = run(cfg, px4_sitl, tmp_path, "--mode", "rates", name="fence")
    assert p.returncode == 7 and result["reason"] == "ENVELOPE" and "north" in result["detail"]
    assert result["failsafe_action"].startswith("land: ") and "accepted" in result["failsafe_action"]
    modes = heartbeat_modes(px4_sitl, 3.0)
    assert modes and modes[-1][0].name == "AUTO.LAND", [(m.name, a) for m, a in modes]
    log = read_px4_log(until(lambda: px4_sitl.ulogs(), 10.0)[-1])
    # Where it really was when the fence tripped (the last step offboard flew): the truth, not only
    # the estimate, is at the fence (the estimate may be tenths of a metre off).
    from offboard.logs import read_log
    t = read_log(log_dir).col("t_s")
    north = float(log.truth.at(t[-1])[0, 0] - log.truth.at(t[0])[0, 0])
    print(f"\nmeasured truth north of the start at the breach {north:.2f} m (fence 0.8 m)")
    assert abs(north - 0.8) < 0.5
