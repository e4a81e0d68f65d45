"""The MAVLink link to the vehicle: what both backends (pymavlink, MAVSDK) offer the flight code.

A link connects and waits for the vehicle's HEARTBEAT, asks for the state streams, assembles a
:class:`~offboard.state.VehicleState` with the age of each part, sends setpoints and commands
(each command waits for its COMMAND_ACK), sends our own HEARTBEAT at 1 Hz as an onboard
controller (type 18, autopilot 8, component 191), and counts what it did. Every frame sent and
received is handed to ``on_frame(raw_bytes, t_wall_s)`` (the flight log's tlog writer).

Backends: :mod:`offboard.link.pymavlink_link` (default) and :mod:`offboard.link.mavsdk_link`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from ..state import Setpoint
from .assembler import StateSample
from ..connection import normalize_url
from .px4 import Px4Mode, ack_name, refusal_hint

BACKENDS = ("pymavlink", "mavsdk")
FrameSink = Callable[[bytes, float], None]


class LinkError(RuntimeError):
    """The link cannot do what was asked; the message says what to check."""


class NoHeartbeatError(LinkError):
    pass


@dataclass(frozen=True)
class CommandResult:
    """The outcome of one command: the ACK result (None when none came) after ``attempts`` tries."""

    command: int
    result: int | None
    attempts: int
    what: str = ""

    @property
    def ok(self) -> bool:
        return self.result == 0

    def describe(self) -> str:
        name = self.what or f"command {self.command}"
        if self.ok:
            return f"{name}: accepted"
        return (f"{name}: {ack_name(self.result)} after {self.attempts} attempt(s); "
                f"{refusal_hint(self.command, self.result)}")


@dataclass(frozen=True)
class VehicleStatus:
    """What the vehicle's last HEARTBEAT (and EXTENDED_SYS_STATE) said."""

    system_id: int
    component_id: int
    mode: Px4Mode
    armed: bool
    system_status: int
    heartbeat_age_s: float
    landed_state: int | None = None      # MAV_LANDED_STATE: 1 on ground, 2 in air, 4 landing
    last_text: str = ""                  # newest STATUSTEXT (or EVENT in words), for error messages
    autopilot: int = 0                   # HEARTBEAT autopilot type (MAV_AUTOPILOT: 12 PX4, 3 ArduPilot)
    signed: bool = False                 # the vehicle's HEARTBEAT carries a MAVLink 2 signature


@dataclass
class LinkCounters:
    """Counters a link keeps (``--json`` prints them)."""

    rx_messages: int = 0
    rx_bad: int = 0                  # garbage or undecodable frames, dropped
    rx_rejected: int = 0             # decodable but NaN/inf fields, dropped
    unknown: int = 0                 # good frames of a message id our dialect does not know (not a refusal)
    tx_messages: int = 0
    setpoints_sent: int = 0
    heartbeats_sent: int = 0
    commands_sent: int = 0
    acks_received: int = 0
    acks_superseded: int = 0         # an ACK replaced by a later one for the same command (PX4's DO_SET_MODE)
    backend_resends_suppressed: int = 0   # MAVSDK's own 20 Hz re-sends we kept off the wire
    wrong_peer: int = 0              # good frames from another system/component than the vehicle, ignored
    wrong_address: int = 0           # UDP datagrams from another address while the vehicle talks, unparsed
    vehicle_unparsed: int = 0        # the vehicle's datagrams dropped by the rate limit before it was known
    udp_filter_connects: int = 0     # times the socket was connected to the vehicle (kernel drops the rest)
    udp_filter_releases: int = 0     # times it was opened to everyone again (the vehicle went quiet)
    out_of_order: int = 0            # state older than the newest already taken (reordered, duplicated)
    internal_errors: int = 0         # exceptions in our own receive code (a bug; said on the console)
    unadmitted: int = 0              # good frames from addresses not (yet) taken for the vehicle
    signing: Any = None              # offboard.signing.SigningCounters when signing is on
    by_type: dict[str, int] = field(default_factory=dict)

    def refused(self) -> dict[str, int]:
        """Frames refused by kind (signing kinds only when signing is on)."""
        out = {"wrong_peer": self.wrong_peer, "wrong_address": self.wrong_address,
               "not_finite": self.rx_rejected, "garbage": self.rx_bad}
        if self.signing is not None:
            s = self.signing
            out.update(unsigned=s.unsigned, bad_signature=s.bad_signature, replayed=s.replayed)
            # a refused signed frame also makes the parser report BAD_DATA: not garbage too
            out["garbage"] = max(0, self.rx_bad - s.refused)
        return out

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["signing"] = self.signing.as_dict() if self.signing is not None else None
        d["refused"] = self.refused()
        for _ in range(5):
            try:   # the receive thread may add a message type meanwhile
                d["by_type"] = dict(sorted(list(self.by_type.items())))
                break
            except RuntimeError:
                continue
        return d


@dataclass(frozen=True)
class StreamResult:
    message: str
    rate_hz: float
    result: CommandResult


class Link(Protocol):
    """The interface :mod:`offboard.flight` uses; both backends implement it."""

    counters: LinkCounters
    name: str
    events: Any        # offboard.link.vehicle_events.VehicleEvents: the vehicle's EVENTs in words

    def connect(self, timeout_s: float) -> VehicleStatus:
        """Open the connection, start our heartbeat, wait for the vehicle's HEARTBEAT.
        Raises :class:`NoHeartbeatError` with a message saying what to check."""

    def request_streams(self, rate_hz: float) -> list[StreamResult]:
        """Ask for attitude and local position at ``rate_hz`` (and landed state slowly)."""

    def latest(self) -> StateSample | None:
        """The newest complete state, ages as of now."""

    def wait_fresh(self, mark: tuple[int, int] | None, timeout_s: float) -> StateSample | None:
        """Block until a state newer than ``mark`` exists (both parts updated); None on timeout."""

    def status(self) -> VehicleStatus | None:
        """The vehicle's last HEARTBEAT, None before the first."""

    def autopilot_version(self, timeout_s: float) -> Any:
        """The vehicle's AUTOPILOT_VERSION message (asked for when not heard yet), None when it
        does not answer within ``timeout_s``."""

    def send_setpoint(self, sp: Setpoint, time_boot_ms: int) -> None:
        """Encode and send one setpoint (raises NotFiniteSetpoint on NaN)."""

    def stop_setpoints(self) -> None:
        """No setpoint leaves this process from now on (until the next send_setpoint)."""

    def set_mode(self, mode: Px4Mode, retries: int = 3) -> CommandResult: ...

    def arm(self, arm: bool, force: bool = False, retries: int = 3) -> CommandResult: ...

    def land(self, retries: int = 2) -> CommandResult:
        """Ask the vehicle to land by itself (AUTO.LAND)."""

    def hold(self, retries: int = 2) -> CommandResult:
        """Ask the vehicle to hold position by itself (AUTO.LOITER)."""

    def close(self) -> None: ...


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
