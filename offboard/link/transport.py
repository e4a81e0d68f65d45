"""The byte pipe both backends share: a pymavlink connection opened and closed, logged sends.

It owns the socket (or serial port) so that every frame in and out reaches the flight log, and
puts together the parts that each do one job: the receive path (:mod:`offboard.link.receive`),
who the vehicle is and what it says (:mod:`offboard.link.vehicle`), our HEARTBEAT
(:mod:`offboard.link.heartbeat`) and the tlog hand-off (:mod:`offboard.link.tlog`).
"""
from __future__ import annotations

import os
import threading
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")   # our frames are MAVLink 2 from the first byte

from pymavlink import mavutil  # noqa: E402

from ..connection import normalize_url  # noqa: E402
from ..signing import enable_signing  # noqa: E402
from . import dialect  # noqa: E402
from .counters import LinkCounters  # noqa: E402
from .datagram import DatagramFramer  # noqa: E402
from .heartbeat import HeartbeatSender  # noqa: E402
from .interface import FrameSink, LinkError, NoHeartbeatError, VehicleStatus  # noqa: E402
from .px4 import MAV_COMP_ID_ONBOARD_COMPUTER  # noqa: E402
from .receive import Receiver  # noqa: E402
from .tlog import FrameLog  # noqa: E402
from .trust import PeerAdmission, RefusalReporter  # noqa: E402
from .vehicle import VehicleTracker  # noqa: E402


