"""What both link backends stand on: one transport, commander, state assembler and event reader,
the counters as a snapshot, the stream requests and the vehicle's modes (its flight stack's, offboard.link.stack) as commands.

A backend adds only what differs: :class:`~offboard.link.pymavlink_link.PymavlinkLink` decodes
the state itself and sends its own setpoint frames; :class:`~offboard.link.mavsdk_link.MavsdkLink`
hands the bytes to MAVSDK's raw connection and flies through MAVSDK's plugins.
"""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from .assembler import StateAssembler, StateSample
from .commander import ACK_TIMEOUT_S, Commander
from .counters import LinkCounters
from .interface import CommandResult, StreamResult, VehicleStatus
from .px4 import (CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, CMD_NAV_LAND, CMD_SET_MESSAGE_INTERVAL,
                  FORCE_ARM_MAGIC, MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_STACK, SET_MODE_FINAL_ACK_S)
from .stack import FlightMode, FlightStack
from .transport import Transport
from .vehicle_events import VehicleEvents
from .vehicle_params import VehicleParams

# The streams asked for (SET_MESSAGE_INTERVAL): name, message id, fixed rate (Hz; None: the loop's).
STREAMS = (("ATTITUDE_QUATERNION", mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, None),
           ("LOCAL_POSITION_NED", mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, None),
           ("EXTENDED_SYS_STATE", mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0))


class LinkCore:
    """The parts of a :class:`~offboard.link.Link` both backends share (see the module docstring)."""

    name = ""

    def __init__(self, url: str, on_frame=None, **transport_kwargs):
        self.transport = Transport(url, on_frame=on_frame, **transport_kwargs)
        self.assembler = StateAssembler(counters=self.transport.counters)
        self.commander = Commander(self.transport)
        self.events = VehicleEvents(self.transport, self.commander)   # EVENT messages in words
        self._vehicle_params: VehicleParams | None = None             # its parameters, once asked for

    @property
    def counters(self) -> LinkCounters:
        """A frozen snapshot of the link's counters as of now (reading it changes nothing)."""
        return self.transport.counters.snapshot()

    # --- lifecycle -------------------------------------------------------------------------

    def connect(self, timeout_s: float) -> VehicleStatus:
        self.transport.open()
        return self.transport.wait_heartbeat(timeout_s)

    def close(self) -> None:
        self.transport.close()

    def _params(self) -> VehicleParams:
        if self._vehicle_params is None:
            self._vehicle_params = VehicleParams(self.transport, self.stack.params_bytewise)
        return self._vehicle_params

    def read_params(self, names, timeout_s: float) -> dict[str, float | None]:
        """The vehicle's values of ``names`` (None: not answered within ``timeout_s``)."""
        return self._params().read(names, timeout_s)

    def write_param(self, name: str, value: float, timeout_s: float) -> float | None:
        """Set an integer parameter on the vehicle; the value it then reports (None: no answer)."""
        return self._params().write(name, value, timeout_s)

    def status(self) -> VehicleStatus | None:
        return self.transport.status()

    def autopilot_version(self, timeout_s: float):
        return self.commander.autopilot_version(timeout_s)

    # --- state -----------------------------------------------------------------------------

    def latest(self) -> StateSample | None:
        return self.assembler.latest()

    def wait_fresh(self, mark, timeout_s: float) -> StateSample | None:
        return self.assembler.wait_fresh(mark, timeout_s)

    def request_streams(self, rate_hz: float) -> list[StreamResult]:
        """SET_MESSAGE_INTERVAL for each of :data:`STREAMS`, each acknowledged (both backends: MAVSDK
        4.1's ``telemetry.set_rate_attitude_quaternion`` returned success without sending anything,
        seen in the tlog, so the rate we fly at is not left to it)."""
        out = []
        for name, msg_id, fixed in STREAMS:
            hz = fixed or rate_hz
            r = self.command_long(CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz),
                                  what=f"SET_MESSAGE_INTERVAL {name} {hz:g} Hz")
            out.append(StreamResult(name, hz, r))
        return out

    # --- commands --------------------------------------------------------------------------

    def command_long(self, command: int, params: tuple[float, ...], what: str = "",
                     retries: int = 3, timeout_s: float = ACK_TIMEOUT_S, final_ack_s: float = 0.0) -> CommandResult:
        return self.commander.command_long(command, params, what, retries, timeout_s, final_ack_s)

    def stop_setpoints(self) -> None:
        """Nothing to stop by default: a backend that sends a setpoint only when asked sends none."""

    @property
    def stack(self) -> FlightStack:
        """The connected vehicle's flight stack (PX4 until its HEARTBEAT says otherwise)."""
        st = self.status()
        return st.stack if st is not None else PX4_STACK

    def set_mode(self, mode: FlightMode, retries: int = 3) -> CommandResult:
        return self.command_long(CMD_DO_SET_MODE, (MODE_FLAG_CUSTOM_MODE_ENABLED, *mode.do_set_mode_params),
                                 what=f"set mode {mode.name}", retries=retries, final_ack_s=SET_MODE_FINAL_ACK_S)

    def arm(self, arm: bool, force: bool = False, retries: int = 3) -> CommandResult:
        return self.command_long(CMD_COMPONENT_ARM_DISARM,
                                 (1.0 if arm else 0.0, FORCE_ARM_MAGIC if force else 0.0),
                                 what=("force " if force else "") + ("arm" if arm else "disarm"),
                                 retries=retries)

    def land(self, retries: int = 2) -> CommandResult:
        r = self.set_mode(self.stack.land_mode, retries=retries)
        if r.ok or r.result is None:
            return r
        # Some stacks take NAV_LAND but not a mode change to AUTO.LAND.
        return self.command_long(CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
                                 what="land (NAV_LAND)", retries=retries)

    def hold(self, retries: int = 2) -> CommandResult:
        return self.set_mode(self.stack.hold_mode, retries=retries)
