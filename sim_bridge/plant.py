"""The simulated quadrotor: a 6-DoF rigid body in NED/FRD with rotors, drag, wind and ground.

State (plain floats, for speed): position NED (m), velocity NED (m/s, world frame), unit
quaternion (w, x, y, z) body FRD -> world NED, body rates FRD (rad/s), and one thrust per rotor
(N). The body is integrated with classic RK4 at a fixed step (1 ms by default); the first-order
rotor lag is integrated exactly at the start of each step and held over it (zero-order hold).

Forces (world frame): gravity m g along +down, rotor thrust -T along body z, linear and quadratic
drag on the velocity relative to the air, the external body force r of seed 000 rotated to the
world. Moments (body): the allocation's torques, the external moment n, rotational drag, and the
gyroscopic term -omega x I omega.

The ground is the plane down = 0 (the home level). The vehicle rests on it and never falls
through it; touching it faster than ``crash_speed_m_s`` or tilted past ``crash_tilt_rad`` is a
crash, after which the plant is frozen.

Nothing here allocates numpy arrays per step: a step is a few hundred float operations.
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field


# Tilted past this on touching the ground is a crash (the [sim] crash_tilt_deg default).
CRASH_TILT_DEG = 70.0


@dataclass(frozen=True)
class PlantParams:
    """The physical truth the simulator integrates (may differ from the design model).

    ``alloc`` holds the allocation rows (T, Mx, My, Mz) as tuples over the rotors, the same
    matrix as offboard.model.allocation_matrix for the vehicle.
    """

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    gravity_m_s2: float
    alloc: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], tuple[float, ...]]
    max_rotor_thrust_n: float
    motor_time_constant_s: float = 0.0
    motor_scale: float = 1.0             # actual thrust = motor_scale * command
    drag_linear_n_per_m_s: float = 0.0
    drag_quadratic_n_per_m2_s2: float = 0.0
    drag_rotational_nm_per_rad_s: float = 0.0
    external_force_body_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    external_moment_body_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 2.0
    ground: bool = True
    crash_speed_m_s: float = 3.0
    crash_tilt_rad: float = math.radians(CRASH_TILT_DEG)
    physics_rate_hz: float = 1000.0

    @property
    def n_rotors(self) -> int:
        return len(self.alloc[0])


def plant_params_from_vehicle(vehicle, **overrides) -> PlantParams:
    """PlantParams for a VehicleParams (offboard.config), with the allocation of offboard.model."""
    from offboard.model import allocation_matrix

    G = allocation_matrix(vehicle)
    alloc = tuple(tuple(float(x) for x in row) for row in G)
    base = dict(mass_kg=vehicle.mass_kg, inertia_kg_m2=tuple(vehicle.inertia_kg_m2),
                gravity_m_s2=vehicle.gravity_m_s2, alloc=alloc,
                max_rotor_thrust_n=vehicle.max_rotor_thrust_n,
                motor_time_constant_s=vehicle.motor_time_constant_s,
                drag_linear_n_per_m_s=vehicle.drag_linear_n_per_m_s,
                drag_rotational_nm_per_rad_s=vehicle.drag_rotational_nm_per_rad_s)
    base.update(overrides)
    return PlantParams(**base)


@dataclass
class BodyState:
    """A snapshot of the rigid body (true or estimated). Units in the names; frames NED / FRD."""

    t_s: float = 0.0
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0
    qw: float = 1.0
    qx: float = 0.0
    qy: float = 0.0
    qz: float = 0.0
    p_rad_s: float = 0.0
    q_rad_s: float = 0.0
    r_rad_s: float = 0.0
    # Specific force in the body frame (what an accelerometer reads), m/s^2.
    acc_x_m_s2: float = 0.0
    acc_y_m_s2: float = 0.0
    acc_z_m_s2: float = 0.0

    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) 3-2-1 from the quaternion."""
        w, x, y, z = self.qw, self.qx, self.qy, self.qz
        phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        theta = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return phi, theta, psi

    def as_tuple(self) -> tuple[float, ...]:
        return (self.t_s, self.north_m, self.east_m, self.down_m, self.vn_m_s, self.ve_m_s,
                self.vd_m_s, self.qw, self.qx, self.qy, self.qz, self.p_rad_s, self.q_rad_s,
                self.r_rad_s)


