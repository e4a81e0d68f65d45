"""The PX4-like flight stack: modes, arming rules, failsafes and cascaded control loops.

What it emulates is recorded in REFERENCE.md ("What a real PX4 SITL does"): modes
OFFBOARD / AUTO.LOITER (hold) / AUTO.LAND / AUTO.TAKEOFF / AUTO.RTL / POSCTL, arming refused
until the estimator settles and, in OFFBOARD, until setpoints stream; OFFBOARD accepted on the
ground; disarm by itself when left armed on the ground; the offboard-loss failsafe after
COM_OF_LOSS_T.

Control runs at a fixed rate on SIMULATION time (:meth:`FlightStack.tick`) on the vehicle's
estimate, with the NOMINAL vehicle (the design model of the vehicle file), so a plant that
differs (``[sim]``) is felt as a real vehicle would feel it. The cascade is PX4's:
position -> velocity -> acceleration -> attitude + thrust -> body rates -> torques -> mixer.
All vectors are plain floats: NED world, FRD body, quaternions (w, x, y, z) body -> world.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from offboard.config import ControllerConfig
from offboard.inner_loops import RATE_INTEGRAL_LIMIT, cascade_gains

# PX4 main / sub modes (custom_mode = main << 16 | sub << 24).
MODES = {
    "POSCTL": (3, 0),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
    "OFFBOARD": (6, 0),
}
MODE_BY_CODE = {v: k for k, v in MODES.items()}
# Modes PX4 will not arm in (HealthAndArmingChecks::modePreventsArming) and the take-off it
# treats alike: never the mode it goes back to on disarm.
MODES_PREVENTING_ARMING = frozenset({"AUTO.TAKEOFF", "AUTO.RTL", "AUTO.LAND"})

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
# MAV_SEVERITY
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6

FORCE_MAGIC = 21196.0

# Parameters served over PARAM_* (PX4 names where PX4 has one). Offboard-loss action
# COM_OBL_RC_ACT as PX4: 3 RTL, 4 land, 5 hold (then land after SIM_OBL_HOLD_T).
PARAM_DEFAULTS: dict[str, float] = {
    "COM_OF_LOSS_T": 1.0,
    "COM_OBL_RC_ACT": 5.0,
    "SIM_OBL_HOLD_T": 2.0,
    "COM_DISARM_PRFLT": 10.0,
    "COM_DISARM_LAND": 2.0,
    "MIS_TAKEOFF_ALT": 2.5,
    "MPC_LAND_SPEED": 0.7,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_XY_VEL_MAX": 5.0,
    "SIM_EST_SETTLE_T": 1.0,
}
INT_PARAMS = frozenset({"COM_OBL_RC_ACT"})
HOVER_THRUST_PARAM = "MPC_THR_HOVER"
OBL_ACTIONS = (3, 4, 5)
# A stream counts as live when the newest setpoint is younger than this (PX4: faster than 2 Hz).
STREAM_FRESH_S = 0.5


class SetpointError(ValueError):
    """A setpoint that must be dropped; ``kind`` names the counter it goes to."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass
