"""The full nonlinear closed loop vectorised over trials: plant, estimate, flight stack, controller.

One :class:`BatchClosedLoop` flies N vehicles at once, each a column of every array. It is the same
physics as sim_bridge's plant (quaternion rigid body in NED/FRD integrated with classic RK4 at the
physics rate, first-order rotor lag integrated exactly and held over a step, linear and quadratic
drag on the air-relative velocity, steady wind plus first-order Markov gusts updated at 100 Hz,
external body force and moment, gyroscopic term), the same estimate (the truth delayed by whole
control periods, biased and noisy), the same simulated flight stack (for rates and attitude
setpoints its PX4-like attitude and rate loops and mixer; for thrust-torque setpoints its mixer)
and the same control law as :class:`offboard.controller.Controller`, whose precomputed constants
(K, u_trim, limits, clamps, integral bounds, mixer) it reads, so there is one owner for each.

What is vectorised differs from the scalar code only in round-off (``tests/test_batch_sim.py``
flies one trial step by step against sim_bridge's Plant + Estimator + Cascade and the scalar
Controller). Two things are deliberately narrower than sim_bridge:

- A trial starts in the air and flies a reference (no take-off or landing); touching the ground
  (down >= 0, the home level) ends it as a crash.
- The wire is not modelled: setpoints stay float64 (pymavlink's float32 adds ~1e-7 relative).

Each trial may differ in every physical parameter (:class:`TrialParams`), including the true rotor
geometry (allocation) and a thrust scale per rotor. The plant kernel runs on numpy
(:func:`rk4_step_numpy`) or compiled (``backend="numba"``: :func:`rk4_steps_numba`, the same
arithmetic in the same order, per trial). ``backend="fused"`` (the ``"auto"`` choice when numba is
installed) flies the whole loop in one compiled kernel per control tick (:mod:`offboard.batch_fused`);
the numpy path here stays the reference it is tested against.
"""
from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass

import numpy as np

from .controller import SAT_TOL, Controller
from .inner_loops import RATE_INTEGRAL_LIMIT, cascade_gains
from .model import allocation_matrix

GUST_UPDATE_S = 0.01          # gusts are redrawn at 100 Hz, as sim_bridge's plant
# Plant state rows: position NED, velocity NED, quaternion (w, x, y, z), body rates FRD.
PN, PE, PD, VN, VE, VD, QW, QX, QY, QZ, P, Q, R = range(13)
N_BODY = 13


@dataclass(frozen=True)
class TrialParams:
    """The physical truth of N trials (one column each). SI units; frames NED / FRD.

    ``alloc`` is the true allocation (4 x n rows T, Mx, My, Mz over the rotors) of each trial,
    ``rotor_scale`` the thrust each rotor really gives per newton commanded (sim_bridge's
    ``motor_scale``, per rotor). ``delay_s`` is the estimate's delay; it acts in whole control
    periods, as sim_bridge's estimator (the newest truth sample at least ``delay_s`` old).
    """

    mass_kg: np.ndarray                       # (N,)
    inertia_kg_m2: np.ndarray                 # (N, 3)
    alloc: np.ndarray                         # (N, 4, n)
    rotor_scale: np.ndarray                   # (N, n)
    motor_time_constant_s: np.ndarray         # (N,)
    drag_linear_n_per_m_s: np.ndarray         # (N,)
    drag_quadratic_n_per_m2_s2: np.ndarray    # (N,)
    drag_rotational_nm_per_rad_s: np.ndarray  # (N,)
    external_force_body_n: np.ndarray         # (N, 3)
    external_moment_body_nm: np.ndarray       # (N, 3)
    wind_ned_m_s: np.ndarray                  # (N, 3)
    gust_std_m_s: np.ndarray                  # (N,)
    gust_time_constant_s: np.ndarray          # (N,)
    position_noise_m: np.ndarray              # (N,)
    velocity_noise_m_s: np.ndarray            # (N,)
    attitude_noise_rad: np.ndarray            # (N,)
    rate_noise_rad_s: np.ndarray              # (N,)
    position_bias_m: np.ndarray               # (N, 3)
    delay_s: np.ndarray                       # (N,)

    @property
    def n(self) -> int:
        return int(self.mass_kg.shape[0])

    @classmethod
    def nominal(cls, vehicle, n: int, **overrides) -> "TrialParams":
        """N copies of the design vehicle (no drag, wind or noise); ``overrides`` replace fields
        (scalars and short vectors are broadcast to every trial)."""
        G = allocation_matrix(vehicle)
        nr = G.shape[1]
        base = dict(
            mass_kg=vehicle.mass_kg, inertia_kg_m2=np.asarray(vehicle.inertia_kg_m2, float),
            alloc=G, rotor_scale=np.ones(nr), motor_time_constant_s=vehicle.motor_time_constant_s,
            drag_linear_n_per_m_s=0.0, drag_quadratic_n_per_m2_s2=0.0, drag_rotational_nm_per_rad_s=0.0,
            external_force_body_n=np.zeros(3), external_moment_body_nm=np.zeros(3),
            wind_ned_m_s=np.zeros(3), gust_std_m_s=0.0, gust_time_constant_s=2.0,
            position_noise_m=0.0, velocity_noise_m_s=0.0, attitude_noise_rad=0.0, rate_noise_rad_s=0.0,
            position_bias_m=np.zeros(3), delay_s=0.0)
        unknown = set(overrides) - set(base)
        if unknown:
            raise TypeError(f"unknown trial parameters: {', '.join(sorted(unknown))}")
        base.update(overrides)
        shapes = {"inertia_kg_m2": (3,), "alloc": (4, nr), "rotor_scale": (nr,), "external_force_body_n": (3,),
                  "external_moment_body_nm": (3,), "wind_ned_m_s": (3,), "position_bias_m": (3,)}
        out = {}
        for k, v in base.items():
            shape = shapes.get(k, ())
            a = np.asarray(v, dtype=float)
            out[k] = np.ascontiguousarray(np.broadcast_to(a, (n,) + shape), dtype=float)
        return cls(**out)

    def take(self, idx) -> "TrialParams":
        """The trials ``idx`` (an index array or slice) as their own TrialParams."""
        return TrialParams(**{k: np.ascontiguousarray(getattr(self, k)[idx]) for k in self.__dataclass_fields__})


# --- the plant ------------------------------------------------------------------------------------


@dataclass
class PlantConstants:
    """Per-trial constants of the rigid body, precomputed once (arrays (N,) unless noted)."""

    m_inv: np.ndarray
    g: float
    ix: np.ndarray
    iy: np.ndarray
    iz: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    cz: np.ndarray
    kl: np.ndarray
    kq: np.ndarray
    kr: np.ndarray
    fx0: np.ndarray
    fy0: np.ndarray
    fz0: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    alloc_scaled: np.ndarray        # (4, n, N): rows T Mx My Mz, columns rotors, motor scale applied
    motor_alpha: np.ndarray
    gust_a: np.ndarray
    gust_b: np.ndarray
    wind: np.ndarray                # (3, N)
    has_external_force: bool
    has_quadratic_drag: bool


