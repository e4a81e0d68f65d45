"""`offboard run --gcs URL`: an endpoint of our own for a ground station (a pymavlink connection
string, e.g. ``udpin:0.0.0.0:14551``), serving this component's parameters on it
(offboard.link.param_server) as (vehicle system, 191), with a HEARTBEAT so that the station sees
the component. Only PARAM_* requests are taken; nothing else a ground station sends here
reaches the vehicle or the loop.

With a signing key the endpoint signs what it sends; unsigned HEARTBEATs and parameter reads are
taken (a ground station may look), an unsigned PARAM_SET reaches the server to be refused with a
STATUSTEXT saying so, and every other unsigned or wrongly signed frame is dropped.
"""
from __future__ import annotations

import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from ..signing import enable_signing  # noqa: E402
from . import dialect  # noqa: E402
from .interface import LinkError  # noqa: E402
from .param_server import PARAM_TYPES  # noqa: E402
from .px4 import MAV_COMP_ID_ONBOARD_COMPUTER  # noqa: E402
from .receive import RECV_ERRORS  # noqa: E402

# Unsigned frames a signing endpoint still decodes (a PARAM_SET among them only to refuse it).
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
                         mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_PARAM_SET})
SIGNING_LINK_ID = 1         # ours to the vehicle is link 0
# Datagrams a second parsed from the ground station (a list, a few reads and sets need tens).
PARSE_RATE_HZ = 200.0
PARSE_BURST = 50.0


class GcsEndpoint:
    """One ground-station connection feeding ``server`` (a ParamServer)."""

    heartbeat = True

    def __init__(self, url: str, server, signing_key: bytes | None = None):
        self.url = url
        self.name = f"--gcs {url}"
        self.server = server
        self.signing = signing_key is not None
        try:
            self._conn = mavutil.mavlink_connection(url, source_system=1, source_component=MAV_COMP_ID_ONBOARD_COMPUTER,
                                                    dialect=dialect.NAME, autoreconnect=True)
        except Exception as e:  # pymavlink raises many kinds for a bad URL or a busy port
            raise LinkError(f"--gcs: cannot open {url!r}: {e}") from None
        self._conn.mav.robust_parsing = True
        if signing_key is not None:
            enable_signing(self._conn.mav, signing_key, SIGNING_LINK_ID, allow_unsigned=UNSIGNED_OK.__contains__)
        self._lock = threading.Lock()
        self.dropped = 0                # datagrams beyond PARSE_RATE_HZ, read and not parsed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-endpoint", daemon=True)
        server.add_channel(self)
        self._thread.start()

    def send(self, msg, system_id: int) -> None:
        with self._lock:
            mav = self._conn.mav
            mav.srcSystem = system_id
            self._conn.write(msg.pack(mav))
            mav.seq = (mav.seq + 1) % 256

    def _run(self) -> None:
        """Read and hand over requests. Over UDP at most PARSE_RATE_HZ datagrams a second are
        parsed (a token bucket, PARSE_BURST deep); the rest are read and dropped unparsed
        (``dropped``): parsing is the dear part in Python (tens of µs a frame, with the GIL the
        loop needs), so a flooding station costs the loop a recvfrom per datagram, no more."""
        conn = self._conn
        udp = isinstance(conn, mavutil.mavudp)
        tokens, t_last = PARSE_BURST, time.monotonic()
        while not self._stop.is_set():
            try:
                data = conn.recv()
            except RECV_ERRORS:
                data = None
            if not data:
                try:
                    conn.select(0.05)
                except (OSError, ValueError):
                    self._stop.wait(0.05)
                continue
            if udp:
                now = time.monotonic()
                tokens, t_last = min(PARSE_BURST, tokens + (now - t_last) * PARSE_RATE_HZ), now
                if tokens < 1.0:
                    self.dropped += 1
                    continue
                tokens -= 1.0
            try:
                msgs = conn.mav.parse_buffer(data) or []
            except RECV_ERRORS:
                continue
            for msg in msgs:
                if msg.get_type() in PARAM_TYPES:
                    self.server.request(msg, self)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if self.dropped:
            self.server.on_event("param", f"{self.name}: {self.dropped} datagrams beyond {PARSE_RATE_HZ:g} a second "
                                 "dropped unparsed")
        try:
            self._conn.close()
        except OSError:
            pass
