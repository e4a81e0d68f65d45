"""The quadrotor model of seed 000 in NED/FRD: allocation, mixing, state equation, linearization.

State z (12): ``x y z  phi theta psi  vx vy vz  p q r`` (m, rad, m/s world NED, rad/s body FRD).
Wrench input w (4): ``T Mx My Mz`` (collective thrust N along -body z, body torques N m FRD).
Rotor input u (n): rotor thrusts in N, numbered by the geometry (REFERENCE.md).
External force r and moment n (seed 000) are body-frame components (N, N m).
Linear drag (the vehicle's ``drag_linear_n_per_m_s`` k_v and ``drag_rotational_nm_per_rad_s``
k_w, zero by default) is one such r and n: r = -k_v R^T v (the world velocity seen in the body),
n = -k_w omega, as PX4's SIH applies them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from .config import STATE_NAMES, Rotor, VehicleParams
from .frames import euler_rates_matrix_inv, euler_to_rot

STATE_ORDER = STATE_NAMES
WRENCH_ORDER = ("T", "Mx", "My", "Mz")
N_STATES = 12
# Indices into the 12-state vector.
POS, ATT, VEL, RATE = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


# --- geometry and allocation ------------------------------------------------------------------


def rotor_layout(vehicle: VehicleParams) -> tuple[Rotor, ...]:
    """Rotor positions (FRD, m) and spins for the vehicle's geometry (REFERENCE.md numbering)."""
    l = vehicle.arm_length_m
    if vehicle.geometry == "plus":
        # Seed 000: 1 front, 2 left, 3 back, 4 right; Mz = sigma(-u1 + u2 - u3 + u4) in FRD,
        # so 2 and 4 spin counter-clockwise seen from above.
        return (Rotor(l, 0.0, -1), Rotor(0.0, -l, 1), Rotor(-l, 0.0, -1), Rotor(0.0, l, 1))
    if vehicle.geometry == "x":
        # PX4 quad-x: 1 front-right, 2 rear-left (CCW), 3 front-left, 4 rear-right (CW).
        a = l / math.sqrt(2.0)
        return (Rotor(a, a, 1), Rotor(-a, -a, 1), Rotor(a, -a, -1), Rotor(-a, a, -1))
    return vehicle.rotors


def allocation_matrix(vehicle: VehicleParams) -> np.ndarray:
    """G (4 x n): wrench [T, Mx, My, Mz] = G @ rotor thrusts.

    A rotor at (f, r) in FRD pushes -u along body z, so its moment is (f, r, 0) x (0, 0, -u)
    = (-r u, f u, 0); its drag torque is +sigma u about body z (down) when it spins
    counter-clockwise seen from above.
    """
    rotors = rotor_layout(vehicle)
    sigma = vehicle.torque_coefficient_m
    return np.array([
        [1.0] * len(rotors),
        [-r.right_m for r in rotors],
        [r.forward_m for r in rotors],
        [sigma * r.spin for r in rotors],
    ])


def max_torques(vehicle: VehicleParams) -> np.ndarray:
    """M_axis_max for Mx, My, Mz (N m): every rotor that pushes that way at u_max, others at 0."""
    G = allocation_matrix(vehicle)
    return vehicle.max_rotor_thrust_n * np.clip(G[1:], 0.0, None).sum(axis=1)


def max_collective_n(vehicle: VehicleParams) -> float:
    return vehicle.max_rotor_thrust_n * len(rotor_layout(vehicle))


