"""Tooling for the test_trust_offboard* files (a small signed vehicle, sim-bridge with trust
options, an in-process flight with signing and reconnect), and the unit tests of the refusal
reporter it relies on."""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from offboard.link import LinkCounters
from offboard.link.trust import RefusalReporter
from offboard.signing import SigningCounters, enable_signing
from test_flight_sim import Sim

MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 = 2, 12


def write_key(path: Path, key: bytes) -> Path:
    path.write_text(key.hex() + "\n")
    os.chmod(path, 0o600)
    return path


class TinyVehicle:
    """A pymavlink 'vehicle' that sends HEARTBEAT and state to a udpin port, optionally signed."""

    def __init__(self, port: int, key: bytes | None = None, sysid: int = 1, compid: int = 1):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=compid, dialect="common")
        if key is not None:
            enable_signing(self.conn.mav, key)
        self.t_ms = 0

    def pack(self, msg) -> bytes:
        return msg.pack(self.conn.mav)

    def send(self, msg) -> bytes:
        buf = msg.pack(self.conn.mav)
        self.conn.mav.seq = (self.conn.mav.seq + 1) % 256
        self.conn.write(buf)
        return buf

    def heartbeat(self) -> bytes:
        return self.send(mavlink.MAVLink_heartbeat_message(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, 0, 0, 4, 3))

    def state(self, pos=(0.0, 0.0, -1.0), quat=(1.0, 0.0, 0.0, 0.0)) -> tuple[bytes, bytes]:
        self.t_ms += 10
        a = self.send(mavlink.MAVLink_attitude_quaternion_message(self.t_ms, *quat, 0.0, 0.0, 0.0))
        p = self.send(mavlink.MAVLink_local_position_ned_message(self.t_ms, *pos, 0.0, 0.0, 0.0))
        return a, p

    def close(self) -> None:
        self.conn.close()


class TrustSim(Sim):
    """sim-bridge with extra arguments (signing key, speed...), status lines kept like Sim."""

    def __init__(self, config: Path, port: int, extra: list[str], lockstep: bool = True,
                 speed: float | None = None, log_path: Path | None = None):
        super().__init__(config, port, lockstep=lockstep, speed=speed, log_path=log_path, extra=tuple(extra))


def fly(config: Path, port: int, log_dir: Path, mode: str = "rates", trajectory: str = "hover",
        sync_state: bool = True, signing_key: bytes | None = None, reconnect: int = 0,
        reconnect_wait_s: float = 30.0, lines: list | None = None,
        vehicle_address: tuple[str, int] | None = None):
    """One flight in this process, offboard.cli.run's code path (no signal handlers)."""
    from offboard.cli.run import fly as run_fly, setup_flight
    args = argparse.Namespace(config=str(config), mode=mode, trajectory=trajectory, rate_hz=None,
                              no_feedforward=False)
    setup = setup_flight(args)
    kw = {"signing_key": signing_key} if signing_key is not None else {}
    if vehicle_address is not None:
        kw["vehicle_address"] = vehicle_address
    sink = lines.append if lines is not None else (lambda s: None)
    return run_fly(setup, f"udpin:127.0.0.1:{port}", "pymavlink", log_dir, sync_state, link_kwargs=kw,
                   install_signals=False, echo=sink, reconnect=reconnect, reconnect_wait_s=reconnect_wait_s)


def events(log_dir: Path) -> list[tuple[float, str, str]]:
    """events.csv rows as (t_s, kind, message)."""
    import csv
    with open(log_dir / "events.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    return [(float(r[0]), r[1], r[2] if len(r) > 2 else "") for r in rows[1:] if len(r) >= 2]


def result_json(log_dir: Path) -> dict:
    return json.loads((log_dir / "result.json").read_text())


# --- the refusal reporter ---------------------------------------------------------------------


def test_refusal_reporter_reports_at_most_once_a_second():
    c = LinkCounters()
    c.signing = SigningCounters()
    now = [0.0]
    lines: list[str] = []
    rep = RefusalReporter(c, lines.append, clock=lambda: now[0])
    for i in range(2500):          # 2.5 s of a flood, one refusal per ms
        now[0] = i * 1e-3
        c.signing.bad_signature += 1
        c.rx_bad += 1
        rep.poke()
    assert len(lines) == 3, lines                      # at t = 0, 1 and 2 s
    rep.flush()
    assert "bad_signature +" in lines[-1] and "bad_signature 2500" in lines[-1]
    assert "garbage" not in lines[-1]                  # a refused signed frame is not garbage too
    rep.flush()
    assert len(lines) == 4                             # nothing grew: nothing said


def test_refusal_reporter_without_a_sink_and_the_connect_hint():
    c = LinkCounters()
    rep = RefusalReporter(c, None)
    c.wrong_peer = 3
    rep.poke()
    rep.flush()
    assert "3 frames from systems other than the configured vehicle" in rep.connect_hint()
    c.signing = SigningCounters(bad_signature=2, unsigned=1)
    hint = rep.connect_hint()
    assert "bad signature" in hint and "another key" in hint and "does not sign" in hint


def test_loop_timing_samples_stay_bounded_for_a_long_flight():
    """The soak's flat memory rests on this: a reservoir of at most max_samples per figure, whose
    percentiles still describe the whole flight."""
    from offboard.loop import LoopStats
    s = LoopStats(0.01, max_samples=1000)
    for i in range(20_000):
        s.add(i / 20_000 * 0.01, 1e-4, 1e-5)    # state age rising uniformly over the flight
    assert len(s.state_age_s) == len(s.latency_s) == 1000
    summary = s.summary()
    assert summary["steps"] == 20_000
    assert abs(summary["state_age_ms_p50"] - 5.0) < 0.5    # the median of the whole flight, not its start
