"""The MAVLink link to the vehicle: what both backends (pymavlink, MAVSDK) offer the flight code.

A link connects and waits for the vehicle's HEARTBEAT, asks for the state streams, assembles a
:class:`~offboard.state.VehicleState` with the age of each part, sends setpoints and commands
(each command waits for its COMMAND_ACK), sends our own HEARTBEAT at 1 Hz as an onboard
controller (type 18, autopilot 8, component 191), and counts what it did. Every frame sent and
received is handed to ``on_frame(raw_bytes, t_wall_s)`` (the flight log's tlog writer).

Backends: :mod:`offboard.link.pymavlink_link` (default) and :mod:`offboard.link.mavsdk_link`.
"""
from __future__ import annotations

from ..connection import normalize_url
from .assembler import StateSample
from .counters import LinkCounters
from .interface import (CommandResult, FrameSink, Link, LinkError, NoHeartbeatError, StreamResult,
                        VehicleStatus)

BACKENDS = ("pymavlink", "mavsdk")


def open_link(backend: str, url: str, on_frame: FrameSink | None = None, **kwargs) -> Link:
    """A link of the named backend (``pymavlink`` or ``mavsdk``); not yet connected."""
    if backend == "pymavlink":
        from .pymavlink_link import PymavlinkLink
        return PymavlinkLink(url, on_frame=on_frame, **kwargs)
    if backend == "mavsdk":
        from .mavsdk_link import MavsdkLink
        return MavsdkLink(url, on_frame=on_frame, **kwargs)
    raise ValueError(f"unknown link backend {backend!r} (known: {', '.join(BACKENDS)})")


__all__ = ["BACKENDS", "CommandResult", "FrameSink", "Link", "LinkCounters", "LinkError",
           "NoHeartbeatError", "StateSample", "StreamResult", "VehicleStatus", "normalize_url",
           "open_link"]
