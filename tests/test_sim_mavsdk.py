"""A real outside client flies sim-bridge: MAVSDK (the C++ core behind the `mavsdk` 4.x package)
connects, sees telemetry and health, arms, flies offboard on attitude rates, holds, lands and
disarms, exactly as it would against PX4 SITL."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import AttitudeRate, Offboard  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402
from offboard.cli.demo import free_udp_port
from waiting import until

ROOT = Path(__file__).resolve().parents[1]

# Each wait ends once its condition holds; the bound is for a busy 2-core machine, where MAVSDK's
# telemetry and the simulator both wait for a core.
MODE_WAIT_S = 15.0


@pytest.fixture
def sim_on_port(tmp_path):
    port = free_udp_port()
    cfg = tmp_path / "x500.toml"
    cfg.write_text((ROOT / "configs" / "x500.toml").read_text().split("\n[sim]")[0]
                   + "\n[sim]\nestimator_settle = 0.5\nhome = [47.397742, 8.545594, 488.0]\n"
                     "[sim.params]\nMPC_LAND_SPEED = 1.5\nCOM_DISARM_LAND = 1.0\n")
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--speed", "2",
                             "--mavlink", f"udpout:127.0.0.1:{port}"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    yield port
    proc.send_signal(signal.SIGINT)
    try:
        assert proc.wait(10) == 0
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        raise


def test_mavsdk_flies_offboard_on_attitude_rates(sim_on_port):
    mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(mav.add_any_connection(f"udpin://127.0.0.1:{sim_on_port}")) == 0
        system = mav.first_autopilot(15.0)
        assert system is not None and system.get_system_id() == 1
        tel, act, off = Telemetry(system), Action(system), Offboard(system)

        def healthy():
            h = tel.health()
            return all((h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok,
                        h.is_magnetometer_calibration_ok, h.is_local_position_ok, h.is_global_position_ok,
                        h.is_home_position_ok, h.is_armable)) and h

        assert until(healthy, 15.0, every_s=0.05), tel.health()
        pos = tel.position()
        assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-6)
        assert pos.longitude_deg == pytest.approx(8.545594, abs=1e-6)
        assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)
        att = tel.attitude_euler()
        assert abs(att.roll_deg) < 0.5 and abs(att.pitch_deg) < 0.5 and att.timestamp_us > 0
        assert tel.flight_mode() == FlightMode.HOLD and not tel.armed()

        act.arm()
        assert until(tel.armed, MODE_WAIT_S, every_s=0.05)
        off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.68))
        off.start()
        assert until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, MODE_WAIT_S, every_s=0.05)
        assert until(lambda: tel.position().relative_altitude_m > 2.0, 10.0, every_s=0.05), tel.position()
        assert tel.in_air()
        att = tel.attitude_euler()
        assert abs(att.roll_deg) < 3.0 and abs(att.pitch_deg) < 3.0   # a level climb on zero rates

        off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.61))
        off.stop()
        assert until(lambda: tel.flight_mode() == FlightMode.HOLD, MODE_WAIT_S, every_s=0.05)
        height = tel.position().relative_altitude_m
        act.land()
        assert until(lambda: tel.flight_mode() == FlightMode.LAND, MODE_WAIT_S, every_s=0.05)
        assert until(lambda: not tel.armed(), MODE_WAIT_S + height / 1.5, every_s=0.05), tel.position()
        assert not tel.in_air()
        assert math.isclose(tel.position().relative_altitude_m, 0.0, abs_tol=0.01)
    finally:
        mav.destroy()