def plant_constants(tp: TrialParams, gravity_m_s2: float, dt_s: float) -> PlantConstants:
    ix, iy, iz = (np.ascontiguousarray(tp.inertia_kg_m2[:, i]) for i in range(3))
    tau = tp.motor_time_constant_s
    with np.errstate(divide="ignore", over="ignore"):
        alpha = np.where(tau <= 0.0, 1.0, 1.0 - np.exp(-dt_s / np.where(tau > 0, tau, 1.0)))
    gust_steps = max(1, int(round(GUST_UPDATE_S / dt_s)))
    tc = np.maximum(tp.gust_time_constant_s, 1e-3)
    ga = np.exp(-(gust_steps * dt_s) / tc)
    gb = tp.gust_std_m_s * np.sqrt(1.0 - ga ** 2)
    f = tp.external_force_body_n
    mo = tp.external_moment_body_nm
    alloc_scaled = np.ascontiguousarray(np.transpose(tp.alloc * tp.rotor_scale[:, None, :], (1, 2, 0)))
    return PlantConstants(
        m_inv=1.0 / tp.mass_kg, g=float(gravity_m_s2), ix=ix, iy=iy, iz=iz,
        cx=(iz - iy) / ix, cy=(ix - iz) / iy, cz=(iy - ix) / iz,
        kl=tp.drag_linear_n_per_m_s.copy(), kq=tp.drag_quadratic_n_per_m2_s2.copy(),
        kr=tp.drag_rotational_nm_per_rad_s.copy(),
        fx0=np.ascontiguousarray(f[:, 0]), fy0=np.ascontiguousarray(f[:, 1]), fz0=np.ascontiguousarray(f[:, 2]),
        nx=np.ascontiguousarray(mo[:, 0]), ny=np.ascontiguousarray(mo[:, 1]), nz=np.ascontiguousarray(mo[:, 2]),
        alloc_scaled=alloc_scaled, motor_alpha=alpha, gust_a=ga, gust_b=gb,
        wind=np.ascontiguousarray(tp.wind_ned_m_s.T),
        has_external_force=bool(np.any(f != 0.0)), has_quadratic_drag=bool(np.any(tp.drag_quadratic_n_per_m2_s2 != 0.0)))


def _derivative(c: PlantConstants, T, Lx, Ly, Lz, wn, we, wd, vn, ve, vd, qw, qx, qy, qz, p, q, r):
    """d(vel, quat, rates)/dt of sim_bridge.plant.Plant._dynamics, term by term in its order."""
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    fz0 = c.fz0 - T
    if c.has_external_force:
        fx0, fy0 = c.fx0, c.fy0
        Fn = (1.0 - 2.0 * (yy + zz)) * fx0 + 2.0 * (xy - wz) * fy0 + 2.0 * (xz + wy) * fz0
        Fe = 2.0 * (xy + wz) * fx0 + (1.0 - 2.0 * (xx + zz)) * fy0 + 2.0 * (yz - wx) * fz0
        Fd = 2.0 * (xz - wy) * fx0 + 2.0 * (yz + wx) * fy0 + (1.0 - 2.0 * (xx + yy)) * fz0
    else:  # 0 * a + 0 * b + c == c exactly: the same numbers as the full sum
        Fn = 2.0 * (xz + wy) * fz0
        Fe = 2.0 * (yz - wx) * fz0
        Fd = (1.0 - 2.0 * (xx + yy)) * fz0
    an, ae, ad = vn - wn, ve - we, vd - wd
    k = c.kl + c.kq * np.sqrt(an * an + ae * ae + ad * ad) if c.has_quadratic_drag else c.kl
    Fn = Fn - k * an
    Fe = Fe - k * ae
    Fd = Fd - k * ad
    m_inv = c.m_inv
    return (Fn * m_inv, Fe * m_inv, c.g + Fd * m_inv,
            0.5 * (-qx * p - qy * q - qz * r), 0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q - qx * r + qz * p), 0.5 * (qw * r + qx * q - qy * p),
            (Lx - c.kr * p) / c.ix - c.cx * q * r, (Ly - c.kr * q) / c.iy - c.cy * r * p,
            (Lz - c.kr * r) / c.iz - c.cz * p * q)


def rk4_step_numpy(c: PlantConstants, x: np.ndarray, rotors: np.ndarray, cmd: np.ndarray, gust: np.ndarray,
                   h: float) -> None:
    """One physics step of every trial in place: rotor lag, wrench, RK4 on the body (numpy).

    ``x`` (13, N) body state, ``rotors`` / ``cmd`` (n, N) rotor thrusts and commands (N),
    ``gust`` (3, N) current gust (m/s)."""
    rotors += c.motor_alpha * (cmd - rotors)
    A = c.alloc_scaled
    n = rotors.shape[0]
    W = []
    for row in range(4):
        acc = A[row, 0] * rotors[0]
        for j in range(1, n):
            acc = acc + A[row, j] * rotors[j]
        W.append(acc)
    T, Mx, My, Mz = W
    Lx, Ly, Lz = Mx + c.nx, My + c.ny, Mz + c.nz
    wn, we, wd = c.wind[0] + gust[0], c.wind[1] + gust[1], c.wind[2] + gust[2]
    vn, ve, vd, qw, qx, qy, qz, p, q, r = x[3:]
    h2 = 0.5 * h

    def f(*s):
        return _derivative(c, T, Lx, Ly, Lz, wn, we, wd, *s)

    s1 = (vn, ve, vd, qw, qx, qy, qz, p, q, r)
    a1 = f(*s1)
    s2 = tuple(si + h2 * ai for si, ai in zip(s1, a1))
    a2 = f(*s2)
    s3 = tuple(si + h2 * ai for si, ai in zip(s1, a2))
    a3 = f(*s3)
    s4 = tuple(si + h * ai for si, ai in zip(s1, a3))
    a4 = f(*s4)
    h6 = h / 6.0
    for i in range(3):
        x[i] += h6 * (s1[i] + 2.0 * s2[i] + 2.0 * s3[i] + s4[i])
    new = [s1[i] + h6 * (a1[i] + 2.0 * (a2[i] + a3[i]) + a4[i]) for i in range(10)]
    qw, qx, qy, qz = new[3:7]
    nq = 1.0 / np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    x[3], x[4], x[5] = new[0], new[1], new[2]
    x[6], x[7], x[8], x[9] = qw * nq, qx * nq, qy * nq, qz * nq
    x[10], x[11], x[12] = new[7], new[8], new[9]


# The compiled kernel (numba): compiled on first use, so that importing this module (and every
# `offboard` command) does not pay for importing numba.
_numba_found = importlib.util.find_spec("numba") is not None
_compiled = None


