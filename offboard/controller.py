"""The controller core: state + reference -> one setpoint, the same law for every output mode.

Per step (``Controller.step``):

1. e = state - reference in the design's state order. Horizontal position and velocity errors
   (and the reference acceleration) are rotated into the heading frame of the *current* yaw, and
   the yaw error is wrapped to (-pi, pi], so the hover linearization holds at any heading: the
   design's x/y are heading-frame forward/right.
2. Feedforward from the reference acceleration: ``a_ref - g e3 + (k_v/m) v_ref = -T/m b3`` gives
   the thrust ``T_ff`` and the tilt (phi_ref, theta_ref) the reference needs (k_v: the vehicle's
   linear drag, zero by default); its time derivative (from the reference jerk, acceleration and
   yaw rate) gives the body rates of the reference attitude. In thrust-torque mode the
   rotational drag k_w omega_ref is added to the torques. The attitude and
   rate errors are taken against those; the rates design sends those rates as its feedforward.
3. u = u_trim + u_ff - K e (``u_trim + u_ff`` is the feedforward command).
4. Limits (``ControllerConfig``): collective within [min, max]_thrust_frac of 4 u_max, body
   rates within max_rate_dps, commanded tilt within max_tilt_deg; in thrust-torque mode the
   wrench goes through :class:`offboard.model.Mixer` (roll/pitch first, then collective, then
   yaw) and the wrench actually achievable is what is sent.
5. Encoding to the wire setpoint of the mode, normalized per REFERENCE.md.

Integral states (lqi, and rates / attitude designed with integral action) are the running integrals of (measured - reference) for x, y, z (world
frame, rotated into the heading frame when used) and psi; they stop while the command saturates
(conditional integration) and are clamped.

Errors: a non-finite state or reference raises :class:`ControllerError` before anything is
computed, so the caller can stop commanding and fail safe; ``step`` never returns NaN.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .config import DESIGN_FOR_MODE, INTEGRAL_STATES, STATE_NAMES, ControllerConfig, VehicleParams
from .estimate import EstimateConditioner
from .hover_thrust import HoverThrustEstimator
from .frames import euler_to_quat, quat_to_euler
from .model import Mixer, allocation_matrix, max_collective_n, max_torques
from .state import MODES, SETPOINT_TYPES, AttitudeSetpoint, RatesSetpoint, Setpoint, ThrustTorqueSetpoint, VehicleState
from .trajectory import Reference

# Every quantity an error vector can hold, in this order; a design picks its states from it.
ERROR_NAMES = STATE_NAMES + INTEGRAL_STATES
UNITS = {"x": "m", "y": "m", "z": "m", "phi": "rad", "theta": "rad", "psi": "rad",
         "vx": "m_s", "vy": "m_s", "vz": "m_s", "p": "rad_s", "q": "rad_s", "r": "rad_s",
         "int_x": "m_s", "int_y": "m_s", "int_z": "m_s", "int_psi": "rad_s",
         "T": "n", "Mx": "n_m", "My": "n_m", "Mz": "n_m"}
# Wire fields of each mode's setpoint, in the order StepInfo.setpoint holds them.
SETPOINT_FIELDS = {mode: cls.FIELDS for mode, cls in SETPOINT_TYPES.items()}
# Share of max tilt the position error alone may ask for at rest; velocity and feedforward need
# the rest.
POSITION_TILT_SHARE = 0.7
# Integrators are clamped where they alone would ask for this share of the limits.
INTEGRAL_TILT_SHARE = 0.5
INTEGRAL_THRUST_SHARE = 0.3         # of m g
INTEGRAL_YAW_RAD = 0.5              # equivalent yaw error
# The hover-thrust estimate learns only this far (m) above the ground (Controller.reset).
AIRBORNE_HEIGHT_M = 0.5
# Below this height (m) above the ground the horizontal errors are not fed back (level lift-off).
LIFTOFF_HEIGHT_M = 0.1
# Steps of integration kept for a reset its counter names late (estimate.RESET_WINDOW_S at up to
# 1 kHz).
RESET_HISTORY_STEPS = 320
# Relative difference at which a limited command counts as saturated.
SAT_TOL = 1e-9
# A gain swap in flight (Controller.stage): what the new integrators cannot take of the command's
# difference between the old and the new law fades out over this long (s), so u has no step.
SWAP_BLEND_S = 0.5
# What a design and the limits decide in a Controller (copied from a staged one at a swap); the
# rest (vehicle, mode, mixer, estimate conditioner, hover thrust, integrators) is the flight's.
GAIN_ATTRS = ("design", "ccfg", "K", "u_trim", "max_tilt_rad", "max_rate_rad_s", "max_position_error_m",
              "max_integral", "_integral_bounds")


class ControllerError(RuntimeError):
    """The controller cannot compute a command (non-finite state, reference or result)."""


@dataclass(frozen=True)
class StepInfo:
    """What one step computed, for the log and the failsafes (SI units, fresh arrays each step).

    ``error``: e in ``error_names`` order (the design's state order; x/y and vx/vy in the
    heading frame). ``command``: the limited command in ``command_names`` order (N, N m, rad/s,
    rad), what the setpoint encodes. ``command_unlimited``: u before limits. ``setpoint``: the
    wire values of the setpoint (``SETPOINT_FIELDS[mode]``).
    """

    error: np.ndarray
    command: np.ndarray
    command_unlimited: np.ndarray
    setpoint: tuple[float, ...]
    thrust_ff_n: float
    phi_ref_rad: float
    theta_ref_rad: float
    thrust_saturated: bool          # collective clipped (limits or mixer)
    attitude_saturated: bool        # torques (mixer), rates or tilt clipped
    error_clamped: bool             # horizontal position error limited to keep the tilt sane
    integrating: bool               # integral states advanced this step (lqi only)
    integral: tuple[float, float, float, float]   # world-frame integrals x, y, z (m s), psi (rad s)
    error_names: tuple[str, ...]
    command_names: tuple[str, ...]
    rates_ff_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)   # body rates of the reference attitude

    @property
    def saturated(self) -> bool:
        return self.thrust_saturated or self.attitude_saturated


class _Feedforward(NamedTuple):
    """The reference's own command (Controller._feedforward): collective (N), tilt (rad), tilt
    rates (rad/s) and the body rates (rad/s) of the reference attitude."""

    thrust_n: float
    phi_rad: float
    theta_rad: float
    phi_rate_rad_s: float
    theta_rate_rad_s: float
    rates_rad_s: tuple[float, float, float]


class _LastStep(NamedTuple):
    """What the last Controller.command computed, kept as it came (plain lists and floats) for
    last_info, which makes the StepInfo off the state-to-setpoint path."""

    error: list[float]
    command: list[float] | tuple[float, ...]
    unlimited: list[float]
    wire: tuple[float, ...]
    feedforward: _Feedforward
    thrust_saturated: bool
    attitude_saturated: bool
    error_clamped: bool
    integrating: bool
    integral: tuple[float, float, float, float]


class StagedGains:
    """A new design and limits waiting for the loop's next step (:meth:`Controller.stage`);
    ``applied`` is set once the step took them, ``applied_s`` (time.monotonic) says when,
    ``step_without_reseed`` is |u_new - u_old| (each input, in its unit) the swap would have made
    without re-seeding and blending, ``jump`` what it made."""

    def __init__(self, shadow: "Controller"):
        self.values = {name: getattr(shadow, name) for name in GAIN_ATTRS}
        self.applied = threading.Event()
        self.applied_s = math.nan
        self.step_without_reseed: tuple[float, ...] = ()
        self.jump: tuple[float, ...] = ()
        self.u_old: list[float] = []          # the old law's feedback on the swap's step


class Controller:
    """State feedback ``u = u_trim + u_ff - K e`` for one design and one output mode.

    ``design`` is an :class:`offboard.design.Design` (kind, state_order, input_order, K, u_trim).
    ``mode`` is one of :data:`MODES`; the design kind must fit it (:data:`DESIGN_FOR_MODE`).
    ``feedforward=False`` drops the trajectory feedforward (thrust and tilt from the reference
    acceleration, rates from the yaw rate): the law then acts on the error alone.
    Everything is precomputed here; :meth:`step` does arithmetic only.
    """

    def __init__(self, design, vehicle: VehicleParams, ccfg: ControllerConfig, mode: str,
                 feedforward: bool = True):
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r} (one of {', '.join(MODES)})")
        if design.kind not in DESIGN_FOR_MODE[mode]:
            fits = [m for m, kinds in DESIGN_FOR_MODE.items() if design.kind in kinds]
            raise ValueError(f"design {design.kind!r} does not fit mode {mode!r}: mode {mode!r} takes "
                             f"design {' or '.join(DESIGN_FOR_MODE[mode])}; design {design.kind!r} "
                             f"flies mode {fits[0] if fits else '?'}")
        states, inputs = tuple(design.state_order), tuple(design.input_order)
        K = np.array(design.K, dtype=float)
        unknown = [s for s in states if s not in ERROR_NAMES]
        if unknown or K.shape != (len(inputs), len(states)) or not np.all(np.isfinite(K)):
            raise ValueError(f"design {design.kind!r}: K must be a finite {len(inputs)} x {len(states)} "
                             f"matrix over known states, got shape {K.shape}, unknown {unknown}")
        self.design = design
        self.vehicle = vehicle
        self.ccfg = ccfg
        self.mode = mode
        self.feedforward = bool(feedforward)
        self.error_names = states
        self.command_names = inputs
        self.setpoint_fields = SETPOINT_FIELDS[mode]
        self.K = K
        self.u_trim = np.array(design.u_trim, dtype=float)
        self.has_integral = "int_x" in states

        self.m = vehicle.mass_kg
        self.g = vehicle.gravity_m_s2
        self.kv_m = vehicle.drag_linear_n_per_m_s / vehicle.mass_kg     # 1/s
        self.kw = vehicle.drag_rotational_nm_per_rad_s
        self.attitude_lag_s = ccfg.attitude_lag_s if "phi" in states else 0.0
        self.max_collective_n = max_collective_n(vehicle)
        # Newtons -> the wire's normalised thrust: the file's rotor curve (REFERENCE.md) until
        # the flight stack's hover thrust is known (set_hover_thrust).
        self.thrust_per_n = 1.0 / self.max_collective_n
        self._set_thrust_band()
        self.max_tilt_rad = math.radians(ccfg.max_tilt_deg)
        self.max_rate_rad_s = math.radians(ccfg.max_rate_dps)
        self.max_torques_n_m = max_torques(vehicle)
        self.mixer = Mixer.for_vehicle(vehicle)
        self.G = allocation_matrix(vehicle)

        self.conditioner = EstimateConditioner(ccfg.velocity_bias_tau_s, ccfg.estimate_jump_m)
        # Where the estimate's frame has moved to since the flight began (sum of the resets):
        # the reference moves with it.
        self.ref_offset_m = [0.0, 0.0, 0.0]
        self._idx = tuple(ERROR_NAMES.index(s) for s in states)
        self._integral = [0.0, 0.0, 0.0, 0.0]
        # The mixer and allocation as rows of floats for the step (see _mix).
        self._pinv_rows = tuple(tuple(r) for r in self.mixer.G_pinv.tolist())
        self._G_rows = tuple(tuple(r) for r in self.G.tolist())
        self._max_torques = tuple(float(x) for x in self.max_torques_n_m)
        self.max_position_error_m = self._position_error_limits()
        self.max_integral = self._integral_limits()
        # An integrator the design does not have stays at zero.
        self._integral_bounds = tuple(lim if name in states else 0.0 for lim, name in
                                      zip(self.max_integral.tolist(), ERROR_NAMES[12:]))
        # The hover-thrust estimate (rates / attitude): it remaps newtons to the wire's thrust.
        self.hover_estimator = None
        if ccfg.hover_thrust_estimate and mode != "thrust-torque":
            self.hover_estimator = HoverThrustEstimator(self.m * self.g * self.thrust_per_n, self.g, self.kv_m)
        self._last_sent = None              # (thrust N, vertical part of the normalised thrust)
        # False while the vehicle flies itself (its own land mode after a handover): what we send
        # is not what it flies, and the hover thrust must not be learnt from it.
        self.hover_learning = True
        self._integrated_s: deque[tuple[float, float, float]] = deque(maxlen=RESET_HISTORY_STEPS)
        self._ground_down_m = None          # down (m) of the ground, when the flight started there
        self._ground_pending = False
        self._last = None
        # Gains the next step swaps in (stage): written by the staging thread only; the loop
        # takes one when it is not the one it took last (no lost update, no lock).
        self._staged: StagedGains | None = None
        self._taken: StagedGains | None = None
        self._blend: list | None = None            # [offset per input, seconds left] after a swap

    # --- a new design in flight --------------------------------------------------------------------

    def stage(self, design, ccfg: ControllerConfig) -> StagedGains:
        """Have the next step fly ``design`` with limits ``ccfg`` (same kind, states and inputs),
        without a step in the command: the integrators take up the difference between the old
        and the new law on that step's error, and what they cannot take fades out over
        SWAP_BLEND_S. Everything is computed here, in the caller's thread (a controller built
        for the new design); the step only copies it. Raises ValueError for a design that does
        not fit. A design staged before the step took the last one replaces it."""
        if (design.kind, tuple(design.state_order), tuple(design.input_order)) != (
                self.design.kind, self.error_names, self.command_names):
            raise ValueError(f"design {design.kind!r} over {list(design.state_order)} does not replace "
                             f"{self.design.kind!r} over {list(self.error_names)}")
        staged = StagedGains(Controller(design, self.vehicle, ccfg, self.mode, self.feedforward))
        self._staged = staged
        return staged

    def _swap(self, staged: StagedGains, e: list[float], c: float, s: float) -> list[float]:
        """Take ``staged`` on this step, whose error is ``e`` (the design's order): returns the
        error with the re-seeded integrators. Loop thread only."""
        K_old = self.K
        for name, value in staged.values.items():
            setattr(self, name, value)
        self._set_thrust_band()
        ev = np.array(e)
        u_old = -(K_old @ ev)
        if self.has_integral:
            cols = [self.error_names.index(n) for n in INTEGRAL_STATES if n in self.error_names]
            # K_I dI = (K_old - K_new) e: the integrals (heading frame) that keep u where it was.
            dI = np.linalg.lstsq(self.K[:, cols], (K_old - self.K) @ ev, rcond=None)[0]
            d = dict(zip((self.error_names[i] for i in cols), dI.tolist()))
            dx, dy = d.get("int_x", 0.0), d.get("int_y", 0.0)
            I, lim = self._integral, self._integral_bounds
            # heading -> world: the inverse of (c I0 + s I1, -s I0 + c I1)
            for i, de in enumerate((c * dx - s * dy, s * dx + c * dy, d.get("int_z", 0.0), d.get("int_psi", 0.0))):
                I[i] = min(max(I[i] + de, -lim[i]), lim[i])
            world = {"int_x": c * I[0] + s * I[1], "int_y": -s * I[0] + c * I[1], "int_z": I[2], "int_psi": I[3]}
            for i in cols:
                ev[i] = world[self.error_names[i]]
        u_new = -(self.K @ ev)
        staged.u_old = u_old.tolist()
        staged.step_without_reseed = tuple(abs(x) for x in ((K_old - self.K) @ np.array(e)).tolist())
        offset = (u_old - u_new).tolist()
        self._blend = [offset, SWAP_BLEND_S] if any(offset) else None
        staged.applied_s = time.monotonic()
        return ev.tolist()

    # --- precomputation -------------------------------------------------------------------------

    def _tilt_per_unit(self, state: str, tilt_state: str) -> float:
        """Steady tilt (rad) the law asks for per unit of ``state`` error, all else at rest."""
        K, s = self.K, self.error_names
        if state not in s:
            return 0.0
        j = s.index(state)
        if self.mode == "attitude":
            row = self.command_names.index(tilt_state)
            if tilt_state in s:
                # The design models the attitude loop: it settles where tilt = tilt_sp, and the
                # setpoint also feeds back the tilt: tilt (1 + K_tilt) = -K_state state.
                return abs(K[row, j] / (1.0 + K[row, s.index(tilt_state)]))
            return abs(K[row, j])
        # The torque (or rate) loop settles where its input is zero: the tilt error balances the
        # position error through the gains of the input that drives that tilt.
        a = s.index(tilt_state)
        row = int(np.argmax(np.abs(K[:, a])))
        return abs(K[row, j] / K[row, a]) if K[row, a] != 0 else 0.0

    def _position_error_limits(self) -> tuple[float, float]:
        out = []
        for pos, tilt in (("x", "theta"), ("y", "phi")):
            k = self._tilt_per_unit(pos, tilt)
            out.append(POSITION_TILT_SHARE * self.max_tilt_rad / k if k > 0 else math.inf)
        return out[0], out[1]

    def _integral_limits(self) -> np.ndarray:
        lim = np.full(4, math.inf)
        if not self.has_integral:
            return lim
        for i, (name, tilt) in enumerate((("int_x", "theta"), ("int_y", "phi"))):
            k = self._tilt_per_unit(name, tilt)
            if k > 0:
                lim[i] = INTEGRAL_TILT_SHARE * self.max_tilt_rad / k
        kz = abs(self.K[self.command_names.index("T"), self.error_names.index("int_z")])
        if kz > 0:
            lim[2] = INTEGRAL_THRUST_SHARE * self.m * self.g / kz
        k = self._tilt_per_unit("int_psi", "psi")
        if k > 0:
            lim[3] = INTEGRAL_YAW_RAD / k
        return lim

    def _remap_thrust(self, hover_thrust: float) -> None:
        """set_hover_thrust without a jump in what goes on the wire: the z integrator takes up the
        difference (it was holding the mapping error the new hover thrust removes)."""
        k1 = self.thrust_per_n
        self.set_hover_thrust(hover_thrust)
        k2 = self.thrust_per_n
        if self._last_sent is None or "int_z" not in self.error_names or k1 == k2:
            return
        kiz = self.K[0, self.error_names.index("int_z")]
        if kiz != 0.0:
            # u0 = ... - kiz I_z must become (k1 / k2) u0 so that k2 u0' = k1 u0.
            self._integral[2] -= (k1 / k2 - 1.0) * self._last_sent[0] / kiz

    def set_hover_thrust(self, hover_thrust: float) -> None:
        """Map newtons to the wire's normalised thrust through the vehicle's hover point: the
        normalised thrust ``hover_thrust`` (0..1, e.g. PX4's MPC_THR_HOVER or its hover-thrust
        estimate) gives m g, linearly, as PX4's own position controller maps acceleration to
        thrust. Replaces the file's rotor curve, which a real vehicle may not follow."""
        if not (math.isfinite(hover_thrust) and 0.0 < hover_thrust < 1.0):
            raise ValueError(f"hover thrust must be in (0, 1), got {hover_thrust}")
        self.thrust_per_n = hover_thrust / (self.m * self.g)
        self._set_thrust_band()

    def _set_thrust_band(self) -> None:
        """The collective band (N) of ccfg's thrust fractions: fractions of the vehicle's
        maximum collective for thrust-torque setpoints, of the wire's normalised thrust range
        (through thrust_per_n) for rates and attitude."""
        per_n = 1.0 / self.max_collective_n if self.mode == "thrust-torque" else self.thrust_per_n
        self.t_min_n = self.ccfg.min_thrust_frac / per_n
        self.t_max_n = self.ccfg.max_thrust_frac / per_n

    def adopt_hover_thrust(self, hover_thrust: float, learn: bool = False) -> None:
        """The flight stack's own hover thrust (PX4's MPC_THR_HOVER, ArduCopter's
        MOT_THST_HOVER), before the flight: the newton mapping and the hover-thrust estimate
        start from it. ``learn``: estimate it in flight from there even when the file's
        ``hover_thrust_estimate`` is off (the stack's figure is only a setting: PX4's)."""
        self.set_hover_thrust(hover_thrust)
        if (self.hover_estimator is not None or learn) and self.mode != "thrust-torque":
            self.hover_estimator = HoverThrustEstimator(hover_thrust, self.g, self.kv_m)

    def thrust_n(self, normalised: float) -> float:
        """The collective (N) a normalised wire thrust stands for (inverse of the mapping)."""
        return normalised / self.thrust_per_n

    def reset(self, on_ground: bool = False) -> None:
        """Clear the integrators and the estimate's history (call when the vehicle leaves the
        ground or the law takes over). ``on_ground``: the vehicle stands on the ground now; the
        next state's height is the ground's. Below LIFTOFF_HEIGHT_M above it the horizontal
        errors are not fed back (a level lift-off: a vehicle on its legs cannot move sideways,
        and tilt commands from an estimate drifting on the ground tip it over, as a heavy
        vehicle waiting for its thrust did on PX4), and the hover thrust is not learnt below
        AIRBORNE_HEIGHT_M."""
        staged = self._staged
        if staged is not self._taken:   # nothing flies yet: taken as it is
            self._taken = staged
            self._swap(staged, [0.0] * len(self.error_names), 1.0, 0.0)
            staged.applied.set()
        self._blend = None
        self._integral = [0.0, 0.0, 0.0, 0.0]
        self.conditioner.reset()
        self._integrated_s.clear()
        self._last_sent = None          # the hover-thrust estimate itself is kept: it is the vehicle's
        self.hover_learning = True
        self._ground_pending = bool(on_ground)
        self._ground_down_m = None

    @property
    def integral(self) -> np.ndarray:
        """World-frame integrals of (measured - reference): x, y, z (m s), psi (rad s); a copy."""
        return np.array(self._integral)

    # --- the step ----------------------------------------------------------------------------

    def step(self, state: VehicleState, ref: Reference, dt_s: float) -> tuple[Setpoint, StepInfo]:
        """One control step: the setpoint for ``state`` against ``ref``, and what it computed;
        ``dt_s`` (s) advances the integrators. Raises :class:`ControllerError` on a non-finite input."""
        sp = self.command(state, ref, dt_s)
        return sp, self.last_info()

    def command(self, state: VehicleState, ref: Reference, dt_s: float) -> Setpoint:
        """The setpoint of :meth:`step` alone; :meth:`last_info` then gives its StepInfo. The
        flight loop sends the setpoint first and builds the StepInfo after, off the
        state-to-setpoint path: scalars are plain floats here because numpy's per-call cost on
        3- and 4-vectors would be most of the step."""
        pos, vel, q, w = state.position_ned_m, state.velocity_ned_m_s, state.attitude_quat, state.rates_frd_rad_s
        x, y, z = pos                   # plain floats, as the state carries them
        vx, vy, vz = vel
        qw, qx, qy, qz = q
        p, qq, r = w
        xr, yr, zr = ref.position_ned_m.tolist()
        vxr, vyr, vzr = ref.velocity_ned_m_s.tolist()
        an, ae, ad = ref.accel_ned_m_s2.tolist()
        yaw_ref, yaw_rate_ref = float(ref.yaw_rad), float(ref.yaw_rate_rad_s)
        if not math.isfinite(x + y + z + vx + vy + vz + qw + qx + qy + qz + p + qq + r):
            raise ControllerError(f"non-finite state: position {list(pos)}, velocity {list(vel)}, "
                                  f"quaternion {list(q)}, rates {list(w)}")
        if not math.isfinite(xr + yr + zr + vxr + vyr + vzr + an + ae + ad + yaw_ref + yaw_rate_ref):
            raise ControllerError(f"non-finite reference: {ref}")
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ControllerError(f"dt_s must be finite and >= 0, got {dt_s}")
        if qw * qw + qx * qx + qy * qy + qz * qz < 0.25:
            raise ControllerError(f"attitude quaternion far from unit norm: {list(q)}")
        phi, theta, psi = quat_to_euler((qw, qx, qy, qz))
        c, s = math.cos(psi), math.sin(psi)
        if self._ground_pending:
            self._ground_down_m, self._ground_pending = z, False
        ground = self._ground_down_m
        if self.hover_estimator is not None:
            self._learn_hover_thrust(z, vz, dt_s, ground)
        vx, vy, vz, jump = self.conditioner.update(x, y, z, vx, vy, vz, dt_s, state.estimate_resets)
        off = self.ref_offset_m
        if jump is not None:
            # An estimator reset: the vehicle did not move, its estimate did; so does the path.
            off[0] += jump[0]
            off[1] += jump[1]
            off[2] += jump[2]
            age = self.conditioner.jump_age_s
            if age > 0.0:
                # Known late (its counter came after it): what the integrators took of the jump
                # meanwhile is taken back, so they hold the force they held before it.
                h_s = z_s = 0.0
                for dt, h, zi in reversed(self._integrated_s):
                    if age <= 1e-9:
                        break
                    age -= dt
                    h_s, z_s = h_s + h, z_s + zi
                I, lim = self._integral, self._integral_bounds
                for i, d in enumerate((jump[0] * h_s, jump[1] * h_s, jump[2] * z_s)):
                    I[i] = min(max(I[i] - d, -lim[i]), lim[i])
        xr, yr, zr = xr + off[0], yr + off[1], zr + off[2]

        # World -> heading frame of the current yaw: (forward, right) = Rz(psi)^T (north, east).
        dxn, dyn = x - xr, y - yr
        ex, ey, ez = c * dxn + s * dyn, -s * dxn + c * dyn, z - zr
        dvn, dve = vx - vxr, vy - vyr
        evx, evy, evz = c * dvn + s * dve, -s * dvn + c * dve, vz - vzr
        e_psi = math.atan2(math.sin(psi - yaw_ref), math.cos(psi - yaw_ref))

        lifting_off = ground is not None and z > ground - LIFTOFF_HEIGHT_M
        if lifting_off:
            ex = ey = evx = evy = 0.0
        clamped = False
        ex_max, ey_max = self.max_position_error_m
        if abs(ex) > ex_max:
            ex, clamped = math.copysign(ex_max, ex), True
        if abs(ey) > ey_max:
            ey, clamped = math.copysign(ey_max, ey), True

        ff = self._feedforward(ref, c, s, an, ae, ad, vxr, vyr, vzr, yaw_rate_ref) if self.feedforward else \
            _Feedforward(self.m * self.g, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, yaw_rate_ref))
        t_ff, phi_ref, theta_ref = ff.thrust_n, ff.phi_rad, ff.theta_rad
        p_ref, q_ref, r_ref = ff.rates_rad_s

        full = [ex, ey, ez, phi - phi_ref, theta - theta_ref, e_psi, evx, evy, evz,
                p - p_ref, qq - q_ref, r - r_ref]
        I = self._integral
        if self.has_integral:
            full += (c * I[0] + s * I[1], -s * I[0] + c * I[1], I[2], I[3])
        e = [full[i] for i in self._idx]
        staged = self._staged
        if staged is self._taken:
            staged = None
        else:                           # a design set in flight: swapped here, between two steps
            self._taken = staged
            e = self._swap(staged, e, c, s)
        Ke = self.K.dot(np.array(e)).tolist()
        u = [-k for k in Ke]
        blend = self._blend
        if blend is not None:
            offset, left = blend
            share = left / SWAP_BLEND_S
            u = [a + share * b for a, b in zip(u, offset)]
            blend[1] = left - dt_s
            if blend[1] <= 0.0:
                self._blend = None
        if staged is not None:
            staged.jump = tuple(abs(a - b) for a, b in zip(u, staged.u_old))
            staged.applied.set()
        u[0] += t_ff
        if self.mode == "rates" and self.feedforward:
            u[1] += p_ref
            u[2] += q_ref
            u[3] += r_ref
        elif self.mode == "attitude":
            # Lead through the flight stack's attitude lag: the setpoint runs ahead by lag x rate.
            u[1] += phi_ref + self.attitude_lag_s * ff.phi_rate_rad_s
            u[2] += theta_ref + self.attitude_lag_s * ff.theta_rate_rad_s
        elif self.mode == "thrust-torque" and self.kw and self.feedforward:
            # the torque that holds the reference rates against rotational drag
            u[1] += self.kw * p_ref
            u[2] += self.kw * q_ref
            u[3] += self.kw * r_ref
        if not all(map(math.isfinite, u)):
            raise ControllerError(f"non-finite command {u} from error {e}")

        command, setpoint, values, thrust_sat, att_sat = self._limit_and_encode(u, psi, yaw_ref)
        if self.hover_estimator is not None:
            self._last_sent = (command[0], values[0] * math.cos(phi) * math.cos(theta))

        integrating = self.has_integral and not (thrust_sat or att_sat) and dt_s > 0.0
        if integrating:
            # World-frame errors (the integrals are world-frame); none sideways while lifting off.
            self._integrate((0.0, 0.0) if lifting_off else (dxn, dyn), ez, e_psi, dt_s)
        # How long each recent step integrated (sideways, down): a reset known late takes its
        # jump back out of the integrators over those.
        self._integrated_s.append((dt_s, dt_s if integrating and not lifting_off else 0.0,
                                   dt_s if integrating else 0.0))
        self._last = _LastStep(e, command, u, values, ff, thrust_sat, att_sat, clamped, integrating, tuple(I))
        return setpoint

    def _learn_hover_thrust(self, down_m: float, vd_m_s: float, dt_s: float, ground_down_m: float | None) -> None:
        """One step of the hover-thrust estimate from the last thrust sent and the climb rate;
        only in the air (PX4 waits for its land detector): on the legs the thrust holds nothing
        up and the filter would learn a hover thrust of zero. Not while the vehicle flies itself
        (``hover_learning`` False: it ignores the thrust sent, and the filter would run to its bound)."""
        if self._last_sent is not None and dt_s > 0.0 and self.hover_learning and (
                ground_down_m is None or down_m < ground_down_m - AIRBORNE_HEIGHT_M):
            self._remap_thrust(self.hover_estimator.update(self._last_sent[1], vd_m_s, dt_s))

    def _integrate(self, horizontal_m: tuple[float, float], down_m: float, yaw_rad: float, dt_s: float) -> None:
        """Advance the integrals by the world-frame errors (m, rad) over ``dt_s``, clamped."""
        I, lim = self._integral, self._integral_bounds
        for i, de in enumerate((horizontal_m[0], horizontal_m[1], down_m, yaw_rad)):
            I[i] = min(max(I[i] + de * dt_s, -lim[i]), lim[i])

    def _feedforward(self, ref: Reference, c: float, s: float, an: float, ae: float, ad: float,
                     vxr: float, vyr: float, vzr: float, yaw_rate_ref: float) -> _Feedforward:
        """What the reference asks for by itself: the thrust vector T b3 = m (g e3 - a_ref), seen
        in the heading frame (cos/sin of the current yaw ``c``, ``s``), as a collective (N) and a
        tilt (rad), their rates from the jerk, and the body rates of that attitude."""
        # Drag: the thrust also pushes k_v v_ref against the air (a_eff = a_ref + k_v/m v_ref).
        kv = self.kv_m
        an, ae, ad = an + kv * vxr, ae + kv * vyr, ad + kv * vzr
        af, ar_ = c * an + s * ae, -s * an + c * ae
        vzf = self.g - ad
        t_ff = self.m * math.sqrt(af * af + ar_ * ar_ + vzf * vzf)
        theta_ref = math.atan2(-af, vzf)
        phi_ref = math.atan2(ar_, math.hypot(af, vzf))
        # Tilt rate from the jerk: d/dt of the heading-frame thrust direction, the frame
        # turning at the reference yaw rate (the vehicle follows it).
        jr = ref.jerk_ned_m_s3
        jn, je, jd = (0.0, 0.0, 0.0) if jr is None else jr.tolist()
        if not math.isfinite(jn + je + jd):
            raise ControllerError(f"non-finite reference jerk: {jr}")
        if kv:
            a0n, a0e, a0d = ref.accel_ned_m_s2.tolist()
            jn, je, jd = jn + kv * a0n, je + kv * a0e, jd + kv * a0d
        daf = c * jn + s * je + yaw_rate_ref * ar_
        dar = -s * jn + c * je - yaw_rate_ref * af
        # Thrust direction (-af, -ar, vzf) and its derivative (-daf, -dar, -jd).
        h2 = af * af + vzf * vzf
        theta_rate = (vzf * -daf - (-af) * -jd) / h2
        h = math.sqrt(h2)
        dh = ((-af) * -daf + vzf * -jd) / h
        phi_rate = (h * dar - ar_ * dh) / (h2 + ar_ * ar_)
        lim = self.max_tilt_rad
        if abs(theta_ref) > lim:
            theta_ref, theta_rate = math.copysign(lim, theta_ref), 0.0
        if abs(phi_ref) > lim:
            phi_ref, phi_rate = math.copysign(lim, phi_ref), 0.0
        # Body rates of the reference attitude (T of seed 000 applied to the Euler rates).
        sf, cf = math.sin(phi_ref), math.cos(phi_ref)
        st, ct = math.sin(theta_ref), math.cos(theta_ref)
        p_ref = phi_rate - st * yaw_rate_ref
        q_ref = cf * theta_rate + sf * ct * yaw_rate_ref
        r_ref = -sf * theta_rate + cf * ct * yaw_rate_ref
        return _Feedforward(t_ff, phi_ref, theta_ref, phi_rate, theta_rate, (p_ref, q_ref, r_ref))

    def last_info(self) -> StepInfo:
        """The StepInfo of the last :meth:`command` (fresh arrays)."""
        last = self._last
        ff = last.feedforward
        return StepInfo(error=np.array(last.error), command=np.array(last.command, dtype=float),
                        command_unlimited=np.array(last.unlimited), setpoint=last.wire,
                        thrust_ff_n=ff.thrust_n, phi_ref_rad=ff.phi_rad, theta_ref_rad=ff.theta_rad,
                        thrust_saturated=last.thrust_saturated, attitude_saturated=last.attitude_saturated,
                        error_clamped=last.error_clamped, integrating=last.integrating, integral=last.integral,
                        error_names=self.error_names, command_names=self.command_names,
                        rates_ff_rad_s=ff.rates_rad_s)

    def _mix(self, wrench: list[float]) -> list[float]:
        """Rotor thrusts (N) for the wrench [T, Mx, My, Mz]: Mixer.mix, short-cut when it would
        return the plain pseudo-inverse (roll/pitch/collective and then yaw all fit), which is
        the common case; in plain floats, which for a few rotors beats numpy's per-call cost."""
        T, mx, my, mz = wrench
        umax = self.mixer.u_max
        rotors = []
        for a, b, c, d in self._pinv_rows:
            rpt = a * T + b * mx + c * my
            u = rpt + d * mz
            if not (0.0 <= rpt <= umax and 0.0 <= u <= umax):
                return self.mixer.mix(np.array(wrench)).tolist()
            rotors.append(u)
        return rotors

    def _limit_and_encode(self, u: list[float], psi: float, yaw_ref: float):
        t_req = u[0]
        t = min(max(t_req, self.t_min_n), self.t_max_n)
        thrust_sat = t != t_req
        if self.mode == "thrust-torque":
            wrench = [t, u[1], u[2], u[3]]
            rotors = self._mix(wrench)
            achieved = [math.fsum(g * r for g, r in zip(row, rotors)) for row in self._G_rows]
            tol = SAT_TOL * max(1.0, self.max_collective_n)
            thrust_sat = thrust_sat or abs(achieved[0] - t) > tol
            mt = self._max_torques
            att_sat = any(abs(achieved[i] - wrench[i]) > SAT_TOL * mt[i - 1] + 1e-15 for i in (1, 2, 3))
            norm = (achieved[1] / mt[0], achieved[2] / mt[1], achieved[3] / mt[2])
            thrust = achieved[0] / self.max_collective_n
            sp = ThrustTorqueSetpoint(thrust, *norm)
            return achieved, sp, (thrust, *norm), thrust_sat, att_sat
        if self.mode == "rates":
            lim = self.max_rate_rad_s
            p, q, r = (min(max(v, -lim), lim) for v in u[1:])
            att_sat = p != u[1] or q != u[2] or r != u[3]
            thrust = t * self.thrust_per_n
            sp = RatesSetpoint(thrust, p, q, r)
            return (t, p, q, r), sp, (thrust, p, q, r), thrust_sat, att_sat
        # attitude: the tilt is commanded about the current heading; re-express it for the yaw
        # the setpoint carries (the reference's), so the thrust points where the law wants.
        lim = self.max_tilt_rad
        phi = min(max(u[1], -lim), lim)
        theta = min(max(u[2], -lim), lim)
        att_sat = phi != u[1] or theta != u[2]
        phi_sp, theta_sp = retilt(phi, theta, psi - yaw_ref)
        quat = euler_to_quat(phi_sp, theta_sp, yaw_ref)
        thrust = t * self.thrust_per_n
        sp = AttitudeSetpoint(thrust, quat)
        return (t, phi, theta), sp, (thrust, float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])), thrust_sat, att_sat


def retilt(phi: float, theta: float, dpsi: float) -> tuple[float, float]:
    """Roll and pitch (rad) that point body z the same way seen from another heading frame:
    (phi, theta) hold about yaw psi, the result about yaw psi - dpsi."""
    if dpsi == 0.0:
        return phi, theta
    # b3 in the heading frame: (cos phi sin theta, -sin phi, cos phi cos theta).
    bx, by, bz = math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(phi) * math.cos(theta)
    c, s = math.cos(dpsi), math.sin(dpsi)
    bx, by = c * bx - s * by, s * bx + c * by
    return math.atan2(-by, math.hypot(bx, bz)), math.atan2(bx, bz)


def tilt_rad(phi: float, theta: float) -> float:
    """Angle between body z and world z (rad) for 3-2-1 roll and pitch."""
    return math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta))))
