"""offboard against the real ArduPilot flight stack (ArduCopter SITL with its built-in "+" quad),
in GUIDED_NOGPS, through the ardupilot_sitl fixture: one vehicle shared by the tests of this file
(it needs ~24 s before it arms), each leaving it landed and disarmed, its parameters as found.
Real time, so few and short flights (a 10 s figure-8, about 7 deg of tilt: the 6 s one of the
PX4 tests asks 23 deg, and a state stream stalled 0.1-0.3 s by a loaded machine tipped a rates
flight past the 40 deg envelope)."""
from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from offboard.link.ardupilot import GUIDED_NOGPS, LAND
from offboard.link.transport import Transport
from offboard.link.vehicle_params import VehicleParams
from waiting import until

ROOT = Path(__file__).resolve().parents[1]
OFFBOARD_CMD = [sys.executable, "-m", "offboard"]
SHORT_FIGURE8 = "{ period_s = 10.0, length_m = 3.0, width_m = 1.5, ramp_s = 2.0 }"   # ~7 deg of tilt
# The first test waits for the vehicle's boot too; one worker runs them all, on its one ArduCopter
# (ardupilot_sitl, taken through getfixturevalue, which tests/conftest.py cannot see).
pytestmark = [pytest.mark.timeout(300), pytest.mark.xdist_group("test_ardupilot_flights")]


def copter_config(tmp_path: Path) -> Path:
    """configs/ardupilot_quad.toml with a 10 s figure-8, 0.5 s settles, a 0.5 s state age bound and
    a 60 deg envelope tilt (the vehicle and the loop share two cores with the rest of the suite)."""
    text = (ROOT / "configs" / "ardupilot_quad.toml").read_text()
    text = re.sub(r"^figure8 = .*$", f"figure8 = {SHORT_FIGURE8}", text, flags=re.M)
    text = re.sub(r"^settle_s = [^#\n]*", "settle_s = 0.5  ", text, flags=re.M)
    text = re.sub(r"^state_max_age_s = [^#\n]*", "state_max_age_s = 0.5  ", text, flags=re.M)
    # The envelope's tilt at 60 deg, not 40: in rates mode ArduCopter keeps turning at the last
    # body rates while a loaded machine stalls the state stream (0.1-0.3 s seen at load 15-20,
    # 47 deg reached); these tests are of the handshake and the landing, not of that stall.
    text = re.sub(r"^(max_tilt_deg = 40\.0)", "max_tilt_deg = 60.0", text, count=0, flags=re.M)
    p = tmp_path / "copter.toml"
    p.write_text(text)
    return p