class Plant:
    """Fixed-step 6-DoF integration. Call :meth:`set_rotor_commands` then :meth:`step`."""

    def __init__(self, params: PlantParams, seed: int = 0):
        self.params = params
        self.dt_s = 1.0 / params.physics_rate_hz
        self.rng = random.Random(seed)
        n = params.n_rotors
        self.t_s = 0.0
        self.steps = 0
        # Body state.
        self.pn = self.pe = self.pd = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.qw, self.qx, self.qy, self.qz = 1.0, 0.0, 0.0, 0.0
        self.p = self.q = self.r = 0.0
        self.rotor_n = [0.0] * n
        self.rotor_cmd_n = [0.0] * n
        self.gust = [0.0, 0.0, 0.0]
        self.on_ground = params.ground
        self.crashed = False
        self.crash_reason = ""
        self.last_impact_m_s = 0.0
        self._wrench = (0.0, 0.0, 0.0, 0.0)
        self._set_constants()

    def _set_constants(self) -> None:
        p = self.params
        self._m = p.mass_kg
        self._g = p.gravity_m_s2
        self._ix, self._iy, self._iz = p.inertia_kg_m2
        tau = p.motor_time_constant_s
        self._motor_alpha = 1.0 if tau <= 0.0 else 1.0 - math.exp(-self.dt_s / tau)
        self._u_max = p.max_rotor_thrust_n * p.motor_scale
        self._alloc_scaled = tuple(tuple(a * p.motor_scale for a in row) for row in p.alloc)
        self._gust_steps = max(1, int(round(0.01 / self.dt_s)))  # gusts updated at 100 Hz
        dtg = self._gust_steps * self.dt_s
        tc = max(p.gust_time_constant_s, 1e-3)
        self._gust_a = math.exp(-dtg / tc)
        self._gust_b = p.gust_std_m_s * math.sqrt(1.0 - self._gust_a ** 2)

    # --- inputs -------------------------------------------------------------------------------

    def set_rotor_commands(self, thrusts_n) -> None:
        """Commanded rotor thrusts (N, before the plant's motor scale); clipped to [0, u_max]."""
        u_max = self.params.max_rotor_thrust_n
        cmd = self.rotor_cmd_n
        for i, u in enumerate(thrusts_n):
            u = float(u)
            cmd[i] = 0.0 if not (u > 0.0) else (u_max if u > u_max else u)

    def set_state(self, north_m=0.0, east_m=0.0, down_m=0.0, vn=0.0, ve=0.0, vd=0.0,
                  quat=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), rotors_n=None) -> None:
        """Place the body (used by tests and to start in the air)."""
        self.pn, self.pe, self.pd = float(north_m), float(east_m), float(down_m)
        self.vn, self.ve, self.vd = float(vn), float(ve), float(vd)
        w, x, y, z = (float(c) for c in quat)
        nq = math.sqrt(w * w + x * x + y * y + z * z)
        self.qw, self.qx, self.qy, self.qz = w / nq, x / nq, y / nq, z / nq
        self.p, self.q, self.r = (float(c) for c in rates)
        if rotors_n is not None:
            self.rotor_n = [float(u) for u in rotors_n]
            self.rotor_cmd_n = list(self.rotor_n)
        self.on_ground = self.params.ground and self.pd >= 0.0

    # --- dynamics -----------------------------------------------------------------------------

    def wrench(self) -> tuple[float, float, float, float]:
        """Current [T, Mx, My, Mz] from the rotor thrusts (N, N m), motor scale applied."""
        u = self.rotor_n
        if len(u) == 4:
            u0, u1, u2, u3 = u
            out = []
            for a, b, c, d in self._alloc_scaled:
                out.append(a * u0 + b * u1 + c * u2 + d * u3)
            return out[0], out[1], out[2], out[3]
        return tuple(sum(a * b for a, b in zip(row, u)) for row in self._alloc_scaled)

    def derivative(self, vn, ve, vd, qw, qx, qy, qz, p, q, r, T, Mx, My, Mz, wn, we, wd):
        """Time derivative of (pos, vel, quat, rates) for a constant wrench and air velocity."""
        return (vn, ve, vd) + self._dynamics(T, Mx, My, Mz, wn, we, wd)(vn, ve, vd, qw, qx, qy, qz, p, q, r)

    def _dynamics(self, T, Mx, My, Mz, wn, we, wd):
        """f(vn, ve, vd, qw, qx, qy, qz, p, q, r) -> d(vel, quat, rates)/dt for this wrench and
        air velocity, on local floats: this is the simulator's inner loop."""
        m_inv, g = 1.0 / self._m, self._g
        ix, iy, iz = self._ix, self._iy, self._iz
        P = self.params
        fx0, fy0, fz0 = P.external_force_body_n
        fz0 -= T
        nx, ny, nz = P.external_moment_body_nm
        kl, kq, kr = P.drag_linear_n_per_m_s, P.drag_quadratic_n_per_m2_s2, P.drag_rotational_nm_per_rad_s
        drag = bool(kl or kq)
        Lx, Ly, Lz = Mx + nx, My + ny, Mz + nz
        # Gyroscopic term -omega x I omega, per unit inertia.
        cx, cy, cz = (iz - iy) / ix, (ix - iz) / iy, (iy - ix) / iz
        sqrt = math.sqrt

        def f(vn, ve, vd, qw, qx, qy, qz, p, q, r):
            xx, yy, zz = qx * qx, qy * qy, qz * qz
            xy, xz, yz = qx * qy, qx * qz, qy * qz
            wx, wy, wz = qw * qx, qw * qy, qw * qz
            # Body force (external r and thrust -T along body z) rotated to the world: R f.
            Fn = (1.0 - 2.0 * (yy + zz)) * fx0 + 2.0 * (xy - wz) * fy0 + 2.0 * (xz + wy) * fz0
            Fe = 2.0 * (xy + wz) * fx0 + (1.0 - 2.0 * (xx + zz)) * fy0 + 2.0 * (yz - wx) * fz0
            Fd = 2.0 * (xz - wy) * fx0 + 2.0 * (yz + wx) * fy0 + (1.0 - 2.0 * (xx + yy)) * fz0
            if drag:
                an, ae, ad = vn - wn, ve - we, vd - wd
                k = kl + kq * sqrt(an * an + ae * ae + ad * ad)
                Fn -= k * an
                Fe -= k * ae
                Fd -= k * ad
            return (Fn * m_inv, Fe * m_inv, g + Fd * m_inv,
                    0.5 * (-qx * p - qy * q - qz * r), 0.5 * (qw * p + qy * r - qz * q),
                    0.5 * (qw * q - qx * r + qz * p), 0.5 * (qw * r + qx * q - qy * p),
                    (Lx - kr * p) / ix - cx * q * r, (Ly - kr * q) / iy - cy * r * p,
                    (Lz - kr * r) / iz - cz * p * q)

        return f

    def step(self) -> None:
        """Advance one physics step (dt_s)."""
        if self.crashed:
            self.t_s = (self.steps + 1) * self.dt_s
            self.steps += 1
            return
        a = self._motor_alpha
        u, cmd = self.rotor_n, self.rotor_cmd_n
        for i in range(len(u)):
            u[i] += a * (cmd[i] - u[i])
        if self.params.gust_std_m_s > 0.0 and self.steps % self._gust_steps == 0:
            g = self.gust
            ga, gb, gauss = self._gust_a, self._gust_b, self.rng.gauss
            g[0] = ga * g[0] + gb * gauss(0.0, 1.0)
            g[1] = ga * g[1] + gb * gauss(0.0, 1.0)
            g[2] = ga * g[2] + gb * gauss(0.0, 1.0)
        T, Mx, My, Mz = self._wrench = self.wrench()
        w0, w1, w2 = self.params.wind_ned_m_s
        wn, we, wd = w0 + self.gust[0], w1 + self.gust[1], w2 + self.gust[2]
        self._rk4(T, Mx, My, Mz, wn, we, wd)
        self.steps += 1
        self.t_s = self.steps * self.dt_s
        if self.params.ground:
            self._ground_contact(T)

    def _rk4(self, T, Mx, My, Mz, wn, we, wd) -> None:
        """Classic RK4 on the body with the wrench and air velocity held over the step."""
        h = self.dt_s
        f = self._dynamics(T, Mx, My, Mz, wn, we, wd)
        sqrt = math.sqrt
        vn, ve, vd = self.vn, self.ve, self.vd
        qw, qx, qy, qz = self.qw, self.qx, self.qy, self.qz
        p, q, r = self.p, self.q, self.r
        h2 = 0.5 * h
        a1 = f(vn, ve, vd, qw, qx, qy, qz, p, q, r)
        a2 = f(vn + h2 * a1[0], ve + h2 * a1[1], vd + h2 * a1[2], qw + h2 * a1[3], qx + h2 * a1[4],
               qy + h2 * a1[5], qz + h2 * a1[6], p + h2 * a1[7], q + h2 * a1[8], r + h2 * a1[9])
        a3 = f(vn + h2 * a2[0], ve + h2 * a2[1], vd + h2 * a2[2], qw + h2 * a2[3], qx + h2 * a2[4],
               qy + h2 * a2[5], qz + h2 * a2[6], p + h2 * a2[7], q + h2 * a2[8], r + h2 * a2[9])
        a4 = f(vn + h * a3[0], ve + h * a3[1], vd + h * a3[2], qw + h * a3[3], qx + h * a3[4],
               qy + h * a3[5], qz + h * a3[6], p + h * a3[7], q + h * a3[8], r + h * a3[9])
        h6 = h / 6.0
        # Position: its derivative is the velocity at each stage.
        self.pn += h6 * (vn + 2.0 * (vn + h2 * a1[0]) + 2.0 * (vn + h2 * a2[0]) + (vn + h * a3[0]))
        self.pe += h6 * (ve + 2.0 * (ve + h2 * a1[1]) + 2.0 * (ve + h2 * a2[1]) + (ve + h * a3[1]))
        self.pd += h6 * (vd + 2.0 * (vd + h2 * a1[2]) + 2.0 * (vd + h2 * a2[2]) + (vd + h * a3[2]))
        self.vn = vn + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
        self.ve = ve + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
        self.vd = vd + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
        qw += h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
        qx += h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4])
        qy += h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5])
        qz += h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6])
        self.p = p + h6 * (a1[7] + 2.0 * (a2[7] + a3[7]) + a4[7])
        self.q = q + h6 * (a1[8] + 2.0 * (a2[8] + a3[8]) + a4[8])
        self.r = r + h6 * (a1[9] + 2.0 * (a2[9] + a3[9]) + a4[9])
        nq = 1.0 / sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self.qw, self.qx, self.qy, self.qz = qw * nq, qx * nq, qy * nq, qz * nq

    def tilt_rad(self) -> float:
        """Angle between body down and world down."""
        r22 = 1.0 - 2.0 * (self.qx * self.qx + self.qy * self.qy)
        return math.acos(max(-1.0, min(1.0, r22)))

    def _ground_contact(self, T: float) -> None:
        if self.pd < 0.0:
            self.on_ground = False
            return
        impact = self.vd
        tilt = self.tilt_rad()
        if not self.on_ground:
            self.last_impact_m_s = impact
        if impact > self.params.crash_speed_m_s:
            self._crash(f"ground impact at {impact:.1f} m/s")
        elif tilt > self.params.crash_tilt_rad:
            self._crash(f"ground contact tilted {math.degrees(tilt):.0f} deg")
        self.on_ground = True
        self.pd = 0.0
        r22 = 1.0 - 2.0 * (self.qx * self.qx + self.qy * self.qy)
        if self.crashed or T * r22 < self._m * self._g:
            # Resting on the legs: no sliding, level, only yaw kept.
            self.vn = self.ve = self.vd = 0.0
            self.p = self.q = self.r = 0.0
            yaw = math.atan2(2.0 * (self.qw * self.qz + self.qx * self.qy),
                             1.0 - 2.0 * (self.qy * self.qy + self.qz * self.qz))
            self.qw, self.qx, self.qy, self.qz = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
        elif self.vd > 0.0:
            self.vd = 0.0

    def _crash(self, reason: str) -> None:
        self.crashed = True
        self.crash_reason = reason
        self.rotor_n = [0.0] * len(self.rotor_n)
        self.rotor_cmd_n = [0.0] * len(self.rotor_n)

    # --- output -------------------------------------------------------------------------------

    def specific_force_body(self) -> tuple[float, float, float]:
        """Accelerometer reading (m/s^2, FRD): (total force - gravity) / m in the body frame."""
        if self.on_ground and self.vd == 0.0 and self.pd == 0.0 and not self._airborne_thrust():
            # Resting: the ground pushes up with m g.
            fx, fy, fz = self._gravity_body()
            return -fx, -fy, -fz
        d = self.derivative(self.vn, self.ve, self.vd, self.qw, self.qx, self.qy, self.qz,
                            self.p, self.q, self.r, *self._wrench, *self.params.wind_ned_m_s)
        an, ae, ad = d[3], d[4], d[5] - self._g
        return self._world_to_body(an, ae, ad)

    def _airborne_thrust(self) -> bool:
        return self._wrench[0] >= self._m * self._g

    def _gravity_body(self) -> tuple[float, float, float]:
        return self._world_to_body(0.0, 0.0, self._g)

    def _world_to_body(self, a, b, c) -> tuple[float, float, float]:
        w, x, y, z = self.qw, self.qx, self.qy, self.qz
        # R^T v.
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        return (r00 * a + r10 * b + r20 * c, r01 * a + r11 * b + r21 * c, r02 * a + r12 * b + r22 * c)

    def snapshot(self) -> BodyState:
        ax, ay, az = self.specific_force_body()
        return BodyState(self.t_s, self.pn, self.pe, self.pd, self.vn, self.ve, self.vd,
                         self.qw, self.qx, self.qy, self.qz, self.p, self.q, self.r, ax, ay, az)


