"""Setpoints to MAVLink messages, one encoder per output mode (REFERENCE.md "Normalized setpoints").

Pure functions: a :mod:`offboard.state` setpoint in, a pymavlink message object out, ready to be
packed by any link. No I/O here.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ..state import AttitudeSetpoint, RatesSetpoint, Setpoint, ThrustTorqueSetpoint

# SET_ATTITUDE_TARGET type_mask bits.
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE = 1, 2, 4
IGNORE_THRUST, IGNORE_ATTITUDE = 64, 128
TYPE_MASK_RATES = IGNORE_ATTITUDE                                          # 128
TYPE_MASK_ATTITUDE = IGNORE_ROLL_RATE | IGNORE_PITCH_RATE | IGNORE_YAW_RATE  # 7
LEVEL_QUAT = (1.0, 0.0, 0.0, 0.0)

SETPOINT_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
                              mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
                              mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED})


class NotFiniteSetpoint(ValueError):
    """A setpoint with NaN or infinity: never put on the wire."""


def _finite(values: tuple[float, ...], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise NotFiniteSetpoint(f"{what} is not finite: {values}")


def _clip(v: float, lo: float, hi: float) -> float:
    return min(hi, max(lo, float(v)))


def encode_setpoint(sp: Setpoint, target_system: int, target_component: int,
                    time_boot_ms: int = 0) -> mavlink.MAVLink_message:
    """The MAVLink message for ``sp``: thrust clipped to [0, 1], torques to [-1, 1].

    Raises :class:`NotFiniteSetpoint` on NaN/inf, so a bad computation never reaches the vehicle.
    """
    time_boot_ms = int(time_boot_ms) & 0xFFFFFFFF
    if isinstance(sp, ThrustTorqueSetpoint):
        _finite((sp.thrust, sp.roll, sp.pitch, sp.yaw), "thrust-torque setpoint")
        controls = [_clip(sp.roll, -1, 1), _clip(sp.pitch, -1, 1), _clip(sp.yaw, -1, 1),
                    _clip(sp.thrust, 0, 1), 0.0, 0.0, 0.0, 0.0]
        return mavlink.MAVLink_set_actuator_control_target_message(
            time_boot_ms * 1000, 0, target_system, target_component, controls)
    if isinstance(sp, RatesSetpoint):
        _finite((sp.thrust, sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s),
                "rates setpoint")
        return mavlink.MAVLink_set_attitude_target_message(
            time_boot_ms, target_system, target_component, TYPE_MASK_RATES, LEVEL_QUAT,
            float(sp.roll_rate_rad_s), float(sp.pitch_rate_rad_s), float(sp.yaw_rate_rad_s),
            _clip(sp.thrust, 0, 1))
    if isinstance(sp, AttitudeSetpoint):
        q = np.asarray(sp.attitude_quat, dtype=float)
        _finite((sp.thrust, *q.tolist()), "attitude setpoint")
        n = float(np.linalg.norm(q))
        if n < 1e-6:
            raise NotFiniteSetpoint(f"attitude quaternion has zero norm: {q.tolist()}")
        q = q / n
        return mavlink.MAVLink_set_attitude_target_message(
            time_boot_ms, target_system, target_component, TYPE_MASK_ATTITUDE,
            [float(x) for x in q], 0.0, 0.0, 0.0, _clip(sp.thrust, 0, 1))
    raise TypeError(f"not a setpoint: {type(sp).__name__}")


def idle_setpoint(mode: str, yaw_rad: float = 0.0, thrust: float = 0.0) -> Setpoint:
    """The 'do nothing' setpoint of an output mode: level, no rates, ``thrust`` (0..1)."""
    if mode == "thrust-torque":
        return ThrustTorqueSetpoint(thrust=thrust, roll=0.0, pitch=0.0, yaw=0.0)
    if mode == "rates":
        return RatesSetpoint(thrust=thrust, roll_rate_rad_s=0.0, pitch_rate_rad_s=0.0,
                             yaw_rate_rad_s=0.0)
    if mode == "attitude":
        half = 0.5 * yaw_rad
        return AttitudeSetpoint(thrust=thrust,
                                attitude_quat=np.array([math.cos(half), 0.0, 0.0, math.sin(half)]))
    raise ValueError(f"unknown output mode {mode!r}")
