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
from offboard.link.trust import ADMIT_HEARTBEATS, ADMIT_WINDOW_S, CLAIM_HOLD_S, PeerAdmission  # noqa: E402
from test_flight_sim import REPO, check_logs, quick_config  # noqa: E402
from test_link_pymavlink import TinyVehicle  # noqa: E402
from test_trust_offboard_helpers import TrustSim, fly  # noqa: E402
from waiting import until  # noqa: E402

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


class _Clock:
    """A monotonic clock the test moves (s)."""

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


STEP_S = 0.6 * ADMIT_WINDOW_S    # between one HEARTBEAT (and state) of _feed and the next: its third is past the window


def _feed(adm: PeerAdmission, addr, heartbeats=ADMIT_HEARTBEATS, good=3, bad=0, clock: _Clock | None = None):
    """HEARTBEATs and state from ``addr`` (bad state first), ``STEP_S`` apart on ``clock`` (the
    first at the clock's time); what was taken on the way."""
    taken = None
    for i in range(max(heartbeats, good + bad)):
        if clock is not None and i:
            clock.t += STEP_S
        if i < heartbeats:
            adm.heartbeat(addr, _Msg(_hb()))
        if i < good + bad:
            adm.state(addr, _Msg(_state(i >= bad)), i >= bad)
        taken = adm.decide(addr) or taken
    return taken


def test_an_address_is_taken_with_heartbeats_and_never_after_a_bad_state():
    a, b = ("127.0.0.1", 1000), ("127.0.0.1", 1001)
    clock = _Clock()
    adm = PeerAdmission(clock=clock)
    assert _feed(adm, a, heartbeats=ADMIT_HEARTBEATS - 1, clock=clock) is None      # not yet
    taken = _feed(adm, a, heartbeats=1, good=0, clock=clock)
    assert taken is not None and taken.addr == a and adm.vehicle == a
    assert (taken.system_id, taken.component_id) == (1, 1)
    clock = _Clock()
    adm = PeerAdmission(clock=clock)
    assert _feed(adm, b, heartbeats=5, good=10, bad=1, clock=clock) is None         # one NaN state: never
    assert adm.vehicle is None and "1 bad state" in adm.hint()


def test_two_addresses_claiming_one_system_are_reported_and_neither_is_taken():
    lines: list[str] = []
    clock = _Clock()
    adm = PeerAdmission(lines.append, clock=clock)
    a, b, c = ("127.0.0.1", 2000), ("127.0.0.1", 2001), ("127.0.0.1", 2002)
    assert _feed(adm, a, heartbeats=1, clock=clock) is None     # a claims system 1 ...
    assert _feed(adm, b, clock=clock) is None                   # ... while b would be taken
    assert adm.decide(a) is None and adm.decide(b) is None and adm.vehicle is None
    assert len(lines) == 1 and "127.0.0.1:2000" in lines[0] and "127.0.0.1:2001" in lines[0]
    assert "system 1" in lines[0]
    assert "127.0.0.1:2000" in adm.hint() and "127.0.0.1:2001" in adm.hint()
    # A flooder's NaN state ends its claim: the one that is left is taken.
    assert _feed(adm, c, heartbeats=1, good=0, bad=1, clock=clock) is None
    _feed(adm, a, heartbeats=0, good=0, bad=1, clock=clock)
    assert adm.decide(b) is not None and adm.vehicle == b


def test_a_sender_gone_quiet_is_no_rival_for_the_vehicle_that_restarted_elsewhere():
    clock = _Clock()
    adm = PeerAdmission(clock=clock)
    old, new = ("127.0.0.1", 3000), ("127.0.0.1", 3001)
    assert _feed(adm, old, clock=clock) is not None             # the first simulator, killed then
    clock.t += CLAIM_HOLD_S + 0.1
    taken = _feed(adm, new, clock=clock)                        # its restart, from a new port
    assert taken is not None and adm.vehicle == new


def test_a_fast_heartbeat_is_not_taken_before_a_1hz_vehicle_had_its_say():
    """A sender with a 10 Hz HEARTBEAT and clean state is listened to for ADMIT_WINDOW_S like any
    other: a real vehicle's 1 Hz HEARTBEAT in that time makes them rivals, and neither is taken."""
    clock = _Clock()
    adm = PeerAdmission(clock=clock)
    fast, vehicle = ("127.0.0.1", 5000), ("127.0.0.1", 5001)
    taken = None
    while clock.t < ADMIT_WINDOW_S + 1.0:
        adm.heartbeat(fast, _Msg(_hb()))
        adm.state(fast, _Msg(_state()), True)
        taken = adm.decide(fast) or taken
        if abs(clock.t - 0.5) < 1e-9:
            adm.heartbeat(vehicle, _Msg(_hb()))          # the vehicle's first HEARTBEAT, 0.5 s in
        clock.t = round(clock.t + 0.1, 6)
        if clock.t < ADMIT_WINDOW_S:
            assert taken is None                         # too early for anyone
    assert taken is None and adm.vehicle is None and set(adm.rivals) == {fast, vehicle}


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


