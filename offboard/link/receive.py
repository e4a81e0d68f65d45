"""The receive path: frames from the socket to the vehicle tracker and the handlers.

One reader at a time (the receive thread, or the loop's thread while it pumps, see
:meth:`Receiver.pump`) takes every datagram waiting; the two hot state messages from the vehicle
go through :mod:`offboard.link.fastpath`, everything else through pymavlink's parser. Garbage is
counted and dropped, never raised; an exception of our own code is counted and said
(``internal_errors``), never taken for bad input.
"""
from __future__ import annotations

import os
import select
import struct
import threading
import time
import traceback
from typing import Callable

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from . import dialect, fastpath
from .datagram import UDP_MAX_PACKET_LEN

# The hot messages offboard.link.fastpath decodes without pymavlink: msg id -> (decoder, counter key).
FAST_DECODERS = {fastpath.MSG_ID_ATTITUDE_QUATERNION: (fastpath.decode_attitude_quaternion, "rx.ATTITUDE_QUATERNION"),
                 fastpath.MSG_ID_LOCAL_POSITION_NED: (fastpath.decode_local_position_ned, "rx.LOCAL_POSITION_NED")}
_FAST_DONE = object()
# While a caller pumps the socket itself (Receiver.pump, from the loop's wait_fresh), the receive
# thread stands aside until this long after the last pump (s).
PUMP_HOLD_S = 0.1
_monotonic, _wall = time.monotonic, time.time
# What reading one frame may raise for reasons outside this program: a closed or failing socket
# (OSError, ValueError on a closed descriptor) or a frame pymavlink's parser could not take.
RECV_ERRORS = (OSError, ValueError, struct.error, mavlink.MAVError)