class Transport:
    """A MAVLink connection with a receive thread calling ``handler(msg)`` for each good frame."""

    def __init__(self, url: str, on_frame: FrameSink | None = None, source_system: int = 1,
                 source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 target_system: int | None = None, target_component: int | None = None,
                 baud: int = 57600, signing_key: bytes | None = None, signing_link_id: int = 0,
                 on_notice: Callable[[str], None] | None = None,
                 vehicle_address: tuple[str, int] | None = None):
        self.url = normalize_url(url)
        # The vehicle's UDP (host, port) when the user named it: no other address is taken.
        self.vehicle_address = tuple(vehicle_address) if vehicle_address is not None else None
        self.source_system = source_system
        self.source_component = source_component
        self.baud = baud
        self.counters = LinkCounters()
        self.log = FrameLog(on_frame)
        self.vehicle = VehicleTracker(self.counters, target_system, target_component)
        # Signing and peer filtering (offboard.link.trust): refusals counted, reported <= 1/s.
        self.refusals = RefusalReporter(self.counters, on_notice)
        self.receiver = Receiver(self.counters, self.vehicle, self.log, self.refusals)
        self.heartbeat = HeartbeatSender(self.send, self.counters)
        # The receiving side as the backends and the loop use it.
        self.handlers = self.receiver.handlers              # called with each good frame from the vehicle
        self.event_handlers = self.vehicle.event_handlers   # called with each EVENT from the vehicle
        self.from_vehicle = self.vehicle.from_vehicle
        self.status = self.vehicle.status
        self.about = self.vehicle.about
        self.wait_about = self.vehicle.wait_about
        self.set_last_text = self.vehicle.set_last_text
        self.set_fast_handlers = self.receiver.set_fast_handlers
        # The loop's wait_fresh calls these every step: bound straight to the receiver's.
        self.pump = self.receiver.pump
        self.poll = self.receiver.poll
        self._conn = None
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._signing_key = signing_key
        self._signing_link_id = signing_link_id
        self._framer: DatagramFramer | None = None
        self._signed = False             # signing is on (fixed at open)
        self._on_notice = on_notice

    # --- who the vehicle is (offboard.link.vehicle) --------------------------------------------

    @property
    def target_system(self) -> int | None:
        return self.vehicle.target_system

    @property
    def target_component(self) -> int | None:
        return self.vehicle.target_component

    @property
    def admission(self) -> PeerAdmission | None:
        return self.vehicle.admission

    @property
    def can_pump(self) -> bool:
        return self.receiver.can_pump

    def fileno(self) -> int | None:
        """The socket a caller that pumps (:attr:`can_pump`) may wait on with its others
        (offboard.swarm selects over every vehicle's); None when it may not."""
        return self._conn.port.fileno() if self._conn is not None and self.can_pump else None

    # --- lifecycle -------------------------------------------------------------------------

    def open(self) -> None:
        try:
            self._conn = mavutil.mavlink_connection(
                self.url, baud=self.baud, source_system=self.source_system,
                source_component=self.source_component, dialect=dialect.NAME, autoreconnect=True)
        except Exception as e:  # pymavlink raises many kinds for a bad URL or a busy port
            raise LinkError(f"cannot open {self.url!r}: {e}. Use a pymavlink connection string "
                            "such as udpin:0.0.0.0:14540, udpout:127.0.0.1:14580, "
                            "tcp:127.0.0.1:5760 or /dev/ttyUSB0 with --baud") from None
        self._conn.mav.robust_parsing = True
        if self._signing_key is not None:
            # The controller takes no unsigned frame at all: a vehicle's state must be signed.
            self.counters.signing = enable_signing(self._conn.mav, self._signing_key,
                                                   self._signing_link_id, allow_unsigned=lambda _id: False)
            self._signing_key = None     # kept by pymavlink's signing state only
            self._signed = True
        rx = self.receiver
        if DatagramFramer.applies_to(self._conn):
            self._framer = DatagramFramer(self._conn, rx.on_truncated, rx.on_foreign, self.counters)
            if not self._signed or self.vehicle_address is not None:
                self.vehicle.admission = PeerAdmission(self._on_notice, self.vehicle.target_system,
                                                       vehicle_address=self.vehicle_address)
        elif self.vehicle_address is not None:
            self._conn.close()
            raise LinkError(f"a vehicle address ({self.vehicle_address[0]}:{self.vehicle_address[1]}) "
                            f"names a UDP sender, and {self.url!r} is not a UDP connection")
        rx.attach(self._conn, self._framer, self._signed)
        for target, name in ((rx.run, "mavlink-rx"), (self.heartbeat.run, "mavlink-hb")):
            t = threading.Thread(target=target, args=(self._stop,), name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        if self.log.on_frame is not None:
            self.log.flush()
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass

    @property
    def mav(self):
        return self._conn.mav

    # --- sending -------------------------------------------------------------------------

    def send(self, msg) -> None:
        """Pack and send one message (thread-safe), log it, count it."""
        if self._conn is None:
            raise LinkError("link not open")
        with self._send_lock:
            buf = msg.pack(self._conn.mav)
            self._conn.mav.seq = (self._conn.mav.seq + 1) % 256
            self._write(buf)
        self._count_tx(msg.get_type(), buf)

    def send_as(self, msg, system_id: int) -> None:
        """:meth:`send` with ``system_id`` as the frame's source system: the parameter server
        answers as a component of the vehicle's system (offboard.link.param_server)."""
        if self._conn is None:
            raise LinkError("link not open")
        with self._send_lock:
            mav = self._conn.mav
            own = mav.srcSystem
            mav.srcSystem = system_id
            try:
                buf = msg.pack(mav)
            finally:
                mav.srcSystem = own
            mav.seq = (mav.seq + 1) % 256
            self._write(buf)
        self._count_tx(msg.get_type(), buf)

    @property
    def signing(self) -> bool:
        return self._signed

    def send_built(self, build: Callable[..., tuple[str, bytes]], *args) -> None:
        """Send the unsigned frame ``build(*args, seq, source_system, source_component)`` returns
        as (message name, bytes), with the next sequence number; log it, count it. The loop's
        lean path (no pymavlink message object); a signed link must use :meth:`send`."""
        if self._conn is None:
            raise LinkError("link not open")
        with self._send_lock:
            mav = self._conn.mav
            msg_type, buf = build(*args, mav.seq, mav.srcSystem, mav.srcComponent)
            mav.seq = (mav.seq + 1) % 256
            self._write(buf)
        self._count_tx(msg_type, buf)

    def _write(self, buf: bytes) -> None:
        framer = self._framer
        if framer is not None and framer.connected_to is not None:
            # Kernel-filtered to the vehicle: one send, without pymavlink's loop over clients.
            try:
                self._conn.port.send(buf)
            except OSError:      # as pymavlink's write: a lost datagram, not a dead link
                pass
        else:
            self._conn.write(buf)

    def write_raw(self, buf: bytes, msg_type: str = "RAW") -> None:
        """Send bytes another MAVLink stack packed (MAVSDK), logging them like our own."""
        if self._conn is None or self._stop.is_set():
            return
        with self._send_lock:
            self._write(buf)
        self._count_tx(msg_type, buf)

    def _count_tx(self, msg_type: str, buf: bytes) -> None:
        """Count a frame sent (and its type) and hand it to the log."""
        self.counters.tx_messages += 1
        key = f"tx.{msg_type}"
        self.counters.by_type[key] = self.counters.by_type.get(key, 0) + 1
        self.log.frame(buf)

    def wait_heartbeat(self, timeout_s: float) -> VehicleStatus:
        """The vehicle's status once its first HEARTBEAT came; :class:`NoHeartbeatError` saying
        what was heard and what to check after ``timeout_s``."""
        if not self.vehicle.heard.wait(timeout_s):
            if self._framer is not None:
                self._framer.settle_pending(None)     # nobody was the vehicle: all foreign
            who = (f"system {self.target_system}" if self.target_system is not None
                   else "any vehicle")
            raise NoHeartbeatError(
                f"no HEARTBEAT from {who} on {self.url} within {timeout_s:g} s "
                f"({self.counters.rx_messages} MAVLink messages, {self.counters.rx_bad} bad frames "
                f"received){self.refusals.connect_hint()}{self.admission.hint() if self.admission else ''}. Check that the vehicle or simulator runs and sends to this address "
                f"(PX4 SITL sends to 127.0.0.1:14540: use udpin:0.0.0.0:14540), and that no "
                f"other program holds the port.")
        st = self.status()
        assert st is not None
        return st