class OffboardSetpoint:
    """The last valid offboard setpoint. ``kind``: actuator | rates | attitude | position."""

    kind: str
    t_s: float
    thrust: float = 0.0                      # normalized [0, 1]
    controls: tuple[float, float, float] = (0.0, 0.0, 0.0)   # roll, pitch, yaw in [-1, 1]
    rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    position_ned_m: tuple | None = None      # each entry a float or None (ignored)
    velocity_ned_m_s: tuple | None = None
    accel_ned_m_s2: tuple | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def parse_attitude_target(type_mask: int, q, rates, thrust: float, last: OffboardSetpoint | None,
                          t_s: float) -> OffboardSetpoint:
    """SET_ATTITUDE_TARGET -> setpoint (PX4 semantics). Raises SetpointError."""
    ignore_att = bool(type_mask & 128)
    ignore_thrust = bool(type_mask & 64)
    rr = [0.0 if type_mask & bit else float(v) for bit, v in zip((1, 2, 4), rates)]
    if not _finite(*rr) or any(abs(v) > 100.0 for v in rr):
        raise SetpointError("bad_setpoint", f"body rates not finite or > 100 rad/s: {rr}")
    if ignore_thrust:
        if last is None:
            raise SetpointError("bad_setpoint", "thrust ignored but no earlier thrust to keep")
        thr = last.thrust
    else:
        thr = float(thrust)
        if not _finite(thr) or not (-1e-6 <= thr <= 1.0 + 1e-6):
            raise SetpointError("bad_setpoint", f"thrust must be in [0, 1], got {thrust}")
        thr = min(max(thr, 0.0), 1.0)
    if ignore_att:
        return OffboardSetpoint("rates", t_s, thrust=thr, rates_rad_s=tuple(rr))
    qq = [float(v) for v in q]
    nq = math.sqrt(sum(v * v for v in qq)) if _finite(*qq) else float("nan")
    if not math.isfinite(nq) or abs(nq - 1.0) > 0.1:
        raise SetpointError("bad_setpoint", f"quaternion not finite or not unit: {qq}")
    return OffboardSetpoint("attitude", t_s, thrust=thr, rates_rad_s=tuple(rr),
                            quat=tuple(v / nq for v in qq))


def parse_actuator_target(group: int, controls, t_s: float) -> OffboardSetpoint:
    """SET_ACTUATOR_CONTROL_TARGET group 0: [roll, pitch, yaw, thrust]. Raises SetpointError."""
    if group != 0:
        raise SetpointError("bad_setpoint", f"only control group 0 is flown, got {group}")
    c = [float(v) for v in controls[:4]]
    if not _finite(*c):
        raise SetpointError("bad_setpoint", f"controls not finite: {c}")
    if any(abs(v) > 1.0 + 1e-6 for v in c[:3]) or not (-1e-6 <= c[3] <= 1.0 + 1e-6):
        raise SetpointError("bad_setpoint", f"controls out of range (torques [-1, 1], thrust [0, 1]): {c}")
    cl = lambda v, lo: min(max(v, lo), 1.0)  # noqa: E731
    return OffboardSetpoint("actuator", t_s, thrust=cl(c[3], 0.0),
                            controls=(cl(c[0], -1.0), cl(c[1], -1.0), cl(c[2], -1.0)))


POS_FRAMES = (1, 7, 8, 9)  # LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED


def parse_position_target(frame: int, type_mask: int, pos, vel, acc, yaw: float, yaw_rate: float,
                          t_s: float, est_pos, est_yaw: float) -> OffboardSetpoint:
    """SET_POSITION_TARGET_LOCAL_NED -> setpoint in LOCAL_NED. Raises SetpointError."""
    if frame not in POS_FRAMES:
        raise SetpointError("bad_setpoint", f"coordinate frame {frame} not supported (use 1 LOCAL_NED)")

    def pick(values, bits, limit):
        if all(type_mask & b for b in bits):
            return None
        out = []
        for v, b in zip(values, bits):
            if type_mask & b:
                out.append(None)
                continue
            v = float(v)
            if not math.isfinite(v) or abs(v) > limit:
                raise SetpointError("bad_setpoint", f"setpoint field not finite or beyond {limit}: {v}")
            out.append(v)
        return tuple(out)

    p = pick(pos, (1, 2, 4), 1e5)
    v = pick(vel, (8, 16, 32), 100.0)
    a = pick(acc, (64, 128, 256), 100.0)
    if p is None and v is None and a is None:
        raise SetpointError("bad_setpoint", "type_mask ignores position, velocity and acceleration")
    y = None if type_mask & 1024 else float(yaw)
    yr = None if type_mask & 2048 else float(yaw_rate)
    if (y is not None and not math.isfinite(y)) or (yr is not None and not math.isfinite(yr)):
        raise SetpointError("bad_setpoint", "yaw or yaw rate not finite")
    if frame in (8, 9):
        # Body frames: vectors rotate by the current yaw (PX4's BODY_NED convention).
        c, s = math.cos(est_yaw), math.sin(est_yaw)

        def rot(t):
            if t is None or t[0] is None or t[1] is None:
                return t  # a horizontal vector turns only when both of its parts are given
            return (c * t[0] - s * t[1], s * t[0] + c * t[1], t[2])

        p, v, a = rot(p), rot(v), rot(a)
    if frame in (7, 9) and p is not None:
        p = tuple(None if x is None else x + e for x, e in zip(p, est_pos))
    return OffboardSetpoint("position", t_s, position_ned_m=p, velocity_ned_m_s=v, accel_ned_m_s2=a,
                            yaw_rad=y, yaw_rate_rad_s=yr)


