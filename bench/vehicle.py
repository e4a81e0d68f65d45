"""A bench vehicle: the simulator side of the latency benchmarks, instrumented.

It stands in for PX4 / sim-bridge with nothing but what the loop needs, so that every contender
meets the same vehicle: HEARTBEAT (type 2, autopilot 12) at 1 Hz and at once after a change,
COMMAND_LONG answered with COMMAND_ACK accepted (arm, mode, stream rates), and at ``rate_hz`` one
ATTITUDE_QUATERNION and one LOCAL_POSITION_NED whose time_boot_ms is unique per state. It is one
thread around ``select``, so no GIL hand-off sits between a datagram and its timestamp.

Timestamps are ``time.perf_counter_ns()`` in this process: a state is *sent* when the sendto of
its LOCAL_POSITION_NED (the message that completes the state) returns (on loopback the datagram
is then in the contender's socket); a setpoint is *received* when the kernel queued it at the
vehicle's socket (``SO_TIMESTAMPNS``, on Linux; elsewhere when its recvmsg returns). The kernel
stamp leaves out the bench vehicle's own wake-up from ``select``, 60-100 µs on a VM and paid only
when the answer comes after the vehicle fell asleep: that would be the vehicle's latency, not the
contender's. The recvmsg return time is kept too (``sp_user_t_ns``; their difference is the
``vehicle_wake_us`` of the results). The vehicle sits still at home, level, with a tiny
deterministic wobble so that no contender can cache its way through.
"""
from __future__ import annotations

import bisect
import math
import os
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

SETPOINT_IDS = {82: "<I", 84: "<I", 139: "<Q"}      # message id -> its first field (the timestamp)
# The state's tag: LOCAL_POSITION_NED down = -TAG_STEP_M * (time_boot_ms % TAG_MODULUS), so an
# echo that computes its thrust from the altitude (thrust = TAG_HOVER + TAG_GAIN * down, as
# bench/mavsdk_echo.py does) tells which state its setpoint answers even when the stack stamps
# the setpoint with its own clock.
TAG_STEP_M, TAG_MODULUS = 1e-5, 1024
TAG_HOVER, TAG_GAIN = 0.5, 10.0
THRUST_OFFSET = 32                                   # SET_ATTITUDE_TARGET payload: float thrust
# Linux: SO_TIMESTAMPNS (the kernel's receive time as a struct timespec, CLOCK_REALTIME).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35) if sys.platform.startswith("linux") else None
ANC_BUFSIZE = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 0
MAIN_OFFBOARD = 6
HOVER_MODE = (4 << 16) | (3 << 24)                   # AUTO.LOITER, as PX4 boots


@dataclass
class Record:
    """What the vehicle saw: states sent and setpoints received, on its own clock (ns)."""

    rate_hz: float
    state_ms: list[int] = field(default_factory=list)
    state_t_ns: list[int] = field(default_factory=list)
    sp_t_ns: list[int] = field(default_factory=list)        # kernel receive time (see module doc)
    sp_user_t_ns: list[int] = field(default_factory=list)   # when recvmsg returned it to the vehicle
    time_source: str = "recvmsg"                            # or "kernel" (SO_TIMESTAMPNS)
    sp_stamp_ms: list[int] = field(default_factory=list)
    sp_engaged: list[bool] = field(default_factory=list)   # armed in OFFBOARD when it came
    sp_tag: list[int] = field(default_factory=list)        # state tag read from the thrust (-1: none)
    engaged_t_ns: int | None = None                        # first time armed in OFFBOARD
    first_sp_t_ns: int | None = None
    late_ticks: int = 0                                    # state ticks the vehicle itself missed
    commands: dict[int, int] = field(default_factory=dict)


