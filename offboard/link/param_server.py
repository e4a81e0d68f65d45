"""The MAVLink parameter protocol for this component (MAV_COMP_ID_ONBOARD_COMPUTER, 191, on the
vehicle's system id): PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name or index) and PARAM_SET,
each answered with PARAM_VALUE (param_count, param_index), per
https://mavlink.io/en/services/parameter.html.

The receive path only queues a request (:meth:`ParamServer.request`, called from the link's
receive thread or a ground-station endpoint's); one worker thread answers, designs and streams,
so nothing on the loop's path waits for it. A list is streamed one PARAM_VALUE every
:data:`LIST_GAP_S`, so a ground station's sync never crowds the setpoint stream out of the
socket or the send lock; a list request on a channel whose list is still streaming makes the
stream go on round to where it is (every index once more from then), so a flood of requests
costs a queue entry each and a stream at that pace, no more. A refused
PARAM_SET is answered with the value still in force and a STATUSTEXT saying why. On a channel
that signs, an unsigned PARAM_SET is refused the same way (offboard.link.param_gcs lets unsigned
reads through).

A channel is where a request came from and its answer goes: ``send(msg, system_id)`` and
``signing`` (the vehicle link: :class:`VehicleChannel`; ``--gcs``: offboard.link.param_gcs).
"""
from __future__ import annotations

import math
import queue
import threading
import time
from typing import Callable, Protocol

from pymavlink.dialects.v20 import common as mavlink

from .heartbeat import MAV_STATE_ACTIVE, MAVLINK_VERSION
from .param_wire import int_to_wire, param_id, wire_to_int
from .px4 import MAV_AUTOPILOT_INVALID, MAV_COMP_ID_ONBOARD_COMPUTER, MAV_TYPE_ONBOARD_CONTROLLER

PARAM_TYPES = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")
# MAV_PARAM_TYPE of the values served
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
TYPE_NAMES = {REAL32: "REAL32", INT32: "INT32"}
MAV_COMP_ID_ALL = 0
# Between two PARAM_VALUEs of a list: 45 parameters in about 0.23 s. PX4 SITL's forwarding (a
# ring buffer of about two messages' size per link, emptied once per MAVLink loop) lost two of
# 28 at 2 ms, none at 5 ms (tests/test_param_server.py, 2026-12-18).
LIST_GAP_S = 0.005
QUEUE_MAX = 256              # requests waiting; beyond, dropped and counted (a flood)
IDLE_WAIT_S = 0.2
HEARTBEAT_PERIOD_S = 1.0
STATUSTEXT_LEN = 50
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6
# While a staged design waits for the loop, the worker looks this often whether it was taken (s).
STAGED_POLL_S = 0.002
STAGED_FAST_S = 0.5


# --- the wire: ids and values as PARAM_* carry them (``p``: an offboard.params.ParamSpec) --------

def encode(p, value: float) -> float:
    """The float PARAM_VALUE / PARAM_SET carries for ``value``: itself (REAL32), or an INT32's
    four bytes read as a float (bytewise encoding)."""
    if p.type == INT32:
        return int_to_wire(int(value))
    return float(value)


def decode(p, wire: float, wire_type: int) -> float:
    """The value a PARAM_SET's float field means for ``p`` (the sender's type ``wire_type``: an
    INT32 sent bytewise is read back from its bytes; a REAL32 for an INT32 parameter is taken as
    the number it holds, as some ground stations send it)."""
    if p.type == INT32 and wire_type == INT32:
        return float(wire_to_int(wire))
    return float(wire)


class Channel(Protocol):
    name: str
    signing: bool
    heartbeat: bool              # the channel needs our HEARTBEAT from the server (see ParamServer)

    def send(self, msg, system_id: int) -> None: ...


class VehicleChannel:
    """The link to the vehicle: answers go out on it as (vehicle system, 191). It carries our
    HEARTBEAT already; one as the vehicle's system is added when that differs from ours."""

    name = "vehicle"

    def __init__(self, transport):
        self.transport = transport

    @property
    def signing(self) -> bool:
        return self.transport.signing

    @property
    def heartbeat(self) -> bool:
        sysid = self.transport.target_system
        return sysid is not None and sysid != self.transport.source_system

    def send(self, msg, system_id: int) -> None:
        self.transport.send_as(msg, system_id)