def test_the_named_address_is_the_only_candidate():
    a, b = ("127.0.0.1", 4000), ("127.0.0.1", 4001)
    adm = PeerAdmission(vehicle_address=b)
    assert _feed(adm, a) is None and not adm.candidates            # another sender is no candidate ...
    taken = _feed(adm, b)
    assert taken is not None and adm.vehicle == b                   # ... nor a rival of the named one
    adm = PeerAdmission(vehicle_address=b)
    _feed(adm, a)
    assert "only 127.0.0.1:4001 (--vehicle-address)" in adm.hint() and "ignored" in adm.hint()


def test_two_vehicles_on_one_system_id_and_the_named_one_is_taken():
    port = free_udp_port()
    v1, v2 = TinyVehicle(port), TinyVehicle(port)
    named = ("127.0.0.1", v2.conn.port.getsockname()[1])
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", vehicle_address=named)
    try:
        st = link.connect(10.0)
        assert (st.system_id, st.component_id) == (1, 1)
        assert link.transport.admission.vehicle == named and link.transport.admission.rivals == ()
        assert until(lambda: link.latest() is not None, 5.0)
        assert until(lambda: link.transport._framer.vehicle_addr == named, 5.0)
        assert link.counters.unadmitted > 0                         # v1 was heard, and not taken
    finally:
        link.close()
        v1.close()
        v2.close()


def _udp_port_of(pid: int) -> int | None:
    """The local port of process ``pid``'s UDP socket (Linux /proc), None while it has none."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                return int(fields[1].split(":")[1], 16)
    return None


@pytest.mark.skipif(not os.path.isdir("/proc/net"), reason="reads the simulator's UDP port from /proc")
def test_sim_bridge_and_a_hostile_sender_claiming_system_1_fly_only_once_the_vehicle_is_named(tmp_path):
    """Without --vehicle-address neither is taken and both are named; with it the sim flies."""
    cfg = quick_config(tmp_path, connect_timeout_s=4.0)
    port = free_udp_port()
    hostile = TinyVehicle(port)                 # HEARTBEATs and a clean state stream, system 1, as the sim's
    sim = TrustSim(cfg, port, [], log_path=tmp_path / "sim.log")
    try:
        sim_port = until(lambda: _udp_port_of(sim.proc.pid), 30.0)
        assert sim_port, "sim-bridge opened no UDP socket"
        lines: list[str] = []
        r = fly(cfg, port, tmp_path / "unnamed", lines=lines)
        assert r.reason is ExitReason.NO_HEARTBEAT, (r.reason, r.detail)
        said = " ".join(lines) + " " + r.detail
        # Its address once it has sent (an unconnected UDP socket has its port from its first send).
        hostile_addr = f"127.0.0.1:{hostile.conn.port.getsockname()[1]}"
        assert hostile_addr in said and f"127.0.0.1:{sim_port}" in said, said
        assert "--vehicle-address" in said
        r = fly(cfg, port, tmp_path / "named", mode="rates", trajectory="hover",
                vehicle_address=("127.0.0.1", sim_port))
    finally:
        hostile.close()
        sim.stop()
    print(f"\nmeasured named vehicle beside a rival: tracking rms {r.track_rms_m:.4f} m, "
          f"unadmitted {r.counters['unadmitted']}")
    assert r.reason is ExitReason.COMPLETE, (r.detail, r.counters)
    assert r.in_envelope and r.track_max_m < 0.3
    assert r.counters["unadmitted"] > 0
    check_logs(tmp_path / "named")


def test_a_malformed_vehicle_address_is_one_line_and_exit_2(tmp_path):
    import argparse

    from offboard.argtypes import vehicle_address
    assert vehicle_address("127.0.0.1:14580") == ("127.0.0.1", 14580)
    assert vehicle_address("localhost:14580") == ("127.0.0.1", 14580)     # compared with where datagrams come from
    for bad, says in (("127.0.0.1", "not HOST:PORT"), ("127.0.0.1:0", "port '0'"), (":14580", "not HOST:PORT"),
                      ("999.0.0.1:14580", "not an IPv4 address")):
        with pytest.raises(argparse.ArgumentTypeError, match=says):
            vehicle_address(bad)
    p = subprocess.run([sys.executable, "-m", "offboard", "run", "--config", str(REPO / "configs" / "x500.toml"),
                        "--vehicle-address", "127.0.0.1:99999"], capture_output=True, text=True, cwd=REPO, timeout=120)
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 2 and "--vehicle-address" in last and "port '99999'" in last, p.stderr
    assert "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "offboard", "run", "--config", str(REPO / "configs" / "x500.toml"),
                        "--connect", "tcp:127.0.0.1:5760", "--vehicle-address", "127.0.0.1:14580"],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and "not UDP" in p.stderr, p.stderr
