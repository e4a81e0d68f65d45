"""Hostile input on sim-bridge's receive path.

In-process property tests (hypothesis) feed one datagram at a time through the same decode and
handle calls the loop uses: random bytes, frames of every known message id with random payloads
and a valid CRC, typed messages with NaN / Inf / huge fields and out-of-range enums, and
truncated or concatenated frames. The vehicle must never raise, never get a non-finite state,
and with signing on never be armed, switched or reconfigured by any of it.

A subprocess test then floods a running sim-bridge at 10x its normal input rate while it flies
an offboard position hold, and checks it keeps holding, keeps answering and its memory stays flat.
"""
from __future__ import annotations

import json
import math
import random
import socket
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from offboard.config import load_config
from sim_bridge.bridge import SimBridge
from sim_bridge.clock import Clock
from sim_bridge.mavlink_endpoints import mavlink as M
from sim_bridge.mavlink_endpoints import open_endpoints
from sim_bridge.sim_config import parse_sim_table
from sim_bridge.trust import sign_endpoints
from test_sim_link import start_sim, stream, stream_until  # noqa: F401 - start_sim: fixture

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))
MSG_IDS = sorted(M.mavlink_map)
# The messages the bridge acts on or answers: typed fuzzing aims at these.
TARGETS = [M.MAVLink_set_attitude_target_message, M.MAVLink_set_position_target_local_ned_message,
           M.MAVLink_set_actuator_control_target_message, M.MAVLink_command_long_message,
           M.MAVLink_command_int_message, M.MAVLink_param_set_message, M.MAVLink_param_request_read_message,
           M.MAVLink_mission_count_message, M.MAVLink_mission_request_int_message, M.MAVLink_timesync_message,
           M.MAVLink_ping_message, M.MAVLink_set_mode_message, M.MAVLink_heartbeat_message]
INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
              "int64_t": (-2**63, 2**63 - 1)}
PROPERTY_SETTINGS = settings(max_examples=300, deadline=None, derandomize=True,
                             suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def frame_v2(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int = 0) -> bytes:
    """A MAVLink 2 frame with a valid CRC around any payload (up to 255 bytes)."""
    hdr = bytes([0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid]) + msg_id.to_bytes(3, "little")
    crc = M.x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([M.mavlink_map[msg_id].crc_extra]))
    return hdr + payload + crc.crc.to_bytes(2, "little")


def random_frame(rng: random.Random, sysid: int = 66) -> bytes:
    mid = rng.choice(MSG_IDS)
    return frame_v2(mid, rng.randbytes(rng.randint(0, 255)), sysid, rng.randint(0, 255), rng.randint(0, 255))


def _value(ftype: str, draw):
    if ftype in ("float", "double"):
        return draw(st.floats(width=32 if ftype == "float" else 64))
    if ftype == "char":
        return draw(st.binary(max_size=1))
    lo, hi = INT_RANGES[ftype]
    return draw(st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0, 1])))


@st.composite
def typed_messages(draw):
    """A message the bridge handles, every field drawn from its full range (NaN and Inf for floats,
    any integer for enums and masks); targets mostly this vehicle so the handlers run."""
    cls = draw(st.sampled_from(TARGETS))
    values = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))   # array_lengths is in wire order
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths[name]
        if name in ("target_system", "target_component"):
            values.append(draw(st.sampled_from([1, 1, 1, 0, 9])))
        elif ftype == "char":
            values.append(draw(st.one_of(st.binary(max_size=n or 1), st.sampled_from(
                [b"COM_OF_LOSS_T", b"MPC_XY_VEL_MAX", b"SIM_EST_SETTLE_T", b"\xff\xfe"]))))
        elif n:
            values.append([_value(ftype, draw) for _ in range(n)])
        else:
            values.append(_value(ftype, draw))
    if cls is M.MAVLink_command_long_message or cls is M.MAVLink_command_int_message:
        # Aim at the commands the bridge knows, as well as random ones.
        known = st.sampled_from([400, 176, 21, 22, 20, 511, 512, 510, 520, 410, 31000])
        values[cls.fieldnames.index("command")] = draw(st.one_of(known, st.integers(0, 65535)))
    return cls(*values)