# --- small quaternion helpers (plain floats) ----------------------------------------------------


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _quat_from_rot_cols(xb, yb, zb):
    """Quaternion of the rotation whose columns are the body axes in the world frame."""
    m00, m10, m20 = xb
    m01, m11, m21 = yb
    m02, m12, m22 = zb
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    if m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        return ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    if m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        return ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
    return ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)


# The limits a vehicle file's [controller.limits] gives when it gives none (one owner: offboard.config).
DEFAULT_MAX_TILT_RAD = math.radians(ControllerConfig.max_tilt_deg)
DEFAULT_MAX_RATE_RAD_S = math.radians(ControllerConfig.max_rate_dps)


# The flight stack's control loop rate (Hz) when [sim] control_rate_hz says nothing (PX4's 250 Hz).
DEFAULT_CONTROL_RATE_HZ = 250.0


def _clip(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)


# --- the control cascade -------------------------------------------------------------------------


class Cascade:
    """PX4-style cascaded loops for the NOMINAL vehicle. Gains follow from its motor lag."""

    def __init__(self, vehicle, dt_s: float, max_tilt_rad: float = DEFAULT_MAX_TILT_RAD,
                 max_rate_rad_s: float = DEFAULT_MAX_RATE_RAD_S):
        from offboard.model import Mixer, max_collective_n, max_torques

        self.vehicle = vehicle
        self.dt_s = dt_s
        self.mass_kg = vehicle.mass_kg
        self.g = vehicle.gravity_m_s2
        self.ix, self.iy, self.iz = vehicle.inertia_kg_m2
        self.mixer = Mixer.for_vehicle(vehicle)
        self.max_collective_n = float(max_collective_n(vehicle))
        self.max_torque_nm = tuple(float(x) for x in max_torques(vehicle))
        self._pinv_rows = [tuple(float(x) for x in row) for row in self.mixer.G_pinv]
        g = cascade_gains(vehicle.motor_time_constant_s)
        self.k_rate, self.ki_rate = g.k_rate, g.ki_rate
        self.k_att, self.k_att_yaw = g.k_att, g.k_att_yaw
        self.k_vel_xy, self.ki_vel_xy = g.k_vel_xy, g.ki_vel_xy
        self.k_vel_z, self.ki_vel_z = g.k_vel_z, g.ki_vel_z
        self.k_pos_xy, self.k_pos_z = g.k_pos_xy, g.k_pos_z
        self.max_tilt_rad = max_tilt_rad
        self.max_rate_rad_s = max_rate_rad_s
        self.reset()

    def reset(self) -> None:
        self.i_rate = [0.0, 0.0, 0.0]
        self.i_vel = [0.0, 0.0, 0.0]

    # position / velocity -> acceleration (world NED)
    def accel_setpoint(self, est, pos_sp, vel_sp, acc_ff, vmax_xy, vmax_up, vmax_dn, freeze_i=False):
        p = (est.north_m, est.east_m, est.down_m)
        v = (est.vn_m_s, est.ve_m_s, est.vd_m_s)
        vs = [0.0, 0.0, 0.0]
        for i in range(3):
            if vel_sp is not None and vel_sp[i] is not None:
                vs[i] = vel_sp[i]
            if pos_sp is not None and pos_sp[i] is not None:
                vs[i] += (self.k_pos_xy if i < 2 else self.k_pos_z) * (pos_sp[i] - p[i])
        hs = math.hypot(vs[0], vs[1])
        if hs > vmax_xy:
            vs[0] *= vmax_xy / hs
            vs[1] *= vmax_xy / hs
        vs[2] = min(max(vs[2], -vmax_up), vmax_dn)
        acc = [0.0, 0.0, 0.0]
        dt = self.dt_s
        for i in range(3):
            kp, ki = (self.k_vel_xy, self.ki_vel_xy) if i < 2 else (self.k_vel_z, self.ki_vel_z)
            e = vs[i] - v[i]
            if not freeze_i:
                self.i_vel[i] = _clip(self.i_vel[i] + ki * e * dt, 0.5 * self.g)
            acc[i] = kp * e + self.i_vel[i]
            if acc_ff is not None and acc_ff[i] is not None:
                acc[i] += acc_ff[i]
        return acc, vs

    # acceleration + yaw -> attitude + collective thrust (N)
    def attitude_from_accel(self, acc, yaw: float):
        g, m = self.g, self.mass_kg
        # Thrust force per unit mass, world: a - g e3; the body z axis points against it.
        fx, fy, fz = acc[0], acc[1], acc[2] - g
        fz = min(fz, -0.1 * g)
        # Tilt limit: keep the vertical part, shrink the horizontal part.
        h = math.hypot(fx, fy)
        hmax = -fz * math.tan(self.max_tilt_rad)
        if h > hmax:
            fx, fy = fx * hmax / h, fy * hmax / h
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        zb = (fx / n, fy / n, fz / n)  # body z (down) = -thrust direction = f / |f| since f points up
        zb = (-zb[0], -zb[1], -zb[2])
        xc = (math.cos(yaw), math.sin(yaw), 0.0)
        yb = (zb[1] * xc[2] - zb[2] * xc[1], zb[2] * xc[0] - zb[0] * xc[2], zb[0] * xc[1] - zb[1] * xc[0])
        ny = math.sqrt(yb[0] ** 2 + yb[1] ** 2 + yb[2] ** 2)
        yb = (yb[0] / ny, yb[1] / ny, yb[2] / ny)
        xb = (yb[1] * zb[2] - yb[2] * zb[1], yb[2] * zb[0] - yb[0] * zb[2], yb[0] * zb[1] - yb[1] * zb[0])
        q = _quat_from_rot_cols(xb, yb, zb)
        return q, m * n

    def rates_from_attitude(self, est, q_sp, rates_ff=(0.0, 0.0, 0.0)):
        qe = _qmul(_qconj((est.qw, est.qx, est.qy, est.qz)), q_sp)
        s = 2.0 if qe[0] >= 0.0 else -2.0
        lim = self.max_rate_rad_s
        return (_clip(s * self.k_att * qe[1] + rates_ff[0], lim),
                _clip(s * self.k_att * qe[2] + rates_ff[1], lim),
                _clip(s * self.k_att_yaw * qe[3] + rates_ff[2], lim))

    def torque_from_rates(self, est, rates_sp, freeze_i=False):
        w = (est.p_rad_s, est.q_rad_s, est.r_rad_s)
        I = (self.ix, self.iy, self.iz)
        dt = self.dt_s
        out = []
        for i in range(3):
            e = rates_sp[i] - w[i]
            if not freeze_i:
                self.i_rate[i] = _clip(self.i_rate[i] + self.ki_rate * e * dt, RATE_INTEGRAL_LIMIT)
            out.append(I[i] * (self.k_rate * e + self.i_rate[i]))
        p, q, r = w
        ix, iy, iz = I
        # Cancel the gyroscopic term so each axis is a clean double integrator.
        out[0] += q * r * (iz - iy)
        out[1] += r * p * (ix - iz)
        out[2] += p * q * (iy - ix)
        return out

    def mix(self, thrust_n: float, torque_nm) -> list[float]:
        """Rotor thrusts for the wrench, by offboard.model.Mixer's rules. When neither the
        roll/pitch + collective part nor the whole fits outside [0, u_max], the Mixer has
        nothing to resolve and its answer is the least-norm one, computed here on floats."""
        w = (thrust_n, torque_nm[0], torque_nm[1], torque_nm[2])
        u_max = self.mixer.u_max
        u = []
        for a, b, c, d in self._pinv_rows:
            base = a * w[0] + b * w[1] + c * w[2]
            if not 0.0 <= base <= u_max:
                break
            full = base + d * w[3]
            if not 0.0 <= full <= u_max:
                break
            u.append(full)
        else:
            return u
        import numpy as np

        return [float(x) for x in self.mixer.mix(np.array(w))]


