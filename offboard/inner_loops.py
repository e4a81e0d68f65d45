"""The gains of the simulated flight stack's cascade (PX4-like), one owner for sim_bridge's
:class:`sim_bridge.flight_stack.Cascade` and offboard's batch simulator.

They follow from the NOMINAL vehicle's motor lag: the rate loop's bandwidth well inside the motor
lag (phase margin about 50 deg), each outer loop about 4x slower. Gains are per second (rate loop:
rad/s^2 per rad/s, scaled by the inertia into torque), integrals per second squared.
"""
from __future__ import annotations

from dataclasses import dataclass

MAX_RATE_GAIN = 20.0            # 1/s: the rate loop never faster than this
RATE_INTEGRAL_LIMIT = 5.0       # rad/s^2: clamp of the rate integrator (per unit inertia)


@dataclass(frozen=True)
class CascadeGains:
    k_rate: float
    ki_rate: float
    k_att: float
    k_att_yaw: float
    k_vel_xy: float
    ki_vel_xy: float
    k_vel_z: float
    ki_vel_z: float
    k_pos_xy: float
    k_pos_z: float


def cascade_gains(motor_time_constant_s: float) -> CascadeGains:
    """The cascade's gains for a nominal motor time constant (s)."""
    tau = motor_time_constant_s
    k_rate = min(MAX_RATE_GAIN, 0.8 / tau) if tau > 0 else MAX_RATE_GAIN
    k_att = k_rate / 4.0
    k_vel_xy, k_vel_z = 0.35 * k_att, 0.6 * k_att
    return CascadeGains(k_rate=k_rate, ki_rate=0.3 * k_rate, k_att=k_att, k_att_yaw=k_att / 2.0,
                        k_vel_xy=k_vel_xy, ki_vel_xy=0.05 * k_att, k_vel_z=k_vel_z,
                        ki_vel_z=0.15 * k_att, k_pos_xy=0.5 * k_vel_xy, k_pos_z=0.35 * k_vel_z)
