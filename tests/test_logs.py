"""Flight logs: the tlog reads back with pymavlink, the CSV with its units, both survive kill -9."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from offboard.config import load_config
from offboard.controller import Controller
from offboard.design import design_from_config
from offboard.frames import euler_to_quat
from offboard.logs import (CSV_NAME, EVENTS_NAME, META_NAME, TLOG_NAME, FlightLog, read_log, summarize,
                           tlog_record)
from offboard.state import VehicleState
from offboard.trajectory import Hover
from waiting import until

ROOT = Path(__file__).resolve().parent.parent
CFG = load_config(ROOT / "configs" / "sih_quadx.toml")


def make_controller(kind="rates", mode="rates") -> Controller:
    return Controller(design_from_config(CFG, kind), CFG.vehicle, CFG.controller, mode)


def encoder(system=1, component=1) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.robust_parsing = True
    return mav


def frames(n: int) -> list[tuple[str, bytes]]:
    """Real MAVLink 2 frames: heartbeats from the vehicle, attitude targets from us."""
    vehicle, companion = encoder(1, 1), encoder(1, 191)
    out = []
    for i in range(n):
        hb = mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)
        out.append(("HEARTBEAT", hb.pack(vehicle)))
        sp = mavlink2.MAVLink_set_attitude_target_message(i, 1, 1, 128, [1, 0, 0, 0], 0.01 * i, 0.0, 0.0, 0.49)
        out.append(("SET_ATTITUDE_TARGET", sp.pack(companion)))
    return out


def state_at(pos) -> VehicleState:
    return VehicleState(0.0, np.array(pos, float), np.zeros(3), euler_to_quat(0.01, -0.02, 0.3), np.zeros(3))


def test_tlog_reads_back_with_pymavlink(tmp_path):
    sent = frames(20)
    t0 = 1_800_000_000.0
    with FlightLog(tmp_path, controller=make_controller()) as log:
        for i, (_, raw) in enumerate(sent):
            log.record_mavlink(raw, t0 + 0.01 * i)
    assert (tmp_path / TLOG_NAME).stat().st_size == sum(8 + len(raw) for _, raw in sent)
    mlog = mavutil.mavlink_connection(str(tmp_path / TLOG_NAME))
    got = []
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        got.append(m)
    assert [m.get_type() for m in got] == [name for name, _ in sent]
    for i, m in enumerate(got):
        assert m._timestamp == pytest.approx(t0 + 0.01 * i, abs=2e-6)
    assert got[1].body_roll_rate == pytest.approx(0.0) and got[3].body_roll_rate == pytest.approx(0.01)
    assert got[0].get_srcComponent() == 1 and got[1].get_srcComponent() == 191


def test_tlog_record_is_big_endian_microseconds():
    rec = tlog_record(b"\xfd\x00", 1.5)
    assert rec[:8] == (1_500_000).to_bytes(8, "big") and rec[8:] == b"\xfd\x00"


def test_csv_columns_have_units_and_values_read_back(tmp_path):
    ctrl = make_controller("lqi", "thrust-torque")
    ref = Hover([0.0, 0.0, -2.0], 0.3, 5.0).sample(0.0)
    recorded = []
    with FlightLog(tmp_path, controller=ctrl, meta={"trajectory": "hover"}) as log:
        for k in range(50):
            st = state_at([0.01 * k, -0.02, -1.9])
            sp, info = ctrl.step(st, ref, 0.004)
            log.record_step(0.004 * k, st, ref, info, 0.002, 25e-6, 5e-6, k == 7, "track")
            recorded.append(info)
        log.record_event(0.1, "failsafe", 'stale state, {"age_s": 0.5}')
    header = (tmp_path / CSV_NAME).read_text().splitlines()[0].split(",")
    for col in ("t_s", "x_m", "phi_rad", "vx_m_s", "p_rad_s", "ref_ax_m_s2", "err_int_x_m_s", "err_psi_rad",
                "cmd_T_n", "cmd_Mx_n_m", "sp_thrust", "sp_roll", "state_age_s", "compute_us", "send_us",
                "deadline_miss", "sat_thrust", "integrating"):
        assert col in header
    data = read_log(tmp_path)
    assert len(data) == 50 and data.torn_rows == 0
    assert list(data.phase) == ["track"] * 50
    np.testing.assert_allclose(data.col("x_m"), 0.01 * np.arange(50), atol=1e-7)
    np.testing.assert_allclose(data.col("cmd_T_n"), [i.command[0] for i in recorded], rtol=1e-6)
    np.testing.assert_allclose(data.col("err_x_m"), [i.error[0] for i in recorded], rtol=1e-6, atol=1e-9)
    assert data.col("compute_us")[0] == pytest.approx(25.0)
    assert data.col("deadline_miss").sum() == 1
    assert data.events == [(0.1, "failsafe", 'stale state, {"age_s": 0.5}')]
    assert data.meta["mode"] == "thrust-torque" and data.meta["design"] == "lqi"
    assert data.meta["trajectory"] == "hover"
    assert data.meta["limits"]["max_tilt_deg"] == CFG.controller.max_tilt_deg


# The setpoint columns as flight logs have always had them (analysis scripts read them by name).
SP_COLUMNS = {"thrust-torque": ("sp_thrust", "sp_roll", "sp_pitch", "sp_yaw"),
              "rates": ("sp_thrust", "sp_roll_rate_rad_s", "sp_pitch_rate_rad_s", "sp_yaw_rate_rad_s"),
              "attitude": ("sp_thrust", "sp_qw", "sp_qx", "sp_qy", "sp_qz")}


@pytest.mark.parametrize("kind,mode", [("lqi", "thrust-torque"), ("rates", "rates"), ("attitude", "attitude")])
def test_setpoint_columns_are_what_each_setpoint_puts_on_the_wire(tmp_path, kind, mode):
    from offboard.controller import SETPOINT_FIELDS
    from offboard.flight import idle_info
    from offboard.link.encode import idle_setpoint
    from offboard.state import SETPOINT_TYPES
    ctrl = make_controller(kind, mode)
    assert SETPOINT_FIELDS[mode] == SETPOINT_TYPES[mode].FIELDS
    ref = Hover([0.0, 0.0, -2.0], 0.3, 5.0).sample(0.0)
    st = state_at([0.1, -0.2, -1.9])
    sp, info = ctrl.step(st, ref, 0.004)
    assert type(sp) is SETPOINT_TYPES[mode]
    assert sp.wire_values() == info.setpoint and len(info.setpoint) == len(SP_COLUMNS[mode])
    idle = idle_info(ctrl, idle_setpoint(mode, 0.3))
    with FlightLog(tmp_path, controller=ctrl) as log:
        log.record_step(0.0, st, ref, info, 0.002, 25e-6, 5e-6, False, "track")
        log.record_step(0.01, st, ref, idle, 0.002, 25e-6, 5e-6, False, "prestream")
    data = read_log(tmp_path)
    assert tuple(c for c in data.columns if c.startswith("sp_")) == SP_COLUMNS[mode]
    for i, col in enumerate(SP_COLUMNS[mode]):
        np.testing.assert_allclose(data.col(col), [info.setpoint[i], idle.setpoint[i]], rtol=1e-6, atol=1e-12)
    assert data.col("sp_thrust")[1] == 0.0


def test_header_from_the_first_step_when_no_controller_given(tmp_path):
    ctrl = make_controller("attitude", "attitude")
    ref = Hover([0.0, 0.0, -2.0]).sample(0.0)
    with FlightLog(tmp_path, meta={"mode": "attitude"}) as log:
        assert log.columns is None
        _, info = ctrl.step(state_at([0, 0, -2]), ref, 0.004)
        log.record_step(0.0, state_at([0, 0, -2]), ref, info, 0.0, 1e-5)
    data = read_log(tmp_path)
    assert "sp_qw" in data.columns and "cmd_theta_rad" in data.columns
    assert math.isnan(data.col("send_us")[0])


def test_records_after_close_are_dropped_not_raised(tmp_path):
    log = FlightLog(tmp_path)
    log.close()
    log.close()
    log.record_mavlink(b"\xfd", time.time())
    log.record_event(0.0, "late")
    assert log.dropped_after_close == 2


def test_summary_figures(tmp_path):
    ctrl = make_controller()
    ref = Hover([0.0, 0.0, -2.0]).sample(0.0)
    with FlightLog(tmp_path, controller=ctrl) as log:
        for k in range(100):
            st = state_at([0.1, 0.0, -2.0] if k < 50 else [0.0, 0.3, -2.0])
            _, info = ctrl.step(st, ref, 0.004)
            log.record_step(0.01 * k, st, ref, info, 0.001 * (k % 10), 1e-6 * k, phase="a" if k < 50 else "b")
    data = read_log(tmp_path)
    s = summarize(data)
    assert s.steps == 100
    assert s.rms_position_error_m == pytest.approx(math.sqrt((0.1 ** 2 + 0.3 ** 2) / 2), rel=1e-5)
    assert s.max_position_error_m == pytest.approx(0.3, rel=1e-5)
    assert s.max_tilt_deg == pytest.approx(math.degrees(math.acos(math.cos(0.01) * math.cos(0.02))), rel=1e-4)
    assert s.compute_p50_us == pytest.approx(49.5, rel=1e-3)
    assert summarize(data, ["a"]).max_position_error_m == pytest.approx(0.1, rel=1e-5)
    assert "RMS" in s.line()
    json.dumps(s.as_dict())


CHILD = r"""
import sys, time, numpy as np
from pymavlink.dialects.v20 import common as mavlink2
from offboard.config import load_config
from offboard.controller import Controller
from offboard.design import design_from_config
from offboard.frames import euler_to_quat
from offboard.logs import FlightLog
from offboard.state import VehicleState
from offboard.trajectory import load_trajectory
cfg = load_config(sys.argv[2])
ctrl = Controller(design_from_config(cfg, "rates"), cfg.vehicle, cfg.controller, "rates")
traj = load_trajectory("circle", np.zeros(3), 2.0)
mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
log = FlightLog(sys.argv[1], controller=ctrl)
t0 = time.monotonic()
k = 0
while True:
    t = time.monotonic() - t0
    ref = traj.sample(t)
    st = VehicleState(t, ref.position_ned_m + 0.01, ref.velocity_ned_m_s, euler_to_quat(0, 0, 0), np.zeros(3))
    sp, info = ctrl.step(st, ref, 0.002)
    log.record_step(t, st, ref, info, 0.001, 2e-5, phase="track")
    msg = mavlink2.MAVLink_set_attitude_target_message(k, 1, 1, 128, [1, 0, 0, 0], sp.roll_rate_rad_s,
                                                       sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, sp.thrust)
    log.record_mavlink(msg.pack(mav), time.time())
    k += 1
    if k % 50 == 0:
        print(f"{t:.6f}", flush=True)
    time.sleep(0.001)
