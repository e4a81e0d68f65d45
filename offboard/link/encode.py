"""Setpoints to MAVLink messages, one encoder per output mode (REFERENCE.md "Normalized setpoints").

Pure functions: a :mod:`offboard.state` setpoint in, its wire fields (:func:`wire_setpoint`, the
one place setpoints are checked and clipped) out, as a pymavlink message object
(:func:`encode_setpoint`) or as the frame's bytes (:func:`setpoint_frame`, the loop's lean path).
No I/O here.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import fastpath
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


def wire_setpoint(sp: Setpoint) -> tuple[int, tuple]:
    """(message id, wire fields) of ``sp``: thrust clipped to [0, 1], torques to [-1, 1];
    SET_ACTUATOR_CONTROL_TARGET's fields are (controls,), SET_ATTITUDE_TARGET's (type_mask,
    quaternion, roll rate, pitch rate, yaw rate, thrust).

    Raises :class:`NotFiniteSetpoint` on NaN/inf, so a bad computation never reaches the vehicle.
    """
    if isinstance(sp, ThrustTorqueSetpoint):
        _finite((sp.thrust, sp.roll, sp.pitch, sp.yaw), "thrust-torque setpoint")
        controls = (_clip(sp.roll, -1, 1), _clip(sp.pitch, -1, 1), _clip(sp.yaw, -1, 1),
                    _clip(sp.thrust, 0, 1), 0.0, 0.0, 0.0, 0.0)
        return mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, (controls,)
    if isinstance(sp, RatesSetpoint):
        _finite((sp.thrust, sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s),
                "rates setpoint")
        return mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, (
            TYPE_MASK_RATES, LEVEL_QUAT, float(sp.roll_rate_rad_s), float(sp.pitch_rate_rad_s),
            float(sp.yaw_rate_rad_s), _clip(sp.thrust, 0, 1))
    if isinstance(sp, AttitudeSetpoint):
        q = [float(x) for x in sp.attitude_quat]
        _finite((sp.thrust, *q), "attitude setpoint")
        n = math.sqrt(sum(x * x for x in q))
        if n < 1e-6:
            raise NotFiniteSetpoint(f"attitude quaternion has zero norm: {q}")
        return mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, (
            TYPE_MASK_ATTITUDE, tuple(x / n for x in q), 0.0, 0.0, 0.0, _clip(sp.thrust, 0, 1))
    raise TypeError(f"not a setpoint: {type(sp).__name__}")


def encode_setpoint(sp: Setpoint, target_system: int, target_component: int,
                    time_boot_ms: int = 0) -> mavlink.MAVLink_message:
    """The pymavlink message for ``sp`` (see :func:`wire_setpoint`), ready to be packed by any link."""
    time_boot_ms = int(time_boot_ms) & 0xFFFFFFFF
    msg_id, f = wire_setpoint(sp)
    if msg_id == mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
        return mavlink.MAVLink_set_actuator_control_target_message(
            time_boot_ms * 1000, 0, target_system, target_component, list(f[0]))
    return mavlink.MAVLink_set_attitude_target_message(time_boot_ms, target_system, target_component,
                                                       f[0], list(f[1]), *f[2:])


def setpoint_frame(sp: Setpoint, target_system: int, target_component: int, time_boot_ms: int,
                   seq: int, source_system: int, source_component: int) -> tuple[str, bytes]:
    """(message name, unsigned MAVLink 2 frame) for ``sp``: the bytes pymavlink packs from
    :func:`encode_setpoint`, through the lean encoder (offboard.link.fastpath)."""
    time_boot_ms = int(time_boot_ms) & 0xFFFFFFFF
    msg_id, f = wire_setpoint(sp)
    if msg_id == mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
        return "SET_ACTUATOR_CONTROL_TARGET", fastpath.encode_set_actuator_control_target(
            time_boot_ms * 1000, 0, target_system, target_component, f[0], seq, source_system,
            source_component)
    return "SET_ATTITUDE_TARGET", fastpath.encode_set_attitude_target(
        time_boot_ms, target_system, target_component, f[0], f[1], *f[2:], seq, source_system,
        source_component)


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
