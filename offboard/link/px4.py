"""PX4's flight modes and MAVLink command results as numbers on the wire (REFERENCE.md).

Pure data and small pure functions: encoding a mode for MAV_CMD_DO_SET_MODE, decoding HEARTBEAT
custom_mode, and naming a COMMAND_ACK result with a hint of what to check.
"""
from __future__ import annotations

from dataclasses import dataclass

# HEARTBEAT base_mode flags.
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_SAFETY_ARMED = 128

# PX4 main modes (custom_mode bits 16..23) and AUTO sub modes (bits 24..31).
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = (
    1, 2, 3, 4, 5, 6, 7)
SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 2, 3, 4, 5, 6

MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
              7: "STABILIZED"}
AUTO_NAMES = {2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}

# MAV_CMD numbers used here.
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_NAV_LAND = 21
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
MSG_ID_AUTOPILOT_VERSION = 148
FORCE_ARM_MAGIC = 21196
# How long after a DO_SET_MODE ACK a later one may still come (s): PX4's commander answers a few
# ms after its MAVLink receiver; on a loaded machine, tens of ms.
SET_MODE_FINAL_ACK_S = 0.25

# PX4 multi-instance SITL's ports (ROMFS init.d-posix/px4-rc.mavlink): instance i (system id
# i + 1) sends its offboard/API link to 127.0.0.1:OFFBOARD_PORT_BASE + i, every instance above
# SHARED_PORT_ABOVE to OFFBOARD_PORT_BASE + SHARED_PORT_ABOVE (14549), its GCS link to GCS_PORT.
OFFBOARD_PORT_BASE = 14540
SHARED_PORT_ABOVE = 9
GCS_PORT = 14550


def instance_offboard_port(instance: int, base_port: int = OFFBOARD_PORT_BASE) -> int:
    """Where PX4 SITL instance ``instance`` sends its offboard/API link (see OFFBOARD_PORT_BASE)."""
    return base_port + min(instance, SHARED_PORT_ABOVE)


MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_COMP_ID_ONBOARD_COMPUTER = 191

# HEARTBEAT autopilot types.
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
AUTOPILOT_NAMES = {0: "generic", MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", MAV_AUTOPILOT_INVALID: "none (not an autopilot)",
                   MAV_AUTOPILOT_PX4: "PX4"}

# AUTOPILOT_VERSION.capabilities bits (MAV_PROTOCOL_CAPABILITY) that say which setpoints a vehicle
# takes. 1024 was SET_ACTUATOR_TARGET; MAVLink renamed it RESERVED3 when the flight stacks dropped
# SET_ACTUATOR_CONTROL_TARGET (PX4 around v1.14): a vehicle that still takes it says so with it.
CAP_FTP = 32
CAP_SET_ATTITUDE_TARGET = 64
CAP_SET_ACTUATOR_TARGET = 1024
#: The capability each output mode needs (mode name as offboard.controller's).
MODE_CAPABILITY = {"thrust-torque": CAP_SET_ACTUATOR_TARGET, "rates": CAP_SET_ATTITUDE_TARGET,
                   "attitude": CAP_SET_ATTITUDE_TARGET}
MODE_MESSAGE = {"thrust-torque": "SET_ACTUATOR_CONTROL_TARGET", "rates": "SET_ATTITUDE_TARGET",
                "attitude": "SET_ATTITUDE_TARGET"}

ACK_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
             4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
ACK_ACCEPTED, ACK_TEMPORARILY_REJECTED, ACK_IN_PROGRESS = 0, 1, 5


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 flight mode as main mode and sub mode (sub is 0 outside AUTO)."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        return (self.main << 16) | (self.sub << 24)

    @property
    def do_set_mode_params(self) -> tuple[float, float]:
        """MAV_CMD_DO_SET_MODE's param2, param3 for this mode (main mode, sub mode)."""
        return float(self.main), float(self.sub)

    @property
    def name(self) -> str:
        main = MAIN_NAMES.get(self.main, f"main{self.main}")
        if self.main == MAIN_AUTO:
            return f"AUTO.{AUTO_NAMES.get(self.sub, f'sub{self.sub}')}"
        return main

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "Px4Mode":
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        return cls(main, sub if main == MAIN_AUTO else 0)