@dataclass(frozen=True)
class EstimateParams:
    """What the reported estimate adds to the truth: white noise (1 sigma), constant bias, delay,
    and slow drifts (second-order Gauss-Markov, 1 sigma, one time constant) on the position, on
    the velocity and on the attitude, each independent: PX4's EKF2 on SIH is off the truth by
    about 0.1 m, 0.2 m/s and 1 degree of tilt with correlation times of 1-1.5 s, and its velocity
    is not the derivative of its position (ULog, vehicle_local_position and vehicle_attitude
    against their ``_groundtruth``)."""

    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    attitude_noise_rad: float = 0.0
    rate_noise_rad_s: float = 0.0
    position_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_s: float = 0.0
    position_drift_m: float = 0.0
    velocity_drift_m_s: float = 0.0
    drift_time_constant_s: float = 1.0
    attitude_drift_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)   # about north, east, down (world)


@dataclass
class Estimator:
    """The vehicle's estimate: the truth delayed, biased and noisy. Sampled once per control tick
    (sim time), so the same seed gives the same estimates whatever the wall clock does."""

    params: EstimateParams
    seed: int = 0
    history: deque = field(default_factory=deque)
    latest: BodyState = field(default_factory=BodyState)

    def __post_init__(self):
        self.rng = random.Random(self.seed + 0x5EED)
        self.drift = [0.0] * 6          # position (m) and velocity (m/s) drifts, NED
        self._drift_stage = [0.0] * 6   # the first lag of each drift
        self.attitude_drift = [0.0] * 3         # rad, small rotation about N, E, D (world)
        self._attitude_stage = [0.0] * 3
        self._drift_t_s: float | None = None

    @property
    def noisy(self) -> bool:
        p = self.params
        return bool(p.position_noise_m or p.velocity_noise_m_s or p.attitude_noise_rad
                    or p.rate_noise_rad_s or any(p.position_bias_m) or p.delay_s > 0.0
                    or p.position_drift_m or p.velocity_drift_m_s or any(p.attitude_drift_rad))

    def _advance_drift(self, t_s: float) -> None:
        """Second-order Gauss-Markov step to ``t_s``: white noise through two first-order lags of
        time constant tau (a = exp(-dt / tau)), scaled to 1 sigma. Smooth like an EKF's error:
        PX4's per-sample change of its position error is below 1 mm, which a first-order
        (random-walk-like) drift of the same sigma would exceed tenfold."""
        p = self.params
        last, self._drift_t_s = self._drift_t_s, t_s
        if last is None or t_s <= last:
            return
        a = math.exp(-(t_s - last) / p.drift_time_constant_s)
        # Two equal lags halve the variance of the first: the input is scaled by sqrt(2).
        k = math.sqrt(2.0 * (1.0 - a * a))
        g = self.rng.gauss
        # Each part draws only when it is on, so a table without it keeps its noise sequence.
        if p.position_drift_m or p.velocity_drift_m_s:
            d, stage = self.drift, self._drift_stage
            for i in range(6):
                sigma = p.position_drift_m if i < 3 else p.velocity_drift_m_s
                stage[i] = a * stage[i] + sigma * k * g(0.0, 1.0)
                d[i] = a * d[i] + (1.0 - a) * stage[i]
        if any(p.attitude_drift_rad):
            d, stage = self.attitude_drift, self._attitude_stage
            for i, sigma in enumerate(p.attitude_drift_rad):
                stage[i] = a * stage[i] + sigma * k * g(0.0, 1.0)
                d[i] = a * d[i] + (1.0 - a) * stage[i]

    def update(self, truth: BodyState) -> BodyState:
        p = self.params
        if not self.noisy:
            self.latest = truth
            return truth
        if p.delay_s > 0.0:
            self.history.append(truth)
            while len(self.history) > 1 and self.history[1].t_s <= truth.t_s - p.delay_s:
                self.history.popleft()
            base = self.history[0]
        else:
            base = truth
        g = self.rng.gauss
        sp, sv, sa, sr = p.position_noise_m, p.velocity_noise_m_s, p.attitude_noise_rad, p.rate_noise_rad_s
        self._advance_drift(truth.t_s)
        dn, de, dd, dvn, dve, dvd = self.drift
        bx, by, bz = p.position_bias_m
        bx, by, bz = bx + dn, by + de, bz + dd
        w, x, y, z = base.qw, base.qx, base.qy, base.qz
        if any(p.attitude_drift_rad):
            # The attitude drift turns the true attitude in the world frame: (1, drift/2) (x) q.
            ax, ay, az = (v / 2 for v in self.attitude_drift)
            w, x, y, z = (w - ax * x - ay * y - az * z, x + ax * w + ay * z - az * y,
                          y + ay * w - ax * z + az * x, z + az * w + ax * y - ay * x)
        # A small random rotation for attitude noise: q_est = q (x) (1, d/2).
        dx, dy, dz = g(0.0, sa) / 2, g(0.0, sa) / 2, g(0.0, sa) / 2
        qw = w - x * dx - y * dy - z * dz
        qx = x + w * dx + y * dz - z * dy
        qy = y + w * dy - x * dz + z * dx
        qz = z + w * dz + x * dy - y * dx
        nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        est = BodyState(
            truth.t_s, base.north_m + bx + g(0.0, sp), base.east_m + by + g(0.0, sp),
            base.down_m + bz + g(0.0, sp), base.vn_m_s + dvn + g(0.0, sv), base.ve_m_s + dve + g(0.0, sv),
            base.vd_m_s + dvd + g(0.0, sv), qw * nq, qx * nq, qy * nq, qz * nq,
            base.p_rad_s + g(0.0, sr), base.q_rad_s + g(0.0, sr), base.r_rad_s + g(0.0, sr),
            base.acc_x_m_s2, base.acc_y_m_s2, base.acc_z_m_s2)
        self.latest = est
        return est
