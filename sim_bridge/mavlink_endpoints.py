"""MAVLink 2 endpoints: connection strings, per-datagram decoding with bad-input counters,
and the message streams with their PX4 default rates.

Connection strings are pymavlink's: ``udpout:HOST:PORT`` sends there and hears the peer's
replies on its own source port, as PX4 SITL does; ``udpin:HOST:PORT`` (or ``udp:``) listens and
answers every client that spoke. These two are served by a small socket wrapper around
pymavlink's common dialect (importing ``mavutil`` drags numpy in and would delay the first
HEARTBEAT); any other pymavlink string (``tcp:``, ``tcpin:``, a serial device) goes through
``mavutil.mavlink_connection``. Datagrams are decoded one at a time with a fresh parser state,
so a truncated or corrupt datagram never swallows the next good one; whatever fails is counted
by kind and dropped.
"""
from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

DEFAULT_URLS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")

M = mavlink
# PX4's default rates (Hz) on the offboard/API link (REFERENCE.md).
API_RATES_HZ = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 8.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
# The ground-station link: 50 Hz attitude and position, the rest slow.
GCS_RATES_HZ = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
# Streams that run on the wall clock in every clock mode (a peer must see them even when the
# simulation is paused in lockstep); the others run on simulation time.
WALL_STREAMS = frozenset({
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_HOME_POSITION,
})
# The state a lockstep controller gets right after every step.
LOCKSTEP_STATE = (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                  M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ODOMETRY)

# pymavlink's BAD_DATA reason for a frame the signing check refused.
SIGNATURE_REFUSED = "Invalid signature"

BAD_KINDS = ("garbage", "bad_crc", "truncated", "unknown_id", "malformed", "bad_setpoint", "wrong_target")


@dataclass
class BadInputCounters:
    """Dropped inputs by kind (see BAD_KINDS)."""

    counts: dict[str, int] = field(default_factory=lambda: {k: 0 for k in BAD_KINDS})

    def add(self, kind: str, n: int = 1) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + n

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        d = dict(self.counts)
        d["total"] = self.total
        return d


def classify_bad_data(reason: str) -> str:
    r = reason.lower()
    if "crc" in r:
        return "bad_crc"
    if "prefix" in r:
        return "garbage"
    return "malformed"


class UdpLink:
    """The UDP side of a pymavlink ``udpout:`` / ``udpin:`` / ``udp:`` connection string."""

    stream = False  # one datagram holds whole messages

    def __init__(self, url: str):
        scheme, _, rest = url.partition(":")
        host, _, port_s = rest.rpartition(":")
        if scheme not in ("udpout", "udpin", "udp") or not host or not port_s.isdigit():
            raise ValueError(f"not a UDP connection string: {url!r} (use udpout:HOST:PORT or udpin:HOST:PORT)")
        port = int(port_s)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp_server = scheme != "udpout"
        self.clients: set = set()
        if self.udp_server:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.destination = None
        else:
            self.destination = (socket.gethostbyname(host), port)
        self.sock.setblocking(False)

    def write(self, buf: bytes) -> None:
        targets = self.clients if self.udp_server else (self.destination,)
        for addr in targets:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                # Nobody listening (ECONNREFUSED) or a full buffer: UDP drops, so do we.
                pass

    def recv(self) -> bytes | None:
        try:
            data, addr = self.sock.recvfrom(65535)
        except OSError:
            # EAGAIN, or ECONNREFUSED left over from an earlier send to a closed port.
            return None
        if self.udp_server:
            self.clients.add(addr)
        return data

    def close(self) -> None:
        self.sock.close()


class _MavutilLink:
    """Any other pymavlink connection string, through mavutil (imported only then)."""

    stream = True  # TCP / serial: a message may span reads

    def __init__(self, url: str):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, dialect="common", autoreconnect=False)
        self.sock = self.conn.port

    def write(self, buf: bytes) -> None:
        try:
            self.conn.write(buf)
        except OSError:
            pass

    def recv(self) -> bytes | None:
        try:
            data = self.conn.recv()
        except OSError:
            return None
        return bytes(data) if data else None

    def close(self) -> None:
        self.conn.close()