OFFBOARD = Px4Mode(MAIN_OFFBOARD)
HOLD = Px4Mode(MAIN_AUTO, SUB_LOITER)
LAND = Px4Mode(MAIN_AUTO, SUB_LAND)
RTL = Px4Mode(MAIN_AUTO, SUB_RTL)


def mode_refusal(mode: str, capabilities: int, autopilot: int, version: str = "") -> str | None:
    """Why a vehicle with these AUTOPILOT_VERSION ``capabilities`` cannot fly output ``mode``
    (None: it can). Names the mode, the message it needs and what to use instead."""
    need = MODE_CAPABILITY[mode]
    if capabilities & need:
        return None
    stack = AUTOPILOT_NAMES.get(autopilot, f"autopilot type {autopilot}")
    takes = [m for m, bit in MODE_CAPABILITY.items() if capabilities & bit]
    why = (f"--mode {mode} sends {MODE_MESSAGE[mode]}, and this vehicle ({stack}"
           f"{' ' + version if version else ''}) does not take it: its AUTOPILOT_VERSION does not claim "
           f"that capability")
    if mode == "thrust-torque" and autopilot == MAV_AUTOPILOT_PX4:
        why += (" (PX4 dropped SET_ACTUATOR_CONTROL_TARGET around v1.14; thrust and torque setpoints "
                "exist only over ROS 2 / uXRCE-DDS)")
    return why + (f"; use --mode {takes[0]}" if takes else "; it claims no setpoint message offboard sends")


def ack_name(result: int | None) -> str:
    if result is None:
        return "no COMMAND_ACK"
    return ACK_NAMES.get(result, f"result {result}")


def refusal_hint(command: int, result: int | None) -> str:
    """What a user should check when the vehicle refuses ``command`` with ``result``."""
    if result is None:
        return ("the vehicle did not answer: check that it is the right system/component, that "
                "the link carries traffic both ways (udpin vs udpout) and that no other program "
                "holds the port")
    if command == CMD_COMPONENT_ARM_DISARM:
        if result == ACK_TEMPORARILY_REJECTED:
            return ("arming is temporarily rejected: the estimator may still be settling (PX4 needs "
                    "about 3 s after boot) or offboard setpoints are not streaming yet (current PX4 "
                    "ignores SET_ACTUATOR_CONTROL_TARGET: fly it with --mode rates or attitude)")
        return "arming refused: check pre-arm checks (health, calibration, safety switch) on the vehicle"
    if command == CMD_DO_SET_MODE:
        return ("mode change refused: OFFBOARD needs setpoints streaming faster than 2 Hz and a "
                "valid local position estimate")
    if command == CMD_SET_MESSAGE_INTERVAL:
        return "stream rate request refused: the vehicle may not support that message"
    return "check the vehicle's console or ground station for the reason"


# --- what a flight stack is and what it takes (HEARTBEAT.autopilot, AUTOPILOT_VERSION) ------------------

VERSION_TYPES = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "release"}


def autopilot_name(autopilot: int) -> str:
    return AUTOPILOT_NAMES.get(autopilot, f"autopilot {autopilot}")


def capability_names(capabilities: int) -> list[str]:
    """The MAV_PROTOCOL_CAPABILITY names set in ``capabilities`` (pymavlink's enum)."""
    from pymavlink.dialects.v20 import common as mavlink
    entries = mavlink.enums["MAV_PROTOCOL_CAPABILITY"]
    return [entries[bit].name.removeprefix("MAV_PROTOCOL_CAPABILITY_") for bit in sorted(entries)
            if bit and capabilities & bit and not entries[bit].name.endswith("ENUM_END")]


def version_string(flight_sw_version: int) -> str:
    """AUTOPILOT_VERSION.flight_sw_version as ``v1.15.0`` (``-dev``, ``-rc``...: its type byte)."""
    major, minor, patch, kind = ((flight_sw_version >> s) & 0xFF for s in (24, 16, 8, 0))
    suffix = "" if kind == 255 else f"-{VERSION_TYPES.get(kind, kind)}"
    untagged = " (untagged build)" if (major, minor, patch) == (0, 0, 0) else ""
    return f"v{major}.{minor}.{patch}{suffix}{untagged}"


