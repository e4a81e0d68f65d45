"""The flight stacks offboard flies (offboard.link.stack), chosen from HEARTBEAT.autopilot."""
from __future__ import annotations

from .ardupilot import ARDUCOPTER, MAV_AUTOPILOT_ARDUPILOTMEGA
from .px4 import PX4_STACK
from .stack import FlightStack

STACKS = (PX4_STACK, ARDUCOPTER)


def flight_stack(autopilot: int) -> FlightStack:
    """The stack a HEARTBEAT's ``autopilot`` names: 3 ArduPilot (ArduCopter), anything else PX4
    (12, and the generic autopilots and simulators that speak PX4's modes, such as sim_bridge)."""
    return ARDUCOPTER if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA else PX4_STACK


def stack_named(name: str) -> FlightStack:
    """The stack whose :attr:`FlightStack.name` is ``name`` (offboard check's report names it)."""
    return {s.name: s for s in STACKS}[name]
