"""sim-bridge over real UDP: heartbeat and streams, every command's ACK, modes, arming rules,
the offboard-loss failsafe, bad input, lockstep repeatability and the CLI.

Each test starts a ``python -m sim_bridge`` subprocess that sends to an ephemeral port a
MavClient listens on; clocks run faster than real time where the behaviour allows it.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim_bridge.client import M, MavClient, px4_mode
from offboard.cli.demo import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
# The vehicle file without its own [sim] table: each test states the plant it wants.
X500 = (ROOT / "configs" / "x500.toml").read_text().split("\n[sim]")[0] + "\n"


class Sim:
    """A sim-bridge subprocess, its JSON status lines, and a client on its API link."""

    def __init__(self, tmp_path: Path, sim_toml: str = "", args=(), extra_urls=(), client: MavClient | None = None):
        self.cfg = tmp_path / "vehicle.toml"
        self.cfg.write_text(X500 + "\n" + sim_toml)
        self.client = client or MavClient()
        urls = [f"udpout:127.0.0.1:{self.client.port}", *extra_urls]
        cmd = [sys.executable, "-m", "sim_bridge", "--config", str(self.cfg), "--json-status", *args]
        for u in urls:
            cmd += ["--mavlink", u]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.status: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        # Bounds for a busy machine (the imports alone took over 20 s while compiling beside it).
        assert self.client.wait_heartbeat(60.0) is not None, "no HEARTBEAT from sim-bridge"
        # The boot HEARTBEAT comes first; SYS_STATUS only once the simulator proper runs.
        assert self.client.wait("SYS_STATUS", timeout_s=60.0) is not None, "sim-bridge never got going"

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.status.append(json.loads(line))
            except json.JSONDecodeError:
                pass

    def wait_status(self, cond, timeout_s: float = 10.0) -> dict | None:
        end = time.monotonic() + timeout_s
        n = 0
        while time.monotonic() < end:
            while n < len(self.status):
                if cond(self.status[n]):
                    return self.status[n]
                n += 1
            self.client.pump(0.05)
        return None

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.client.close()
        return self.proc.returncode


@pytest.fixture
def start_sim(tmp_path):
    sims = []

    def start(*a, **kw) -> Sim:
        s = Sim(tmp_path, *a, **kw)
        sims.append(s)
        return s

    yield start
    for s in sims:
        s.stop()


def wait_mode(c: MavClient, mode: str, timeout_s: float = 10.0):
    return c.wait("HEARTBEAT", lambda m: px4_mode(m.custom_mode) == mode, timeout_s)


def saw_text(c: MavClient, needle: str, timeout_s: float = 3.0) -> bool:
    """A STATUSTEXT containing needle was seen already or arrives within timeout_s."""
    return any(needle in t for t in c.statustexts) or c.wait(
        "STATUSTEXT", lambda m: needle in m.text, timeout_s) is not None


def wait_arm(c: MavClient, timeout_s: float = 10.0) -> int:
    end = time.monotonic() + timeout_s
    result = None
    while time.monotonic() < end:
        result = c.arm()
        if result == 0:
            return 0
        c.pump(0.1)
    return result


def stream(c: MavClient, send, seconds: float, hz: float = 50.0) -> None:
    """Call send() at hz (wall clock) for seconds, reading the vehicle in between."""
    t = time.monotonic()
    end = t + seconds
    while t < end:
        send()
        t += 1.0 / hz
        while time.monotonic() < t:
            c.read_once()
    c.pump(0.0)


def stream_until(c: MavClient, send, mtype: str, cond, timeout_s: float = 5.0, hz: float = 50.0):
    """Call send() at hz until a message of mtype satisfies cond; that message or None."""
    t = time.monotonic()
    end = t + timeout_s
    while t < end:
        send()
        t += 1.0 / hz
        while time.monotonic() < t:
            for m in c.read_once():
                if m.get_type() == mtype and cond(m):
                    return m
    return None


def stream_rates(c: MavClient, thrust: float, seconds: float, hz: float = 50.0, **kw) -> None:
    stream(c, lambda: c.rates_setpoint(thrust, **kw), seconds, hz)


# --- a shared, read-mostly vehicle ---------------------------------------------------------------


@pytest.fixture(scope="module")
def idle_sim(tmp_path_factory):
    """One vehicle at real time with a pymavlink mavutil GCS link beside the API link."""
    from pymavlink import mavutil

    gcs_port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    sim = Sim(tmp_path_factory.mktemp("idle"), "[sim]\nhome = [47.0, 8.0, 400.0]\nestimator_settle = 0.3\n",
              extra_urls=[f"udpout:127.0.0.1:{gcs_port}"])
    yield sim, gcs
    sim.stop()
    gcs.close()


def test_heartbeat_is_px4_like(idle_sim):
    sim, _ = idle_sim
    hb = sim.client.wait_heartbeat()
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 3)
    assert hb.base_mode == 29 and px4_mode(hb.custom_mode) == "AUTO.LOITER"
    hb = sim.client.wait("HEARTBEAT", lambda m: m.system_status == M.MAV_STATE_STANDBY, 5.0)
    assert hb is not None


def test_gcs_link_sees_heartbeat_and_mode(idle_sim):
    _, gcs = idle_sim
    hb = gcs.wait_heartbeat(timeout=5)
    assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_PX4
    # pymavlink's own PX4 mode decoding names the boot mode.
    assert gcs.flightmode == "LOITER"
    att = gcs.recv_match(type="ATTITUDE", blocking=True, timeout=5)
    pos = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
    assert att is not None and pos is not None
    assert pos.lat == 470000000 and pos.lon == 80000000 and abs(pos.alt - 400000) <= 1


def test_streams_carry_sim_time_and_health(idle_sim):
    c = idle_sim[0].client
    seen = set()
    end = time.monotonic() + 5.0
    want = {"ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY", "HIGHRES_IMU",
            "GLOBAL_POSITION_INT", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "BATTERY_STATUS",
            "VFR_HUD", "GPS_RAW_INT", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED"}
    while time.monotonic() < end and not want <= seen:
        seen |= {m.get_type() for m in c.pump(0.1)}
    assert want <= seen
    ss = c.last["SYS_STATUS"]
    needed = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
              | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK)
    assert ss.onboard_control_sensors_health & needed == needed
    assert c.last["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    q = c.last["ATTITUDE_QUATERNION"]
    lp = c.wait("LOCAL_POSITION_NED")
    imu = c.wait("HIGHRES_IMU")
    # Sim time in ms and us on one clock; resting on the ground the accelerometer reads -g.
    assert abs(imu.time_usec / 1000 - lp.time_boot_ms) < 200
    assert imu.zacc == pytest.approx(-9.80665, abs=1e-3)
    assert (q.q1, q.q2, q.q3, q.q4) == (1.0, 0.0, 0.0, 0.0) and lp.z == 0.0


def test_every_command_gets_an_ack(idle_sim):
    c = idle_sim[0].client
    assert c.command(31000) == M.MAV_RESULT_UNSUPPORTED          # MAV_CMD_USER_1
    assert c.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == M.MAV_RESULT_UNSUPPORTED
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, 100000) == 0
    c.pump(0.2)
    n0 = c.counts.get("BATTERY_STATUS", 0)
    c.pump(1.0)
    assert c.counts.get("BATTERY_STATUS", 0) - n0 >= 5       # 10 Hz now instead of 1 Hz
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, 0) == 0
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 60000, 1000) == M.MAV_RESULT_DENIED
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    av = c.wait("AUTOPILOT_VERSION", timeout_s=2.0) or c.last.get("AUTOPILOT_VERSION")
    assert av is not None and av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, 60000) == M.MAV_RESULT_DENIED
    assert c.command(M.MAV_CMD_GET_HOME_POSITION) == 0
    assert c.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0
    assert c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE) == 0
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 1, 0) == M.MAV_RESULT_DENIED   # MANUAL: no RC here
    assert c.command(M.MAV_CMD_DO_SET_MODE, 0, 4, 3) == M.MAV_RESULT_UNSUPPORTED  # not a custom mode
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.5) == M.MAV_RESULT_DENIED
    assert c.disarm() == 0                                    # already disarmed
    # COMMAND_INT is answered as well.
    c.mav.command_int_send(1, 1, 0, M.MAV_CMD_DO_SET_MODE, 0, 0, 1, 4, 3, 0, 0, 0, 0)
    ack = c.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
    assert ack.result == 0 and ack.target_system == 245 and ack.target_component == 190


def test_params_mission_timesync_ping(idle_sim):
    c = idle_sim[0].client
    c.mav.param_request_list_send(1, 1)
    names = set()
    end = time.monotonic() + 15.0          # bounds for a busy machine: over once both are in
    while time.monotonic() < end and not {"COM_OF_LOSS_T", "COM_OBL_RC_ACT"} <= names:
        m = c.wait("PARAM_VALUE", timeout_s=5.0)
        if m is None:
            break
        names.add(m.param_id)
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT"} <= names
    c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.7, M.MAV_PARAM_TYPE_REAL32)
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")
    assert pv.param_value == pytest.approx(0.7)
    # Integers travel bytewise, as PX4 sends them.
    import struct

    wire4 = struct.unpack("<f", struct.pack("<i", 4))[0]
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", wire4, M.MAV_PARAM_TYPE_INT32)
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T").param_value == pytest.approx(0.7)
    for name, value in ((b"COM_OF_LOSS_T", 1.0), (b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 5))[0])):
        c.mav.param_set_send(1, 1, name, value, M.MAV_PARAM_TYPE_REAL32 if b"LOSS" in name else M.MAV_PARAM_TYPE_INT32)
        assert c.wait("PARAM_VALUE", lambda m: m.param_id == name.decode()) is not None
    c.mav.mission_request_list_send(1, 1, 0)
    assert c.wait("MISSION_COUNT").count == 0
    c.mav.mission_count_send(1, 1, 3, 0)
    assert c.wait("MISSION_ACK").type != M.MAV_MISSION_ACCEPTED
    c.mav.timesync_send(0, 123456789)
    ts = c.wait("TIMESYNC", lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 > 0
    c.mav.ping_send(42, 7, 0, 0)
    ping = c.wait("PING", lambda m: m.seq == 7)
    assert ping.time_usec == 42 and ping.target_system == 245


def test_bad_input_is_counted_and_survived(idle_sim):
    sim, _ = idle_sim
    c = sim.client
    good = M.MAVLink_command_long_message(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0).pack(M.MAVLink(None, 245, 190))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(good)
    unknown[7:10] = (9999).to_bytes(3, "little")     # a message id no dialect has
    c.send_raw(b"\x00garbage that is not mavlink at all")
    c.send_raw(bytes(bad_crc))
    c.send_raw(good[:9])                                 # truncated frame
    c.send_raw(bytes(unknown))
    nan = float("nan")
    c.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], nan, 0, 0, 0.5)       # NaN rate
    c.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, float("inf"))   # Inf thrust
    c.mav.set_actuator_control_target_send(0, 0, 1, 1, [0, 0, 0, 1.5, 0, 0, 0, 0])     # thrust out of range
    c.mav.set_attitude_target_send(0, 7, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5)           # other system
    c.mav.command_long_send(9, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    st = sim.wait_status(lambda s: s["bad_input"]["bad_setpoint"] >= 3 and s["bad_input"]["wrong_target"] >= 2
                         and s["bad_input"]["garbage"] >= 1 and s["bad_input"]["bad_crc"] >= 1
                         and s["bad_input"]["truncated"] >= 1 and s["bad_input"]["unknown_id"] >= 1)
    assert st is not None, sim.status[-1:]
    assert not st["armed"]
    assert saw_text(c, "Bad input", 3.0)
    # Still answering.
    assert c.command(31000) == M.MAV_RESULT_UNSUPPORTED


# --- flying ----------------------------------------------------------------------------------------


def test_offboard_arming_rules_and_loss_failsafe(start_sim):
    # COM_OF_LOSS_T 2 s of sim time is 0.5 s of wall time at x4: room for a busy machine.
    sim = start_sim("[sim]\nestimator_settle = 2.0\n[sim.params]\nCOM_OF_LOSS_T = 2.0\nMPC_LAND_SPEED = 2.0\n",
                    args=["--speed", "4"])
    c = sim.client
    assert c.arm() == M.MAV_RESULT_TEMPORARILY_REJECTED          # estimator not settled yet
    assert saw_text(c, "estimator", 2.0)
    # OFFBOARD is accepted on the ground with no setpoints (as PX4), arming in it is not.
    assert c.set_mode(6) == 0
    hb = wait_mode(c, "OFFBOARD")
    assert hb.base_mode == 17
    c.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK, 10.0)
    assert c.arm() == M.MAV_RESULT_TEMPORARILY_REJECTED
    stream_rates(c, 0.3, 0.3)
    assert c.arm() == 0
    climb = lambda: c.rates_setpoint(0.66)  # noqa: E731
    hb = stream_until(c, climb, "HEARTBEAT", lambda m: True)
    assert hb.base_mode == 129 and px4_mode(hb.custom_mode) == "OFFBOARD"   # armed, body rates
    assert stream_until(c, climb, "LOCAL_POSITION_NED", lambda m: m.z < -1.0) is not None
    c.rates_setpoint(0.62)
    assert c.disarm() == M.MAV_RESULT_TEMPORARILY_REJECTED       # in the air
    # Setpoints stop: after COM_OF_LOSS_T the failsafe holds, then lands and disarms.
    hb = c.wait("HEARTBEAT", lambda m: m.base_mode == 157, 5.0)
    assert hb is not None and px4_mode(hb.custom_mode) == "AUTO.LOITER"
    assert hb.system_status == M.MAV_STATE_CRITICAL
    assert saw_text(c, "offboard signal lost", 2.0)
    assert c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING, 5.0)
    assert saw_text(c, "Mode AUTO.LAND: failsafe")
    hb = c.wait("HEARTBEAT", lambda m: not m.base_mode & 128, 20.0)
    # Disarmed on the ground, PX4 shows the mode last asked for again (UserModeIntention::onDisarm;
    # PX4 SITL after its offboard-loss RTL: OFFBOARD, disarmed).
    assert hb is not None and px4_mode(hb.custom_mode) == "OFFBOARD"
    st = sim.wait_status(lambda s: not s["armed"] and s["landed"])
    assert st["position_ned_m"][2] == 0.0 and not st["crashed"]


def test_takeoff_hold_land_and_auto_disarm(start_sim):
    sim = start_sim("[sim]\nestimator_settle = 0.5\n[sim.params]\nCOM_DISARM_PRFLT = 3.0\nMPC_LAND_SPEED = 1.5\n",
                    args=["--speed", "4"])
    c = sim.client
    assert wait_arm(c) == 0
    # Armed on the ground and left alone: it disarms by itself.
    assert c.wait("HEARTBEAT", lambda m: not m.base_mode & 128, 10.0) is not None
    assert wait_arm(c) == 0
    # param7 is the altitude AMSL: home is at 488 m, so this asks for 5 m.
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 493.0) == 0
    assert c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_TAKEOFF, 3.0)
    assert saw_text(c, "Mode AUTO.TAKEOFF")
    assert wait_mode(c, "AUTO.LOITER", 10.0) is not None
    lp = c.wait("LOCAL_POSITION_NED")
    assert lp.z == pytest.approx(-5.0, abs=0.2)
    assert c.last["HEARTBEAT"].base_mode == 157
    # POSCTL holds as well.
    assert c.set_mode(3) == 0
    c.pump(0.5)
    assert c.wait("LOCAL_POSITION_NED").z == pytest.approx(-5.0, abs=0.2)
    assert c.command(M.MAV_CMD_NAV_LAND) == 0
    assert wait_mode(c, "AUTO.LAND", 2.0) is not None
    hb = c.wait("HEARTBEAT", lambda m: not m.base_mode & 128, 15.0)
    assert hb is not None
    assert c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 3.0)
    assert c.wait("LOCAL_POSITION_NED").z == 0.0


def test_setpoint_types_fly_and_rtl_failsafe(start_sim):
    sim = start_sim("[sim]\nestimator_settle = 0.2\n[sim.params]\nCOM_OBL_RC_ACT = 3\nMPC_LAND_SPEED = 2.0\n"
                    "COM_OF_LOSS_T = 2.0\n",
                    args=["--speed", "4"])
    c = sim.client
    c.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK, 10.0)
    # Position setpoints: fly to (2, 1, -3).
    stream(c, lambda: c.position_setpoint(2.0, 1.0, -3.0), 0.2)
    assert c.set_mode(6) == 0 and c.arm() == 0
    goal = lambda: c.position_setpoint(2.0, 1.0, -3.0)  # noqa: E731
    hb = stream_until(c, goal, "HEARTBEAT", lambda m: m.base_mode & 128, 3.0)
    assert hb.base_mode == 145                                       # armed, attitude-controlled
    lp = stream_until(c, goal, "LOCAL_POSITION_NED",
                      lambda m: math.dist((m.x, m.y, m.z), (2.0, 1.0, -3.0)) < 0.2 and abs(m.vz) < 0.2, 8.0)
    assert lp is not None
    # Attitude + thrust: pitch nose down 10 deg -> accelerates north.
    th = math.radians(-10.0)
    x0 = c.wait("LOCAL_POSITION_NED").vx
    stream(c, lambda: c.attitude_setpoint((math.cos(th / 2), 0.0, math.sin(th / 2), 0.0), 0.63), 0.2)
    att = c.wait("ATTITUDE")
    lp = c.wait("LOCAL_POSITION_NED")
    assert att.pitch == pytest.approx(th, abs=0.05) and lp.vx > x0 + 0.5
    # Thrust and torques, normalized per REFERENCE.md: a small roll torque rolls right.
    stream(c, lambda: c.actuator_setpoint(0.0, 0.0, 0.0, 0.62), 0.2)
    r0 = c.wait("ATTITUDE").roll
    stream(c, lambda: c.actuator_setpoint(0.01, 0.0, 0.0, 0.62), 0.1)
    assert c.wait("ATTITUDE").roll > r0
    # Back to position hold; then 1 s (sim) of junk: NaN setpoints and random datagrams. The
    # vehicle flies on its last valid setpoint, and stays in OFFBOARD (under COM_OF_LOSS_T).
    at_goal = lambda m: math.dist((m.x, m.y, m.z), (2.0, 1.0, -3.0)) < 0.3 and math.hypot(m.vx, m.vy) < 0.3  # noqa: E731
    assert stream_until(c, goal, "LOCAL_POSITION_NED", at_goal, 10.0) is not None
    nan = float("nan")

    def junk():
        c.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], nan, nan, nan, nan)
        c.send_raw(os.urandom(40))

    stream(c, junk, 0.25)
    lp = stream_until(c, goal, "LOCAL_POSITION_NED", lambda m: True)
    assert math.dist((lp.x, lp.y, lp.z), (2.0, 1.0, -3.0)) < 0.5
    # Keep the valid stream going while the once-a-second status line catches up.
    st, end = None, time.monotonic() + 5.0
    while st is None and time.monotonic() < end:
        stream(c, goal, 0.05)
        st = next((s for s in sim.status if s["bad_input"]["bad_setpoint"] >= 5), None)
    assert st is not None and st["mode"] == "OFFBOARD" and st["armed"] and not st["failsafe"]
    # Stop: COM_OBL_RC_ACT = 3 returns home and lands there.
    assert saw_text(c, "Mode AUTO.RTL: failsafe", 5.0)
    hb = c.wait("HEARTBEAT", lambda m: not m.base_mode & 128, 20.0)
    assert hb is not None
    lp = c.wait("LOCAL_POSITION_NED")
    assert math.hypot(lp.x, lp.y) < 0.7 and lp.z == 0.0


# --- lockstep ------------------------------------------------------------------------------------


def lockstep_run(tmp_path: Path, seed: int, n_steps: int = 300, step_ms: int = 4) -> tuple[list, str]:
    toml = ("[sim]\nestimator_settle = 0.0\ngust_std = 0.8\nwind = [1.0, 0.5, 0.0]\nposition_noise = 0.01\n"
            "attitude_noise = 0.001\nrate_noise = 0.01\n")
    log = tmp_path / f"log{seed}-{time.monotonic_ns()}"
    sim = Sim(tmp_path, toml, args=["--lockstep", "--step-ms", str(step_ms), "--seed", str(seed),
                                    "--log", str(log)])
    c = sim.client
    try:
        # Idle: state keeps coming on the wall clock with unchanged sim time.
        lp = c.wait("LOCAL_POSITION_NED", timeout_s=3.0)
        lp2 = c.wait("LOCAL_POSITION_NED", timeout_s=3.0)
        assert lp.time_boot_ms == lp2.time_boot_ms == 0
        assert c.set_mode(6) == 0
        c.rates_setpoint(0.0)
        assert c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == step_ms) is not None
        assert c.arm() == 0
        states = []
        for k in range(n_steps):
            thrust = 0.75 if k < 150 else 0.55
            c.rates_setpoint(thrust, 0.2 * math.sin(k / 20), 0.1, 0.0)
            want = step_ms * (k + 2)
            q = c.wait("ATTITUDE_QUATERNION", lambda m: m.time_boot_ms == want, 3.0)
            lp = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == want, 3.0)
            assert q is not None and lp is not None
            states.append((lp.time_boot_ms, lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz, q.q1, q.q2, q.q3, q.q4,
                           q.rollspeed, q.pitchspeed, q.yawspeed))
    finally:
        assert sim.stop() == 0
    return states, (log / "state.csv").read_text()


def test_lockstep_is_repeatable_to_the_bit(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    # Three independent runs side by side; wall-clock timing differs between them, states must not.
    dirs = [tmp_path / name for name in ("a", "b", "c", "d")]
    for d in dirs:
        d.mkdir()
    with ThreadPoolExecutor(4) as pool:
        fa = pool.submit(lockstep_run, dirs[0], 11)
        fb = pool.submit(lockstep_run, dirs[1], 11)
        fc = pool.submit(lockstep_run, dirs[2], 12, 60)
        fd = pool.submit(lockstep_run, dirs[3], 11, 40, 10)
        (a, log_a), (b, log_b), (c, _), (d, _) = fa.result(), fb.result(), fc.result(), fd.result()
    assert a == b
    assert log_a == log_b and len(log_a.splitlines()) > 300
    assert a[-1][0] == 8 + 4 * 299 and a[149][3] < -0.1      # sim time moved 4 ms a step, it flew
    assert c != a[:60]                                      # another seed, other noise and gusts
    assert [row[0] for row in d] == [10 * (k + 2) for k in range(40)]   # --step-ms 10


# --- the command line ----------------------------------------------------------------------------


def test_cli_help_bad_config_and_clean_exit(tmp_path):
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and "--lockstep" in out.stdout and "14540" in out.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(X500 + "\n[sim]\nmass_scale = -2\n")
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(bad)], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "sim.mass_scale" in out.stderr and "bad.toml" in out.stderr
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(bad), "--speed", "0"], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--speed" in out.stderr


def test_json_status_and_sigterm(start_sim):
    sim = start_sim("[sim]\nestimator_settle = 0.2\n", args=["--speed", "3", "--sysid", "7"])
    assert sim.client.last["HEARTBEAT"].get_srcSystem() == 7
    st = sim.wait_status(lambda s: s["t_sim_s"] > 0)
    for key in ("t_sim_s", "mode", "armed", "position_ned_m", "setpoint_rate_hz", "realtime_factor", "landed",
                "crashed", "bad_input"):
        assert key in st
    assert st["mode"] == "AUTO.LOITER" and st["landed"] and st["realtime_factor"] > 0
    sim.proc.send_signal(signal.SIGTERM)
    assert sim.proc.wait(10) == 0