def _deriv1(vn, ve, vd, qw, qx, qy, qz, p, q, r, fx0, fy0, fz0, wn, we, wd, kl, kq, kr, m_inv, g,
            Lx, Ly, Lz, ix, iy, iz, cx, cy, cz):  # pragma: no cover - compiled
    """One trial's derivative, term by term as sim_bridge.plant.Plant._dynamics."""
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    Fn = (1.0 - 2.0 * (yy + zz)) * fx0 + 2.0 * (xy - wz) * fy0 + 2.0 * (xz + wy) * fz0
    Fe = 2.0 * (xy + wz) * fx0 + (1.0 - 2.0 * (xx + zz)) * fy0 + 2.0 * (yz - wx) * fz0
    Fd = 2.0 * (xz - wy) * fx0 + 2.0 * (yz + wx) * fy0 + (1.0 - 2.0 * (xx + yy)) * fz0
    an, ae, ad = vn - wn, ve - we, vd - wd
    k = kl + kq * math.sqrt(an * an + ae * ae + ad * ad)
    Fn -= k * an
    Fe -= k * ae
    Fd -= k * ad
    return (Fn * m_inv, Fe * m_inv, g + Fd * m_inv,
            0.5 * (-qx * p - qy * q - qz * r), 0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q - qx * r + qz * p), 0.5 * (qw * r + qx * q - qy * p),
            (Lx - kr * p) / ix - cx * q * r, (Ly - kr * q) / iy - cy * r * p,
            (Lz - kr * r) / iz - cz * p * q)


def _rk4_kernel(x, rotors, cmd, gust, h, m_inv, g, ix, iy, iz, cx, cy, cz, kl, kq, kr, fx0, fy0, fzx,
                nx, ny, nz, A, alpha, wind, steps):  # pragma: no cover - compiled
    """``steps`` physics steps of every trial in place (gusts held): sim_bridge's Plant.step
    per trial, on local floats."""
    for i in range(x.shape[1]):
        _rk4_trial(x, rotors, cmd, gust, i, h, m_inv, g, ix, iy, iz, cx, cy, cz, kl, kq, kr, fx0, fy0, fzx,
                   nx, ny, nz, A, alpha, wind, steps)


def _rk4_trial(x, rotors, cmd, gust, i, h, m_inv, g, ix, iy, iz, cx, cy, cz, kl, kq, kr, fx0, fy0, fzx,
               nx, ny, nz, A, alpha, wind, steps):  # pragma: no cover - compiled
    """``steps`` physics steps of trial ``i`` (column i of every array) in place, gusts held: the
    one copy of the plant's arithmetic the compiled kernels share."""
    nr = rotors.shape[0]
    h2 = 0.5 * h
    h6 = h / 6.0
    wn = wind[0, i] + gust[0, i]
    we = wind[1, i] + gust[1, i]
    wd = wind[2, i] + gust[2, i]
    pn, pe, pd = x[0, i], x[1, i], x[2, i]
    vn, ve, vd = x[3, i], x[4, i], x[5, i]
    qw, qx, qy, qz = x[6, i], x[7, i], x[8, i], x[9, i]
    p, q, r = x[10, i], x[11, i], x[12, i]
    c = (fx0[i], fy0[i], 0.0, wn, we, wd, kl[i], kq[i], kr[i], m_inv[i], g)
    for _ in range(steps):
        T = Mx = My = Mz = 0.0
        for j in range(nr):
            u = rotors[j, i] + alpha[i] * (cmd[j, i] - rotors[j, i])
            rotors[j, i] = u
            if j == 0:
                T, Mx, My, Mz = A[0, 0, i] * u, A[1, 0, i] * u, A[2, 0, i] * u, A[3, 0, i] * u
            else:
                T += A[0, j, i] * u
                Mx += A[1, j, i] * u
                My += A[2, j, i] * u
                Mz += A[3, j, i] * u
        fz = fzx[i] - T
        Lx, Ly, Lz = Mx + nx[i], My + ny[i], Mz + nz[i]
        a1 = _deriv1(vn, ve, vd, qw, qx, qy, qz, p, q, r, c[0], c[1], fz, c[3], c[4], c[5], c[6], c[7],
                     c[8], c[9], c[10], Lx, Ly, Lz, ix[i], iy[i], iz[i], cx[i], cy[i], cz[i])
        a2 = _deriv1(vn + h2 * a1[0], ve + h2 * a1[1], vd + h2 * a1[2], qw + h2 * a1[3], qx + h2 * a1[4],
                     qy + h2 * a1[5], qz + h2 * a1[6], p + h2 * a1[7], q + h2 * a1[8], r + h2 * a1[9],
                     c[0], c[1], fz, c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], Lx, Ly, Lz,
                     ix[i], iy[i], iz[i], cx[i], cy[i], cz[i])
        a3 = _deriv1(vn + h2 * a2[0], ve + h2 * a2[1], vd + h2 * a2[2], qw + h2 * a2[3], qx + h2 * a2[4],
                     qy + h2 * a2[5], qz + h2 * a2[6], p + h2 * a2[7], q + h2 * a2[8], r + h2 * a2[9],
                     c[0], c[1], fz, c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], Lx, Ly, Lz,
                     ix[i], iy[i], iz[i], cx[i], cy[i], cz[i])
        a4 = _deriv1(vn + h * a3[0], ve + h * a3[1], vd + h * a3[2], qw + h * a3[3], qx + h * a3[4],
                     qy + h * a3[5], qz + h * a3[6], p + h * a3[7], q + h * a3[8], r + h * a3[9],
                     c[0], c[1], fz, c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], Lx, Ly, Lz,
                     ix[i], iy[i], iz[i], cx[i], cy[i], cz[i])
        pn += h6 * (vn + 2.0 * (vn + h2 * a1[0]) + 2.0 * (vn + h2 * a2[0]) + (vn + h * a3[0]))
        pe += h6 * (ve + 2.0 * (ve + h2 * a1[1]) + 2.0 * (ve + h2 * a2[1]) + (ve + h * a3[1]))
        pd += h6 * (vd + 2.0 * (vd + h2 * a1[2]) + 2.0 * (vd + h2 * a2[2]) + (vd + h * a3[2]))
        vn = vn + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
        ve = ve + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
        vd = vd + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
        qw += h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
        qx += h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4])
        qy += h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5])
        qz += h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6])
        p = p + h6 * (a1[7] + 2.0 * (a2[7] + a3[7]) + a4[7])
        q = q + h6 * (a1[8] + 2.0 * (a2[8] + a3[8]) + a4[8])
        r = r + h6 * (a1[9] + 2.0 * (a2[9] + a3[9]) + a4[9])
        nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * nq, qx * nq, qy * nq, qz * nq
    x[0, i], x[1, i], x[2, i] = pn, pe, pd
    x[3, i], x[4, i], x[5, i] = vn, ve, vd
    x[6, i], x[7, i], x[8, i], x[9, i] = qw, qx, qy, qz
    x[10, i], x[11, i], x[12, i] = p, q, r


