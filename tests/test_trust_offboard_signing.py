"""Who offboard listens to: MAVLink 2 signing on its receive path, and the peer filter.

A small pymavlink vehicle (signed with the right key, another key, or not at all) and spoofers
talk to a real PymavlinkLink over loopback UDP; then whole flights against sim-bridge with
``--signing-key``: one with the same key, one where the simulator signs with another key.
"""
from __future__ import annotations

import os
import secrets
import subprocess
import sys
import threading

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from offboard.flight import ExitReason
from offboard.link import NoHeartbeatError
from offboard.link.pymavlink_link import PymavlinkLink
from offboard.signing import key_fingerprint
from test_flight_sim import REPO, check_logs, free_udp_port, quick_config
from test_trust_offboard_helpers import TinyVehicle, TrustSim, events, fly, result_json, write_key
from waiting import until


class Streaming:
    """A vehicle sending HEARTBEAT and state every 20 ms from a thread until stopped."""

    def __init__(self, vehicle: TinyVehicle, pos=(0.0, 0.0, -1.0)):
        self.vehicle, self.pos = vehicle, pos
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.vehicle.heartbeat()
            self.vehicle.state(self.pos)
            self._stop.wait(0.02)

    def stop(self) -> None:
        self._stop.set()
        self._t.join(2)


@pytest.fixture
def link_factory():
    made: list = []

    def make(**kw):
        port = free_udp_port()
        lines: list[str] = []
        link = PymavlinkLink(f"udpin:127.0.0.1:{port}", on_notice=lines.append, **kw)
        made.append(link)
        return link, port, lines

    yield make
    for link in made:
        link.close()


def test_signed_vehicle_is_heard_and_its_state_taken(link_factory):
    key = secrets.token_bytes(32)
    link, port, lines = link_factory(signing_key=key)
    v = TinyVehicle(port, key)
    s = Streaming(v, pos=(1.0, 2.0, -3.0))
    try:
        st = link.connect(5.0)
        assert (st.system_id, st.component_id) == (1, 1)
        sample = link.wait_fresh(None, 5.0)
        assert sample is not None and np.allclose(sample.state.position_ned_m, (1.0, 2.0, -3.0))
    finally:
        s.stop()
        v.close()
    c = link.counters
    assert c.signing.good > 0 and c.signing.refused == 0
    assert c.refused()["garbage"] == 0 and lines == []
    assert key.hex() not in repr(c.as_dict())


@pytest.mark.parametrize("vehicle_key, hint", [("other", "bad signature"), (None, "does not sign")])
def test_no_state_from_a_vehicle_with_another_key_or_none(link_factory, vehicle_key, hint):
    key = secrets.token_bytes(32)
    link, port, lines = link_factory(signing_key=key)
    v = TinyVehicle(port, secrets.token_bytes(32) if vehicle_key == "other" else None)
    s = Streaming(v)
    try:
        with pytest.raises(NoHeartbeatError) as e:
            link.connect(1.5)
    finally:
        s.stop()
        v.close()
    assert hint in str(e.value), str(e.value)
    assert link.latest() is None and link.status() is None
    c = link.counters
    refused = c.refused()
    kind = "bad_signature" if vehicle_key == "other" else "unsigned"
    print(f"\nmeasured refused ({kind} vehicle, 1.5 s at 50 Hz x 3 messages): {refused}")
    assert refused[kind] > 20 and c.signing.good == 0
    assert c.rx_messages == 0            # nothing refused ever reached a handler
    assert 1 <= len(lines) <= 3          # at most one line a second
    assert all(key.hex() not in line for line in lines)


def test_replayed_frames_are_dropped(link_factory):
    key = secrets.token_bytes(32)
    link, port, _ = link_factory(signing_key=key)
    v = TinyVehicle(port, key)
    v.heartbeat()
    recorded = v.state(pos=(9.0, 9.0, -9.0))   # an attacker records these...
    s = Streaming(v, pos=(0.0, 0.0, -1.0))
    try:
        link.connect(5.0)
        first = link.wait_fresh(None, 5.0)
        for _ in range(20):                    # ...and plays them back later
            for buf in recorded:
                v.conn.write(buf)
        assert until(lambda: link.counters.signing.replayed >= 40, 5.0), link.counters.signing
        later = link.wait_fresh(first.mark, 5.0)
    finally:
        s.stop()
        v.close()
    assert later is not None and np.allclose(later.state.position_ned_m, (0.0, 0.0, -1.0))
    assert link.counters.signing.bad_signature == 0