def pack(msg, sysid: int = 245, compid: int = 190, key: bytes | None = None, v1: bool = False) -> bytes:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        from offboard.signing import enable_signing

        enable_signing(mav, key)
    return bytes(msg.pack(mav, force_mavlink1=v1))


def make_bridge(signing: bool) -> SimBridge:
    cfg = load_config(ROOT / "configs" / "x500.toml")
    sim = parse_sim_table(cfg.path, {"estimator_settle": 0.0})
    eps = open_endpoints(["udpin:127.0.0.1:0"], 1, 1)
    if signing:
        sign_endpoints(eps, KEY)
    return SimBridge(cfg, sim, eps, Clock(lockstep=True, step_s=0.004))


@pytest.fixture(scope="module")
def open_bridge():
    b = make_bridge(signing=False)
    yield b
    b.close()


@pytest.fixture(scope="module")
def signed_bridge():
    b = make_bridge(signing=True)
    yield b
    b.close()


def feed(bridge: SimBridge, data: bytes) -> int:
    """One datagram through decode + handle, as SimBridge.poll does, but letting errors out."""
    ep = bridge.endpoints[0]
    msgs = ep.decode(data, bridge.bad)
    for msg in msgs:
        bridge.handle(ep, msg)
    return len(msgs)


def assert_sane(bridge: SimBridge) -> None:
    p = bridge.plant
    state = (p.pn, p.pe, p.pd, p.vn, p.ve, p.vd, p.qw, p.qx, p.qy, p.qz, p.p, p.q, p.r)
    assert all(math.isfinite(v) for v in state), state
    assert abs(math.hypot(p.qw, p.qx, p.qy, p.qz) - 1.0) < 1e-6
    assert all(math.isfinite(v) for v in bridge.fs.params.values())
    # Status is built from all of it, and must stay JSON.
    json.dumps(bridge.status(bridge.clock.wall_s()).as_dict(), allow_nan=False)


@PROPERTY_SETTINGS
@given(data=st.binary(max_size=600))
def test_random_datagrams(open_bridge, data):
    feed(open_bridge, data)
    assert_sane(open_bridge)


@PROPERTY_SETTINGS
@given(mid=st.sampled_from(MSG_IDS), payload=st.binary(max_size=255), sysid=st.integers(0, 255),
       compid=st.integers(0, 255))
def test_valid_crc_random_payloads(open_bridge, mid, payload, sysid, compid):
    feed(open_bridge, frame_v2(mid, payload, sysid, compid))
    assert_sane(open_bridge)


@PROPERTY_SETTINGS
@given(msgs=st.lists(typed_messages(), min_size=1, max_size=4), cut=st.integers(-40, 400),
       v1=st.booleans())
def test_typed_fields_truncated_and_concatenated(open_bridge, msgs, cut, v1):
    frames = b"".join(pack(m, v1=v1) for m in msgs)   # MAVLink 1 framing too
    n = feed(open_bridge, frames)                         # concatenated: all decoded
    assert n == len(msgs)
    feed(open_bridge, frames[:cut])                       # truncated anywhere
    feed(open_bridge, frames[cut:] + frames)              # a tail, then whole frames again
    assert_sane(open_bridge)
    if open_bridge.fs.armed:                              # random orders may arm it: that is fine,
        open_bridge.fs._disarm("test")                    # but start the next example on the ground


@PROPERTY_SETTINGS
@given(msgs=st.lists(typed_messages(), min_size=1, max_size=3), how=st.sampled_from(["unsigned", "wrong_key"]),
       junk=st.binary(max_size=80))
