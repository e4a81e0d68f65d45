"""Frames and attitude: rotation matrices, Euler kinematics, quaternions, the z-up <-> NED map.

Conventions (REFERENCE.md): world frame local NED, body frame FRD, 3-2-1 (z-y-x) Euler angles
(phi roll, theta pitch, psi yaw, rad). ``R`` is seed 000's R_{C/E}: it maps body components to
world components, v_world = R @ v_body. Quaternions are (w, x, y, z), Hamilton, body -> world,
as MAVLink's ATTITUDE_QUATERNION and SET_ATTITUDE_TARGET.
"""
from __future__ import annotations

import math

import numpy as np

# Seed 000 is z-up (FLU body); NED/FRD is the rotation by pi about x: (x, y, z) -> (x, -y, -z).
# Applied to the 12-state [pos, euler, vel, rates] it flips the sign of every y and z component.
ZUP_TO_NED_STATE = np.diag([1.0, -1.0, -1.0] * 4)
# The wrench [T, Mx, My, Mz] flips the same way: thrust is a magnitude, My and Mz change sign.
ZUP_TO_NED_WRENCH = np.diag([1.0, 1.0, -1.0, -1.0])

# cos(theta) below this is treated as the Euler singularity at theta = +-pi/2.
GIMBAL_COS_MIN = 1e-6


class GimbalLockError(ValueError):
    """Euler kinematics asked for at theta = +-pi/2, where T^-1 (seed 000 (1.10)) does not exist."""


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_rot(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_{C/E} = R3(psi) R2(theta) R1(phi), seed 000 (1.3)-(1.4), written out for speed."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([
        [ct * cp, sf * st * cp - cf * sp, sf * sp + cf * st * cp],
        [ct * sp, cf * cp + sf * st * sp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ])


def rot_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`euler_to_rot`; theta in [-pi/2, pi/2]."""
    theta = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    phi = math.atan2(R[2, 1], R[2, 2])
    psi = math.atan2(R[1, 0], R[0, 0])
    return phi, theta, psi


def euler_rates_matrix(phi: float, theta: float) -> np.ndarray:
    """T of seed 000 (1.9): body rates = T @ Euler-angle rates."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0.0, -st], [0.0, cf, sf * ct], [0.0, -sf, cf * ct]])


def euler_rates_matrix_inv(phi: float, theta: float) -> np.ndarray:
    """T^-1 of seed 000 (1.10): Euler-angle rates = T^-1 @ body rates. Refuses at theta = +-pi/2."""
    ct = math.cos(theta)
    if abs(ct) < GIMBAL_COS_MIN:
        raise GimbalLockError(f"Euler kinematics undefined at theta = {theta:.6f} rad (cos theta = {ct:.2e}); "
                              "use the quaternion form")
    cf, sf = math.cos(phi), math.sin(phi)
    tt = math.tan(theta)
    return np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])


def euler_to_quat(phi: float, theta: float, psi: float) -> np.ndarray:
    """(w, x, y, z) of R3(psi) R2(theta) R1(phi)."""
    cf, sf = math.cos(phi / 2), math.sin(phi / 2)
    ct, st = math.cos(theta / 2), math.sin(theta / 2)
    cp, sp = math.cos(psi / 2), math.sin(psi / 2)
    return np.array([
        cf * ct * cp + sf * st * sp,
        sf * ct * cp - cf * st * sp,
        cf * st * cp + sf * ct * sp,
        cf * ct * sp - sf * st * cp,
    ])


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    w, x, y, z = q
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return phi, theta, psi


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_derivative(q: np.ndarray, omega_body: np.ndarray) -> np.ndarray:
    """dq/dt = 1/2 q (x) (0, omega) for body rates omega (rad/s, FRD)."""
    return 0.5 * quat_multiply(q, np.array([0.0, omega_body[0], omega_body[1], omega_body[2]]))


def wrap_pi(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))
