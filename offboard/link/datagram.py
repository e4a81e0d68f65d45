"""UDP is datagrams, not a byte stream: make pymavlink's UDP connection treat it so.

Two things pymavlink's ``mavudp`` does that a hostile sender can use, found by the fuzz tests
(tests/test_trust_offboard_fuzz.py):

* Its parser keeps one byte buffer across datagrams, so a datagram with a truncated frame (or
  just a header claiming 255 payload bytes) eats the frames of the *next* datagrams, the
  vehicle's real state among them: three bytes from anyone could blind the controller. Here a
  datagram is a parsing unit: what is left of one once the parser can take nothing more from it
  is a truncated frame, dropped and counted, before the next datagram is read.
* In server mode (``udpin``) it sends everything it writes to *every* address that ever sent it
  a datagram, so any sender on the network received our setpoints and commands, and a flood from
  many source ports made every send loop over a set that only grew. Here nobody is added by
  merely sending: the transport names the vehicle's address (:meth:`DatagramFramer.vehicle_seen`,
  called for each frame from the configured vehicle), and replies go there only. A vehicle that
  restarts on another source port is followed as soon as its frames arrive from there.

And one thing a flood needs: while the vehicle talks (a datagram from its address less than
:data:`VEHICLE_QUIET_S` ago), datagrams from any other address are dropped unparsed (counted,
``wrong_address``), at the cost of a ``recvfrom``, so a sender flooding the port cannot starve
the parser of the vehicle's frames. Before the vehicle is known, and once it has been quiet
that long, datagrams are parsed again, at most :data:`PARSE_RATE_HZ` a second from each source
address (a token bucket per address, the newest :data:`MAX_TRACKED_ADDRESSES` addresses), so a
vehicle that comes back from elsewhere is found even while one sender floods the port. What the
bucket drops before the vehicle is known is counted per address and settled once it is: the
vehicle's own (PX4 streams faster than that after a flight that asked for 250 Hz, before its
1 Hz HEARTBEAT names it) as ``vehicle_unparsed``, everyone else's as foreign (``wrong_address``).

Dropping in Python still costs a ``recvfrom`` per datagram, and a sender on the same machine
can outpace that: the socket buffer fills and the kernel drops the vehicle's datagrams with the
rest. So on Linux the socket is also *connected* to the vehicle's address while the vehicle
talks: the kernel then delivers nothing else to it, whatever the flood. After
:data:`VEHICLE_QUIET_S` of silence the association is dissolved (``connect`` with AF_UNSPEC) and
the socket hears everyone again.
"""
from __future__ import annotations

import ctypes
import errno
import socket
import sys
import time
from collections import OrderedDict
from typing import Callable

from pymavlink import mavutil

from .fastpath import frame_msg_id

UDP_MAX_PACKET_LEN = 65535
VEHICLE_QUIET_S = 1.0            # s without a datagram from the vehicle before others are parsed again
MAX_DROPS_PER_CALL = 256         # then return, so the receive thread can look at its stop flag
PARSE_RATE_HZ = 500.0            # datagrams a second parsed per unknown address (vehicle unknown or quiet)
PARSE_BURST = 50.0
# A vehicle that streams faster than PARSE_RATE_HZ before we know it (state at 1 kHz) must still
# be found: datagrams that start with a HEARTBEAT get a bucket of their own, so the stream's
# tokens cannot starve the vehicle's 1 Hz heartbeat, and a heartbeat flood is still bounded.
HEARTBEAT_PARSE_RATE_HZ = 20.0
MAX_TRACKED_ADDRESSES = 256
RCVBUF_BYTES = 1 << 21           # absorbs bursts (the kernel may cap it at net.core.rmem_max)
MSG_ID_HEARTBEAT = 0
_PARSER_IDLE_LENGTH = 8          # pymavlink's expected_length with an empty buffer (HEADER_LEN_V1 + 2)


class _SockaddrUnspec(ctypes.Structure):
    _fields_ = [("sa_family", ctypes.c_ushort), ("sa_data", ctypes.c_char * 14)]


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
    except OSError:
        return None


_LIBC = _libc()


def disconnect_udp(sock: socket.socket) -> bool:
    """Dissolve a connected UDP socket's association (POSIX: connect to AF_UNSPEC)."""
    if _LIBC is None:
        return False
    addr = _SockaddrUnspec(0)
    rc = _LIBC.connect(sock.fileno(), ctypes.byref(addr), ctypes.sizeof(addr))
    return rc == 0 or ctypes.get_errno() == errno.EAFNOSUPPORT   # Linux may say EAFNOSUPPORT and still do it


