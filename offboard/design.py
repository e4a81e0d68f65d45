"""Linear state-feedback designs on the hover linearization (seed 000 chapter 2, seed 001).

Every design returns a :class:`Design`: the gain K (rows = inputs, columns = states, in the
documented orders), the trim input, the closed-loop poles and a per-loop analysis (zeta, wn, time
constant, step metrics) computed with python-control's ``damp`` and ``step_info``.

The control law everywhere is ``u = u_trim + u_ff - K e`` with ``e = state - reference``; for the
integral design the extra states are the running integrals of (measured - reference).

Kinds:
- ``poles``: seed 001's pole placement, block by block (roll, pitch, yaw, vertical from one
  (zeta, wn) pair each; lateral and longitudinal four-state blocks from the attitude pair and an
  outer position pair).
- ``lqr``: continuous LQR on the 12-state model; Q, R from Bryson's rule.
- ``dlqr``: the same, discretized with a zero-order hold at the loop rate.
- ``lqi``: LQR with integral action on x, y, z, psi.
- ``rates``: 9 states (no body rates), inputs collective thrust and body rates.
- ``attitude``: 6 states (position, velocity), inputs thrust, roll and pitch (yaw follows the
  reference).

``[controller] integral = true`` makes ``rates`` and ``attitude`` LQI designs: python-control's
``lqr(A, B, Q, R, integral_action=C)`` augments the model with the integrals of C x (x, y, z,
and psi for rates; the attitude design has no yaw state, the flight stack holds the yaw it is
sent) and returns K over [x; int]. A standing force the model lacks (drag it gets wrong, a
heavier vehicle, a rotor curve that is off, an estimate bias) then leaves no standing error.

The vehicle's linear drag (``drag_linear``, ``drag_rotational``) is part of every model here.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Mapping

import control
import numpy as np

from .config import INTEGRAL_NAMES, INTEGRAL_STATES, Config, ControllerConfig, DESIGN_KINDS, LoopSpec, VehicleParams
from .model import (STATE_ORDER, WRENCH_ORDER, Controllability, QuadModel, controllability, max_collective_n,
                    max_torques)

RATES_STATES = STATE_ORDER[:9]
RATES_INPUTS = ("T", "p", "q", "r")
ATTITUDE_STATES = ("x", "y", "z", "vx", "vy", "vz")
ATTITUDE_INPUTS = ("T", "phi", "theta")

DEFAULT_POLES = {
    "roll": LoopSpec(0.7, 8.0), "pitch": LoopSpec(0.7, 8.0), "yaw": LoopSpec(0.8, 3.0),
    "vertical": LoopSpec(0.9, 2.0), "lateral": LoopSpec(0.9, 1.0), "longitudinal": LoopSpec(0.9, 1.0),
}
# Bryson's rule defaults: the largest acceptable excursion of each state (m, rad, m/s, rad/s).
DEFAULT_MAX_STATE = {"x": 0.5, "y": 0.5, "z": 0.3, "phi": 0.3, "theta": 0.3, "psi": 0.5,
                     "vx": 1.0, "vy": 1.0, "vz": 0.5, "p": 2.0, "q": 2.0, "r": 1.0}
DEFAULT_MAX_INTEGRAL = {"x": 0.5, "y": 0.5, "z": 0.3, "psi": 0.5}
# Loops whose damping ratio is below this are flagged as poorly damped.
MIN_GOOD_ZETA = 0.4
# A loop faster than this fraction of the sampling frequency is flagged: a fixed-rate loop only
# behaves like its continuous design when the poles are well below the sample rate.
MAX_POLE_FRACTION_OF_SAMPLE = 0.1


# --- the loops each kind reports ---------------------------------------------------------------

# name -> (states of the block, input that drives it); the first state is the loop's output.
LOOPS_BY_KIND: dict[str, dict[str, tuple[tuple[str, ...], str]]] = {
    "wrench": {
        "roll": (("phi", "p"), "Mx"),
        "pitch": (("theta", "q"), "My"),
        "yaw": (("psi", "r"), "Mz"),
        "vertical": (("z", "vz"), "T"),
        "lateral": (("y", "vy", "phi", "p"), "Mx"),
        "longitudinal": (("x", "vx", "theta", "q"), "My"),
    },
    "rates": {
        "roll": (("phi",), "p"),
        "pitch": (("theta",), "q"),
        "yaw": (("psi",), "r"),
        "vertical": (("z", "vz"), "T"),
        "lateral": (("y", "vy", "phi"), "p"),
        "longitudinal": (("x", "vx", "theta"), "q"),
    },
    "attitude": {
        "vertical": (("z", "vz"), "T"),
        "lateral": (("y", "vy"), "phi"),
        "longitudinal": (("x", "vx"), "theta"),
    },
}
# Inner-loop states a rates or attitude design carries when it models the flight stack's lag.
INNER_STATES = {
    "rates": {"roll": ("p",), "pitch": ("q",), "yaw": ("r",), "lateral": ("p",), "longitudinal": ("q",)},
    "attitude": {"lateral": ("phi",), "longitudinal": ("theta",)},
}
# The integral design adds each axis' integrator to the blocks that hold its position.
INTEGRATOR_OF = dict(zip(INTEGRAL_NAMES, INTEGRAL_STATES))


@dataclass(frozen=True)
class Mode:
    """One closed-loop mode: pole (rad/s, continuous equivalent), damping ratio, natural frequency."""

    pole: complex
    zeta: float
    wn_rad_s: float

    @property
    def tau_s(self) -> float:
        """Time constant 1 / (zeta wn) of the envelope (inf for a pole on the imaginary axis)."""
        decay = self.zeta * self.wn_rad_s
        return math.inf if decay <= 0 else 1.0 / decay


@dataclass(frozen=True)
class LoopReport:
    name: str
    states: tuple[str, ...]
    input: str
    K: np.ndarray                  # gains on ``states``
    A_cl: np.ndarray               # closed-loop matrix of the block (discrete for dlqr)
    B_ref: np.ndarray              # how a step in the output's reference enters the block
    dt_s: float | None
    poles: np.ndarray              # closed-loop eigenvalues (z-plane for dlqr)
    modes: tuple[Mode, ...]
    overshoot_pct: float
    rise_s: float
    settling_s: float

    def system(self) -> control.StateSpace:
        """Reference of the first state -> that state, through the closed loop."""
        C = np.zeros((1, len(self.states)))
        C[0, 0] = 1.0
        return control.ss(self.A_cl, self.B_ref, C, 0.0, self.dt_s if self.dt_s else 0)

    @property
    def dominant(self) -> Mode:
        """The slowest mode: it sets how the loop settles."""
        return min(self.modes, key=lambda m: m.wn_rad_s)

    @property
    def zeta(self) -> float:
        return self.dominant.zeta

    @property
    def worst_zeta(self) -> float:
        return min(m.zeta for m in self.modes)

    @property
    def wn_rad_s(self) -> float:
        return self.dominant.wn_rad_s


@dataclass(frozen=True)
class Design:
    kind: str
    state_order: tuple[str, ...]
    input_order: tuple[str, ...]
    K: np.ndarray                  # (n_inputs, n_states)
    u_trim: np.ndarray             # (n_inputs,)
    rate_hz: float
    dt_s: float | None             # sample period of a discrete design, else None
    A: np.ndarray                  # the design model (continuous, or discrete for dlqr)
    B: np.ndarray
    poles: np.ndarray              # closed-loop eigenvalues of A - B K
    controllability: Controllability
    loops: Mapping[str, LoopReport]
    spec: Mapping[str, Any]        # what it was designed from
    warnings: tuple[str, ...] = ()
    from_gains: bool = False       # loaded from the file's [gains] table, not designed anew
    stale_gains: str = ""          # why the file's [gains] were not used (offboard.gains_file)

    @property
    def discrete(self) -> bool:
        return self.dt_s is not None

    @property
    def A_cl(self) -> np.ndarray:
        return self.A - self.B @ self.K


# --- the models of each kind ---------------------------------------------------------------------


def wrench_model(vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """A, B at hover with inputs [T, Mx, My, Mz]: seed 000 (2.13)-(2.16) in NED/FRD."""
    return QuadModel(vehicle).hover_linearization()


def rates_model(vehicle: VehicleParams, lag_s: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Model with inputs [T, p, q, r] (collective thrust, body-rate setpoints), and its states.

    ``lag_s`` = 0: 9 states (position, Euler angles, velocity); at hover T^-1 = I, so the Euler
    rates are the commanded body rates: the flight stack's rate loop is taken as ideal.
    ``lag_s`` > 0: the flight stack's rate loop (its rate controller, mixer and motors) as a
    first-order lag, d omega/dt = (omega_sp - omega) / lag_s, on all 12 states (the body rates are
    measured). On PX4 SIH the measured rates trail the setpoints by about 0.08 s.
    """
    A12, B12 = wrench_model(vehicle)
    if lag_s <= 0.0:
        A = A12[:9, :9].copy()
        B = np.zeros((9, 4))
        B[:, 0] = B12[:9, 0]
        B[3:6, 1:4] = np.eye(3)
        return A, B, RATES_STATES
    A = A12.copy()
    A[9:12, 9:12] = -np.eye(3) / lag_s
    B = np.zeros((12, 4))
    B[:, 0] = B12[:, 0]
    B[9:12, 1:4] = np.eye(3) / lag_s
    return A, B, STATE_ORDER


