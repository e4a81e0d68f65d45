"""Who is the vehicle: an address is taken only when its HEARTBEATs come with a finite, coherent
state stream, and only if no other address claims the same system. Real UDP, real sim-bridge.

The flood: many source ports send random bytes, truncated frames, valid-CRC HEARTBEATs of a
PX4 quadrotor (system 1, component 1) and state of system 1 with NaN and infinity, from 0.5 s
before sim-bridge starts and on through the connect. Before admission the first such HEARTBEAT
was taken for the vehicle (mode "main41", the real one refused as wrong_address, STALE_STATE in
prestream); now the flight is flown as without the flood.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import threading

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from offboard.cli.demo import free_udp_port  # noqa: E402
from offboard.flight import ExitReason  # noqa: E402
from offboard.link import NoHeartbeatError, open_link  # noqa: E402
from offboard.link.trust import ADMIT_HEARTBEATS, CLAIM_HOLD_S, PeerAdmission  # noqa: E402
from test_flight_sim import REPO, check_logs, quick_config  # noqa: E402
from test_link_pymavlink import TinyVehicle  # noqa: E402
from test_trust_offboard_helpers import TrustSim, fly  # noqa: E402

FLOODER = r"""
import math, random, socket, sys, time
from pymavlink.dialects.v20 import common as m
port, seconds, n_ports = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
nan, inf = math.nan, math.inf
frames = [m.MAVLink_heartbeat_message(2, 12, 157, (4 << 16) | (1 << 24), 4, 3).pack(mav),
          m.MAVLink_attitude_quaternion_message(0, nan, 0, 0, 0, 0, 0, 0).pack(mav),
          m.MAVLink_local_position_ned_message(0, inf, 0, -1, 0, 0, 0).pack(mav),
          m.MAVLink_attitude_quaternion_message(0, 1, 0, 0, 0, inf, 0, 0).pack(mav),
          m.MAVLink_local_position_ned_message(0, 0, nan, -1, 0, 0, 0).pack(mav)]
rng = random.Random(4)
junk = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(16)]
pool = frames * 4 + junk + [b"\xfd\xff\x00", frames[0][:7]] * 4
socks = []
for _ in range(n_ports):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    socks.append(s)
n, i, end = 0, 0, time.monotonic() + seconds
print("go", flush=True)
while time.monotonic() < end:
    for k, s in enumerate(socks):       # each port goes through the whole pool in turn
        s.sendto(pool[(i + k) % len(pool)], ("127.0.0.1", port))
    i += 1
    n += len(socks)
    time.sleep(0.0005)