def run(tmp_path: Path, sitl, *args: str, name: str = "flight", timeout_s: float = 200.0):
    log_dir = tmp_path / name
    p = subprocess.run(OFFBOARD_CMD + ["run", "--config", str(copter_config(tmp_path)), "--connect", sitl.connection,
                                       "--json", "--log-dir", str(log_dir), *args],
                       cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    result = json.loads(p.stdout) if p.stdout.strip() else None
    print(f"\nArduCopter flight {' '.join(args)}: exit {p.returncode}\n{p.stderr}")
    return p, result, log_dir


def commands_sent(log_dir: Path) -> list:
    m = mavutil.mavlink_connection(str(log_dir / "flight.tlog"))
    out = []
    while (msg := m.recv_match(type="COMMAND_LONG")) is not None:
        out.append(msg)
    return out


def check_landed_by_ardupilot(result: dict, log_dir: Path) -> None:
    """Complete; the last metre flown by ArduCopter's LAND, which detected the ground and
    disarmed by itself: offboard never sent a disarm."""
    assert result["reason"] == "COMPLETE", result["detail"]
    assert [p["phase"] for p in result["phases"]][-3:] == ["land", "touchdown", "done"]
    td = result["touchdown"]
    assert td["by"] == "the vehicle's land detector (LAND)" and td["disarm"] == "by the vehicle", td
    assert not [c for c in commands_sent(log_dir) if c.command == 400 and c.param1 == 0.0]
    c = result["counters"]
    assert all(v == 0 for v in c["refused"].values()) and c["unknown"] == 0, c
    assert result["vehicle"]["params"]["GUID_OPTIONS"] == 8.0


def set_param(sitl, name: str, value: float) -> float | None:
    tr = Transport(sitl.connection)
    tr.open()
    try:
        tr.wait_heartbeat(10.0)
        return VehicleParams(tr, bytewise=False).write(name, value, 10.0)
    finally:
        tr.close()


@pytest.fixture(params=["arducopter-sitl", "sim-bridge"])
def copter(request, sim_vehicle_factory):
    """The real ArduCopter SITL, or sim-bridge behaving as ArduCopter (--flight-stack ardupilot,
    GUID_OPTIONS 8): the same test flies on both."""
    if request.param == "sim-bridge":
        return sim_vehicle_factory(vehicle=ROOT / "configs" / "ardupilot_quad.toml",
                                   sim={"params": {"GUID_OPTIONS": 8}}, flight_stack="ardupilot")
    return request.getfixturevalue("ardupilot_sitl")


def test_thrust_torque_is_refused_before_arming(copter, tmp_path):
    p, result, log_dir = run(tmp_path, copter, "--mode", "thrust-torque")
    assert p.returncode == 4 and result["reason"] == "REFUSED"
    assert "refused before arming" in result["detail"] and "ArduCopter" in result["detail"]
    assert "use --mode rates" in result["detail"]
    assert not [c for c in commands_sent(log_dir) if c.command in (176, 400)]     # no mode change, no arming


def test_guid_options_without_bit_3_is_refused_saying_how_to_set_it(copter, tmp_path):
    assert set_param(copter, "GUID_OPTIONS", 0) == 0.0
    try:
        p, result, log_dir = run(tmp_path, copter, "--mode", "rates")
    finally:
        assert set_param(copter, "GUID_OPTIONS", 8) == 8.0
    assert p.returncode == 4
    line = result["detail"]
    assert "GUID_OPTIONS is 0" in line and "climb rate" in line and "GUID_OPTIONS = 8" in line
    assert "--set-guid-options" in line
    assert not [c for c in commands_sent(log_dir) if c.command in (176, 400)]


def test_check_describes_arducopter(ardupilot_sitl, capsys):
    from offboard.cli import main
    assert main(["check", "--connect", ardupilot_sitl.connection, "--json", "--listen-s", "2"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["autopilot"] == "ArduPilot" and r["flight_stack"] == "ArduCopter"
    assert r["system_id"] == ardupilot_sitl.system_id and r["version"].startswith("v4.")
    assert r["mode"] in ("STABILIZE", "LAND") and not r["armed"]
    assert r["output_modes"] == {"thrust-torque": False, "rates": True, "attitude": True}
    assert r["params"]["GUID_OPTIONS"] == 8.0 and r["params"]["GUID_TIMEOUT"] == 3.0   # cast, not bytewise
    assert 0.1 < r["params"]["MOT_THST_HOVER"] < 0.9
    assert not [p for p in r["problems"] if "GUID_OPTIONS" in p or "output modes" in p], r["problems"]
    assert any("GUID_TIMEOUT" in n for n in r["notes"])


def test_rates_figure8_landed_and_disarmed_by_arducopter(copter, tmp_path):
    """On both: GUIDED_NOGPS on the ground, armed in it, the figure-8 on rates, the last metre
    handed to LAND, which lands and disarms by itself; parameters cast, not bytewise."""
    p, result, log_dir = run(tmp_path, copter, "--mode", "rates")
    assert p.returncode == 0, p.stderr[-3000:]
    check_landed_by_ardupilot(result, log_dir)
    assert result["track_rms_position_error_m"] < 0.15
    assert result["vehicle"]["autopilot"] == 3
    modes = [c for c in commands_sent(log_dir) if c.command == 176]
    assert [int(c.param2) for c in modes] == [GUIDED_NOGPS.number, LAND.number]   # GUIDED_NOGPS first, then LAND
    names = [p["phase"] for p in result["phases"]]
    assert names.index("offboard") < names.index("arm") < names.index("takeoff")


def test_attitude_waypoints_landed_and_disarmed_by_arducopter(ardupilot_sitl, tmp_path):
    p, result, log_dir = run(tmp_path, ardupilot_sitl, "--mode", "attitude", "--waypoints", "1.5,0,2;1.5,1.5,2;0,0,2")
    assert p.returncode == 0, p.stderr[-3000:]
    check_landed_by_ardupilot(result, log_dir)
    assert result["track_rms_position_error_m"] < 0.15


def test_a_killed_controller_leaves_arducopter_to_its_guid_timeout(copter, tmp_path):
    """SIGKILL mid-flight (attitude mode): no setpoint leaves any more; ArduCopter flies the last
    attitude for GUID_TIMEOUT (3 s), then levels and holds its height, still armed, still in
    GUIDED_NOGPS. Then it is landed by hand. (In rates mode it keeps turning at the last rates for
    those 3 s: offboard warns about a GUID_TIMEOUT above 0.5 s for rates.)"""
    log_dir = tmp_path / "killed"
    proc = subprocess.Popen(OFFBOARD_CMD + ["run", "--config", str(copter_config(tmp_path)), "--connect",
                                            copter.connection, "--mode", "attitude", "--trajectory", "hover",
                                            "--log-dir", str(log_dir)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    events = log_dir / "events.csv"
    try:
        assert until(lambda: events.exists() and "phase,track" in events.read_text(), 150.0, every_s=0.2,
                     give_up=lambda: proc.poll() is not None), events.read_text() if events.exists() else "no log"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        t_kill = time.monotonic()
        m = mavutil.mavlink_connection(copter.connection, source_system=255, source_component=190)
        seen = []          # (s after the kill, mode, armed, tilt deg, up m, climb m/s)
        att, mode, armed = None, None, None
        try:
            while time.monotonic() - t_kill < 3.0 + 3.0:
                msg = m.recv_match(type=["HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"], blocking=True,
                                   timeout=1.0)
                if msg is None or msg.get_srcComponent() != 1:
                    continue
                if msg.get_type() == "HEARTBEAT":
                    mode, armed = msg.custom_mode, bool(msg.base_mode & 128)
                elif msg.get_type() == "ATTITUDE_QUATERNION":
                    att = math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (msg.q2 ** 2 + msg.q3 ** 2)))))
                elif att is not None and mode is not None:
                    seen.append((time.monotonic() - t_kill, mode, armed, att, -msg.z, -msg.vz))
            after = [s for s in seen if s[0] > 3.0 + 1.5]     # GUID_TIMEOUT and its levelling behind it
            assert after, seen[-5:]
            assert all(s[1] == GUIDED_NOGPS.number and s[2] for s in seen), "left GUIDED_NOGPS or disarmed"
            assert max(s[3] for s in after) < 3.0, "not levelled"
            assert max(abs(s[5]) for s in after) < 0.3 and min(s[4] for s in after) > 1.0, "did not hold its height"
            print(f"\nafter the kill: tilt {max(s[3] for s in after):.2f} deg, climb {max(abs(s[5]) for s in after):.3f} "
                  f"m/s, height {min(s[4] for s in after):.2f} m")
        finally:
            # Land it by hand (DO_SET_MODE LAND), and wait until ArduCopter has disarmed it.
            tgt = (getattr(copter, "system_id", 1), 1)     # sim-bridge: sysid 1

            def landed() -> bool:
                m.mav.command_long_send(*tgt, 176, 0, 1, LAND.number, 0, 0, 0, 0, 0)
                hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
                return hb is not None and hb.get_srcComponent() == 1 and not hb.base_mode & 128
            assert until(landed, 60.0, every_s=0.5)
            m.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