class Receiver:
    """Reads and dispatches frames: counts them (``counters``), logs them (``log``, a
    :class:`~offboard.link.tlog.FrameLog`), lets ``vehicle`` (a
    :class:`~offboard.link.vehicle.VehicleTracker`) admit and track them, and calls each of
    :attr:`handlers` with every good frame from the vehicle."""

    def __init__(self, counters, vehicle, log, refusals):
        self.counters = counters
        self.vehicle = vehicle
        self.log = log
        self.refusals = refusals          # offboard.link.trust.RefusalReporter
        self.handlers: list[Callable] = []
        # Message type -> handler for requests addressed to this component by someone other than
        # the vehicle (a ground station's PARAM_*, forwarded by the flight stack): handed over
        # before the peer filter, after admission and signing; the handler only queues them.
        self.requests: dict[str, Callable] = {}
        # msg id -> (decoder, counter key, handler(decoded tuple)) for the hot messages (see
        # set_fast_handlers, _recv_fast); a backend that needs pymavlink message objects for them
        # (MAVSDK: the raw bytes) registers none.
        self._fast: dict[int, tuple] = {}
        self._rx_gate = threading.Lock()      # held by whoever is reading and dispatching frames
        self._pump_until = 0.0
        self._conn = None
        self._framer = None               # offboard.link.datagram.DatagramFramer on UDP
        self._signed = False
        # The socket's readiness, asked without reading (see _queued); used by the pumping thread
        # only (a poll object refuses concurrent calls).
        self._poller: select.poll | None = None
        self._internal_said: set[tuple[str, str]] = set()

    def attach(self, conn, framer, signed: bool) -> None:
        """Read from ``conn`` (an open pymavlink connection) from now on."""
        self._conn, self._framer, self._signed = conn, framer, signed
        if framer is not None and hasattr(select, "poll"):
            self._poller = select.poll()
            self._poller.register(conn.port.fileno(), select.POLLIN)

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
            readable, _, _ = select.select((self._conn.port,), (), (), max(0.0, timeout_s))
        except (OSError, ValueError):
            return 0
        if readable and self._hot():
            return self._drain_hot()
        # (Nothing came: the framer's path, which also notices a vehicle gone quiet.)
        return self._drain(self._conn, probe=True)

    def poll(self) -> int:
        """Dispatch, in the calling thread, every frame that can be read now, without waiting;
        returns how many (see :meth:`pump`; a busy-polling loop calls this over and over)."""
        self._pump_until = _monotonic() + PUMP_HOLD_S
        if self._hot():
            return self._drain_hot() if self._poller.poll(0) else 0
        if not self._queued():
            return 0
        return self._drain(self._conn, probe=True)

    def _hot(self) -> bool:
        """Whether every datagram the socket holds is the vehicle's, for the lean decoder: UDP
        kernel-filtered to the address taken for the vehicle (offboard.link.datagram), unsigned,
        nothing left in pymavlink's parser. Then :meth:`_drain_hot` reads them."""
        framer = self._framer
        if framer is None or self._signed or not self._fast:
            return False
        to = framer.connected_to
        if to is None or self._conn.mav.buf_len():
            return False
        adm = self.vehicle.admission
        return adm is None or adm.vehicle == to

    def _drain_hot(self) -> int:
        """:meth:`_drain` where :meth:`_hot` holds: each datagram goes from the socket to its
        fast handler (the state assembler) in this one loop (:meth:`_take_hot`, as for
        :meth:`_fast_frame`), the framer's vehicle time noted once; a datagram that is
        not a hot message from the vehicle, or that the decoder refuses, goes to pymavlink as in
        :meth:`_drain`. Called when a datagram is waiting; returns how many were read."""
        conn, framer, v = self._conn, self._framer, self.vehicle
        ready, recv = self._poller.poll, conn.port.recv
        fast, c = self._fast, self.counters
        sysid, compid = v.target_system, v.target_component
        n = 0
        with self._rx_gate:
            framer.vehicle_datagram()     # for all read here: they come within microseconds
            while n == 0 or ready(0):
                try:
                    data = recv(UDP_MAX_PACKET_LEN)
                except OSError:        # a refused port (ICMP): the framer's path says what it means
                    return self._drain_locked(conn, True, n)
                n += 1
                entry = fast.get(fastpath.frame_msg_id(data))
                if entry is not None and data[5] == sysid and data[6] == compid and self._take_hot(entry, data):
                    continue
                # Not a hot message from the vehicle: pymavlink's, then whatever follows.
                try:
                    msg = self._parse(conn, data)
                except RECV_ERRORS:
                    c.rx_bad += 1
                    return n
                except Exception as e:  # a bug of ours, not bad input (as in _drain_locked)
                    self._internal_error("the receive path", e)
                    return n
                if msg is not None:
                    self._dispatch_safely(msg)
                return self._drain_locked(conn, True, n)
        return n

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
        with self._rx_gate:
            return self._drain_locked(conn, probe)

    def _drain_locked(self, conn, probe: bool, n: int = 0) -> int:
        """:meth:`_drain` with the reader's gate held; ``n`` frames were dispatched before."""
        fast = self.can_pump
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
                continue
            self._dispatch_safely(msg)

    def _dispatch_safely(self, msg) -> None:
        """:meth:`_dispatch`, an exception of ours said (tracking, admission, an EVENT handler,
        the log sink: a bug), so the reader goes on."""
        try:
            self._dispatch(msg)
        except Exception as e:
            self._internal_error(f"dispatching {msg.get_type()}", e)

    def run(self, stop: threading.Event) -> None:
        """The receive thread's body, until ``stop`` is set (standing aside while a caller pumps)."""
        conn = self._conn
        while not stop.is_set():
            hold = self._pump_until - time.monotonic()
            if hold > 0:
                stop.wait(hold)
                continue
            if self._drain(conn) == 0:
                try:
                    conn.select(0.02)
                except (OSError, ValueError):      # a closed or failing socket: look at stop again
                    stop.wait(0.02)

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
            self.log.frame(msg.get_msgbuf())
            return
        self.counters.rx_messages += 1
        key = f"rx.{msg.get_type()}"
        self.counters.by_type[key] = self.counters.by_type.get(key, 0) + 1
        self.log.frame(msg.get_msgbuf())
        v = self.vehicle
        if v.admission is not None and not v.admit(msg, self._framer):
            return
        self.vehicle.track(msg)
        request = self.requests.get(msg.get_type()) if self.requests else None
        if request is not None:
            request(msg)
            return
        if v.target_system is not None and (
                msg.get_srcSystem() != v.target_system
                or (v.target_component is not None and msg.get_srcComponent() != v.target_component)):
            self.counters.wrong_peer += 1     # not our vehicle: no handler sees it
            self.refusals.poke()
            return
        if self._framer is not None and v.from_vehicle(msg):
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

    def on_foreign(self) -> None:
        self.counters.wrong_address += 1
        self.refusals.poke()

    def on_truncated(self, n_bytes: int) -> None:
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
        return self._parse(conn, data)

    @staticmethod
    def _parse(conn, data: bytes):
        """pymavlink's parser on ``data`` (b"": on what it still holds), as ``recv_msg`` would:
        a message, or None."""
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
        v = self.vehicle
        if entry is None or data[5] != v.target_system or data[6] != v.target_component:
            return False       # not a hot message from our vehicle: pymavlink's
        framer = self._framer
        adm = v.admission
        if adm is not None and framer.addr != adm.vehicle:
            return False       # not (yet) from the address taken for the vehicle: admission's
        if not self._take_hot(entry, data):
            return False
        if framer is not None:
            framer.vehicle_seen()       # as for any frame from the vehicle
        return True

    def _take_hot(self, entry, data: bytes) -> bool:
        """A hot message from the vehicle (``entry``: its fast decoder, count key and handler):
        decoded, counted, handed to its handler, its tlog frame deferred. False when the decoder
        refuses it (length, CRC): pymavlink's then; True when taken, or when the decoder raised
        (a bug of ours, said)."""
        decoder, key, handler = entry
        try:
            decoded = decoder(data)       # None for a frame it refuses (length, CRC): garbage
        except Exception as e:  # a decoder that raises is a bug of ours, not bad input
            self._internal_error(f"the {key[3:]} decoder", e)
            return True
        if decoded is None:
            return False
        c = self.counters
        c.rx_messages += 1
        by_type = c.by_type
        by_type[key] = by_type.get(key, 0) + 1
        try:
            handler(decoded)
        except Exception as e:  # as in _dispatch: a bug, not bad input
            self._internal_error(f"the {key[3:]} handler", e)
        log = self.log
        if log.on_frame is not None:
            log.defer(data, _wall())
        return True