def output_modes_taken(autopilot: int, capabilities: int) -> dict[str, bool]:
    """Which offboard output modes a flight stack takes, from its AUTOPILOT_VERSION
    ``capabilities`` (see :func:`mode_refusal`, the one rule)."""
    return {mode: mode_refusal(mode, capabilities, autopilot) is None for mode in MODE_CAPABILITY}


# --- PX4 as a flight stack (offboard.link.stack) ---------------------------------------------------------

from .stack import FlightStack, Preflight, hover_thrust_from  # noqa: E402

RCL_EXCEPT_OFFBOARD = 4         # COM_RCL_EXCEPT bit 2: an RC loss in OFFBOARD is not a failsafe


class Px4Stack(FlightStack):
    """PX4: arm, then OFFBOARD (setpoints must already stream); AUTO.LAND lands, offboard asks
    for the disarm; EVENTs in words from its metadata; COM_OF_LOSS_T decides the offboard loss.
    MPC_THR_HOVER, read before arming, is the hover thrust newtons map through (PX4's own
    position controller maps acceleration to thrust through it, or through its hover-thrust
    estimate, which MAVLink does not carry): a setting, which offboard learns in flight from,
    as PX4 does."""

    name = "PX4"
    autopilot = MAV_AUTOPILOT_PX4
    offboard_mode = OFFBOARD
    land_mode = LAND
    hold_mode = HOLD
    has_events = True
    params_bytewise = True
    params = {
        "COM_OF_LOSS_T": "s without setpoints before the offboard-loss failsafe",
        "COM_OBL_RC_ACT": "what the offboard-loss failsafe does (PX4: 0 position, 1 altitude, 2 manual, "
                          "3 return, 4 land, 5 hold)",
        "COM_RCL_EXCEPT": "bit 2 (4): an RC loss in OFFBOARD is not a failsafe",
        "COM_RC_IN_MODE": "RC input (4: none, the companion alone)",
        "COM_DISARM_PRFLT": "s armed on the ground before it disarms by itself",
        "MPC_THR_HOVER": "normalised thrust that hovers (its position controller's; offboard maps newtons through it)",
    }
    preflight_params = ("MPC_THR_HOVER",)
    setpoint_loss = "after COM_OF_LOSS_T s without setpoints, the COM_OBL_RC_ACT failsafe"

    def decode_mode(self, custom_mode: int) -> Px4Mode:
        return Px4Mode.from_custom_mode(custom_mode)

    def mode_refusal(self, mode: str, capabilities: int | None, version: str = "",
                     autopilot: int | None = None) -> str | None:
        if capabilities is None:
            return None
        return mode_refusal(mode, capabilities, MAV_AUTOPILOT_PX4 if autopilot is None else autopilot, version)

    def preflight(self, values: dict[str, float | None], mode: str) -> Preflight:
        hover, notes = hover_thrust_from("MPC_THR_HOVER", values.get("MPC_THR_HOVER"))
        return Preflight(hover_thrust=hover, learn_hover_thrust=hover is not None, notes=notes)

    def readiness(self, values: dict[str, float | None]) -> tuple[list[str], list[str]]:
        notes = []
        if values.get("MPC_THR_HOVER") is not None:
            notes.append(f"hover thrust {values['MPC_THR_HOVER']:.3f} (MPC_THR_HOVER): offboard maps newtons to "
                         "PX4's normalised thrust through it")
        loss = values.get("COM_OF_LOSS_T")
        if loss is not None:
            notes.append(f"offboard loss: after {loss:g} s without setpoints the vehicle's own failsafe acts"
                         + (f" (COM_OBL_RC_ACT {values['COM_OBL_RC_ACT']:g})"
                            if values.get("COM_OBL_RC_ACT") is not None else ""))
        rcl = values.get("COM_RCL_EXCEPT")
        if rcl is not None and not int(rcl) & RCL_EXCEPT_OFFBOARD:
            notes.append("COM_RCL_EXCEPT has no bit 2 (4): an RC loss during OFFBOARD triggers the RC-loss "
                         "failsafe; without an RC set COM_RCL_EXCEPT to 4 (or COM_RC_IN_MODE to 4)")
        return [], notes


PX4_STACK = Px4Stack()