def attitude_model(vehicle: VehicleParams, lag_s: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Model with inputs [T, phi, theta] (collective thrust, roll and pitch setpoints), and its states.

    ``lag_s`` = 0: 6 states (position, velocity), the attitude loop taken as ideal. ``lag_s`` > 0:
    the flight stack's attitude loop as a first-order lag d phi/dt = (phi_sp - phi) / lag_s (the
    same for theta), with roll and pitch as states (measured).
    """
    A12, B12 = wrench_model(vehicle)
    pos_vel = [0, 1, 2, 6, 7, 8]
    if lag_s <= 0.0:
        A = A12[np.ix_(pos_vel, pos_vel)]
        B = np.zeros((6, 3))
        B[:, 0] = B12[pos_vel, 0]
        B[:, 1] = A12[pos_vel, 3]      # v_E' = g phi
        B[:, 2] = A12[pos_vel, 4]      # v_N' = -g theta
        return A, B, ATTITUDE_STATES
    idx = [0, 1, 2, 3, 4, 6, 7, 8]     # x y z phi theta vx vy vz
    A = A12[np.ix_(idx, idx)].copy()
    A[3:5, :] = 0.0
    A[3, 3] = A[4, 4] = -1.0 / lag_s
    B = np.zeros((8, 3))
    B[:, 0] = B12[idx, 0]
    B[3, 1] = B[4, 2] = 1.0 / lag_s
    return A, B, tuple(STATE_ORDER[i] for i in idx)


def integral_selector(states: tuple[str, ...]) -> tuple[np.ndarray, tuple[str, ...]]:
    """C (k x n) picking the states that have an integrator (x, y, z, psi, those present), and the
    integrator names: d/dt int = C x."""
    names = [n for n in INTEGRAL_NAMES if n in states]
    C = np.zeros((len(names), len(states)))
    for row, name in enumerate(names):
        C[row, states.index(name)] = 1.0
    return C, tuple(INTEGRATOR_OF[n] for n in names)


def augment_integral(A: np.ndarray, B: np.ndarray, states: tuple[str, ...] = STATE_ORDER
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Append the integrals of x, y, z, psi (those in ``states``; d/dt int_i = state_i): the
    model python-control's ``lqr(..., integral_action=C)`` designs on."""
    n, m = A.shape[0], B.shape[1]
    C, _ = integral_selector(states)
    k = C.shape[0]
    A_aug = np.block([[A, np.zeros((n, k))], [C, np.zeros((k, k))]])
    B_aug = np.vstack([B, np.zeros((k, m))])
    return A_aug, B_aug