# --- the flight stack ---------------------------------------------------------------------------


@dataclass
class Outputs:
    """What the loops asked for last (for ATTITUDE_TARGET / POSITION_TARGET_LOCAL_NED)."""

    quat_sp: tuple = (1.0, 0.0, 0.0, 0.0)
    rates_sp: tuple = (0.0, 0.0, 0.0)
    thrust_norm: float = 0.0
    position_sp: tuple = (0.0, 0.0, 0.0)
    velocity_sp: tuple = (0.0, 0.0, 0.0)
    rotors_n: list = field(default_factory=list)


class FlightStack:
    """Modes, arming and failsafes on sim time; drives the plant's rotor commands."""

    autopilot = 12           # HEARTBEAT autopilot: MAV_AUTOPILOT_PX4 (sim_bridge.ardupilot_stack: 3)
    reverts_mode_on_disarm = True    # PX4 goes back to the user's last armable mode on disarm
    # PX4's hover-thrust parameter, served as the vehicle file's hover unless [sim.params] sets it
    # (the file's figure, as a user sets MPC_THR_HOVER; [sim] mass_scale etc. make it wrong).
    hover_thrust_param: str | None = HOVER_THRUST_PARAM

    def __init__(self, vehicle, params: dict[str, float] | None = None, control_rate_hz: float = DEFAULT_CONTROL_RATE_HZ,
                 max_tilt_rad: float = DEFAULT_MAX_TILT_RAD, max_rate_rad_s: float = DEFAULT_MAX_RATE_RAD_S):
        self.vehicle = vehicle
        self.params = dict(PARAM_DEFAULTS)
        if params:
            self.params.update(params)
        self.dt_s = 1.0 / control_rate_hz
        self.ctl = Cascade(vehicle, self.dt_s, max_tilt_rad, max_rate_rad_s)
        if self.hover_thrust_param and self.hover_thrust_param not in self.params:
            self.params[self.hover_thrust_param] = round(self.ctl.mass_kg * self.ctl.g / self.ctl.max_collective_n, 4)
        self.mode = "AUTO.LOITER"
        self.mode_after_disarm = self.mode   # PX4's UserModeIntention::_nav_state_after_disarming
        self.armed = False
        self.failsafe = False
        self.crashed = False
        self.estimator_ready = False
        self.landed = True
        self.has_flown = False
        self.t_s = 0.0
        self.offboard_sp: OffboardSetpoint | None = None
        self.last_sp_t: float | None = None
        self.landed_since_s = 0.0
        self.hold_sp: tuple[float, float, float] | None = None
        self.hold_yaw = 0.0
        self.takeoff_down_m = -2.5
        self.rtl_phase = "return"
        self.failsafe_hold_until: float | None = None
        self.events: list[tuple[int, str]] = []
        self.out = Outputs(rotors_n=[0.0] * self.ctl.mixer.G.shape[1])
        self._est = None

    # --- helpers ----------------------------------------------------------------------------
    def note(self, severity: int, text: str) -> None:
        self.events.append((severity, text[:50]))

    def stream_live(self) -> bool:
        return self.last_sp_t is not None and self.t_s - self.last_sp_t <= STREAM_FRESH_S

    def in_air(self) -> bool:
        return not self.landed

    def base_mode(self) -> int:
        flags = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            flags |= 128
        if self.mode.startswith("AUTO."):
            flags |= 4 | 8 | 16
        elif self.mode == "POSCTL":
            flags |= 64 | 16 | 8
        elif self.mode == "OFFBOARD":
            sp = self.offboard_sp
            if sp is None or sp.kind in ("attitude", "position"):
                flags |= 16
        return flags

    def custom_mode(self) -> int:
        main, sub = MODES[self.mode]
        return (main << 16) | (sub << 24)

    def bytewise(self, name: str) -> bool:
        """Whether parameter ``name`` travels bytewise in PARAM_VALUE's float (PX4's integers)."""
        return name in INT_PARAMS

    def system_status(self) -> int:
        if not self.estimator_ready:
            return 0
        if self.crashed:
            return 6
        if self.failsafe:
            return 5
        return 4 if self.armed else 3

    def landed_state(self) -> int:
        if self.landed:
            return LANDED_ON_GROUND
        if self.mode == "AUTO.TAKEOFF":
            return LANDED_TAKEOFF
        if self.mode == "AUTO.LAND" or (self.mode == "AUTO.RTL" and self.rtl_phase == "land"):
            return LANDED_LANDING
        return LANDED_IN_AIR

    def _capture_hold(self) -> None:
        e = self._est
        if e is None:
            self.hold_sp, self.hold_yaw = (0.0, 0.0, 0.0), 0.0
        else:
            self.hold_sp = (e.north_m, e.east_m, e.down_m)
            self.hold_yaw = _yaw_of((e.qw, e.qx, e.qy, e.qz))

    def set_mode(self, mode: str, reason: str = "") -> None:
        if mode != self.mode:
            self.mode = mode
            self.note(SEV_INFO, f"Mode {mode}{': ' + reason if reason else ''}")
        if mode in ("AUTO.LOITER", "POSCTL", "AUTO.LAND", "AUTO.TAKEOFF", "AUTO.RTL"):
            self._capture_hold()
        if mode == "AUTO.RTL":
            self.rtl_phase = "return"

    def _user_mode(self, mode: str) -> None:
        """A mode a user (a command) asked for. As PX4's UserModeIntention::change: one that allows
        arming (not a land, return or take-off) becomes the mode the vehicle goes back to on disarm."""
        self.set_mode(mode)
        if mode not in MODES_PREVENTING_ARMING:
            self.mode_after_disarm = mode

    def _arm(self) -> None:
        self.armed = True
        self.has_flown = False
        self.landed_since_s = self.t_s
        self.failsafe = False
        self.ctl.reset()
        self.note(SEV_INFO, "Armed")

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self.failsafe_hold_until = None
        self.ctl.reset()
        self.note(SEV_INFO, f"Disarmed{': ' + why if why else ''}")
        if self.reverts_mode_on_disarm and self.mode != self.mode_after_disarm:
            # PX4 (UserModeIntention::onDisarm): landed and disarmed in AUTO.LAND, asked for or a
            # failsafe's (an RTL after the offboard loss), its HEARTBEAT shows the last mode a
            # command asked for that allows arming (OFFBOARD after an offboard flight), no "Mode" text.
            self.mode = self.mode_after_disarm
            self._capture_hold()

    # --- commands ---------------------------------------------------------------------------
    def command_arm(self, arm: bool, force: bool) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            if not force:
                if self.crashed:
                    self.note(SEV_CRITICAL, "Arming denied: vehicle crashed")
                    return TEMPORARILY_REJECTED
                if not self.estimator_ready:
                    self.note(SEV_CRITICAL, "Arming denied: estimator not ready")
                    return TEMPORARILY_REJECTED
                if self.mode == "OFFBOARD" and not self.stream_live():
                    self.note(SEV_CRITICAL, "Arming denied: no offboard signal")
                    return TEMPORARILY_REJECTED
            self._arm()
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not force and not self.landed:
            self.note(SEV_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self._disarm("forced" if force else "commanded")
        return ACCEPTED

    def command_set_mode(self, base_mode: float, main: float, sub: float) -> int:
        if not (int(base_mode) & 1):
            self.note(SEV_WARNING, "Only custom modes are supported")
            return UNSUPPORTED
        main_i = int(main) if math.isfinite(main) else -1
        sub_i = int(sub) if math.isfinite(sub) else 0
        if main_i != 4:
            sub_i = 0
        mode = MODE_BY_CODE.get((main_i, sub_i))
        if mode is None:
            self.note(SEV_WARNING, f"Mode {main_i}/{sub_i} not available")
            return DENIED
        if mode == "OFFBOARD" and self.in_air() and not self.stream_live():
            self.note(SEV_CRITICAL, "Offboard denied: no setpoints")
            return TEMPORARILY_REJECTED
        if mode == "AUTO.TAKEOFF":
            self.takeoff_down_m = -self.params["MIS_TAKEOFF_ALT"]
        self.failsafe = False
        self.failsafe_hold_until = None
        self._user_mode(mode)
        return ACCEPTED

    def command_takeoff(self, alt_amsl_m: float, home_alt_m: float) -> int:
        if not self.estimator_ready:
            return TEMPORARILY_REJECTED
        # As PX4: param7 is AMSL; below home + MIS_TAKEOFF_ALT (or NaN) it climbs to that minimum.
        min_rel = self.params["MIS_TAKEOFF_ALT"]
        rel = max(alt_amsl_m - home_alt_m, min_rel) if math.isfinite(alt_amsl_m) else min_rel
        self.takeoff_down_m = -rel
        self.failsafe = False
        self._user_mode("AUTO.TAKEOFF")
        return ACCEPTED

    def command_land(self) -> int:
        self._user_mode("AUTO.LAND")
        return ACCEPTED

    def command_rtl(self) -> int:
        self._user_mode("AUTO.RTL")
        return ACCEPTED

    def set_param(self, name: str, value: float) -> bool:
        if name not in self.params or not math.isfinite(value):
            return False
        if name == "COM_OBL_RC_ACT" and int(value) not in OBL_ACTIONS:
            return False
        if name != "COM_OBL_RC_ACT" and value < 0:
            return False
        self.params[name] = float(int(value)) if name in INT_PARAMS else float(value)
        return True

    # --- setpoints --------------------------------------------------------------------------
    def screen_setpoint(self, message: str, type_mask: int) -> None:
        """Raise SetpointError for a setpoint message this stack does not take (PX4: all three)."""

    def accept_setpoint(self, sp: OffboardSetpoint) -> None:
        self.offboard_sp = sp
        self.last_sp_t = sp.t_s

    # --- the periodic part ------------------------------------------------------------------
    def tick(self, est, plant_on_ground: bool, plant_crashed: bool) -> list[float]:
        """One control period at sim time est.t_s: state machine, then loops. Returns rotor
        thrust commands (N)."""
        self._est = est
        self.t_s = est.t_s
        if self.hold_sp is None:
            self._capture_hold()
        if plant_crashed and not self.crashed:
            self.crashed = True
            self.note(SEV_CRITICAL, "Crash detected, motors stopped")
            if self.armed:
                self._disarm("crash")
        was_landed = self.landed
        self.landed = plant_on_ground
        if self.armed and not self.landed:
            self.has_flown = True
        if self.landed and not was_landed:
            self.landed_since_s = self.t_s
            if self.armed:
                self.note(SEV_INFO, "Landing detected")
        self._state_machine()
        rotors = self._control(est) if self.armed else [0.0] * len(self.out.rotors_n)
        if not self.armed:
            self.ctl.reset()
        self.out.rotors_n = rotors
        return rotors

    def _state_machine(self) -> None:
        p, t = self.params, self.t_s
        if self.armed and self.landed:
            wait = p["COM_DISARM_LAND"] if self.has_flown else p["COM_DISARM_PRFLT"]
            if wait > 0 and t - self.landed_since_s >= wait:
                self._disarm("landed" if self.has_flown else "no takeoff")
        if self.mode == "OFFBOARD" and self.armed and (
                self.last_sp_t is None or t - self.last_sp_t > p["COM_OF_LOSS_T"]):
            self._offboard_lost()
        if self.failsafe and self.failsafe_hold_until is not None and t >= self.failsafe_hold_until:
            self.failsafe_hold_until = None
            self.set_mode("AUTO.LAND", "failsafe")
        if self.mode == "AUTO.TAKEOFF" and self.armed and self._est is not None:
            if abs(self._est.down_m - self.takeoff_down_m) < 0.15:
                self.set_mode("AUTO.LOITER", "takeoff done")
                self.hold_sp = (self.hold_sp[0], self.hold_sp[1], self.takeoff_down_m)
        if self.mode == "AUTO.RTL" and self._est is not None and self.rtl_phase == "return":
            e = self._est
            if math.hypot(e.north_m, e.east_m) < 0.3 and math.hypot(e.vn_m_s, e.ve_m_s) < 0.3:
                self.rtl_phase = "land"

    def _offboard_lost(self) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        self.failsafe = True
        self.note(SEV_CRITICAL, "Failsafe: offboard signal lost")
        if action == 3:
            self.set_mode("AUTO.RTL", "failsafe")
        elif action == 4:
            self.set_mode("AUTO.LAND", "failsafe")
        else:
            self.set_mode("AUTO.LOITER", "failsafe")
            self.failsafe_hold_until = self.t_s + self.params["SIM_OBL_HOLD_T"]

    def _control(self, est) -> list[float]:
        ctl, p = self.ctl, self.params
        vmax = (p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"])
        mode = self.mode
        idle = [0.0] * len(self.out.rotors_n)
        if mode == "OFFBOARD":
            sp = self.offboard_sp
            if sp is None:
                return idle
            if sp.kind == "actuator":
                Mmax = ctl.max_torque_nm
                T = sp.thrust * ctl.max_collective_n
                M = (sp.controls[0] * Mmax[0], sp.controls[1] * Mmax[1], sp.controls[2] * Mmax[2])
                self.out.thrust_norm = sp.thrust
                return ctl.mix(T, M)
            if sp.kind == "rates":
                self.out.rates_sp, self.out.thrust_norm = sp.rates_rad_s, sp.thrust
                M = ctl.torque_from_rates(est, sp.rates_rad_s, freeze_i=self.landed)
                return ctl.mix(sp.thrust * ctl.max_collective_n, M)
            if sp.kind == "attitude":
                rates = ctl.rates_from_attitude(est, sp.quat, sp.rates_rad_s)
                self.out.quat_sp, self.out.rates_sp, self.out.thrust_norm = sp.quat, rates, sp.thrust
                M = ctl.torque_from_rates(est, rates, freeze_i=self.landed)
                return ctl.mix(sp.thrust * ctl.max_collective_n, M)
            yaw = sp.yaw_rad
            if yaw is None:
                yaw = self.hold_yaw if sp.yaw_rate_rad_s is None else self.hold_yaw + sp.yaw_rate_rad_s * self.dt_s
            self.hold_yaw = yaw
            return self._fly_to(est, sp.position_ned_m, sp.velocity_ned_m_s, sp.accel_ned_m_s2, yaw, vmax)
        if self.landed and mode in ("AUTO.LOITER", "POSCTL", "AUTO.LAND") or \
                (self.landed and mode == "AUTO.RTL" and self.rtl_phase == "land"):
            return idle
        if mode in ("AUTO.LOITER", "POSCTL"):
            return self._fly_to(est, self.hold_sp, None, None, self.hold_yaw, vmax)
        if mode == "AUTO.TAKEOFF":
            target = (self.hold_sp[0], self.hold_sp[1], self.takeoff_down_m)
            return self._fly_to(est, target, None, None, self.hold_yaw, (vmax[0], 1.5, vmax[2]))
        if mode == "AUTO.LAND" or (mode == "AUTO.RTL" and self.rtl_phase == "land"):
            if mode == "AUTO.RTL":
                self.hold_sp = (0.0, 0.0, self.hold_sp[2])
            target = (self.hold_sp[0], self.hold_sp[1], None)
            return self._fly_to(est, target, (None, None, p["MPC_LAND_SPEED"]), None, self.hold_yaw, vmax)
        if mode == "AUTO.RTL":
            target = (0.0, 0.0, min(self.hold_sp[2], est.down_m))
            return self._fly_to(est, target, None, None, self.hold_yaw, vmax)
        return idle

    def _fly_to(self, est, pos_sp, vel_sp, acc_ff, yaw, vmax) -> list[float]:
        ctl = self.ctl
        acc, vs = ctl.accel_setpoint(est, pos_sp, vel_sp, acc_ff, *vmax, freeze_i=self.landed and (
            vel_sp is None or vel_sp[2] is None or vel_sp[2] >= 0))
        q_sp, T = ctl.attitude_from_accel(acc, yaw)
        rates = ctl.rates_from_attitude(est, q_sp)
        M = ctl.torque_from_rates(est, rates, freeze_i=self.landed)
        self.out.quat_sp, self.out.rates_sp = q_sp, rates
        self.out.thrust_norm = T / ctl.max_collective_n
        self.out.position_sp = tuple(0.0 if pos_sp is None or x is None else x for x in pos_sp or (0, 0, 0))
        self.out.velocity_sp = tuple(vs)
        return ctl.mix(T, M)
