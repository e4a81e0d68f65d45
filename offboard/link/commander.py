"""Commands to the vehicle: COMMAND_LONG, each waiting for its COMMAND_ACK, resent on silence or
a temporary rejection; and the vehicle's messages about itself asked for on request.
"""
from __future__ import annotations

import threading
import time

from pymavlink.dialects.v20 import common as mavlink

from .interface import CommandResult
from .px4 import ACK_IN_PROGRESS, ACK_TEMPORARILY_REJECTED, CMD_REQUEST_MESSAGE, MSG_ID_AUTOPILOT_VERSION

ACK_TIMEOUT_S = 1.0             # s a command waits for its COMMAND_ACK before it is resent
BACKOFF_S = 0.5                 # s before a command temporarily rejected is tried again


class Commander:
    """COMMAND_LONG with COMMAND_ACK over a :class:`~offboard.link.transport.Transport` (its own
    receive handler)."""

    def __init__(self, transport):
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
                time.sleep(min(BACKOFF_S, timeout_s))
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