def test_without_signing_only_the_vehicle_is_listened_to(link_factory):
    link, port, lines = link_factory()
    v = TinyVehicle(port)
    s = Streaming(v, pos=(0.0, 0.0, -1.0))
    # Other systems and components on the vehicle's own address (what a MAVLink router forwards),
    # and one from an address of its own (dropped before parsing: see offboard/link/datagram.py).
    spoofers = [mavlink.MAVLink(None, srcSystem=42, srcComponent=1), mavlink.MAVLink(None, srcSystem=1, srcComponent=77)]
    elsewhere = TinyVehicle(port, sysid=1, compid=1)
    try:
        link.connect(5.0)
        assert until(lambda: link.wait_fresh(None, 0.1) is not None, 5.0)
        base = link.counters.wrong_peer
        sent = 0
        for _ in range(50):
            for sp in spoofers:
                for m in (mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
                          mavlink.MAVLink_attitude_quaternion_message(0, 0, 1, 0, 0, 0, 0, 0),
                          mavlink.MAVLink_local_position_ned_message(0, 8, 8, -8, 0, 0, 0),
                          mavlink.MAVLink_command_ack_message(400, 0)):
                    v.conn.write(m.pack(sp))
                    sent += 1
            elsewhere.heartbeat()
            elsewhere.state(pos=(7.0, 7.0, -7.0))
            # paced, so that the socket buffer never overflows and every frame can be counted
            until(lambda: link.counters.wrong_peer - base >= sent, 1.0, every_s=0.001)
        assert until(lambda: link.counters.wrong_peer - base >= sent, 5.0), (link.counters.wrong_peer, sent)
        mark = link.latest().mark
        after = link.wait_fresh(mark, 5.0)
    finally:
        s.stop()
        for x in (v, elsewhere):
            x.close()
    print(f"\nmeasured wrong_peer frames ignored: {link.counters.wrong_peer - base} of {sent} sent by spoofers")
    assert link.counters.wrong_peer - base == sent          # every one counted, none taken
    assert np.allclose(after.state.position_ned_m, (0.0, 0.0, -1.0))
    st = link.status()
    assert (st.system_id, st.component_id) == (1, 1)
    assert any("wrong_peer" in line for line in lines)


# --- whole flights against sim-bridge --signing-key ---------------------------------------------------


def test_signed_flight_end_to_end(tmp_path):
    key = secrets.token_bytes(32)
    key_file = write_key(tmp_path / "link.key", key)
    cfg = quick_config(tmp_path)
    port = free_udp_port()
    sim = TrustSim(cfg, port, ["--signing-key", str(key_file)], log_path=tmp_path / "sim.log")
    try:
        r = fly(cfg, port, tmp_path / "log", signing_key=key)
        assert r.reason is ExitReason.COMPLETE, r.detail
        signing = r.counters["signing"]
        print(f"\nmeasured signed flight: {signing}, refused {r.counters['refused']}")
        assert signing["good"] > 300 and signing["unsigned"] == 0 and signing["bad_signature"] == 0
        assert sim.wait_status(lambda d: not d["armed"] and d["landed"], 5.0), sim.last
        refused_by_sim = sim.last.get("refused", {})
        print(f"measured sim-bridge's view of our frames: {refused_by_sim}")
        assert refused_by_sim["total"] == 0 and refused_by_sim["signed_ok"] > 300, refused_by_sim
        check_logs(tmp_path / "log")                 # the tlog holds signed frames and still parses
    finally:
        sim.stop()
    everything = "".join(p.read_text(errors="replace") for p in (tmp_path / "log").iterdir() if p.suffix != ".tlog")
    assert key.hex() not in everything and key_fingerprint(key) in everything


def test_sim_signing_with_another_key_is_refused_with_a_clear_message(tmp_path):
    ours = write_key(tmp_path / "ours.key", secrets.token_bytes(32))
    theirs = write_key(tmp_path / "theirs.key", secrets.token_bytes(32))
    cfg = quick_config(tmp_path, connect_timeout_s=2.0)
    port = free_udp_port()
    sim = TrustSim(cfg, port, ["--signing-key", str(theirs)], log_path=tmp_path / "sim.log")
    log_dir = tmp_path / "log"
    try:
        proc = subprocess.run([sys.executable, "-m", "offboard", "run", "--config", str(cfg),
                               "--connect", f"udpin:127.0.0.1:{port}", "--signing-key", str(ours),
                               "--sync", "state", "--log-dir", str(log_dir), "--json"],
                              capture_output=True, text=True, cwd=REPO, timeout=60,
                              env={**os.environ, "MAVLINK_SIGNING_KEY": ""})
    finally:
        sim.stop()
    assert proc.returncode == ExitReason.NO_HEARTBEAT.code, proc.stderr
    assert "bad signature" in proc.stderr and "another key" in proc.stderr, proc.stderr
    res = result_json(log_dir)
    print(f"\nmeasured refused (sim with another key, 2 s): {res['counters']['refused']}")
    assert res["counters"]["signing"]["bad_signature"] > 0 and res["counters"]["signing"]["good"] == 0
    assert res["counters"]["rx_messages"] == 0
    trust_lines = [e for e in events(log_dir) if e[1] == "trust"]
    assert 1 <= len(trust_lines) <= 4                       # <= 1 a second over ~2 s, plus the last
    for k in (ours, theirs):
        hexkey = k.read_text().strip()
        assert hexkey not in proc.stderr + proc.stdout
        assert all(hexkey not in p.read_text(errors="replace") for p in log_dir.iterdir())


def test_bad_key_file_is_a_clear_error(tmp_path, capsys, monkeypatch):
    from offboard.cli import main
    key_file = write_key(tmp_path / "k.key", secrets.token_bytes(32))
    os.chmod(key_file, 0o644)
    cfg = quick_config(tmp_path)
    assert main(["run", "--config", str(cfg), "--signing-key", str(key_file)]) == 2
    err = capsys.readouterr().err
    assert "readable by others" in err and "chmod 600" in err
    monkeypatch.setenv("MAVLINK_SIGNING_KEY", "")
    assert main(["run", "--config", str(cfg), "--signing"]) == 2
    assert "MAVLINK_SIGNING_KEY" in capsys.readouterr().err
    monkeypatch.setenv("MAVLINK_SIGNING_KEY", "abcd")
    assert main(["run", "--config", str(cfg), "--signing"]) == 2
    assert "must be 32 bytes" in capsys.readouterr().err