def realtime_offset_ns() -> int:
    """CLOCK_REALTIME minus perf_counter (ns), to put kernel stamps on this process's clock: of a
    few reads of realtime between two perf_counter reads, the one with the tightest bracket."""
    best = None
    for _ in range(9):
        a = time.perf_counter_ns()
        r = time.time_ns()
        b = time.perf_counter_ns()
        if best is None or b - a < best[0]:
            best = (b - a, r - (a + b) // 2)
    return best[1]


def frames(data: bytes):
    """(msg_id, payload, frame_bytes) of each MAVLink 1/2 frame in a datagram; garbage ends it."""
    i, n = 0, len(data)
    while i < n:
        stx = data[i]
        if stx == 0xFD and i + 10 <= n:
            ln, incompat = data[i + 1], data[i + 2]
            end = i + 12 + ln + (13 if incompat & 1 else 0)
            msg_id = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            yield msg_id, data[i + 10:i + 10 + ln], data[i:end]
            i = end
        elif stx == 0xFE and i + 6 <= n:
            ln = data[i + 1]
            end = i + 8 + ln
            yield data[i + 5], data[i + 6:i + 6 + ln], data[i:end]
            i = end
        else:
            return


def setpoint_stamp_ms(msg_id: int, payload: bytes) -> int:
    """The timestamp a setpoint carries, in ms (SET_ACTUATOR_CONTROL_TARGET's is in µs)."""
    fmt = SETPOINT_IDS[msg_id]
    size = struct.calcsize(fmt)
    (v,) = struct.unpack_from(fmt, payload.ljust(size, b"\0"))
    return v // 1000 if msg_id == 139 else v


def thrust_tag(payload: bytes) -> int:
    """The state tag an altitude echo put in SET_ATTITUDE_TARGET's thrust (see TAG_*)."""
    (thrust,) = struct.unpack_from("<f", payload.ljust(THRUST_OFFSET + 4, b"\0"), THRUST_OFFSET)
    down = (thrust - TAG_HOVER) / TAG_GAIN
    return int(round(-down / TAG_STEP_M)) % TAG_MODULUS


class BenchVehicle:
    """Streams the state to ``127.0.0.1:peer_port`` at ``rate_hz`` and records what comes back."""

    def __init__(self, peer_port: int, rate_hz: float, sysid: int = 1, compid: int = 1,
                 stream_after_peer: bool = False):
        self.peer = ("127.0.0.1", peer_port)
        self.period_ns = int(round(1e9 / rate_hz))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.kernel_stamps = False
        if SO_TIMESTAMPNS is not None and ANC_BUFSIZE:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass
        self._realtime_offset_ns = realtime_offset_ns()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.armed = False
        self.custom_mode = HOVER_MODE
        self.rec = Record(rate_hz, time_source="kernel" if self.kernel_stamps else "recvmsg")
        self._boot_ns = time.perf_counter_ns()
        self._last_ms = -1
        self._hb_due_ns = 0
        # A companion that rate-limits senders it does not know yet (offboard's datagram
        # framer) hears our HEARTBEAT first; the state streams once it talks back.
        self.stream_after_peer = stream_after_peer
        self.peer_heard = False

    @property
    def engaged(self) -> bool:
        return self.armed and ((self.custom_mode >> 16) & 0xFF) == MAIN_OFFBOARD

    def _send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.peer)
        except OSError:      # nobody listens yet (ECONNREFUSED on loopback): keep going
            pass

    def _heartbeat(self) -> None:
        base = 1 | (128 if self.armed else 0)
        self._send(mavlink.MAVLink_heartbeat_message(2, 12, base, self.custom_mode,
                                                     4 if self.armed else 3, 3))

    def _send_state(self, now_ns: int) -> None:
        ms = max(self._last_ms + 1, (now_ns - self._boot_ns) // 1_000_000)
        self._last_ms = ms
        w = 1e-3 * math.sin(ms * 1e-3)
        att = mavlink.MAVLink_attitude_quaternion_message(ms, 1.0, 0.0, 0.0, 0.0, w, -w, 0.0)
        down = -TAG_STEP_M * (ms % TAG_MODULUS)
        lpn = mavlink.MAVLink_local_position_ned_message(ms, w, -w, down, 0.0, 0.0, w)
        a, b = att.pack(self.mav), lpn.pack(self.mav)
        sock, peer = self.sock, self.peer
        try:
            sock.sendto(a, peer)
            sock.sendto(b, peer)
        except OSError:
            return
        self.rec.state_t_ns.append(time.perf_counter_ns())
        self.rec.state_ms.append(ms)

    def _command(self, msg) -> None:
        cmd = int(msg.command)
        self.rec.commands[cmd] = self.rec.commands.get(cmd, 0) + 1
        changed = False
        if cmd == 400:
            self.armed, changed = msg.param1 > 0.5, True
        elif cmd == 176:
            self.custom_mode, changed = (int(msg.param2) << 16) | (int(msg.param3) << 24), True
        self._send(mavlink.MAVLink_command_ack_message(cmd, 0, 0, 0, msg.get_srcSystem(),
                                                       msg.get_srcComponent()))
        if changed:
            self._heartbeat()
            if self.engaged and self.rec.engaged_t_ns is None:
                self.rec.engaged_t_ns = time.perf_counter_ns()

    def _recv(self) -> tuple[bytes, int, int]:
        """One datagram, its kernel receive time and the time recvmsg returned (perf_counter ns)."""
        if not self.kernel_stamps:
            data = self.sock.recv(4096)
            t = time.perf_counter_ns()
            return data, t, t
        data, anc, _flags, _addr = self.sock.recvmsg(4096, ANC_BUFSIZE)
        t_user = time.perf_counter_ns()
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
                sec, nsec = struct.unpack_from("qq", raw)
                return data, sec * 1_000_000_000 + nsec - self._realtime_offset_ns, t_user
        return data, t_user, t_user

    def _datagram(self, data: bytes, t_ns: int, t_user_ns: int) -> None:
        rec = self.rec
        self.peer_heard = True
        for msg_id, payload, frame in frames(data):
            if msg_id in SETPOINT_IDS:
                rec.sp_t_ns.append(t_ns)
                rec.sp_user_t_ns.append(t_user_ns)
                rec.sp_stamp_ms.append(setpoint_stamp_ms(msg_id, payload))
                rec.sp_engaged.append(self.engaged)
                rec.sp_tag.append(thrust_tag(payload) if msg_id == 82 else -1)
                if rec.first_sp_t_ns is None:
                    rec.first_sp_t_ns = t_ns
            elif msg_id == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
                try:
                    msgs = self.mav.parse_buffer(frame) or []
                except mavlink.MAVError:
                    continue
                for m in msgs:
                    if m.get_type() == "COMMAND_LONG":
                        self._command(m)

    def run(self, until) -> None:
        """Serve until ``until(record, now_ns)`` is true (checked every tick)."""
        sock, period = self.sock, self.period_ns
        next_ns = time.perf_counter_ns()
        while True:
            now = time.perf_counter_ns()
            if now >= self._hb_due_ns:
                self._heartbeat()
                self._hb_due_ns = now + 1_000_000_000
            wait_ns = next_ns - now
            if wait_ns > 0:
                r, _, _ = select.select((sock,), (), (), wait_ns * 1e-9)
                if r:
                    while True:
                        try:
                            data, t_ns, t_user_ns = self._recv()
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:      # ICMP port unreachable surfaced on recv
                            break
                        self._datagram(data, t_ns, t_user_ns)
                    continue
            now = time.perf_counter_ns()
            if now >= next_ns:
                if self.peer_heard or not self.stream_after_peer:
                    self._send_state(now)
                next_ns += period
                if now - next_ns > period:
                    skipped = (now - next_ns) // period
                    self.rec.late_ticks += int(skipped)
                    next_ns += skipped * period
                if until(self.rec, now):
                    return

    def close(self) -> None:
        self.sock.close()


# --- matching setpoints to states --------------------------------------------------------------

def match_by_stamp(rec: Record, t_from_ns: int, engaged_only: bool = True) -> tuple[list[float], int]:
    """Latencies (µs) of setpoints whose time_boot_ms echoes a state's (the first setpoint per
    state counts), for states sent from ``t_from_ns`` on (and, with ``engaged_only``, setpoints
    that came while armed in OFFBOARD, i.e. computed by the controller); and how many setpoints matched none."""
    sent = dict(zip(rec.state_ms, rec.state_t_ns))
    seen: set[int] = set()
    out, unmatched = [], 0
    for t, ms, eng in zip(rec.sp_t_ns, rec.sp_stamp_ms, rec.sp_engaged):
        t0 = sent.get(ms)
        if t0 is None or t < t0:
            unmatched += 1
            continue
        if t0 < t_from_ns or (engaged_only and not eng) or ms in seen:
            continue
        seen.add(ms)
        out.append((t - t0) / 1e3)
    return out, unmatched


def match_latest_before(rec: Record, t_from_ns: int, engaged_only: bool = True) -> tuple[list[float], int]:
    """Latencies (µs) matching each setpoint to the latest state sent before it, the first
    setpoint after each state only (for stacks that stamp setpoints with their own clock); and
    how many setpoints came with no new state since the previous one (re-sends)."""
    out, extra = [], 0
    times = rec.state_t_ns
    last_idx = -1
    for t, eng in zip(rec.sp_t_ns, rec.sp_engaged):
        i = bisect.bisect_right(times, t) - 1
        if i < 0:
            continue
        if i == last_idx:
            extra += 1
            continue
        last_idx = i
        if times[i] < t_from_ns or (engaged_only and not eng):
            continue
        out.append((t - times[i]) / 1e3)
    return out, extra


def match_by_tag(rec: Record, t_from_ns: int, engaged_only: bool = True) -> tuple[list[float], int]:
    """Latencies (µs) matching each setpoint to the latest state sent before it that carries the
    tag its thrust encodes (the first setpoint per state counts); and how many matched none."""
    out, unmatched = [], 0
    times, stamps = rec.state_t_ns, rec.state_ms
    seen: set[int] = set()
    for t, tag, eng in zip(rec.sp_t_ns, rec.sp_tag, rec.sp_engaged):
        i = bisect.bisect_right(times, t) - 1
        lo = max(-1, i - TAG_MODULUS)
        while i > lo and stamps[i] % TAG_MODULUS != tag:
            i -= 1
        if i <= lo or tag < 0:
            unmatched += 1
            continue
        if times[i] < t_from_ns or (engaged_only and not eng) or i in seen:
            continue
        seen.add(i)
        out.append((t - times[i]) / 1e3)
    return out, unmatched


def states_in_window(rec: Record, t_from_ns: int) -> int:
    return len(rec.state_t_ns) - bisect.bisect_left(rec.state_t_ns, t_from_ns)