@dataclass(frozen=True)
class LinearModel:
    """The hover linearization a design kind is computed on: states and inputs in their orders,
    A and B (continuous), the integral selector C (d/dt int = C x) when the design has integral
    action, and the sample period of a discrete design."""

    kind: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    A: np.ndarray
    B: np.ndarray
    C_int: np.ndarray | None = None
    integrators: tuple[str, ...] = ()
    dt_s: float | None = None

    @property
    def design_states(self) -> tuple[str, ...]:
        """The states K acts on: the model's, then its integrators."""
        return self.states + self.integrators

    @functools.cached_property
    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """A, B over :attr:`design_states` (the integrators appended), continuous time."""
        return augment_integral(self.A, self.B, self.states) if self.integrators else (self.A, self.B)

    @functools.cached_property
    def as_designed(self) -> tuple[np.ndarray, np.ndarray]:
        """A, B over :attr:`design_states` in the design's time: zero-order hold at dt_s for a
        discrete design, else :attr:`continuous`."""
        A, B = self.continuous
        if self.dt_s is None:
            return A, B
        sysd = control.c2d(control.ss(A, B, np.eye(len(A)), 0), self.dt_s, method="zoh")
        return np.asarray(sysd.A), np.asarray(sysd.B)


def design_model(vehicle: VehicleParams, ccfg: ControllerConfig, kind: str) -> LinearModel:
    """The model design ``kind`` is computed on (what a stored K of that kind applies to)."""
    if kind == "rates":
        A, B, states = rates_model(vehicle, ccfg.rate_lag_s)
        inputs = RATES_INPUTS
    elif kind == "attitude":
        A, B, states = attitude_model(vehicle, ccfg.attitude_lag_s)
        inputs = ATTITUDE_INPUTS
    else:
        (A, B), states, inputs = wrench_model(vehicle), STATE_ORDER, WRENCH_ORDER
    C, integrators = None, ()
    if kind == "lqi" or (kind in ("rates", "attitude") and ccfg.integral):
        C, integrators = integral_selector(tuple(states))
    return LinearModel(kind, tuple(states), tuple(inputs), A, B, C, integrators,
                       1.0 / ccfg.rate_hz if kind == "dlqr" else None)


