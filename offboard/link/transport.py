"""The byte pipe both backends share: a pymavlink connection, a receive thread, logged sends.

It owns the socket (or serial port) so that every frame in and out reaches the flight log, and
tracks what the vehicle's HEARTBEAT, EXTENDED_SYS_STATE and STATUSTEXT say. Garbage on the wire
is counted and dropped, never raised.
"""
from __future__ import annotations

import os
import select
import struct
import threading
import time
import traceback
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")   # our frames are MAVLink 2 from the first byte

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from . import dialect, fastpath  # noqa: E402
from . import CommandResult, FrameSink, LinkCounters, LinkError, NoHeartbeatError, VehicleStatus, normalize_url  # noqa: E402
from ..signing import enable_signing  # noqa: E402
from .datagram import UDP_MAX_PACKET_LEN, DatagramFramer  # noqa: E402
from .trust import PeerAdmission, RefusalReporter, coherent_state  # noqa: E402
from .px4 import (MAV_AUTOPILOT_INVALID, MAV_COMP_ID_ONBOARD_COMPUTER,  # noqa: E402
                  MAV_TYPE_ONBOARD_CONTROLLER, MODE_FLAG_SAFETY_ARMED, Px4Mode,
                  ACK_IN_PROGRESS, ACK_TEMPORARILY_REJECTED, CMD_REQUEST_MESSAGE, MSG_ID_AUTOPILOT_VERSION)

# HEARTBEAT types that are not a vehicle: GCS, onboard controller, gimbal, ADSB, camera...
NOT_A_VEHICLE_TYPES = frozenset({6, 18, 26, 27, 30, 31})
# The hot messages offboard.link.fastpath decodes without pymavlink: msg id -> (decoder, counter key).
FAST_DECODERS = {fastpath.MSG_ID_ATTITUDE_QUATERNION: (fastpath.decode_attitude_quaternion, "rx.ATTITUDE_QUATERNION"),
                 fastpath.MSG_ID_LOCAL_POSITION_NED: (fastpath.decode_local_position_ned, "rx.LOCAL_POSITION_NED")}
_FAST_DONE = object()
# While a caller pumps the socket itself (Transport.pump, from the loop's wait_fresh), the receive
# thread stands aside until this long after the last pump (s).
PUMP_HOLD_S = 0.1
# What the vehicle says about itself when asked (MAV_CMD_REQUEST_MESSAGE), kept as it comes.
ABOUT_MESSAGES = frozenset({"AUTOPILOT_VERSION", "COMPONENT_METADATA", "COMPONENT_INFORMATION"})
MAV_STATE_ACTIVE = 4
# What reading one frame may raise for reasons outside this program: a closed or failing socket
# (OSError, ValueError on a closed descriptor) or a frame pymavlink's parser could not take.
RECV_ERRORS = (OSError, ValueError, struct.error, mavlink.MAVError)