"""


@pytest.fixture
def child_process():
    procs = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=10)


def test_logs_survive_kill_minus_9(tmp_path, child_process):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    log_dir = tmp_path / "log"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, str(script), str(log_dir), str(ROOT / "configs" / "sih_quadx.toml")],
                         stdout=subprocess.PIPE, env=env, text=True)
    child_process.append(p)
    deadline = time.monotonic() + 30.0
    last_reported = 0.0
    # Let it log past a few flush intervals, then kill it without warning.
    while last_reported < 1.6:
        assert time.monotonic() < deadline, "child did not log in time"
        line = p.stdout.readline()
        assert line, f"child exited early with {p.poll()}"
        last_reported = float(line)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    assert p.returncode == -signal.SIGKILL
    data = read_log(log_dir)
    assert data.torn_rows <= 1
    t = data.col("t_s")
    assert len(t) > 10 and np.all(np.diff(t) > 0)
    # What was on disk covers all but (at most) the last second before the kill.
    assert t[-1] >= last_reported - 1.0
    mlog = mavutil.mavlink_connection(str(log_dir / TLOG_NAME))
    n = 0
    while mlog.recv_match(type="SET_ATTITUDE_TARGET") is not None:
        n += 1
    # the tlog too holds every frame of all but the last second (one frame per CSV row)
    assert n >= np.count_nonzero(t <= last_reported - 1.0)
    assert (log_dir / EVENTS_NAME).exists() and json.loads((log_dir / META_NAME).read_text())["mode"] == "rates"


def test_what_a_stalled_loop_logged_reaches_the_disk_without_further_calls(tmp_path):
    ctrl = make_controller()
    ref = Hover([0.0, 0.0, -2.0]).sample(0.0)
    log = FlightLog(tmp_path, controller=ctrl, flush_interval_s=0.05)
    try:
        for k in range(10):
            _, info = ctrl.step(state_at([0, 0, -2]), ref, 0.004)
            log.record_step(0.01 * k, state_at([0, 0, -2]), ref, info, 0.0, 1e-5)
        log.record_mavlink(frames(1)[0][1], time.time())
        # No more records and no close: the flusher thread alone must get them to the file.
        assert until(lambda: len((tmp_path / CSV_NAME).read_text().splitlines()) >= 11
                     and (tmp_path / TLOG_NAME).stat().st_size > 0, 10.0, every_s=0.01), "background flush did not happen"
    finally:
        log.close()
    assert len(read_log(tmp_path)) == 10