print(n, flush=True)
"""


def _hb():
    return mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)


class _Msg:
    """A decoded message as pymavlink hands it over (type, source, fields)."""

    def __init__(self, msg, sysid=1, compid=1):
        self._m, self._s, self._c = msg, sysid, compid

    def __getattr__(self, k):
        return getattr(self._m, k)

    def get_type(self):
        return self._m.get_type()

    def get_srcSystem(self):
        return self._s

    def get_srcComponent(self):
        return self._c


def _state(ok=True):
    q = (1.0, 0.0, 0.0, 0.0) if ok else (math.nan, 0.0, 0.0, 0.0)
    return mavlink.MAVLink_attitude_quaternion_message(0, *q, 0.0, 0.0, 0.0)


def _feed(adm: PeerAdmission, addr, heartbeats=ADMIT_HEARTBEATS, good=3, bad=0):
    """HEARTBEATs and state from ``addr`` (bad state first); what was taken on the way."""
    taken = None
    for i in range(max(heartbeats, good + bad)):
        if i < heartbeats:
            adm.heartbeat(addr, _Msg(_hb()))
        if i < good + bad:
            adm.state(addr, _Msg(_state(i >= bad)), i >= bad)
        taken = adm.decide(addr) or taken
    return taken


def test_an_address_is_taken_with_heartbeats_and_never_after_a_bad_state():
    a, b = ("127.0.0.1", 1000), ("127.0.0.1", 1001)
    adm = PeerAdmission()
    assert _feed(adm, a, heartbeats=ADMIT_HEARTBEATS - 1) is None      # not yet
    taken = _feed(adm, a, heartbeats=1, good=0)
    assert taken is not None and taken.addr == a and adm.vehicle == a
    assert (taken.system_id, taken.component_id) == (1, 1)
    adm = PeerAdmission()
    assert _feed(adm, b, heartbeats=5, good=10, bad=1) is None         # one NaN state: never
    assert adm.vehicle is None and "1 bad state" in adm.hint()


def test_two_addresses_claiming_one_system_are_reported_and_neither_is_taken():
    lines: list[str] = []
    adm = PeerAdmission(lines.append)
    a, b, c = ("127.0.0.1", 2000), ("127.0.0.1", 2001), ("127.0.0.1", 2002)
    assert _feed(adm, a, heartbeats=1) is None                  # a claims system 1 ...
    assert _feed(adm, b) is None                                # ... while b would be taken
    assert adm.decide(a) is None and adm.decide(b) is None and adm.vehicle is None
    assert len(lines) == 1 and "127.0.0.1:2000" in lines[0] and "127.0.0.1:2001" in lines[0]
    assert "system 1" in lines[0]
    assert "127.0.0.1:2000" in adm.hint() and "127.0.0.1:2001" in adm.hint()
    # A flooder's NaN state ends its claim: the one that is left is taken.
    assert _feed(adm, c, heartbeats=1, good=0, bad=1) is None
    _feed(adm, a, heartbeats=0, good=0, bad=1)
    assert adm.decide(b) is not None and adm.vehicle == b


def test_a_sender_gone_quiet_is_no_rival_for_the_vehicle_that_restarted_elsewhere():
    now = [0.0]
    adm = PeerAdmission(clock=lambda: now[0])
    old, new = ("127.0.0.1", 3000), ("127.0.0.1", 3001)
    assert _feed(adm, old) is not None                          # the first simulator, killed then
    now[0] += CLAIM_HOLD_S + 0.1
    taken = _feed(adm, new)                                     # its restart, from a new port
    assert taken is not None and adm.vehicle == new


def test_two_vehicles_on_one_system_id_are_refused_by_address_at_connect():
    port = free_udp_port()
    notices: list[str] = []
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", on_notice=notices.append)
    v1, v2 = TinyVehicle(port), TinyVehicle(port)
    try:
        with pytest.raises(NoHeartbeatError) as e:
            link.connect(3.0)
        ports = [str(v.conn.port.getsockname()[1]) for v in (v1, v2)]
        assert all(f"127.0.0.1:{p}" in str(e.value) for p in ports), str(e.value)
        assert any(all(p in n for p in ports) and "claim to be system 1" in n for n in notices), notices
        assert link.status() is None and link.latest() is None
    finally:
        link.close()
        v1.close()
        v2.close()


def test_a_flood_from_many_ports_before_and_during_connect_leaves_the_flight_unchanged(tmp_path):
    cfg = quick_config(tmp_path)
    port = free_udp_port()
    box: dict = {}
    flight = threading.Thread(target=lambda: box.update(r=fly(cfg, port, tmp_path / "log", mode="rates",
                                                              trajectory="hover")))
    flooder = subprocess.Popen([sys.executable, "-c", FLOODER, str(port), "6.0", "32"],
                               stdout=subprocess.PIPE, text=True, cwd=REPO)
    sim = None
    try:
        flight.start()
        assert flooder.stdout.readline().strip() == "go"
        threading.Event().wait(0.5)       # the scenario: the flood starts half a second before the vehicle
        sim = TrustSim(cfg, port, [], log_path=tmp_path / "sim.log")
        flight.join(180.0)
        sent = int(flooder.communicate(timeout=60)[0].strip() or 0)
    finally:
        if flooder.poll() is None:
            flooder.kill()
            flooder.wait()
        if sim is not None:
            sim.stop()
    r = box["r"]
    c = r.counters
    print(f"\nmeasured admission flood: {sent} datagrams from 32 ports; unadmitted {c['unadmitted']}, "
          f"refused {c['refused']}; tracking rms {r.track_rms_m:.4f} m max {r.track_max_m:.4f} m")
    assert r.reason is ExitReason.COMPLETE, (r.detail, c)
    assert r.in_envelope and r.track_max_m < 0.3
    assert sent > 1000 and c["unadmitted"] > 0          # the flood was heard, and not taken
    check_logs(tmp_path / "log")