class Transport:
    """A MAVLink connection with a receive thread calling ``handler(msg)`` for each good frame."""

    def __init__(self, url: str, on_frame: FrameSink | None = None, source_system: int = 1,
                 source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 target_system: int | None = None, target_component: int | None = None,
                 baud: int = 57600, signing_key: bytes | None = None, signing_link_id: int = 0,
                 on_notice: Callable[[str], None] | None = None):
        self.url = normalize_url(url)
        self.on_frame = on_frame
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self.baud = baud
        self.counters = LinkCounters()
        self.handlers: list = []
        # msg id -> (decoder, counter key, handler(decoded tuple)) for the hot messages (see
        # set_fast_handlers, _recv_fast); a backend that needs pymavlink message objects for them
        # (MAVSDK: the raw bytes) registers none.
        self._fast: dict[int, tuple] = {}
        self._rx_gate = threading.Lock()      # held by whoever is reading and dispatching frames
        self._pump_until = 0.0
        self._conn = None
        self._send_lock = threading.Lock()
        self._status_lock = threading.Lock()
        self._hb_event = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_hb: mavlink.MAVLink_heartbeat_message | None = None
        self._last_hb_t = 0.0
        self._status_cache: tuple | None = None
        self._landed_state: int | None = None
        # The newest of each message the vehicle sends about itself once, on request.
        self._about: dict[str, object] = {}
        self._about_cond = threading.Condition()
        self.event_handlers: list[Callable] = []   # called with each EVENT / CURRENT_EVENT_SEQUENCE from the vehicle
        self._last_text = ""
        self._vehicle_signs = False
        self.heartbeat_enabled = True
        # Signing and peer filtering (offboard.link.trust): refusals counted, reported <= 1/s.
        self._signing_key = signing_key
        self._signing_link_id = signing_link_id
        self.refusals = RefusalReporter(self.counters, on_notice)
        self._framer: DatagramFramer | None = None
        self._signed = False             # signing is on (fixed at open)
        self._rx_pending: list[tuple[bytes, float]] = []   # hot frames not yet logged (see _log_pending_rx)
        self._rx_pending_lock = threading.Lock()
        # The socket's readiness, asked without reading (see _queued); used by the pumping thread
        # only (a poll object refuses concurrent calls).
        self._poller: select.poll | None = None
        self._internal_said: set[tuple[str, str]] = set()
        # Which UDP address is the vehicle (offboard.link.trust.PeerAdmission); None where the
        # link has one peer by construction (serial, TCP) or signing decides.
        self.admission: PeerAdmission | None = None
        self._on_notice = on_notice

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
        if DatagramFramer.applies_to(self._conn):
            self._framer = DatagramFramer(self._conn, self._on_truncated, self._on_foreign, self.counters)
            if not self._signed:
                self.admission = PeerAdmission(self._on_notice, self.target_system)
            if hasattr(select, "poll"):
                self._poller = select.poll()
                self._poller.register(self._conn.port.fileno(), select.POLLIN)
        for target, name in ((self._rx_loop, "mavlink-rx"), (self._hb_loop, "mavlink-hb")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        if self.on_frame is not None:
            self._log_pending_rx()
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
        self.counters.tx_messages += 1
        key = f"tx.{msg_type}"
        self.counters.by_type[key] = self.counters.by_type.get(key, 0) + 1
        self._log_frame(buf)

    def _log_frame(self, buf) -> None:
        """Hand one frame sent or received (not a deferred hot one) to ``on_frame``, after the
        deferred hot frames that came before it."""
        if self.on_frame is not None:
            t_wall = time.time()
            self._log_pending_rx()
            self.on_frame(bytes(buf), t_wall)

    def _log_pending_rx(self) -> None:
        """Hand the hot frames received since the last call to ``on_frame``, in arrival order,
        each with its arrival time. _fast_frame defers them so that writing the state's frames to
        the log happens after the setpoint computed from them has left (at the next send), not
        between their arrival and that send."""
        if not self._rx_pending:
            return
        with self._rx_pending_lock:
            pending, self._rx_pending = self._rx_pending, []
        for data, t_wall in pending:
            self.on_frame(data, t_wall)

    def _hb_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self.heartbeat_enabled:
                try:
                    self.send(mavlink.MAVLink_heartbeat_message(
                        MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                        MAV_STATE_ACTIVE, 3))
                    self.counters.heartbeats_sent += 1
                except (OSError, LinkError):
                    pass
            next_t += 1.0
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    # --- receiving -----------------------------------------------------------------------

    def set_fast_handlers(self, handlers: dict[int, Callable]) -> None:
        """Take the hot messages (ids of :data:`FAST_DECODERS`) from the vehicle through the lean
        decoder: ``handlers[msg_id](decoded tuple)`` instead of the pymavlink handlers."""
        self._fast = {i: (*FAST_DECODERS[i], h) for i, h in handlers.items()}

    @property
    def can_pump(self) -> bool:
        """Whether a caller may read the socket itself (:meth:`pump`): a UDP connection whose hot
        messages take the lean decoder."""
        return self._conn is not None and bool(self._fast) and isinstance(self._conn, mavutil.mavudp)

    def pump(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for frames and dispatch them in the calling thread; returns
        how many. The loop calls this while it waits for a state: the state is then decoded and
        used by one thread, with no wake-up of another in between (one fewer thread hand-off per
        step); meanwhile the receive thread stands aside."""
        n = self.poll()
        if n:
            return n
        try:
            select.select((self._conn.port,), (), (), max(0.0, timeout_s))
        except (OSError, ValueError):
            return 0
        return self._drain(self._conn, probe=True)

    def poll(self) -> int:
        """Dispatch, in the calling thread, every frame that can be read now, without waiting;
        returns how many (see :meth:`pump`; a busy-polling loop calls this over and over)."""
        self._pump_until = time.monotonic() + PUMP_HOLD_S
        if not self._queued():
            return 0
        return self._drain(self._conn, probe=True)

    def _queued(self) -> bool:
        """Whether a read could return something: a datagram waits in the socket, or the parser
        holds bytes of one already read. One poll(2), a third of a failing recvfrom's cost (no
        exception), so a busy poll stays light and the read that takes a state's last datagram
        is not followed by one that fails. True when it cannot tell (no poll(2), not UDP)."""
        poller = self._poller
        return poller is None or bool(self._conn.mav.buf_len()) or bool(poller.poll(0))

    def _drain(self, conn, probe: bool = False) -> int:
        """Dispatch every frame that can be read now; how many. With ``probe`` (the pumping
        thread), a hot frame is followed by :meth:`_queued` instead of a read that may fail."""
        fast = self.can_pump
        n = 0
        with self._rx_gate:
            while True:
                try:
                    msg = self._recv_fast(conn) if fast else conn.recv_msg()
                except RECV_ERRORS:  # a closed socket, or a frame pymavlink could not take: count, keep going
                    self.counters.rx_bad += 1
                    return n
                except Exception as e:  # a bug of ours, not bad input: said, not counted as garbage
                    self._internal_error("the receive path", e)
                    return n
                if msg is None:
                    return n
                n += 1
                if msg is _FAST_DONE:
                    if probe and not self._queued():
                        return n
                else:
                    self._dispatch(msg)

    def _rx_loop(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            hold = self._pump_until - time.monotonic()
            if hold > 0:
                self._stop.wait(hold)
                continue
            if self._drain(conn) == 0:
                try:
                    conn.select(0.02)
                except Exception:
                    self._stop.wait(0.02)

    def _dispatch(self, msg) -> None:
        """One decoded pymavlink message: count, log, track, filter, hand to the handlers."""
        if msg.get_type() == "BAD_DATA":
            self.counters.rx_bad += 1
            self.refusals.poke()
            return
        if isinstance(msg, dialect.mavlink.MAVLink_unknown):
            # An id our dialect does not know: its header is not decoded (pymavlink's unknown
            # message reads as system 0), so it says nothing about who sent it. Counted, logged,
            # never taken for another sender.
            self.counters.unknown += 1
            key = f"unknown.{msg.get_type()[len('UNKNOWN_'):]}"      # unknown.<msg id>
            self.counters.by_type[key] = self.counters.by_type.get(key, 0) + 1
            self._log_frame(msg.get_msgbuf())
            return
        self.counters.rx_messages += 1
        key = f"rx.{msg.get_type()}"
        self.counters.by_type[key] = self.counters.by_type.get(key, 0) + 1
        self._log_frame(msg.get_msgbuf())
        if self.admission is not None and not self._admitted(msg):
            return
        self._track(msg)
        if self.target_system is not None and (
                msg.get_srcSystem() != self.target_system
                or (self.target_component is not None and msg.get_srcComponent() != self.target_component)):
            self.counters.wrong_peer += 1     # not our vehicle: no handler sees it
            self.refusals.poke()
            return
        if self._framer is not None and self.from_vehicle(msg):
            self._framer.vehicle_seen()       # replies go to the vehicle's address only
        for h in self.handlers:
            try:
                h(msg)
            except Exception as e:  # NaN input is the handlers' to count (rx_rejected): this is a bug
                self._internal_error(f"the {msg.get_type()} handler", e)

    def _internal_error(self, where: str, e: Exception) -> None:
        """An exception our own receive code raised: counted (``internal_errors``) and said once
        per place and kind through ``on_notice`` (with where it was raised), so a programming
        error shows instead of passing for bad input. The receive thread keeps going: it also
        carries the HEARTBEATs and ACKs a failsafe landing needs."""
        self.counters.internal_errors += 1
        key = (where, type(e).__name__)
        if key in self._internal_said or self.refusals.notify is None:
            return
        self._internal_said.add(key)
        frame = traceback.extract_tb(e.__traceback__)[-1]
        try:
            self.refusals.notify(f"internal error in {where}: {type(e).__name__}: {e} "
                                 f"({os.path.basename(frame.filename)}:{frame.lineno}); this is a bug")
        except Exception:  # a broken log sink must not take the receive thread down
            pass

    def _admitted(self, msg) -> bool:
        """Whether a frame comes from the address taken for the vehicle; before one is (or once
        it went quiet), the frame is evidence for :class:`PeerAdmission`, and the frame that makes
        an address the vehicle's goes on."""
        adm, addr = self.admission, self._framer.addr
        if addr == adm.vehicle and not self._framer.vehicle_quiet():
            return True
        if addr == adm.vehicle:
            adm.vehicle = None          # quiet: it may come back from another address
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.type in NOT_A_VEHICLE_TYPES or msg.autopilot == MAV_AUTOPILOT_INVALID or msg.get_srcSystem() == 0:
                return False
            adm.heartbeat(addr, msg)
        else:
            ok = coherent_state(msg)
            if ok is not None:
                adm.state(addr, msg, ok)
        taken = adm.decide(addr)
        if taken is None:
            self.counters.unadmitted += 1
            return False
        self.target_system, self.target_component = taken.system_id, taken.component_id
        if t != "HEARTBEAT" and taken.last_heartbeat is not None:
            self._track(taken.last_heartbeat)      # the status from its newest HEARTBEAT
        return True

    def _on_foreign(self) -> None:
        self.counters.wrong_address += 1
        self.refusals.poke()

    def _on_truncated(self, n_bytes: int) -> None:
        self.counters.rx_bad += 1
        self.refusals.poke()

    def _recv_fast(self, conn):
        """One datagram: a lone, unsigned, well-formed ATTITUDE_QUATERNION or LOCAL_POSITION_NED
        from the vehicle goes to its fast handler (_FAST_DONE); anything else goes to pymavlink
        exactly as ``recv_msg`` would (which counts and drops garbage and checks signatures)."""
        framer = self._framer
        data = None
        if framer is not None and framer.connected_to is not None and not conn.mav.buf_len():
            # Kernel-filtered to the vehicle with nothing left in the parser: every datagram is
            # the vehicle's, so the framer's per-datagram work (address checks, parse budgets)
            # has nothing to decide. Its full path still runs when this read finds nothing (a
            # refused port, a vehicle gone quiet: the framer's release).
            try:
                data = conn.port.recv(UDP_MAX_PACKET_LEN)
            except OSError:
                data = None
            if data:
                framer.vehicle_datagram()
        if not data:
            data = conn.recv()
        if not data and not conn.mav.buf_len():
            return None       # nothing came and nothing is left to parse (a busy poll's usual case)
        if data and self._fast_frame(conn, data):
            return _FAST_DONE
        if data and conn.first_byte:
            conn.auto_mavlink_version(data)
        msg = conn.mav.parse_char(data)
        if msg is not None:
            conn.post_message(msg)
        return msg

    def _fast_frame(self, conn, data: bytes) -> bool:
        # One attribute read per fact: this runs for every state datagram, on the loop's path.
        if self._signed:
            return False       # signing is on: pymavlink checks signatures
        entry = self._fast.get(fastpath.frame_msg_id(data))
        if entry is None or data[5] != self.target_system or data[6] != self.target_component:
            return False       # not a hot message from our vehicle: pymavlink's
        framer = self._framer
        adm = self.admission
        if adm is not None and framer.addr != adm.vehicle:
            return False       # not (yet) from the address taken for the vehicle: admission's
        decoder, key, handler = entry
        decoded = decoder(data)
        if decoded is None:
            return False
        t_wall = time.time()
        c = self.counters
        c.rx_messages += 1
        by_type = c.by_type
        by_type[key] = by_type.get(key, 0) + 1
        if framer is not None and framer.connected_to is None:
            framer.vehicle_seen()       # as for any frame from the vehicle (once connected, done)
        try:
            handler(decoded)
        except Exception as e:  # as in _dispatch: a bug, not bad input
            self._internal_error(f"the {key[3:]} handler", e)
        if self.on_frame is not None:
            with self._rx_pending_lock:
                self._rx_pending.append((data, t_wall))
        return True

    def from_vehicle(self, msg) -> bool:
        return (self.target_system is not None and msg.get_srcSystem() == self.target_system
                and msg.get_srcComponent() == self.target_component)

    def _track(self, msg) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            if self.target_system is None:
                if msg.type in NOT_A_VEHICLE_TYPES or msg.autopilot == MAV_AUTOPILOT_INVALID:
                    return
                if msg.get_srcSystem() == 0:
                    return
                self.target_system = msg.get_srcSystem()
                self.target_component = msg.get_srcComponent()
            elif self.target_component is None and msg.get_srcSystem() == self.target_system:
                if msg.type in NOT_A_VEHICLE_TYPES:
                    return
                self.target_component = msg.get_srcComponent()
            if not self.from_vehicle(msg):
                return
            buf = msg.get_msgbuf()
            # MAVLink 2 frame (magic 0xFD) with MAVLINK_IFLAG_SIGNED in its incompat flags
            self._vehicle_signs = len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)
            with self._status_lock:
                self._last_hb, self._last_hb_t = msg, time.monotonic()
            self._hb_event.set()
        elif t == "EXTENDED_SYS_STATE" and msg.get_srcSystem() == self.target_system:
            self._landed_state = int(msg.landed_state)
        elif t == "STATUSTEXT" and msg.get_srcSystem() == self.target_system:
            self._last_text = str(msg.text).rstrip("\x00")
        elif t in ABOUT_MESSAGES and self.from_vehicle(msg):
            with self._about_cond:
                self._about[t] = msg
                self._about_cond.notify_all()
        elif t in ("EVENT", "CURRENT_EVENT_SEQUENCE") and self.from_vehicle(msg):
            for h in self.event_handlers:
                h(msg)

    def set_last_text(self, text: str) -> None:
        """What the vehicle said last in words (STATUSTEXT, or an EVENT put into words)."""
        self._last_text = text

    def about(self, msg_type: str):
        """The vehicle's last message ``msg_type`` of :data:`ABOUT_MESSAGES` (None: none yet)."""
        return self._about.get(msg_type)

    def wait_about(self, msg_type: str, timeout_s: float):
        """The vehicle's ``msg_type`` (one of :data:`ABOUT_MESSAGES`) once it has come, None after
        ``timeout_s``."""
        with self._about_cond:
            self._about_cond.wait_for(lambda: msg_type in self._about, timeout_s)
            return self._about.get(msg_type)

    def wait_heartbeat(self, timeout_s: float) -> VehicleStatus:
        if not self._hb_event.wait(timeout_s):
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

    def status(self) -> VehicleStatus | None:
        with self._status_lock:
            hb, t = self._last_hb, self._last_hb_t
        if hb is None:
            return None
        # The loop asks every step; decode each HEARTBEAT once (one tuple: atomic across threads).
        cache = self._status_cache
        if cache is None or cache[0] is not hb:
            cache = (hb, hb.get_srcSystem(), hb.get_srcComponent(), Px4Mode.from_custom_mode(int(hb.custom_mode)),
                     bool(hb.base_mode & MODE_FLAG_SAFETY_ARMED), int(hb.system_status), int(hb.autopilot))
            self._status_cache = cache
        _, sysid, compid, mode, armed, system_status, autopilot = cache
        return VehicleStatus(sysid, compid, mode, armed, system_status, time.monotonic() - t,
                             self._landed_state, self._last_text, autopilot, self._vehicle_signs)