# --- the algebra ----------------------------------------------------------------------------------


def second_order_poles(zeta: float, wn: float) -> np.ndarray:
    """Roots of s^2 + 2 zeta wn s + wn^2: -zeta wn +- i wn sqrt(1 - zeta^2) (seed 001)."""
    return np.roots([1.0, 2.0 * zeta * wn, wn * wn])


def place(A: np.ndarray, B: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """python-control's place; Ackermann's formula for a single input with repeated poles,
    which place (Tits-Yang) refuses."""
    try:
        return np.atleast_2d(control.place(A, B, poles))
    except ValueError:
        if B.shape[1] != 1:
            raise
        return np.atleast_2d(control.acker(A, B, poles))


def bryson(names: tuple[str, ...], max_values: Mapping[str, float], overrides: Mapping[str, float]
           ) -> np.ndarray:
    """Diagonal weight 1 / max_i^2 (Bryson's rule); an explicit entry replaces the diagonal."""
    diag = []
    for name in names:
        if name in overrides:
            diag.append(overrides[name])
        else:
            diag.append(1.0 / max_values[name] ** 2)
    return np.diag(diag)


def default_max_input(vehicle: VehicleParams, inputs: tuple[str, ...], ccfg: ControllerConfig
                      ) -> dict[str, float]:
    """Bryson input limits from the vehicle: a share of the thrust headroom and torque range."""
    headroom_n = max_collective_n(vehicle) - vehicle.hover_thrust_n
    mx, my, mz = max_torques(vehicle)
    rate = math.radians(ccfg.max_rate_dps)
    tilt = math.radians(ccfg.max_tilt_deg)
    table = {"T": 0.5 * headroom_n, "Mx": 0.3 * mx, "My": 0.3 * my, "Mz": 0.3 * mz,
             "p": 0.5 * rate, "q": 0.5 * rate, "r": 0.3 * rate, "phi": 0.5 * tilt, "theta": 0.5 * tilt}
    return {n: table[n] for n in inputs}


def _modes(sys: control.StateSpace) -> tuple[Mode, ...]:
    wn, zeta, poles = control.damp(sys, doprint=False)
    return tuple(Mode(complex(p), float(z), float(w)) for w, z, p in zip(wn, zeta, poles))


def analyse_loop(name: str, states: tuple[str, ...], input_name: str, state_order: tuple[str, ...],
                 input_order: tuple[str, ...], A: np.ndarray, B: np.ndarray, K: np.ndarray,
                 dt_s: float | None) -> LoopReport:
    """Closed loop of one block, its modes and the step response of its output to its reference."""
    idx = [state_order.index(s) for s in states]
    j = input_order.index(input_name)
    A_b = A[np.ix_(idx, idx)]
    B_b = B[idx, j:j + 1]
    K_b = K[j:j + 1, idx]
    A_cl = A_b - B_b @ K_b
    # A step in the reference of the first state: u = -K (x - r e1), and an integrator of that
    # state integrates (x - r).
    B_r = B_b * K_b[0, 0]
    integ = INTEGRATOR_OF.get(states[0])
    if integ in states:
        k = states.index(integ)
        B_r = B_r.copy()
        B_r[k, 0] -= dt_s if dt_s else 1.0
    report = LoopReport(name=name, states=states, input=input_name, K=K_b[0].copy(), A_cl=A_cl,
                        B_ref=B_r, dt_s=dt_s, poles=np.linalg.eigvals(A_cl), modes=(),
                        overshoot_pct=math.nan, rise_s=math.nan, settling_s=math.nan)
    sys = report.system()
    modes = _modes(sys)
    if np.all(np.abs(report.poles) < 1.0) if dt_s else np.all(report.poles.real < 0):
        info = control.step_info(sys, SettlingTimeThreshold=0.02)
        overshoot, rise, settling = info["Overshoot"], info["RiseTime"], info["SettlingTime"]
    else:  # a loop that does not settle has no step metrics
        overshoot, rise, settling = math.nan, math.nan, math.nan
    return dataclasses.replace(report, modes=modes, overshoot_pct=float(overshoot), rise_s=float(rise),
                               settling_s=float(settling))


def _loop_family(kind: str) -> str:
    return "rates" if kind == "rates" else "attitude" if kind == "attitude" else "wrench"


def _loops(kind: str, state_order, input_order, A, B, K, dt_s) -> dict[str, LoopReport]:
    out = {}
    for name, (states, inp) in LOOPS_BY_KIND[_loop_family(kind)].items():
        # A block whose output has an integrator in the design (lqi, rates and attitude with
        # integral = true) holds that integrator too; the attitude loops of lqi do not.
        integ = INTEGRATOR_OF.get(states[0])
        if integ in state_order and name in ("lateral", "longitudinal", "vertical", "yaw"):
            states = states + (integ,)
        # A design with the flight stack's inner loop as a lag holds that loop's states too.
        states = states + tuple(s for s in INNER_STATES.get(_loop_family(kind), {}).get(name, ())
                                if s in state_order and s not in states)
        out[name] = analyse_loop(name, states, inp, state_order, input_order, A, B, K, dt_s)
    return out


def _warnings(loops: Mapping[str, LoopReport], rate_hz: float, ctrb: Controllability) -> list[str]:
    out = []
    if not ctrb.controllable:
        out.append(ctrb.describe())
    w_sample = 2 * math.pi * rate_hz
    for loop in loops.values():
        if loop.worst_zeta < MIN_GOOD_ZETA:
            out.append(f"{loop.name}: poorly damped (zeta = {loop.worst_zeta:.2f} < {MIN_GOOD_ZETA})")
        fastest = max(m.wn_rad_s for m in loop.modes)
        if fastest > MAX_POLE_FRACTION_OF_SAMPLE * w_sample:
            out.append(f"{loop.name}: too fast for the loop rate (wn = {fastest:.1f} rad/s > "
                       f"{MAX_POLE_FRACTION_OF_SAMPLE:g} x 2 pi x {rate_hz:g} Hz = "
                       f"{MAX_POLE_FRACTION_OF_SAMPLE * w_sample:.1f} rad/s)")
    return out


# --- the designs -----------------------------------------------------------------------------------


def design_poles(vehicle: VehicleParams, ccfg: ControllerConfig, analyse: bool = True) -> Design:
    """Seed 001: second-order loops from (zeta, wn); four-state blocks from two pairs.
    ``analyse=False``: no per-loop analysis (``loops`` empty; see :func:`design`)."""
    m = design_model(vehicle, ccfg, "poles")
    A, B = m.A, m.B
    spec = {name: ccfg.poles.get(name, DEFAULT_POLES[name]) for name in DEFAULT_POLES}
    K = np.zeros((4, 12))
    blocks = {
        "lateral": (LOOPS_BY_KIND["wrench"]["lateral"], ("roll", "lateral")),
        "longitudinal": (LOOPS_BY_KIND["wrench"]["longitudinal"], ("pitch", "longitudinal")),
        "vertical": (LOOPS_BY_KIND["wrench"]["vertical"], ("vertical",)),
        "yaw": (LOOPS_BY_KIND["wrench"]["yaw"], ("yaw",)),
    }
    for (states, inp), pairs in blocks.values():
        idx = [STATE_ORDER.index(s) for s in states]
        j = WRENCH_ORDER.index(inp)
        poles = np.concatenate([second_order_poles(spec[p].zeta, spec[p].wn_rad_s) for p in pairs])
        K[j, idx] = place(A[np.ix_(idx, idx)], B[idx, j:j + 1], poles)[0]
    spec_out = {"poles": {k: {"zeta": v.zeta, "wn": v.wn_rad_s} for k, v in spec.items()}}
    if not analyse:
        return _finish(m, vehicle, ccfg, K, spec_out, {})
    loops = _loops("poles", STATE_ORDER, WRENCH_ORDER, A, B, K, None)
    # The roll and pitch entries report the attitude loop designed alone (seed 001's example);
    # inside the four-state block the same pair is kept and the position pair added.
    for name, (states, inp) in (("roll", (("phi", "p"), "Mx")), ("pitch", (("theta", "q"), "My"))):
        idx = [STATE_ORDER.index(s) for s in states]
        j = WRENCH_ORDER.index(inp)
        Kb = place(A[np.ix_(idx, idx)], B[idx, j:j + 1],
                   second_order_poles(spec[name].zeta, spec[name].wn_rad_s))
        Kfull = np.zeros_like(K)
        Kfull[j, idx] = Kb[0]
        loops[name] = analyse_loop(name, states, inp, STATE_ORDER, WRENCH_ORDER, A, B, Kfull, None)
    return _finish(m, vehicle, ccfg, K, spec_out, loops)


def _lqr_weights(states, inputs, vehicle, ccfg, integral=False):
    max_state = {**DEFAULT_MAX_STATE, **ccfg.max_state}
    if integral:
        max_state.update({f"int_{k}": v for k, v in {**DEFAULT_MAX_INTEGRAL, **ccfg.max_integral}.items()})
    # A file may carry limits for several designs' inputs; each design takes the ones it has.
    max_input = {**default_max_input(vehicle, inputs, ccfg),
                 **{k: v for k, v in ccfg.max_input.items() if k in inputs}}
    Q = bryson(states, max_state, ccfg.q)
    R = bryson(inputs, max_input, ccfg.r)
    spec = {"max_state": {s: max_state[s] for s in states}, "max_input": max_input,
            "q": dict(ccfg.q), "r": dict(ccfg.r)}
    return Q, R, spec


def design_lqr(vehicle: VehicleParams, ccfg: ControllerConfig, kind: str = "lqr", analyse: bool = True) -> Design:
    """LQR on the kind's model (:func:`design_model`): continuous (``lqr``, ``rates``,
    ``attitude``), zero-order hold at the loop rate (``dlqr``), or with integral action (``lqi``,
    and ``rates``/``attitude`` with ``integral = true``) by python-control's
    ``lqr(A, B, Q, R, integral_action=C)``, which appends the integrators itself."""
    m = design_model(vehicle, ccfg, kind)
    integral = m.C_int is not None
    Q, R, spec = _lqr_weights(m.design_states, m.inputs, vehicle, ccfg, integral=integral)
    if m.dt_s is not None:
        K = control.dlqr(*m.as_designed, Q, R)[0]
    elif integral:
        K = control.lqr(m.A, m.B, Q, R, integral_action=m.C_int)[0]
    else:
        K = control.lqr(m.A, m.B, Q, R)[0]
    if integral and kind != "lqi":
        spec = {**spec, "integral": True}
    return _finish(m, vehicle, ccfg, _clean(K), spec, None if analyse else {})


def _clean(K: np.ndarray) -> np.ndarray:
    """Zero the round-off a Riccati solver leaves where the hover model is decoupled (~1e-15 of the
    largest gain), so the blocks of K read as seed 001's blocks."""
    K = np.array(K, dtype=float)
    K[np.abs(K) < 1e-10 * np.max(np.abs(K))] = 0.0
    return K


def _finish(m: LinearModel, vehicle: VehicleParams, ccfg: ControllerConfig, K: np.ndarray,
            spec: Mapping[str, Any], loops: dict[str, LoopReport] | None = None) -> Design:
    """The Design of gain ``K`` on model ``m``: poles, loop analysis (unless given), warnings."""
    states, inputs = m.design_states, m.inputs
    A, B = m.as_designed
    ctrb = controllability(*m.continuous, names=states)
    if loops is None:
        loops = _loops(m.kind, states, inputs, A, B, K, m.dt_s)
    u_trim = np.zeros(len(inputs))
    u_trim[0] = vehicle.hover_thrust_n
    poles = np.linalg.eigvals(A - B @ K)
    order = np.lexsort((poles.imag, poles.real))
    return Design(kind=m.kind, state_order=states, input_order=inputs, K=K, u_trim=u_trim,
                  rate_hz=ccfg.rate_hz, dt_s=m.dt_s, A=A, B=B, poles=poles[order], controllability=ctrb,
                  loops=loops, spec={"design": m.kind, "rate_hz": ccfg.rate_hz, **spec},
                  warnings=tuple(_warnings(loops, ccfg.rate_hz, ctrb)))


def design(vehicle: VehicleParams, ccfg: ControllerConfig, kind: str | None = None,
           analyse: bool = True) -> Design:
    """Design the controller of kind ``kind`` (default: the config's). ``analyse=False`` skips
    the per-loop analysis (step metrics, ``loops`` empty, no per-loop warnings): most of a
    design's time, and not needed to fly it (a design set in flight)."""
    kind = kind or ccfg.design
    if kind not in DESIGN_KINDS:
        raise ValueError(f"unknown design kind {kind!r} (one of {', '.join(DESIGN_KINDS)})")
    if kind == "poles":
        return design_poles(vehicle, ccfg, analyse)
    return design_lqr(vehicle, ccfg, kind, analyse)


def design_from_gains(vehicle: VehicleParams, ccfg: ControllerConfig, kind: str, K: np.ndarray,
                      designed_from: Mapping[str, Any]) -> Design:
    """The Design of a stored gain ``K`` of ``kind``: the kind's model, poles and loop analysis of
    that K, no gain computed. ``K`` must be over :func:`design_model`'s states and inputs
    (offboard.gains_file checks that first)."""
    d = _finish(design_model(vehicle, ccfg, kind), vehicle, ccfg, np.asarray(K, dtype=float), {})
    return dataclasses.replace(d, spec=dict(designed_from), from_gains=True)


def design_from_config(cfg: Config, kind: str | None = None) -> Design:
    return design(cfg.vehicle, cfg.controller, kind)


# --- modal analysis (seed 001) ----------------------------------------------------------------------


@dataclass(frozen=True)
class ModalResponse:
    """x(t) = e^{A t} x0 = sum_i k_i e^{lambda_i t} v_i for one initial condition."""

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray       # columns v_i
    coefficients: np.ndarray       # k_i with x0 = V k
    t_s: np.ndarray
    x: np.ndarray                  # (n_states, len(t_s)), from python-control's initial_response


def modal_response(A_cl: np.ndarray, x0: np.ndarray, t_s: np.ndarray) -> ModalResponse:
    lam, V = np.linalg.eig(A_cl)
    k = np.linalg.solve(V, x0.astype(complex))
    resp = control.initial_response(control.ss(A_cl, np.zeros((len(x0), 1)), np.eye(len(x0)), 0),
                                    T=t_s, X0=x0)
    return ModalResponse(lam, V, k, np.asarray(resp.time), np.asarray(resp.states))


def modal_sum(m: ModalResponse) -> np.ndarray:
    """The modal form evaluated on m.t_s (real part; imaginary parts cancel in conjugate pairs)."""
    terms = m.eigenvectors[:, :, None] * (m.coefficients[:, None] * np.exp(np.outer(m.eigenvalues, m.t_s)))[None]
    return terms.sum(axis=1).real


# --- the checks a design must pass to be flown in place of another (offboard.params_tuner) -------

# Least phase margin (deg) at each input, the loop broken there with the others closed, after the
# phase a delay of DELAY_PERIODS loop periods takes at the crossover: the sample-and-hold (half a
# period) and the state's age at the step (about half a period). LQR guarantees 60 deg in
# continuous time; 30 deg left is the usual floor for a flown loop.
MIN_PHASE_MARGIN_DEG = 30.0
DELAY_PERIODS = 1.0
MARGIN_GRID = 120
MARGIN_BISECTIONS = 12


@dataclass(frozen=True)
class InputMargin:
    """The loop broken at one input (others closed): gain margin (ratio, inf when the phase never
    crosses -180 deg), phase margin (deg) with and without the loop's delay, crossover (rad/s)."""

    input: str
    gain_margin: float
    phase_margin_deg: float
    phase_margin_delayed_deg: float
    crossover_rad_s: float


def input_margins(d: Design) -> tuple[InputMargin, ...]:
    """Loop-at-a-time margins of ``d`` at each input, on the continuous model (a discrete design:
    the same K on the continuous model it samples). The loop broken at input j, the others
    closed, is L(s) = K_j (sI - A + B_o K_o)^-1 B_j; its frequency response on a log grid
    (MARGIN_GRID points, one batched solve), each gain crossover then found by bisection: a
    design set in flight is checked in a few milliseconds, where python-control's
    stability_margins took 15-20 (the same figures to 0.1 deg)."""
    A, B = _continuous_model(d)
    K = np.asarray(d.K, dtype=float)
    n = A.shape[0]
    delay_s = DELAY_PERIODS / d.rate_hz
    top = max(10.0 * float(np.max(np.abs(np.linalg.eigvals(A - B @ K)))), math.pi * d.rate_hz)
    w = np.logspace(-3.0, math.log10(top), MARGIN_GRID)
    jw = (1j * w)[:, None, None] * np.eye(n)[None]
    out = []
    for j, name in enumerate(d.input_order):
        if not np.any(K[j]):
            continue
        others = [i for i in range(B.shape[1]) if i != j]
        A_j = A - B[:, others] @ K[others, :]
        b, k_row = B[:, j], K[j]

        def loop(w_rad_s: float) -> complex:
            return complex(k_row @ np.linalg.solve(1j * w_rad_s * np.eye(n) - A_j, b))

        x = np.linalg.solve(jw - A_j[None], np.broadcast_to(b[:, None], (len(w), n, 1)))
        L = (k_row[None, None, :] @ x)[:, 0, 0]
        mag, phase = np.abs(L), np.unwrap(np.angle(L))
        pm, pm_delayed, wc = math.inf, math.inf, 0.0
        for k in np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0) | (mag[:-1] < 1.0) & (mag[1:] >= 1.0))[0]:
            lo, hi = math.log(w[k]), math.log(w[k + 1])
            rising = mag[k + 1] > mag[k]
            for _ in range(MARGIN_BISECTIONS):      # |L| = 1 in [w_k, w_k+1]
                mid = 0.5 * (lo + hi)
                if (abs(loop(math.exp(mid))) < 1.0) != rising:
                    hi = mid
                else:
                    lo = mid
            w_c = math.exp(0.5 * (lo + hi))
            ph = float(phase[k] + (np.angle(loop(w_c)) - phase[k] + math.pi) % (2 * math.pi) - math.pi)
            m = (math.degrees(ph) + 180.0 + 180.0) % 360.0 - 180.0
            m_d = m - math.degrees(w_c * delay_s)
            if m_d < pm_delayed:
                pm, pm_delayed, wc = m, m_d, w_c
        gm = math.inf
        for k in np.nonzero(np.diff(np.floor((phase + math.pi) / (2 * math.pi))) != 0)[0]:
            if mag[k] > 0:
                gm = min(gm, 1.0 / float(mag[k]))
        out.append(InputMargin(name, gm, pm, pm_delayed, wc))
    return tuple(out)