class Endpoint:
    """One MAVLink link plus its stream schedule."""

    def __init__(self, url: str, sysid: int, compid: int, rates_hz: dict[int, float]):
        self.url = url
        self.link = UdpLink(url) if url.split(":", 1)[0] in ("udpout", "udpin", "udp") else _MavutilLink(url)
        self.mav = mavlink.MAVLink(self.link, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.default_rates_hz = dict(rates_hz)
        # msg id -> interval s (None: off)
        self.intervals_s: dict[int, float | None] = {k: 1.0 / v for k, v in rates_hz.items()}
        self.next_due: dict[int, float] = {}
        self.rx_datagrams = 0
        self.tx_messages = 0
        self.signing = None  # SigningCounters once enable_signing() ran

    def enable_signing(self, key: bytes, link_id: int, allow_unsigned) -> None:
        """Sign all this endpoint sends; refuse unsigned frames except the ids ``allow_unsigned``
        passes, wrongly signed and replayed ones (counted by kind in ``self.signing``)."""
        from offboard.signing import enable_signing

        self.signing = enable_signing(self.mav, key, link_id=link_id, allow_unsigned=allow_unsigned)

    @property
    def sock(self):
        return self.link.sock

    def send(self, msg) -> None:
        self.mav.send(msg)
        self.tx_messages += 1

    def recv_datagram(self) -> bytes | None:
        """One pending datagram (or stream chunk) or None."""
        data = self.link.recv()
        if data is not None:
            self.rx_datagrams += 1
        return data

    def decode(self, data: bytes, bad: BadInputCounters) -> list:
        """All good messages in one datagram; everything else counted in ``bad``."""
        mav = self.mav
        datagram = not self.link.stream
        if datagram:
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            mav.have_prefix_error = False
        out = []
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises assorted errors on junk
            bad.add("malformed")
            msgs = []
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                reason = getattr(m, "reason", "")
                if reason != SIGNATURE_REFUSED:  # already counted by kind in self.signing
                    bad.add(classify_bad_data(reason))
            elif t.startswith("UNKNOWN"):
                bad.add("unknown_id")
            else:
                out.append(m)
        if datagram:
            if mav.buf_len() > 0:
                bad.add("truncated")
            mav.buf = bytearray()
            mav.buf_index = 0
        return out

    def set_interval(self, msg_id: int, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 the interval in us."""
        if interval_us < 0:
            self.intervals_s[msg_id] = None
        elif interval_us == 0:
            hz = self.default_rates_hz.get(msg_id)
            self.intervals_s[msg_id] = 1.0 / hz if hz else None
        else:
            self.intervals_s[msg_id] = max(interval_us * 1e-6, 1e-3)
        self.next_due.pop(msg_id, None)

    def due(self, msg_id: int, now_s: float) -> bool:
        """True when the stream msg_id should send now (on the clock ``now_s`` belongs to)."""
        iv = self.intervals_s.get(msg_id)
        if iv is None:
            return False
        nd = self.next_due.get(msg_id)
        if nd is None:
            self.next_due[msg_id] = now_s + iv
            return True
        if now_s >= nd:
            nd += iv
            # Fell behind by more than an interval: restart from now rather than burst.
            self.next_due[msg_id] = nd if nd > now_s else now_s + iv
            return True
        return False

    def close(self) -> None:
        try:
            self.link.close()
        except OSError:
            pass


def open_endpoints(urls, sysid: int, compid: int) -> list[Endpoint]:
    """Endpoints for the URLs; the default pair gets the API and GCS stream profiles."""
    out = []
    for url in urls:
        gcs = url.endswith(":14550")
        out.append(Endpoint(url, sysid, compid, GCS_RATES_HZ if gcs else API_RATES_HZ))
    return out


def heartbeat_msg(base_mode: int, custom_mode: int, system_status: int, autopilot: int = mavlink.MAV_AUTOPILOT_PX4):
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, autopilot, base_mode, custom_mode, system_status, 3)


# PX4 custom mode of AUTO.LOITER, the mode it boots in.
BOOT_BASE_MODE = 1 | 4 | 8 | 16
BOOT_CUSTOM_MODE = (4 << 16) | (3 << 24)