ACK_TIMEOUT_S = 1.0


class Commander:
    """COMMAND_LONG with COMMAND_ACK over a :class:`Transport` (its own receive handler)."""

    def __init__(self, transport: Transport):
        self.transport = transport
        self._acks: dict[int, int] = {}
        self._ack_n: dict[int, int] = {}        # ACKs heard per command (a later one replaces an earlier)
        self._ack_cond = threading.Condition()
        transport.handlers.append(self._on_message)

    def _on_message(self, msg) -> None:
        if msg.get_type() == "COMMAND_ACK" and self.transport.from_vehicle(msg):
            self.transport.counters.acks_received += 1
            with self._ack_cond:
                self._acks[int(msg.command)] = int(msg.result)
                self._ack_n[int(msg.command)] = self._ack_n.get(int(msg.command), 0) + 1
                self._ack_cond.notify_all()

    def command_long(self, command: int, params: tuple[float, ...], what: str = "",
                     retries: int = 3, timeout_s: float = ACK_TIMEOUT_S, final_ack_s: float = 0.0) -> CommandResult:
        """Send COMMAND_LONG and wait for its ACK; resend (confirmation + 1) on silence or a
        temporary rejection, up to ``retries`` attempts. ``final_ack_s`` > 0: after an ACK, wait
        that long for a later one and take the last (PX4 answers DO_SET_MODE twice: ACCEPTED from
        its MAVLink receiver, then the commander's real answer a few ms later)."""
        tr = self.transport
        p = list(params) + [0.0] * (7 - len(params))
        result: int | None = None
        for attempt in range(1, retries + 1):
            with self._ack_cond:
                self._acks.pop(command, None)
            tr.send(mavlink.MAVLink_command_long_message(
                tr.target_system or 1, tr.target_component or 1, command, attempt - 1, *p))
            tr.counters.commands_sent += 1
            result = self._wait_ack(command, timeout_s, final_ack_s)
            if result is not None and result != ACK_TEMPORARILY_REJECTED:
                return CommandResult(command, result, attempt, what)
            if result == ACK_TEMPORARILY_REJECTED and attempt < retries:
                time.sleep(min(0.5, timeout_s))
        return CommandResult(command, result, retries, what)

    def _wait_ack(self, command: int, timeout_s: float, final_ack_s: float = 0.0) -> int | None:
        deadline = time.monotonic() + timeout_s
        with self._ack_cond:
            while True:
                r = self._acks.get(command)
                if r is not None and r != ACK_IN_PROGRESS:
                    return self._final_ack(command, final_ack_s) if final_ack_s > 0 else r
                if r == ACK_IN_PROGRESS:
                    # the command is running: give it the full timeout again
                    self._acks.pop(command, None)
                    deadline = time.monotonic() + timeout_s
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._ack_cond.wait(left)

    def request_about(self, msg_type: str, msg_id: int, timeout_s: float):
        """Ask for the vehicle's ``msg_type`` (MAV_CMD_REQUEST_MESSAGE ``msg_id``) unless it came
        already; the message, or None when none came within ``timeout_s``."""
        tr = self.transport
        if tr.about(msg_type) is None:
            res = self.command_long(CMD_REQUEST_MESSAGE, (msg_id,), what=f"request {msg_type}",
                                    retries=2, timeout_s=min(ACK_TIMEOUT_S, timeout_s))
            if res.result is not None and not res.ok:
                return None
        return tr.wait_about(msg_type, timeout_s)

    def autopilot_version(self, timeout_s: float):
        return self.request_about("AUTOPILOT_VERSION", MSG_ID_AUTOPILOT_VERSION, timeout_s)

    def _final_ack(self, command: int, window_s: float) -> int:
        """The last ACK of ``command`` heard within ``window_s`` of the first (lock held)."""
        n, end = self._ack_n.get(command, 0), time.monotonic() + window_s
        while (left := end - time.monotonic()) > 0:
            self._ack_cond.wait(left)
            if self._ack_n.get(command, 0) != n:
                n = self._ack_n[command]
                self.transport.counters.acks_superseded += 1
        return self._acks[command]