def test_signed_vehicle_ignores_unsigned_and_forged_orders(signed_bridge, msgs, how, junk):
    b = signed_bridge
    before = (b.fs.armed, b.fs.mode, dict(b.fs.params), b.setpoints_received)
    for m in msgs:
        data = pack(m, key=None if how == "unsigned" else bytes(32))
        feed(b, data)
        feed(b, data[:-7] + junk)                         # a mangled signature block
    assert (b.fs.armed, b.fs.mode, dict(b.fs.params), b.setpoints_received) == before
    assert_sane(b)


def test_signed_vehicle_counts_refusals_by_kind(signed_bridge):
    """The counters the properties above fed: a replay, an unsigned order, a forged one."""
    b = signed_bridge
    arm = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    r0 = b.refused()
    good = pack(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.5, M.MAV_PARAM_TYPE_REAL32), key=KEY)
    assert feed(b, good) == 1 and b.fs.params["COM_OF_LOSS_T"] == 2.5
    assert feed(b, good) == 0                              # replayed
    feed(b, pack(arm))                                     # unsigned: DENIED
    feed(b, pack(arm, key=bytes(32)))                      # wrong key
    r1 = b.refused()
    assert {k: r1[k] - r0[k] for k in ("unsigned", "bad_signature", "replayed")} == \
        {"unsigned": 1, "bad_signature": 1, "replayed": 1}
    assert not b.fs.armed
    print("\nfuzzed signed vehicle refused:", json.dumps(r1), "bad input:", json.dumps(b.bad.as_dict()))


def test_lockstep_time_moves_only_for_the_stream_owner():
    b = make_bridge(signing=False)
    try:
        def sp(sysid: int, compid: int = 190) -> bytes:
            return pack(M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.3), sysid, compid)

        nan = float("nan")
        feed(b, pack(M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], nan, 0, 0, 0.3), 247, 1))
        assert b.trust.owner is None                      # an invalid setpoint claims nothing
        feed(b, sp(245))
        t1 = b.plant.t_s
        assert t1 > 0 and b.trust.owner.src == (245, 190)
        for src in ((246, 190), (245, 191), (1, 1)):      # another system, component, the vehicle's own id
            feed(b, sp(*src))
        assert b.plant.t_s == t1 and b.refused()["wrong_peer"] == 3
        feed(b, sp(245))
        assert b.plant.t_s > t1
    finally:
        b.close()


# --- a flood against a running sim-bridge --------------------------------------------------------

NORMAL_INPUT_HZ = 250.0     # an offboard controller's setpoint rate (offboard's default loop rate)
FLOOD_HZ = 10 * NORMAL_INPUT_HZ
FLOOD_S = 3.0


def flood_pool(n: int, seed: int = 1) -> list[bytes]:
    """Datagrams an attacker with no key and another system id could send: junk, random frames,
    NaN setpoints, and well-formed orders (disarm, land, thrust 0) that must be refused."""
    rng = random.Random(seed)
    mav = M.MAVLink(None, srcSystem=66, srcComponent=1)
    nan = float("nan")
    orders = [M.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0),
              M.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0),
              M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0),
              M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], nan, nan, nan, nan),
              M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 99.0, M.MAV_PARAM_TYPE_REAL32)]
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            out.append(rng.randbytes(rng.randint(1, 300)))
        elif kind == 1:
            out.append(random_frame(rng))
        elif kind == 2:
            out.append(bytes(rng.choice(orders).pack(mav)))
        else:
            f = b"".join(random_frame(rng) for _ in range(3))
            out.append(f[:rng.randint(1, len(f))])
    return out


def vm_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


