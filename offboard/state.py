"""Typed values that flow through the loop: the vehicle state estimate in, the setpoint out.

wire -> :class:`VehicleState` -> controller -> :class:`Setpoint` -> wire.
Units are in the names; frames are NED (world) and FRD (body), quaternions (w, x, y, z)
body -> world.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple


import numpy as np

from .frames import quat_to_euler


class VehicleState(NamedTuple):
    """One state estimate assembled from the vehicle's messages.

    ``time_s`` is the local monotonic time the newest part arrived; ``*_age_s`` fields are filled
    by the link at the moment the controller reads the state.

    The vectors are tuples of plain floats, the one form the state has from the datagram to the
    setpoint (the controller's arithmetic on 3- and 4-vectors is cheaper in floats than through
    numpy's per-call cost); ``np.asarray(state.position_ned_m)`` where vector maths wants an
    array. Immutable (a NamedTuple: building one costs half of a frozen dataclass's).
    """

    time_s: float
    position_ned_m: tuple[float, float, float]             # north, east, down
    velocity_ned_m_s: tuple[float, float, float]           # world frame
    attitude_quat: tuple[float, float, float, float]       # w, x, y, z, body FRD -> world NED
    rates_frd_rad_s: tuple[float, float, float]            # p, q, r
    attitude_age_s: float = 0.0
    position_age_s: float = 0.0
    # The estimator's count of its own resets (ODOMETRY reset_counter, PX4's EKF2); 0 when the
    # vehicle does not send it. A change says the position may jump without the vehicle moving.
    estimate_resets: int = 0

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll phi, pitch theta, yaw psi), 3-2-1."""
        return quat_to_euler(self.attitude_quat)

    @property
    def age_s(self) -> float:
        """Age of the oldest part of the estimate."""
        return max(self.attitude_age_s, self.position_age_s)

    def as_vector(self) -> np.ndarray:
        """The 12-state z = [x y z, phi theta psi, vx vy vz, p q r] of offboard.model."""
        return np.array((*self.position_ned_m, *self.euler_rad, *self.velocity_ned_m_s, *self.rates_frd_rad_s),
                        dtype=float)


@dataclass(frozen=True)
class ThrustTorqueSetpoint:
    """SET_ACTUATOR_CONTROL_TARGET group 0: thrust in [0, 1], torques in [-1, 1] (REFERENCE.md)."""

    # The wire values' names, in the order wire_values() gives them (the CSV's sp_* columns).
    FIELDS: ClassVar[tuple[str, ...]] = ("thrust", "roll", "pitch", "yaw")

    thrust: float
    roll: float
    pitch: float
    yaw: float

    def wire_values(self) -> tuple[float, ...]:
        return (float(self.thrust), float(self.roll), float(self.pitch), float(self.yaw))


@dataclass(frozen=True)
class RatesSetpoint:
    """SET_ATTITUDE_TARGET body rates + thrust (type_mask 128)."""

    FIELDS: ClassVar[tuple[str, ...]] = ("thrust", "roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s")

    thrust: float
    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float

    def wire_values(self) -> tuple[float, ...]:
        return (float(self.thrust), float(self.roll_rate_rad_s), float(self.pitch_rate_rad_s),
                float(self.yaw_rate_rad_s))


@dataclass(frozen=True)
class AttitudeSetpoint:
    """SET_ATTITUDE_TARGET attitude + thrust (type_mask 7)."""

    FIELDS: ClassVar[tuple[str, ...]] = ("thrust", "qw", "qx", "qy", "qz")

    thrust: float
    attitude_quat: np.ndarray           # (4,) w, x, y, z

    def wire_values(self) -> tuple[float, ...]:
        return (float(self.thrust), *[float(x) for x in self.attitude_quat])


Setpoint = ThrustTorqueSetpoint | RatesSetpoint | AttitudeSetpoint
# The output modes and the setpoint type each flies (the one list: controller, [flight] mode,
# --mode, the CSV's sp_* columns).
SETPOINT_TYPES: dict[str, type[ThrustTorqueSetpoint] | type[RatesSetpoint] | type[AttitudeSetpoint]] = {
    "thrust-torque": ThrustTorqueSetpoint, "rates": RatesSetpoint, "attitude": AttitudeSetpoint}
MODES = tuple(SETPOINT_TYPES)