class DatagramFramer:
    """Wraps ``conn.recv`` of a pymavlink ``mavudp`` connection (see the module docstring)."""

    def __init__(self, conn, on_truncated: Callable[[int], None], on_foreign: Callable[[], None] | None = None,
                 counters=None):
        self.conn = conn
        self.counters = counters      # LinkCounters: udp_filter_connects, udp_filter_releases
        self.on_truncated = on_truncated
        self.on_foreign = on_foreign
        self._vehicle_t = -float("inf")
        self.foreign = 0
        self._buckets: OrderedDict[tuple, list[float]] = OrderedDict()
        self._hb_buckets: OrderedDict[tuple, list[float]] = OrderedDict()
        self._pending: OrderedDict[tuple, int] = OrderedDict()   # dropped before the vehicle was known
        self.connected_to: tuple[str, int] | None = None   # kernel-filtered to this address
        self.connects = 0
        self._bound = conn.port.getsockname()
        try:
            conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        except OSError:
            pass
        self.addr: tuple[str, int] | None = None      # where the datagram being parsed came from
        self.vehicle_addr: tuple[str, int] | None = None
        self._mark = None
        self.truncated = 0
        conn.recv = self.recv

    @staticmethod
    def applies_to(conn) -> bool:
        return isinstance(conn, mavutil.mavudp)

    def recv(self, n=None):
        mav = self.conn.mav
        left = mav.buf_len()
        if left:
            mark = (mav.total_packets_received, mav.total_receive_errors, left)
            if mark != self._mark:
                # Let the parser take the complete frames still in this datagram first.
                self._mark = mark
                return b""
            # Nothing more came out of it: the rest is a truncated frame.
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = _PARSER_IDLE_LENGTH
            mav.have_prefix_error = False
            self.truncated += 1
            self.on_truncated(left)
        self._mark = None
        conn = self.conn
        if self.connected_to is not None and time.monotonic() - self._vehicle_t > VEHICLE_QUIET_S:
            # The vehicle went quiet: hear everyone again, it may come back from another address.
            if disconnect_udp(conn.port):
                self.connected_to = None
                if self.counters is not None:
                    self.counters.udp_filter_releases += 1
                if conn.port.getsockname()[1] == 0:     # an ephemeral bind is undone too: redo it
                    try:
                        conn.port.bind(self._bound)
                    except OSError:
                        pass
        for _ in range(MAX_DROPS_PER_CALL):
            try:
                data, addr = conn.port.recvfrom(UDP_MAX_PACKET_LEN)
            except socket.error as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    return b""
                raise
            now = time.monotonic()
            if addr == self.vehicle_addr:
                self._vehicle_t = now
                break
            if (self.vehicle_addr is None or now - self._vehicle_t > VEHICLE_QUIET_S) and (
                    self._admit(self._buckets, addr, now, PARSE_RATE_HZ)
                    or (frame_msg_id(data) == MSG_ID_HEARTBEAT and self._admit(self._hb_buckets, addr, now, HEARTBEAT_PARSE_RATE_HZ))):
                break
            if self.vehicle_addr is None:
                self._pending[addr] = self._pending.pop(addr, 0) + 1
                if len(self._pending) > MAX_TRACKED_ADDRESSES:
                    self._foreign(self._pending.popitem(last=False)[1])
            else:
                self._foreign(1)
        else:
            return b""
        self.addr = addr
        if not conn.udp_server and conn.broadcast:
            conn.last_address = addr
        return data

    @staticmethod
    def _admit(buckets: OrderedDict, addr, now: float, rate_hz: float) -> bool:
        """One more datagram from ``addr`` may be parsed (its token bucket is not empty)."""
        b = buckets.get(addr)
        if b is None:
            if len(buckets) >= MAX_TRACKED_ADDRESSES:
                buckets.popitem(last=False)
            b = buckets[addr] = [PARSE_BURST, now]
        b[0] = min(PARSE_BURST, b[0] + (now - b[1]) * rate_hz)
        b[1] = now
        if b[0] >= 1.0:
            b[0] -= 1.0
            return True
        return False

    def _foreign(self, n: int) -> None:
        self.foreign += n
        if self.on_foreign is not None:
            for _ in range(n):
                self.on_foreign()

    def settle_pending(self, vehicle_addr: tuple | None) -> None:
        """Datagrams dropped before the vehicle was known: ``vehicle_addr``'s were the vehicle's
        (``vehicle_unparsed``), the rest were foreign."""
        pending, self._pending = self._pending, OrderedDict()
        own = pending.pop(vehicle_addr, 0) if vehicle_addr is not None else 0
        if own and self.counters is not None:
            self.counters.vehicle_unparsed += own
        for n in pending.values():
            self._foreign(n)

    def vehicle_datagram(self) -> None:
        """A datagram was read from the socket while it is connected to the vehicle (what
        :meth:`recv` notes for one from the vehicle's address)."""
        self._vehicle_t = time.monotonic()
        self.addr = self.connected_to

    def vehicle_quiet(self) -> bool:
        """No datagram from the vehicle's address for :data:`VEHICLE_QUIET_S` (or none known)."""
        return time.monotonic() - self._vehicle_t > VEHICLE_QUIET_S

    def vehicle_seen(self) -> None:
        """The frame just parsed is from the vehicle: send to where it came from, and only there."""
        conn, addr = self.conn, self.addr
        if addr is None or addr == self.connected_to:
            return      # kernel-filtered to this address already: all below is done
        if self._pending:
            self.settle_pending(addr)
        if not conn.udp_server:          # udpout: we chose where to send; only remember who talks
            if addr != self.vehicle_addr:
                self.vehicle_addr, self._vehicle_t = addr, time.monotonic()
            return
        if addr != self.vehicle_addr or len(conn.clients) != 1:
            self.vehicle_addr = addr
            self._vehicle_t = time.monotonic()
            conn.clients = {addr}
            conn.clients_last_alive = {addr: time.time()}
        if self.connected_to != addr and _LIBC is not None:
            try:
                conn.port.connect(addr)
                self.connected_to = addr
                self.connects += 1
                if self.counters is not None:
                    self.counters.udp_filter_connects += 1
            except OSError:
                pass