class Flooder(threading.Thread):
    def __init__(self, addr, pool: list[bytes], rate_hz: float, seconds: float):
        super().__init__(daemon=True, name="flooder")
        self.addr, self.pool, self.rate_hz, self.seconds = addr, pool, rate_hz, seconds
        self.sent = 0
        self.elapsed_s = 0.0

    def run(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.monotonic()
        end = t0 + self.seconds
        period = 1.0 / self.rate_hz
        nxt = t0
        try:
            while True:
                now = time.monotonic()
                if now >= end:
                    break
                if now < nxt:
                    time.sleep(min(nxt - now, 0.002))
                    continue
                # Bursts of 10 keep the rate without a sleep per datagram.
                for _ in range(10):
                    try:
                        s.sendto(self.pool[self.sent % len(self.pool)], self.addr)
                    except OSError:
                        pass
                    self.sent += 1
                nxt += 10 * period
        finally:
            self.elapsed_s = time.monotonic() - t0
            s.close()


def test_flood_at_ten_times_the_normal_rate(start_sim):
    sim = start_sim("[sim]\nestimator_settle = 0.3\n", args=["--speed", "2", "--peer-sysid", "245"])
    c = sim.client
    hold = lambda: c.position_setpoint(0.0, 0.0, -3.0)  # noqa: E731
    stream(c, hold, 0.3)
    assert c.set_mode(6) == 0 and c.arm() == 0
    at_hold = lambda m: math.dist((m.x, m.y, m.z), (0.0, 0.0, -3.0)) < 0.2 and abs(m.vz) < 0.2  # noqa: E731
    assert stream_until(c, hold, "LOCAL_POSITION_NED", at_hold, 10.0) is not None
    rss0 = vm_rss_kb(sim.proc.pid)
    texts0 = len(c.statustexts)
    t0 = time.monotonic()
    flooder = Flooder(c.peer, flood_pool(4000), FLOOD_HZ, FLOOD_S)
    flooder.start()
    worst_m = 0.0
    while flooder.is_alive():
        for m in c.pump(1.0 / 50):
            if m.get_type() == "LOCAL_POSITION_NED":
                worst_m = max(worst_m, math.dist((m.x, m.y, m.z), (0.0, 0.0, -3.0)))
        hold()
    flooder.join()
    warnings = [t for t in c.statustexts[texts0:] if t.startswith(("Bad input", "Refused"))]
    assert 1 <= len(warnings) <= math.ceil(time.monotonic() - t0) + 1    # at most one a second
    # Still answering, still holding in OFFBOARD, nothing obeyed from the flood.
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    lp = stream_until(c, hold, "LOCAL_POSITION_NED", lambda m: True)
    assert math.dist((lp.x, lp.y, lp.z), (0.0, 0.0, -3.0)) < 0.3
    st = None
    end = time.monotonic() + 5.0
    while st is None and time.monotonic() < end:
        stream(c, hold, 0.05)
        st = next((s for s in sim.status[::-1] if s["refused"]["wrong_peer"] > 0
                   and s["bad_input"]["total"] > 0), None)
    assert st is not None and st["mode"] == "OFFBOARD" and st["armed"] and not st["failsafe"]
    rss1 = vm_rss_kb(sim.proc.pid)
    rate = flooder.sent / flooder.elapsed_s
    print(f"\nflood: {flooder.sent} datagrams in {flooder.elapsed_s:.2f} s = {rate:.0f}/s "
          f"(target {FLOOD_HZ:.0f}/s); worst distance from hold {worst_m:.3f} m; "
          f"VmRSS {rss0} kB -> {rss1} kB; refused {json.dumps(st['refused'])}; bad {json.dumps(st['bad_input'])}")
    assert flooder.sent > 0
    assert worst_m < 0.5
    assert rss1 - rss0 < 4096, (rss0, rss1)
    stream(c, hold, 0.1)
    assert c.command(M.MAV_CMD_NAV_LAND) == 0


def test_message_interval_fields_out_of_their_wire_range(open_bridge):
    """Found by the typed-fields property: GET_MESSAGE_INTERVAL for an id beyond uint16, or after
    a SET_MESSAGE_INTERVAL beyond int32 microseconds, must be answered, not crash the receive path."""
    b = open_bridge
    for params in ((M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 3e38), (M.MAV_CMD_GET_MESSAGE_INTERVAL, 32, 0),
                   (M.MAV_CMD_GET_MESSAGE_INTERVAL, 1e9, 0), (M.MAV_CMD_GET_MESSAGE_INTERVAL, -5, 0)):
        cmd, p1, p2 = params
        assert feed(b, pack(M.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0))) == 1
    assert_sane(b)