def _numba_kernel():
    """_rk4_kernel compiled (with _deriv1 inlined into it), once per process; numba's cache keeps
    the machine code between processes."""
    global _compiled, _deriv1, _rk4_trial
    if _compiled is None:
        import numba

        _deriv1 = numba.njit(cache=True, fastmath=False, inline="always")(_deriv1)
        _rk4_trial = numba.njit(cache=True, fastmath=False, inline="always")(_rk4_trial)
        _compiled = numba.njit(cache=True, fastmath=False)(_rk4_kernel)
    return _compiled


def rk4_steps_numba(c: PlantConstants, x, rotors, cmd, gust, h: float, steps: int) -> None:
    """``steps`` physics steps in place with the compiled kernel (gusts held over them)."""
    _numba_kernel()(x, rotors, cmd, gust, h, c.m_inv, c.g, c.ix, c.iy, c.iz, c.cx, c.cy, c.cz, c.kl, c.kq,
                c.kr, c.fx0, c.fy0, c.fz0, c.nx, c.ny, c.nz, c.alloc_scaled, c.motor_alpha, c.wind, steps)


# numpy: everything in numpy over trials (the reference); numba: the plant's RK4 compiled, the
# rest numpy; fused: one compiled kernel per control tick for the whole loop (offboard.batch_fused).
BACKENDS = ("auto", "numpy", "numba", "fused")


def resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r} (one of {', '.join(BACKENDS)})")
    if backend == "auto":
        return "fused" if _numba_found else "numpy"
    if backend in ("numba", "fused") and not _numba_found:
        raise ValueError(f"backend {backend!r} needs the numba package (pip install numba)")
    return backend


# --- the mixer (offboard.model.Mixer's rules, per trial) -----------------------------------------