def _continuous_model(d: Design) -> tuple[np.ndarray, np.ndarray]:
    if not d.discrete:
        return d.A, d.B
    # ZOH inverse: A = logm(Ad) / dt, B from the integral of e^{A t}; done through the
    # augmented-matrix logarithm, which holds for the small dt of a loop rate.
    from scipy.linalg import logm
    n, m = d.B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = d.A, d.B
    M[n:, n:] = np.eye(m)
    L = np.real(logm(M)) / d.dt_s
    return L[:n, :n], L[:n, n:]


def closed_loop_problems(d: Design) -> list[str]:
    """Why ``d`` must not be flown (empty: it may): not controllable, a closed-loop pole that does
    not decay (continuous, and sampled at the loop rate with a zero-order hold), a mode too fast
    for the loop rate, a phase margin below :data:`MIN_PHASE_MARGIN_DEG` once the loop's delay
    is taken."""
    out = []
    if not d.controllability.controllable:
        out.append(d.controllability.describe())
    A, B = _continuous_model(d)
    K = np.asarray(d.K, dtype=float)
    poles = np.linalg.eigvals(A - B @ K)
    if np.any(poles.real >= 0):
        worst = poles[np.argmax(poles.real)]
        out.append(f"unstable: closed-loop pole {worst.real:.3g}{worst.imag:+.3g}j rad/s")
    dt = 1.0 / d.rate_hz
    if d.discrete:
        Ad, Bd = d.A, d.B
    else:
        sysd = control.c2d(control.ss(A, B, np.eye(len(A)), 0), dt, method="zoh")
        Ad, Bd = np.asarray(sysd.A), np.asarray(sysd.B)
    rho = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))))
    if rho >= 1.0:
        out.append(f"unstable at {d.rate_hz:g} Hz: sampled closed loop has |z| = {rho:.3f} >= 1")
    # As _warnings says of a loop, on the whole closed loop (its modes are the loops').
    w_max = MAX_POLE_FRACTION_OF_SAMPLE * 2 * math.pi * d.rate_hz
    fastest = float(np.max(np.abs(poles)))
    if fastest > w_max:
        out.append(f"too fast for the loop rate: a closed-loop mode at {fastest:.1f} rad/s > "
                   f"{MAX_POLE_FRACTION_OF_SAMPLE:g} x 2 pi x {d.rate_hz:g} Hz = {w_max:.1f} rad/s")
    if not out:
        for m in input_margins(d):
            if m.phase_margin_delayed_deg < MIN_PHASE_MARGIN_DEG:
                out.append(f"phase margin at {m.input} {m.phase_margin_delayed_deg:.0f} deg with the "
                           f"loop delay (< {MIN_PHASE_MARGIN_DEG:g})")
    return out
