"""Flight-sequence failsafes that need a vehicle misbehaving on purpose: the tiny pymavlink vehicle
of test_link_pymavlink (real UDP, real encoding) stops its heartbeat, refuses to arm, changes mode
under us; and a controller whose output turns NaN. Each must stop commanding with its reason."""
from __future__ import annotations

import math
import threading
from pathlib import Path

import pytest

from offboard.config import load_config
from offboard.controller import Controller
from offboard.gains_file import load_or_design
from offboard.envelope import FlightConfig
from offboard.flight import ExitReason, Flight
from offboard.link import open_link
from offboard.link.px4 import Px4Mode
from offboard.logs import FlightLog, read_log
from offboard.state import RatesSetpoint
from test_link_pymavlink import TinyVehicle, free_udp_port, wait_for

REPO = Path(__file__).resolve().parents[1]
# A generous state age: the tiny vehicle is a Python thread on a shared machine.
FC = FlightConfig(pre_stream_s=0.1, heartbeat_timeout_s=0.5, state_max_age_s=0.4, connect_timeout_s=3.0, arm_timeout_s=1.0,
                  takeoff_altitude_m=1.0, settle_s=0.2)


@pytest.fixture(scope="module")
def controller():
    cfg = load_config(REPO / "configs" / "x500.toml")
    return Controller(load_or_design(cfg, "rates"), cfg.vehicle, cfg.controller, "rates")


class NaNAfter:
    """A real controller whose setpoints turn NaN once ``poison`` is set."""

    def __init__(self, inner):
        self.inner, self.poison = inner, threading.Event()

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def command(self, state, ref, dt_s):
        sp = self.inner.command(state, ref, dt_s)
        if self.poison.is_set():
            sp = RatesSetpoint(math.nan, sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s)
        return sp


def start(tmp_path, controller, vehicle_kw=None, fc=FC):
    port = free_udp_port()
    log = FlightLog(tmp_path / "log", controller=getattr(controller, "inner", controller))
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", on_frame=log.record_mavlink)
    vehicle = TinyVehicle(port, **(vehicle_kw or {}))
    flight = Flight(link, controller, fc, "hover", 100.0, sync_state=True, log=log, echo=lambda s: None)
    box = {}
    th = threading.Thread(target=lambda: box.update(r=flight.run()))
    th.start()

    def finish():
        th.join(10.0)
        assert not th.is_alive()
        link.close()
        vehicle.close()
        log.close()
        return box["r"]
    return vehicle, finish


def in_phase(tmp_path, phase):
    path = tmp_path / "log" / "events.csv"
    return wait_for(lambda: path.exists() and f",phase,{phase}\n" in path.read_text(), 10.0)


def test_lost_vehicle_heartbeat(tmp_path, controller):
    vehicle, finish = start(tmp_path, controller)
    assert in_phase(tmp_path, "takeoff")
    vehicle.send_heartbeat = False
    r = finish()
    assert r.reason is ExitReason.VEHICLE_LOST and r.exit_code == 6, r.detail
    assert "HEARTBEAT" in r.detail
    assert r.failsafe_action.startswith("land: ")
    assert vehicle.mode == Px4Mode(4, 6), "asked for AUTO.LAND"
    assert any(k == "failsafe" for _, k, _ in read_log(tmp_path / "log").events)


def test_nan_in_the_computation_never_reaches_the_wire(tmp_path, controller):
    ctl = NaNAfter(controller)
    vehicle, finish = start(tmp_path, ctl)
    assert in_phase(tmp_path, "takeoff")
    ctl.poison.set()
    r = finish()
    assert r.reason is ExitReason.NOT_FINITE and r.exit_code == 8, r.detail
    assert all(math.isfinite(m.thrust) for m in vehicle.of_type("SET_ATTITUDE_TARGET"))
    assert vehicle.mode == Px4Mode(4, 6)


def test_vehicle_leaving_offboard_is_not_fought(tmp_path, controller):
    vehicle, finish = start(tmp_path, controller)
    assert in_phase(tmp_path, "takeoff")
    vehicle.mode = Px4Mode(3)          # the pilot took POSCTL
    r = finish()
    assert r.reason is ExitReason.MODE_LOST and r.exit_code == 9, r.detail
    assert "POSCTL" in r.detail
    assert vehicle.mode == Px4Mode(3), "no mode change requested against the pilot"


class DenyingVehicle(TinyVehicle):
    def _command(self, m):
        if m.command == 400:
            self.conn.mav.statustext_send(2, b"Arming denied: preflight checks failed")
            self.conn.mav.command_ack_send(m.command, 2)
            return
        super()._command(m)


def test_refused_arming_says_what_and_why(tmp_path, controller):
    port = free_udp_port()
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}")
    vehicle = DenyingVehicle(port)
    try:
        r = Flight(link, controller, FC, "hover", 100.0, sync_state=True, echo=lambda s: None).run()
    finally:
        link.close()
        vehicle.close()
    assert r.reason is ExitReason.REFUSED and r.exit_code == 4
    assert "arming" in r.detail and "DENIED" in r.detail and "preflight checks failed" in r.detail
    assert not vehicle.armed