class BatchMixer:
    """:class:`offboard.model.Mixer` over trials: the plain pseudo-inverse where every rotor fits
    (the scalar fast path of Controller._mix and Cascade.mix), the saturation priorities
    (roll/pitch, then collective, then yaw) elsewhere."""

    def __init__(self, mixer):
        self.mixer = mixer
        self.P = np.asarray(mixer.G_pinv, dtype=float)
        self.u_max = float(mixer.u_max)
        self.t_dir = self.P[:, 0]
        self.closed_form = bool(np.all(self.t_dir > 1e-12))

    def mix(self, W: np.ndarray) -> np.ndarray:
        """Rotor thrusts (n, N) for wrenches W (4, N) [T, Mx, My, Mz]."""
        P, umax = self.P, self.u_max
        T, mx, my, mz = W
        rotors = np.empty((P.shape[0], W.shape[1]))
        fits = np.ones(W.shape[1], dtype=bool)
        for j, (a, b, c, d) in enumerate(P):
            rpt = a * T + b * mx + c * my
            u = rpt + d * mz
            fits &= (0.0 <= rpt) & (rpt <= umax) & (0.0 <= u) & (u <= umax)
            rotors[j] = u
        if not fits.all():
            bad = ~fits
            rotors[:, bad] = self._mix_saturated(W[:, bad])
        return rotors

    def _shift_interval(self, base: np.ndarray, d: np.ndarray):
        """Per trial, the interval of s with 0 <= base + s d <= u_max (lo > hi when empty)."""
        umax = self.u_max
        lo = np.full(base.shape[1], -np.inf)
        hi = np.full(base.shape[1], np.inf)
        bad = np.zeros(base.shape[1], dtype=bool)
        d = np.broadcast_to(d.reshape(d.shape[0], -1), base.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            for b, di in zip(base, d):
                pos, neg = di > 1e-12, di < -1e-12
                r0, r1 = -b / di, (umax - b) / di
                lo = np.where(pos, np.maximum(lo, r0), np.where(neg, np.maximum(lo, r1), lo))
                hi = np.where(pos, np.minimum(hi, r1), np.where(neg, np.minimum(hi, r0), hi))
                bad |= ~(pos | neg) & ~((0.0 <= b) & (b <= umax))
        return np.where(bad, np.inf, lo), np.where(bad, -np.inf, hi)

    def _mix_saturated(self, W: np.ndarray) -> np.ndarray:
        if not self.closed_form:  # an unusual geometry: the scalar mixer trial by trial
            return np.stack([self.mixer.mix(w) for w in W.T], axis=1)
        P, umax, t_dir = self.P, self.u_max, self.t_dir
        u_rp = P[:, 1:2] * W[1] + P[:, 2:3] * W[2]
        u_yaw = P[:, 3:4] * W[3]
        lo, hi = self._shift_interval(u_rp, t_dir)
        empty = lo > hi
        if empty.any():
            c = u_rp[:, empty] / t_dir[:, None]
            gap = c[:, None, :] - c[None, :, :]                     # c_j - c_i, [j, i]
            with np.errstate(divide="ignore"):
                bounds = np.where(gap > 0, umax / (t_dir[:, None, None] * gap), np.inf)
            alpha = np.minimum(1.0, bounds.min(axis=(0, 1)))
            u_rp[:, empty] = alpha * u_rp[:, empty]
            lo, hi = self._shift_interval(u_rp, t_dir)
        thrust = np.minimum(np.maximum(W[0], lo), hi)
        u = u_rp + thrust * t_dir[:, None]
        lo, hi = self._shift_interval(u, u_yaw)
        k = np.where(lo <= hi, np.minimum(np.maximum(1.0, lo), hi), 0.0)
        k = np.minimum(np.maximum(k, 0.0), 1.0)
        return np.clip(u + k * u_yaw, 0.0, umax)


# --- the controller (offboard.controller.Controller, per trial) ----------------------------------


@dataclass
class RefTable:
    """The reference at every control tick (shared by all trials): arrays (K,) or (3, K)."""

    t_s: np.ndarray
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    jerk_ned_m_s3: np.ndarray
    yaw_rad: np.ndarray
    yaw_rate_rad_s: np.ndarray

    @classmethod
    def sample(cls, trajectory, t_s: np.ndarray) -> "RefTable":
        refs = [trajectory.sample(float(t)) for t in t_s]
        z3 = np.zeros(3)
        return cls(t_s=np.asarray(t_s, float),
                   position_ned_m=np.array([r.position_ned_m for r in refs]).T.copy(),
                   velocity_ned_m_s=np.array([r.velocity_ned_m_s for r in refs]).T.copy(),
                   accel_ned_m_s2=np.array([r.accel_ned_m_s2 for r in refs]).T.copy(),
                   jerk_ned_m_s3=np.array([z3 if r.jerk_ned_m_s3 is None else r.jerk_ned_m_s3 for r in refs]).T.copy(),
                   yaw_rad=np.array([float(r.yaw_rad) for r in refs]),
                   yaw_rate_rad_s=np.array([float(r.yaw_rate_rad_s) for r in refs]))


class BatchController:
    """The law of a scalar :class:`Controller` (its constants, read from it) over trials.

    State ``est`` (13, N) rows as the plant's; the reference of one tick as scalars. Returns the
    setpoint of the controller's mode as arrays: thrust-torque (thrust, roll, pitch, yaw)
    normalized; rates (thrust, p, q, r); attitude (thrust, qw, qx, qy, qz); and per trial whether
    the command saturated."""

    def __init__(self, ctl: Controller, n: int):
        self.ctl = ctl
        self.mode = ctl.mode
        self.n = n
        self.K = np.ascontiguousarray(ctl.K)
        self.idx = ctl._idx
        self.has_integral = ctl.has_integral
        self.integral = np.zeros((4, n))
        self.bounds = np.asarray(ctl._integral_bounds, dtype=float)
        self.mixer = BatchMixer(ctl.mixer)
        self.G = np.asarray(ctl.G, dtype=float)
        self.mt = np.asarray(ctl._max_torques, dtype=float)
        self.ex_max, self.ey_max = ctl.max_position_error_m
        self.rates_ff = ctl.mode == "rates" and ctl.feedforward
        if ctl.hover_estimator is not None:
            raise ValueError("the batch law has no hover-thrust estimator: set [controller] "
                             "hover_thrust_estimate = false for a sweep")
        # The scalar EstimateConditioner per trial: velocity bias from the position, and resets.
        self.vel_tau_s = ctl.conditioner.tau_s
        self.jump_m = ctl.conditioner.jump_m
        self.reset()

    def reset(self) -> None:
        self.integral[:] = 0.0
        self.bias = np.zeros((3, self.n))
        self.ref_offset = np.zeros((3, self.n))
        self._last = None                      # (6, N) position and velocity of the last tick

    def keep(self, ok: np.ndarray) -> None:
        """Only the trials ``ok`` (a boolean mask) fly on."""
        self.integral, self.bias, self.ref_offset = self.integral[:, ok], self.bias[:, ok], self.ref_offset[:, ok]
        if self._last is not None:
            self._last = self._last[:, ok]
        self.n = int(np.count_nonzero(ok))

    def _condition(self, pn, pe, pd, vn, ve, vd, dt_s: float):
        """offboard.estimate.EstimateConditioner.update over trials: the velocity to feed back, and
        the reference offset moved by any estimator reset."""
        last, b = self._last, self.bias
        if last is not None and dt_s > 0.0:
            lx, ly, lz, lvx, lvy, lvz = last
            jx = pn - lx - 0.5 * (vn + lvx) * dt_s
            jy = pe - ly - 0.5 * (ve + lvy) * dt_s
            jz = pd - lz - 0.5 * (vd + lvz) * dt_s
            jump = jx * jx + jy * jy + jz * jz > self.jump_m * self.jump_m
            self.ref_offset += np.where(jump, np.stack([jx, jy, jz]), 0.0)
            if self.vel_tau_s > 0.0:
                k = min(1.0, dt_s / self.vel_tau_s)
                for i, (v, x, lx_) in enumerate(((vn, pn, lx), (ve, pe, ly), (vd, pd, lz))):
                    b[i] = np.where(jump, b[i], b[i] + k * ((v - (x - lx_) / dt_s) - b[i]))
        self._last = np.stack([pn, pe, pd, vn, ve, vd])
        return vn - b[0], ve - b[1], vd - b[2]

    def command(self, est: np.ndarray, k: int, ref: RefTable, dt_s: float):
        c_ = self.ctl
        pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, p, q, r = est
        xr, yr, zr = ref.position_ned_m[:, k]
        vxr, vyr, vzr = ref.velocity_ned_m_s[:, k]
        an, ae, ad = ref.accel_ned_m_s2[:, k]
        jn, je, jd = ref.jerk_ned_m_s3[:, k]
        yaw_ref, yaw_rate_ref = float(ref.yaw_rad[k]), float(ref.yaw_rate_rad_s[k])
        phi = np.arctan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        theta = np.arcsin(np.clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
        psi = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        c, s = np.cos(psi), np.sin(psi)
        vn, ve, vd = self._condition(pn, pe, pd, vn, ve, vd, dt_s)
        off = self.ref_offset
        xr, yr, zr = xr + off[0], yr + off[1], zr + off[2]
        dxn, dyn = pn - xr, pe - yr
        ex, ey, ez = c * dxn + s * dyn, -s * dxn + c * dyn, pd - zr
        dvn, dve = vn - vxr, ve - vyr
        evx, evy, evz = c * dvn + s * dve, -s * dvn + c * dve, vd - vzr
        dpsi = psi - yaw_ref
        e_psi = np.arctan2(np.sin(dpsi), np.cos(dpsi))
        ex = np.clip(ex, -self.ex_max, self.ex_max)
        ey = np.clip(ey, -self.ey_max, self.ey_max)
        if c_.feedforward:
            kv = c_.kv_m           # drag: the thrust also pushes k_v v_ref against the air
            if kv:
                jn, je, jd = jn + kv * an, je + kv * ae, jd + kv * ad
                an, ae, ad = an + kv * vxr, ae + kv * vyr, ad + kv * vzr
            af, ar_ = c * an + s * ae, -s * an + c * ae
            vzf = c_.g - ad
            t_ff = c_.m * np.sqrt(af * af + ar_ * ar_ + vzf * vzf)
            theta_ref = np.arctan2(-af, vzf)
            phi_ref = np.arctan2(ar_, np.hypot(af, vzf))
            daf = c * jn + s * je + yaw_rate_ref * ar_
            dar = -s * jn + c * je - yaw_rate_ref * af
            h2 = af * af + vzf * vzf
            theta_rate = (vzf * -daf - (-af) * -jd) / h2
            h = np.sqrt(h2)
            dh = ((-af) * -daf + vzf * -jd) / h
            phi_rate = (h * dar - ar_ * dh) / (h2 + ar_ * ar_)
            lim = c_.max_tilt_rad
            big = np.abs(theta_ref) > lim
            theta_ref = np.where(big, np.copysign(lim, theta_ref), theta_ref)
            theta_rate = np.where(big, 0.0, theta_rate)
            big = np.abs(phi_ref) > lim
            phi_ref = np.where(big, np.copysign(lim, phi_ref), phi_ref)
            phi_rate = np.where(big, 0.0, phi_rate)
            sf, cf = np.sin(phi_ref), np.cos(phi_ref)
            st, ct = np.sin(theta_ref), np.cos(theta_ref)
            p_ref = phi_rate - st * yaw_rate_ref
            q_ref = cf * theta_rate + sf * ct * yaw_rate_ref
            r_ref = -sf * theta_rate + cf * ct * yaw_rate_ref
        else:
            zero = np.zeros(self.n)
            t_ff, phi_ref, theta_ref = zero + c_.m * c_.g, zero, zero
            phi_rate = theta_rate = zero
            p_ref, q_ref, r_ref = zero, zero, zero + yaw_rate_ref
        full = [ex, ey, ez, phi - phi_ref, theta - theta_ref, e_psi, evx, evy, evz,
                p - p_ref, q - q_ref, r - r_ref]
        I = self.integral
        if self.has_integral:
            full += [c * I[0] + s * I[1], -s * I[0] + c * I[1], I[2], I[3]]
        E = np.stack([full[i] for i in self.idx])
        U = -(self.K @ E)
        U[0] += t_ff
        if self.rates_ff:
            U[1] += p_ref
            U[2] += q_ref
            U[3] += r_ref
        elif self.mode == "attitude":
            U[1] += phi_ref + c_.attitude_lag_s * phi_rate
            U[2] += theta_ref + c_.attitude_lag_s * theta_rate
        elif self.mode == "thrust-torque" and c_.kw and c_.feedforward:
            U[1] += c_.kw * p_ref
            U[2] += c_.kw * q_ref
            U[3] += c_.kw * r_ref
        finite = np.isfinite(U).all(axis=0)
        U[:, ~finite] = 0.0
        U[0, ~finite] = c_.m * c_.g
        sp, sat = self._limit_and_encode(U, psi, yaw_ref)
        if self.has_integral and dt_s > 0.0:
            go = ~sat
            for i, de in enumerate((dxn, dyn, ez, e_psi)):
                I[i] = np.where(go, np.clip(I[i] + de * dt_s, -self.bounds[i], self.bounds[i]), I[i])
        return sp, sat, finite

    def _limit_and_encode(self, U: np.ndarray, psi: np.ndarray, yaw_ref: float):
        c_ = self.ctl
        t_req = U[0]
        t = np.minimum(np.maximum(t_req, c_.t_min_n), c_.t_max_n)
        thrust_sat = t != t_req
        if self.mode == "thrust-torque":
            W = np.stack([t, U[1], U[2], U[3]])
            rotors = self.mixer.mix(W)
            achieved = self.G @ rotors
            tol = SAT_TOL * max(1.0, c_.max_collective_n)
            thrust_sat = thrust_sat | (np.abs(achieved[0] - t) > tol)
            mt = self.mt
            att_sat = np.zeros_like(thrust_sat)
            for i in (1, 2, 3):
                att_sat |= np.abs(achieved[i] - W[i]) > SAT_TOL * mt[i - 1] + 1e-15
            sp = np.stack([achieved[0] / c_.max_collective_n, achieved[1] / mt[0], achieved[2] / mt[1],
                           achieved[3] / mt[2]])
            return sp, thrust_sat | att_sat
        if self.mode == "rates":
            lim = c_.max_rate_rad_s
            pqr = np.clip(U[1:4], -lim, lim)
            att_sat = (pqr != U[1:4]).any(axis=0)
            return np.vstack([t * c_.thrust_per_n, pqr]), thrust_sat | att_sat
        lim = c_.max_tilt_rad
        ph = np.clip(U[1], -lim, lim)
        th = np.clip(U[2], -lim, lim)
        att_sat = (ph != U[1]) | (th != U[2])
        ph, th = retilt(ph, th, psi - yaw_ref)
        quat = euler_to_quat(ph, th, np.full_like(ph, yaw_ref))
        return np.vstack([t * c_.thrust_per_n, quat]), thrust_sat | att_sat


def retilt(phi: np.ndarray, theta: np.ndarray, dpsi: np.ndarray):
    """offboard.controller.retilt over trials (dpsi = 0 leaves the angles as they are)."""
    bx, by, bz = np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)
    c, s = np.cos(dpsi), np.sin(dpsi)
    bx, by = c * bx - s * by, s * bx + c * by
    same = dpsi == 0.0
    return (np.where(same, phi, np.arctan2(-by, np.hypot(bx, bz))),
            np.where(same, theta, np.arctan2(bx, bz)))


def euler_to_quat(phi, theta, psi) -> np.ndarray:
    """offboard.frames.euler_to_quat over trials: (4, N)."""
    cf, sf = np.cos(phi / 2), np.sin(phi / 2)
    ct, st = np.cos(theta / 2), np.sin(theta / 2)
    cp, sp = np.cos(psi / 2), np.sin(psi / 2)
    return np.stack([cf * ct * cp + sf * st * sp, sf * ct * cp - cf * st * sp,
                     cf * st * cp + sf * ct * sp, cf * ct * sp - sf * st * cp])


# --- the simulated flight stack's inner loops (sim_bridge.flight_stack.Cascade, per trial) --------


class BatchFlightStack:
    """What sim_bridge's flight stack does in OFFBOARD with each setpoint, over trials: thrust-torque
    (SET_ACTUATOR_CONTROL_TARGET) is scaled and mixed; rates and attitude (SET_ATTITUDE_TARGET) go
    through its attitude loop (attitude only) and its rate loop (PI with gyroscopic cancellation on
    the NOMINAL vehicle) and then the mixer. Gains: :func:`offboard.inner_loops.cascade_gains`."""

    def __init__(self, ctl: Controller, n: int, dt_s: float):
        v = ctl.vehicle
        self.mode = ctl.mode
        self.dt_s = dt_s
        self.gains = cascade_gains(v.motor_time_constant_s)
        self.inertia = tuple(float(x) for x in v.inertia_kg_m2)
        self.max_collective_n = float(ctl.max_collective_n)
        self.max_torque = np.asarray(ctl.max_torques_n_m, dtype=float)
        self.max_rate = ctl.max_rate_rad_s
        self.mixer = BatchMixer(ctl.mixer)
        self.i_rate = np.zeros((3, n))

    def reset(self) -> None:
        self.i_rate[:] = 0.0

    def rotor_commands(self, sp: np.ndarray, est: np.ndarray) -> np.ndarray:
        thrust = np.clip(sp[0], 0.0, 1.0)
        T = thrust * self.max_collective_n
        if self.mode == "thrust-torque":
            M = np.clip(sp[1:4], -1.0, 1.0) * self.max_torque[:, None]
            return self.mixer.mix(np.vstack([T, M]))
        if self.mode == "rates":
            rates = sp[1:4]
        else:
            q = sp[1:5]
            nq = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            rates = self._rates_from_attitude(est, q / nq)
        return self.mixer.mix(np.vstack([T, self._torque_from_rates(est, rates)]))

    def _rates_from_attitude(self, est: np.ndarray, q_sp: np.ndarray) -> np.ndarray:
        aw, ax, ay, az = est[QW], -est[QX], -est[QY], -est[QZ]
        bw, bx, by, bz = q_sp
        e0 = aw * bw - ax * bx - ay * by - az * bz
        e1 = aw * bx + ax * bw + ay * bz - az * by
        e2 = aw * by - ax * bz + ay * bw + az * bx
        e3 = aw * bz + ax * by - ay * bx + az * bw
        s = np.where(e0 >= 0.0, 2.0, -2.0)
        g, lim = self.gains, self.max_rate
        return np.clip(np.stack([s * g.k_att * e1 + 0.0, s * g.k_att * e2 + 0.0, s * g.k_att_yaw * e3 + 0.0]),
                       -lim, lim)

    def _torque_from_rates(self, est: np.ndarray, rates_sp: np.ndarray) -> np.ndarray:
        g, dt = self.gains, self.dt_s
        w = est[P:R + 1]
        e = rates_sp - w
        self.i_rate = np.clip(self.i_rate + g.ki_rate * e * dt, -RATE_INTEGRAL_LIMIT, RATE_INTEGRAL_LIMIT)
        ix, iy, iz = self.inertia
        out = np.stack([ix * (g.k_rate * e[0] + self.i_rate[0]), iy * (g.k_rate * e[1] + self.i_rate[1]),
                        iz * (g.k_rate * e[2] + self.i_rate[2])])
        p, q, r = w
        out[0] += q * r * (iz - iy)
        out[1] += r * p * (ix - iz)
        out[2] += p * q * (iy - ix)
        return out


# --- the estimate, the envelope and the closed loop ------------------------------------------------

# Why a trial failed (0: it did not).
FAILURES = ("", "crashed (touched the ground)", "non-finite state or command", "tilt beyond the envelope",
            "speed beyond the envelope", "altitude outside the band", "outside the geofence")
OK, CRASH, NONFINITE, TILT, SPEED, ALTITUDE, GEOFENCE = range(7)


@dataclass(frozen=True)
class Envelope:
    """offboard.envelope.check_envelope's limits (home at the origin, down = 0 the ground)."""

    max_tilt_deg: float = 45.0
    max_speed_m_s: float = 5.0
    altitude_band_m: tuple[float, float] = (0.3, 10.0)
    geofence_north_m: tuple[float, float] = (-10.0, 10.0)
    geofence_east_m: tuple[float, float] = (-10.0, 10.0)

    @classmethod
    def from_flight_config(cls, fc) -> "Envelope":
        return cls(fc.max_tilt_deg, fc.max_speed_m_s, tuple(fc.altitude_band_m), tuple(fc.geofence_north_m),
                   tuple(fc.geofence_east_m))

    def breach(self, x: np.ndarray) -> np.ndarray:
        """Failure code per trial (0 inside), in check_envelope's order: tilt, speed, altitude, fence."""
        tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x[QX] ** 2 + x[QY] ** 2), -1.0, 1.0)))
        speed = np.sqrt(x[VN] ** 2 + x[VE] ** 2 + x[VD] ** 2)
        alt = -x[PD]
        lo, hi = self.altitude_band_m
        (n0, n1), (e0, e1) = self.geofence_north_m, self.geofence_east_m
        code = np.where(~((n0 <= x[PN]) & (x[PN] <= n1) & (e0 <= x[PE]) & (x[PE] <= e1)), GEOFENCE, OK)
        code = np.where((alt > hi) | (alt < lo), ALTITUDE, code)
        code = np.where(speed > self.max_speed_m_s, SPEED, code)
        return np.where(tilt > self.max_tilt_deg, TILT, code)


