"""What the flight code sees of a link: the :class:`Link` protocol and the values it returns.

Pure types (no I/O); both backends and every link module take them from here, and
:mod:`offboard.link` re-exports them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

from ..state import Setpoint
from .assembler import StateSample
from .counters import LinkCounters
from .px4 import ack_name, refusal_hint
from .stack import FlightMode, FlightStack
from .stacks import flight_stack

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
    mode: FlightMode                     # custom_mode as the vehicle's stack numbers it (Px4Mode, CopterMode)
    armed: bool
    system_status: int
    heartbeat_age_s: float
    landed_state: int | None = None      # MAV_LANDED_STATE: 1 on ground, 2 in air, 4 landing
    last_text: str = ""                  # newest STATUSTEXT (or EVENT in words), for error messages
    autopilot: int = 0                   # HEARTBEAT autopilot type (MAV_AUTOPILOT: 12 PX4, 3 ArduPilot)
    signed: bool = False                 # the vehicle's HEARTBEAT carries a MAVLink 2 signature

    @property
    def stack(self) -> FlightStack:
        """The flight stack the HEARTBEAT's autopilot names (offboard.link.stack)."""
        return flight_stack(self.autopilot)


@dataclass(frozen=True)
class StreamResult:
    message: str
    rate_hz: float
    result: CommandResult


class Link(Protocol):
    """The interface :mod:`offboard.flight` uses; both backends implement it."""

    #: A frozen snapshot of the link's counters as of the call (:meth:`LinkCounters.snapshot`).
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

    def set_mode(self, mode: FlightMode, retries: int = 3) -> CommandResult: ...

    def arm(self, arm: bool, force: bool = False, retries: int = 3) -> CommandResult: ...

    def land(self, retries: int = 2) -> CommandResult:
        """Ask the vehicle to land by itself (its stack's land mode: PX4 AUTO.LAND, ArduCopter LAND)."""

    def hold(self, retries: int = 2) -> CommandResult:
        """Ask the vehicle to hold position by itself (PX4 AUTO.LOITER, ArduCopter LOITER)."""

    def close(self) -> None: ...