class ParamServer:
    """Answers the parameter protocol for ``params`` (an :class:`offboard.params_tuner.LiveParams`)
    as component 191 of ``system_id()`` (the vehicle's; None until known: requests wait).
    ``on_event(kind, message)`` hears what was set or refused (the flight's event log)."""

    def __init__(self, params, system_id: Callable[[], int | None],
                 on_event: Callable[[str, str], None] | None = None, list_gap_s: float = LIST_GAP_S):
        self.params = params
        self.system_id = system_id
        self.on_event = on_event or (lambda kind, message: None)
        self.list_gap_s = float(list_gap_s)
        self.channels: list[Channel] = []
        self.counts = {"requests": 0, "dropped": 0, "param_value": 0, "lists": 0, "sets": 0, "refused": 0,
                       "not_for_us": 0}
        # (what, request wall s, answered s, in force s or None): PARAM_SET timings (bench/params_sync.py)
        self.set_timings: list[dict] = []
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_MAX)
        self._lists: dict[int, list] = {}      # id(channel) -> [channel, next index, next send s, left to send]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_hb = 0.0
        self._staged: list[tuple] = []          # (timing, staged, t_rx, message) the loop has yet to take

    # --- the receive side (any thread; never blocks) ----------------------------------------------

    def request(self, msg, channel: Channel) -> None:
        """Queue one PARAM_* message that came in on ``channel``."""
        try:
            self._queue.put_nowait((msg, channel, time.monotonic()))
        except queue.Full:
            self.counts["dropped"] += 1

    def attach(self, transport) -> VehicleChannel:
        """Take the PARAM_* requests that reach ``transport`` (the vehicle link)."""
        ch = VehicleChannel(transport)
        self.add_channel(ch)
        for t in PARAM_TYPES:
            transport.receiver.requests[t] = lambda msg, ch=ch: self.request(msg, ch)
        return ch

    def add_channel(self, channel: Channel) -> None:
        self.channels.append(channel)

    # --- the worker ---------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="param-server", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            due = min((entry[2] for entry in self._lists.values()), default=now + IDLE_WAIT_S)
            if self._staged:       # looked at often just after the set, then seldom (on the ground)
                fresh = now - self._staged[-1][2] < STAGED_FAST_S
                due = min(due, now + (STAGED_POLL_S if fresh else IDLE_WAIT_S))
            try:
                item = self._queue.get(timeout=max(0.0, due - now))
            except queue.Empty:
                item = None
            try:
                if item is not None:
                    self._handle(*item)
                self._stream_lists()
                self._heartbeats()
                self._in_force()
            except Exception as e:  # a bug of ours: said, and the server keeps serving
                self.on_event("warning", f"parameter server: {type(e).__name__}: {e}")

    def _heartbeats(self) -> None:
        now = time.monotonic()
        if now < self._next_hb:
            return
        self._next_hb = now + HEARTBEAT_PERIOD_S
        sysid = self.system_id()
        if sysid is None:
            return
        for ch in self.channels:
            if ch.heartbeat:
                self._send(ch, mavlink.MAVLink_heartbeat_message(
                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, MAVLINK_VERSION))

    def _send(self, ch: Channel, msg) -> None:
        sysid = self.system_id()
        if sysid is None:
            return
        try:
            ch.send(msg, sysid)
        except OSError:
            pass            # a lost datagram: the client asks again

    def _value_msg(self, i: int):
        p = self.params.table[i]
        v = self.params.value(i)
        self.counts["param_value"] += 1
        return mavlink.MAVLink_param_value_message(p.id.encode("ascii"), encode(p, v) if math.isfinite(v) else v,
                                                   p.type, len(self.params.table), i)

    def _for_us(self, msg, any_component: bool) -> bool:
        sysid = self.system_id()
        ok = sysid is not None and msg.target_system in (sysid, 0) and (
            msg.target_component == MAV_COMP_ID_ONBOARD_COMPUTER
            or (any_component and msg.target_component == MAV_COMP_ID_ALL))
        if not ok:
            self.counts["not_for_us"] += 1
        return ok

    def _handle(self, msg, ch: Channel, t_rx: float) -> None:
        self.counts["requests"] += 1
        t = msg.get_type()
        if t == "PARAM_REQUEST_LIST":
            if self._for_us(msg, any_component=True):
                entry = self._lists.get(id(ch))
                if entry is None:
                    self.counts["lists"] += 1
                    self._lists[id(ch)] = [ch, 0, time.monotonic(), len(self.params.table)]
                else:       # streaming already: it goes on round to where it is now
                    entry[3] = len(self.params.table)
        elif t == "PARAM_REQUEST_READ":
            if not self._for_us(msg, any_component=True):
                return
            i = msg.param_index if msg.param_index >= 0 else self.params.index.get(param_id(msg.param_id), -1)
            if 0 <= i < len(self.params.table):
                self._send(ch, self._value_msg(i))
        elif t == "PARAM_SET":
            if self._for_us(msg, any_component=False):
                self._set(msg, ch, t_rx)

    def _stream_lists(self) -> None:
        now = time.monotonic()
        n = len(self.params.table)
        for key, entry in list(self._lists.items()):
            ch, i, due, left = entry
            if now < due:
                continue
            self._send(ch, self._value_msg(i))
            if left <= 1:
                del self._lists[key]
            else:
                entry[1:] = [(i + 1) % n, max(due + self.list_gap_s, now), left - 1]

    def _set(self, msg, ch: Channel, t_rx: float) -> None:
        pid = param_id(msg.param_id)
        i = self.params.index.get(pid)
        if i is None:
            self._statustext(ch, MAV_SEVERITY_WARNING, f"offboard: no parameter {pid}")
            return
        self.counts["sets"] += 1
        if ch.signing and not getattr(msg, "_signed", False):
            self.counts["refused"] += 1
            self._send(ch, self._value_msg(i))
            self._statustext(ch, MAV_SEVERITY_WARNING, f"offboard: {pid}: unsigned PARAM_SET refused (signing is on)")
            self.on_event("param", f"{pid}: unsigned PARAM_SET on {ch.name} refused (signing is on)")
            return
        p = self.params.table[i]
        value = decode(p, msg.param_value, msg.param_type)
        r = self.params.set(pid, value)
        self._send(ch, self._value_msg(i))
        t_answer = time.monotonic()
        if not r.ok:
            self.counts["refused"] += 1
            self._statustext(ch, MAV_SEVERITY_WARNING, f"offboard: {r.why}")
            self.on_event("param", f"refused on {ch.name}: {r.why}; in force: {pid} = {r.value:g}")
            self.set_timings.append({"id": pid, "ok": False, "answer_ms": (t_answer - t_rx) * 1e3})
            return
        timing = {"id": pid, "ok": True, "answer_ms": (t_answer - t_rx) * 1e3, "design_ms": r.design_s * 1e3}
        self.set_timings.append(timing)
        said = f"{pid} = {r.value:g} set on {ch.name} (answered {timing['answer_ms']:.0f} ms after the request" + (
            f", designed and checked in {timing['design_ms']:.0f} ms)" if r.staged is not None else ")")
        if r.staged is None:
            self.on_event("param", said)
        else:
            # The loop takes it at its next step (when the law runs): said once it has.
            # (one staged before and not taken yet never will be: the new one replaced it)
            self._staged = [entry for entry in self._staged if entry[1].applied.is_set()] + [
                (timing, r.staged, t_rx, said)]

    def _in_force(self) -> None:
        """Say (and time) the staged designs the loop has taken."""
        left = []
        for timing, staged, t_rx, said in self._staged:
            if not staged.applied.is_set():
                left.append((timing, staged, t_rx, said))
                continue
            timing["in_force_ms"] = (staged.applied_s - t_rx) * 1e3
            timing["jump"] = list(staged.jump)
            timing["step_without_reseed"] = list(staged.step_without_reseed)
            self.on_event("param", f"{said}: in force {timing['in_force_ms']:.0f} ms after the request; command "
                          f"step {max(staged.jump, default=0.0):.3g} (without re-seeding "
                          f"{max(staged.step_without_reseed, default=0.0):.3g})")
        self._staged = left

    def _statustext(self, ch: Channel, severity: int, text: str) -> None:
        """STATUSTEXT, in chunks of 50 characters (MAVLink 2 id / chunk_seq) when longer."""
        chunks = [text[k:k + STATUSTEXT_LEN] for k in range(0, len(text), STATUSTEXT_LEN)] or [""]
        msg_id = (int(time.monotonic() * 1000) % 65535) + 1 if len(chunks) > 1 else 0
        for seq, chunk in enumerate(chunks):
            self._send(ch, mavlink.MAVLink_statustext_message(severity, chunk.encode("ascii", "replace"),
                                                              msg_id, seq))