@dataclass
class BatchResult:
    """Per trial (arrays (N,)): tracking error of the TRUE position against the reference (m),
    the largest tilt (deg) and speed (m/s), saturation, and why it failed (``failure`` code into
    :data:`FAILURES`, at ``failure_time_s``). ``trace``: the recorded true body state (K+1, 13, M) of the
    trials asked for (rows as the plant's), with the reference positions (3, K+1)."""

    rms_error_m: np.ndarray
    max_error_m: np.ndarray
    final_error_m: np.ndarray
    max_tilt_deg: np.ndarray
    max_speed_m_s: np.ndarray
    saturated_fraction: np.ndarray
    longest_saturation_s: np.ndarray
    failure: np.ndarray
    failure_time_s: np.ndarray
    vehicle_steps: int
    trace: np.ndarray | None = None
    trace_ref: np.ndarray | None = None


class BatchClosedLoop:
    """N trials of the closed loop: controller at its rate, flight stack, plant at ``physics_rate_hz``.

    ``controller`` is a scalar :class:`Controller` (its design, vehicle, limits and mode are what
    every trial flies); ``params`` the truth of each trial. ``rng`` draws the gusts and the
    estimate noise (a numpy Generator)."""

    def __init__(self, controller: Controller, params: TrialParams, physics_rate_hz: float = 1000.0,
                 envelope: Envelope | None = None, backend: str = "auto"):
        self.ctl = controller
        self.params = params
        self.n = params.n
        self.control_dt_s = 1.0 / controller.design.rate_hz
        self.physics_dt_s = 1.0 / physics_rate_hz
        self.steps_per_tick = max(1, int(round(physics_rate_hz / controller.design.rate_hz)))
        self.gust_steps = max(1, int(round(GUST_UPDATE_S / self.physics_dt_s)))
        self.envelope = envelope or Envelope()
        self.backend = resolve_backend(backend)
        if backend == "auto" and self.backend == "fused" and not BatchMixer(controller.mixer).closed_form:
            self.backend = "numba"      # the fused kernel's mixer has the closed form only
        self.consts = plant_constants(params, controller.vehicle.gravity_m_s2, self.physics_dt_s)
        # The estimate's delay in whole control periods: the newest sample at least delay_s old.
        tick_s = self.steps_per_tick * self.physics_dt_s
        self.lag = np.ceil(params.delay_s / tick_s - 1e-9).astype(int).clip(0)
        self.u_max = float(controller.vehicle.max_rotor_thrust_n)
        lags = np.unique(self.lag)
        self._uniform_lag = int(lags[0]) if len(lags) == 1 else None
        tp = params
        self._noisy = ((tp.position_noise_m > 0) | (tp.velocity_noise_m_s > 0) | (tp.attitude_noise_rad > 0)
                       | (tp.rate_noise_rad_s > 0) | np.any(tp.position_bias_m != 0, axis=1) | (self.lag > 0))
        self._any_noisy, self._all_noisy = bool(self._noisy.any()), bool(self._noisy.all())
        self._bias = np.ascontiguousarray(tp.position_bias_m.T)

    def _step_plant(self, x, rotors, cmd, gust, step0: int, rng) -> None:
        c, h = self.consts, self.physics_dt_s
        spt, gs = self.steps_per_tick, self.gust_steps
        gusty = bool(np.any(c.gust_b > 0.0))
        s = 0
        while s < spt:
            if gusty and (step0 + s) % gs == 0:
                gust[:] = c.gust_a * gust + c.gust_b * rng.standard_normal(gust.shape)
            run = spt - s if not gusty else min(spt - s, gs - (step0 + s) % gs)
            if self.backend == "numba":
                rk4_steps_numba(c, x, rotors, cmd, gust, h, run)
            else:
                for _ in range(run):
                    rk4_step_numpy(c, x, rotors, cmd, gust, h)
            s += run

    def _estimate(self, hist: np.ndarray, k: int, rng) -> np.ndarray:
        """sim_bridge.plant.Estimator.update over trials: the delayed truth, biased and noisy
        (trials with none of these get the truth itself)."""
        tp = self.params
        if self._uniform_lag is not None:
            base = hist[(k - min(self._uniform_lag, k)) % hist.shape[0]].copy()
        else:
            idx = (k - np.minimum(self.lag, k)) % hist.shape[0]
            base = np.take_along_axis(hist, idx[None, None, :], axis=0)[0]
        if not self._any_noisy:
            return base
        nz = rng.standard_normal((12, self.n))
        dx, dy, dz = (nz[0:3] * tp.attitude_noise_rad) / 2
        w, x_, y, z = base[QW], base[QX], base[QY], base[QZ]
        qw = w - x_ * dx - y * dy - z * dz
        qx = x_ + w * dx + y * dz - z * dy
        qy = y + w * dy - x_ * dz + z * dx
        qz = z + w * dz + x_ * dy - y * dx
        nq = 1.0 / np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        est = np.empty_like(base)
        est[QW], est[QX], est[QY], est[QZ] = qw * nq, qx * nq, qy * nq, qz * nq
        est[PN:PD + 1] = base[PN:PD + 1] + self._bias + nz[3:6] * tp.position_noise_m
        est[VN:VD + 1] = base[VN:VD + 1] + nz[6:9] * tp.velocity_noise_m_s
        est[P:R + 1] = base[P:R + 1] + nz[9:12] * tp.rate_noise_rad_s
        if self._all_noisy:
            return est
        return np.where(self._noisy, est, base)

    def initial_state(self, ref: RefTable) -> np.ndarray:
        """Every trial at rest at the reference's first point and heading."""
        x = np.zeros((N_BODY, self.n))
        x[PN:PD + 1] = ref.position_ned_m[:, :1]
        q = euler_to_quat(np.zeros(1), np.zeros(1), np.full(1, ref.yaw_rad[0]))
        x[QW:QZ + 1] = q
        return x

    def hover_rotors(self) -> np.ndarray:
        """The design's hover rotor thrusts (N) for every trial: what the flight starts from."""
        u = self.ctl.mixer.unsaturated(np.array([self.ctl.m * self.ctl.g, 0.0, 0.0, 0.0]))
        return np.repeat(u[:, None], self.n, axis=1)

    def subset(self, keep: np.ndarray) -> "BatchClosedLoop":
        """The same closed loop for the trials ``keep`` (a boolean mask or index array) only."""
        out = BatchClosedLoop.__new__(BatchClosedLoop)
        out.__dict__.update(self.__dict__)
        BatchClosedLoop.__init__(out, self.ctl, self.params.take(keep), 1.0 / self.physics_dt_s, self.envelope,
                                 self.backend)
        return out

    def run(self, ref: RefTable, rng: np.random.Generator, record=()) -> BatchResult:
        """Fly every trial along ``ref`` (one entry per control tick, the first the start): the
        estimate at tick k gives the setpoint that flies to tick k+1. A trial that fails is
        dropped from the arrays (its metrics kept as they were), so the living pay for none."""
        if self.backend == "fused":
            from . import batch_fused

            return batch_fused.run(self, ref, rng, record)
        n, K = self.n, len(ref.t_s) - 1
        w = self
        act = np.arange(n)                       # the trials still flying, in their order
        bc = BatchController(self.ctl, n)
        fs = BatchFlightStack(self.ctl, n, self.control_dt_s)
        x = self.initial_state(ref)
        rotors = self.hover_rotors()
        cmd = rotors.copy()
        gust = np.zeros((3, n))
        hist = np.empty((int(self.lag.max()) + 1, N_BODY, n))
        hist[0] = x
        est = self._estimate(hist, 0, rng)
        failure = np.zeros(n, dtype=int)
        failure_t = np.full(n, np.nan)
        sum_sq = np.zeros(n)
        max_err = np.zeros(n)
        final_err = np.zeros(n)
        max_tilt = np.zeros(n)
        max_speed = np.zeros(n)
        sat_ticks = np.zeros(n)
        run_len = np.zeros(n)
        longest = np.zeros(n)
        count = np.zeros(n)
        record = np.asarray(record, dtype=int)
        trace = np.empty((K + 1, N_BODY, len(record))) if len(record) else None
        if trace is not None:
            trace[0] = x[:, record]
        for k in range(K):
            if not len(act):
                break
            sp, sat, finite = bc.command(est, k, ref, self.control_dt_s)
            u = fs.rotor_commands(sp, est)
            cmd[:] = np.where(u > 0.0, np.minimum(u, self.u_max), 0.0)   # Plant.set_rotor_commands
            w._step_plant(x, rotors, cmd, gust, k * self.steps_per_tick, rng)
            code = self.envelope.breach(x)
            code = np.where(x[PD] >= 0.0, CRASH, code)
            code = np.where(~(np.isfinite(x).all(axis=0) & finite), NONFINITE, code)
            err = np.sqrt(((x[PN:PD + 1] - ref.position_ned_m[:, k + 1:k + 2]) ** 2).sum(axis=0))
            ok = code == OK
            # A failing tick is not counted: the metrics are those of the flight up to the failure.
            e_ok = np.where(ok, err, 0.0)
            sum_sq[act] += e_ok * e_ok
            count[act] += ok
            max_err[act] = np.maximum(max_err[act], e_ok)
            final_err[act] = np.where(ok, err, final_err[act])
            tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x[QX] ** 2 + x[QY] ** 2), -1.0, 1.0)))
            max_tilt[act] = np.maximum(max_tilt[act], np.where(ok, tilt, 0.0))
            speed = np.sqrt(x[VN] ** 2 + x[VE] ** 2 + x[VD] ** 2)
            max_speed[act] = np.maximum(max_speed[act], np.where(ok, speed, 0.0))
            sat = sat & ok
            sat_ticks[act] += sat
            run_len[act] = np.where(sat, run_len[act] + 1, 0.0)
            longest[act] = np.maximum(longest[act], run_len[act])
            if trace is not None:
                live = np.isin(record, act)
                if live.any():
                    trace[k + 1, :, live] = x[:, np.searchsorted(act, record[live])].T
                trace[k + 1, :, ~live] = trace[k, :, ~live]
            hist[(k + 1) % hist.shape[0]] = x
            if not ok.all():
                dead = act[~ok]
                failure[dead] = code[~ok]
                failure_t[dead] = ref.t_s[k + 1]
                act = act[ok]
                w = self.subset(act)
                x, rotors, cmd, gust = x[:, ok], rotors[:, ok], cmd[:, ok], gust[:, ok]
                hist = np.ascontiguousarray(hist[:, :, ok])
                bc.keep(ok)
                fs.i_rate = fs.i_rate[:, ok]
                if not len(act):
                    break
            est = w._estimate(hist, k + 1, rng)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(sum_sq / np.maximum(count, 1))
        return BatchResult(rms_error_m=rms, max_error_m=max_err, final_error_m=final_err, max_tilt_deg=max_tilt,
                           max_speed_m_s=max_speed, saturated_fraction=sat_ticks / max(K, 1),
                           longest_saturation_s=longest * self.control_dt_s, failure=failure,
                           failure_time_s=failure_t, vehicle_steps=int(count.sum()) * self.steps_per_tick,
                           trace=trace, trace_ref=ref.position_ned_m.copy() if trace is not None else None)
