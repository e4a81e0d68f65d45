"""Our own HEARTBEAT at 1 Hz, from a thread of its own: an onboard controller (type 18,
autopilot 8 "invalid", state active) that the flight stack sees alive."""
from __future__ import annotations

import threading
import time
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from .interface import LinkError
from .px4 import MAV_AUTOPILOT_INVALID, MAV_TYPE_ONBOARD_CONTROLLER

MAV_STATE_ACTIVE = 4
MAVLINK_VERSION = 3
HEARTBEAT_PERIOD_S = 1.0


class HeartbeatSender:
    """Sends a HEARTBEAT through ``send(msg)`` every :data:`HEARTBEAT_PERIOD_S` while
    :attr:`enabled` (a backend whose library sends its own turns it off), counted in
    ``counters.heartbeats_sent``."""

    def __init__(self, send: Callable, counters):
        self.send = send
        self.counters = counters
        self.enabled = True

    def run(self, stop: threading.Event) -> None:
        """The thread's body: until ``stop`` is set."""
        next_t = time.monotonic()
        while not stop.is_set():
            if self.enabled:
                try:
                    self.send(mavlink.MAVLink_heartbeat_message(
                        MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                        MAV_STATE_ACTIVE, MAVLINK_VERSION))
                    self.counters.heartbeats_sent += 1
                except (OSError, LinkError):
                    pass       # a lost heartbeat (the link is down or closing): the next one tries again
            next_t += HEARTBEAT_PERIOD_S
            stop.wait(max(0.0, next_t - time.monotonic()))