@dataclass(frozen=True)
class Mixer:
    """Wrench -> rotor thrusts with the saturation priorities of REFERENCE.md (PX4's mixer).

    Roll and pitch torque are kept first, then collective thrust, then yaw: when the request
    does not fit in [0, u_max], collective is shifted, then roll/pitch scaled, and yaw is cut last.
    """

    G: np.ndarray
    G_pinv: np.ndarray
    u_max: float

    @classmethod
    def for_vehicle(cls, vehicle: VehicleParams) -> "Mixer":
        G = allocation_matrix(vehicle)
        return cls(G=G, G_pinv=np.linalg.pinv(G), u_max=vehicle.max_rotor_thrust_n)

    def unsaturated(self, wrench: np.ndarray) -> np.ndarray:
        return self.G_pinv @ wrench

    def _shift_interval(self, base: np.ndarray, d: np.ndarray) -> tuple[float, float]:
        """Interval of s with 0 <= base + s d <= u_max (empty when lo > hi)."""
        lo, hi = -math.inf, math.inf
        for b, di in zip(base, d):
            if di > 1e-12:
                lo, hi = max(lo, -b / di), min(hi, (self.u_max - b) / di)
            elif di < -1e-12:
                lo, hi = max(lo, (self.u_max - b) / di), min(hi, -b / di)
            elif not (0.0 <= b <= self.u_max):
                return math.inf, -math.inf
        return lo, hi

    def _largest_fitting_scale(self, b: np.ndarray, d: np.ndarray) -> float:
        """Largest alpha in [0, 1] for which some shift s puts alpha b + s d inside [0, u_max].

        With every d_i > 0 (collective raises every rotor) and c_i = b_i / d_i, a shift exists
        iff alpha (c_j - c_i) <= u_max / d_j for all pairs, which gives alpha in closed form.
        Other geometries fall back to bisection on the (monotone) feasibility.
        """
        if np.all(d > 1e-12):
            c = b / d
            gap = c[:, None] - c[None, :]                   # c_j - c_i, indexed [j, i]
            with np.errstate(divide="ignore"):
                bounds = np.where(gap > 0, self.u_max / (d[:, None] * gap), np.inf)
            return float(min(1.0, bounds.min()))
        a_lo, a_hi = 0.0, 1.0
        for _ in range(40):
            a = 0.5 * (a_lo + a_hi)
            lo, hi = self._shift_interval(a * b, d)
            a_lo, a_hi = (a, a_hi) if lo <= hi else (a_lo, a)
        return a_lo

    def mix(self, wrench: np.ndarray) -> np.ndarray:
        """Rotor thrusts (N) in [0, u_max] for the wrench [T, Mx, My, Mz]."""
        P = self.G_pinv
        t_dir = P[:, 0]
        u_rp = P[:, 1:3] @ wrench[1:3]
        u_yaw = P[:, 3] * wrench[3]
        lo, hi = self._shift_interval(u_rp, t_dir)
        if lo > hi:
            # Roll/pitch alone do not fit: scale them by the largest alpha that does.
            u_rp = self._largest_fitting_scale(u_rp, t_dir) * u_rp
            lo, hi = self._shift_interval(u_rp, t_dir)
        thrust = min(max(wrench[0], lo), hi)
        u = u_rp + thrust * t_dir
        lo, hi = self._shift_interval(u, u_yaw)
        k = min(max(1.0, lo), hi) if lo <= hi else 0.0
        k = min(max(k, 0.0), 1.0)
        return np.clip(u + k * u_yaw, 0.0, self.u_max)


# --- the state equation -----------------------------------------------------------------------


class QuadModel:
    """Seed 000 (1.11) in NED/FRD for one vehicle."""

    def __init__(self, vehicle: VehicleParams):
        self.vehicle = vehicle
        self.m = vehicle.mass_kg
        self.g = vehicle.gravity_m_s2
        self.I = np.diag(vehicle.inertia_kg_m2)
        self.I_inv = np.diag(1.0 / np.asarray(vehicle.inertia_kg_m2))
        self.G = allocation_matrix(vehicle)
        self.mixer = Mixer.for_vehicle(vehicle)
        self.kv = vehicle.drag_linear_n_per_m_s
        self.kw = vehicle.drag_rotational_nm_per_rad_s

    @property
    def n_rotors(self) -> int:
        return self.G.shape[1]

    def hover_wrench(self) -> np.ndarray:
        return np.array([self.m * self.g, 0.0, 0.0, 0.0])

    def hover_rotors(self) -> np.ndarray:
        """u* of seed 000 (2.1): the least-norm rotor thrusts that give the hover wrench."""
        return self.mixer.unsaturated(self.hover_wrench())

    def f_wrench(self, z: np.ndarray, w: np.ndarray, r: np.ndarray | None = None,
                 n: np.ndarray | None = None) -> np.ndarray:
        """dz/dt for state z, wrench w = [T, Mx, My, Mz], body force r and body moment n (both in
        addition to the vehicle's linear drag)."""
        phi, theta, psi = z[3], z[4], z[5]
        omega = z[RATE]
        R = euler_to_rot(phi, theta, psi)
        force_body = np.array([0.0, 0.0, -w[0]])
        if r is not None:
            force_body = force_body + r
        moment = np.asarray(w[1:4], dtype=float)
        if n is not None:
            moment = moment + n
        dz = np.empty(N_STATES)
        dz[POS] = z[VEL]
        dz[ATT] = euler_rates_matrix_inv(phi, theta) @ omega
        # Drag r = -k_v R^T v rotated back to the world is -k_v v.
        dz[VEL] = np.array([0.0, 0.0, self.g]) + (R @ force_body - self.kv * z[VEL]) / self.m
        dz[RATE] = self.I_inv @ (moment - self.kw * omega - np.cross(omega, self.I @ omega))
        return dz

    def f(self, z: np.ndarray, u: np.ndarray, r: np.ndarray | None = None,
          n: np.ndarray | None = None) -> np.ndarray:
        """dz/dt for rotor thrusts u (N), seed 000 (1.11)."""
        return self.f_wrench(z, self.G @ u, r, n)

    # --- linearization ------------------------------------------------------------------------

    def hover_linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """Analytic A (12x12) and B (12x4, wrench inputs) at hover, seed 000 (2.13)-(2.16) in NED.

        A = [[0, I6], [A22, 0]] with v_N' = -g theta, v_E' = +g phi; B = [[0], [B2]] with
        v_D' = -T/m and omega' = I^-1 M. The rotor-input B of (2.17) is B @ G.
        With linear drag the velocity block gains -k_v/m I and the rate block -k_w I^-1 (hover:
        v = omega = 0, so drag adds no other term); without drag this is the seed's A.
        """
        g, m = self.g, self.m
        A = np.zeros((N_STATES, N_STATES))
        A[0:6, 6:12] = np.eye(6)
        A[6, 4] = -g
        A[7, 3] = g
        A[VEL, VEL] = -self.kv / m * np.eye(3)
        A[RATE, RATE] = -self.kw * self.I_inv
        B = np.zeros((N_STATES, 4))
        B[8, 0] = -1.0 / m
        B[9:12, 1:4] = self.I_inv
        return A, B

    def numeric_linearization(self, z0: np.ndarray, w0: np.ndarray, eps: float = 1e-6,
                              ) -> tuple[np.ndarray, np.ndarray]:
        """Central-difference Jacobians df/dz and df/dw (wrench inputs) at any trim (z0, w0)."""
        z0 = np.asarray(z0, dtype=float)
        w0 = np.asarray(w0, dtype=float)
        A = np.zeros((N_STATES, N_STATES))
        B = np.zeros((N_STATES, len(w0)))
        for i in range(N_STATES):
            dz = np.zeros(N_STATES)
            dz[i] = eps
            A[:, i] = (self.f_wrench(z0 + dz, w0) - self.f_wrench(z0 - dz, w0)) / (2 * eps)
        for j in range(len(w0)):
            dw = np.zeros(len(w0))
            dw[j] = eps * max(1.0, abs(w0[j]))
            B[:, j] = (self.f_wrench(z0, w0 + dw) - self.f_wrench(z0, w0 - dw)) / (2 * dw[j])
        return A, B


# --- controllability --------------------------------------------------------------------------


@dataclass(frozen=True)
class Controllability:
    rank: int
    n_states: int
    lost_directions: tuple[dict[str, float], ...]

    @property
    def controllable(self) -> bool:
        return self.rank == self.n_states

    def describe(self) -> str:
        if self.controllable:
            return f"controllable (rank {self.rank} of {self.n_states})"
        parts = []
        for d in self.lost_directions:
            parts.append(" + ".join(f"{c:+.3g} {name}" for name, c in d.items()))
        return (f"NOT controllable: rank {self.rank} of {self.n_states}; uncontrollable directions: "
                + "; ".join(parts))


def controllability(A: np.ndarray, B: np.ndarray, names: tuple[str, ...] = STATE_ORDER,
                    tol: float = 1e-9) -> Controllability:
    """Rank of [B AB ... A^(n-1)B] (seed 000 (2.18)) and the state directions it cannot reach.

    The lost directions span the left null space of the controllability matrix: no input moves
    the state along them (for sigma = 0, yaw and yaw rate).
    """
    # Time-scaled (A/s, B/s: the same system on a clock s times faster) so that A^k B neither
    # blows up nor vanishes for fast poles (an inner-loop lag of 0.08 s gives 1/0.08^11 in
    # A^11 B); rank and lost directions do not change under time scaling.
    scale_s = max(1.0, float(np.linalg.norm(A, 2)))
    Wc = control.ctrb(A / scale_s, B / scale_s)
    U, s, _ = np.linalg.svd(Wc)
    scale = max(s[0], 1.0) if len(s) else 1.0
    rank = int(np.sum(s > tol * scale))
    lost = []
    for k in range(rank, A.shape[0]):
        v = U[:, k]
        v = v / v[np.argmax(np.abs(v))]
        lost.append({names[i]: float(c) for i, c in enumerate(v) if abs(c) > 1e-6})
    return Controllability(rank=rank, n_states=A.shape[0], lost_directions=tuple(lost))
