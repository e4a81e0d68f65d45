"""What `offboard tune` shows of a design: the table, the JSON object, seed 001's modal analysis."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.linalg import expm

from .config import Config
from .design import Design, LoopReport, modal_response


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _pole(p: complex) -> list[float]:
    return [float(np.real(p)), float(np.imag(p))]


def loop_json(loop: LoopReport) -> dict[str, Any]:
    return {
        "states": list(loop.states), "input": loop.input,
        "K": [float(k) for k in loop.K],
        "poles": [_pole(p) for p in loop.poles],
        "zeta": _num(loop.zeta), "wn": _num(loop.wn_rad_s), "tau_s": _num(loop.dominant.tau_s),
        "overshoot_pct": _num(loop.overshoot_pct), "rise_s": _num(loop.rise_s),
        "settling_s": _num(loop.settling_s),
        "modes": [{"pole": _pole(m.pole), "zeta": _num(m.zeta), "wn": _num(m.wn_rad_s)} for m in loop.modes],
    }


def design_json(config: Config, d: Design) -> dict[str, Any]:
    return {
        "config": str(config.path),
        "vehicle": config.raw["vehicle"].get("name", ""),
        "design": d.kind,
        "rate_hz": d.rate_hz,
        "discrete": d.discrete,
        "dt_s": d.dt_s,
        "from_gains": d.from_gains,
        "state_order": list(d.state_order),
        "input_order": list(d.input_order),
        "K": [[float(x) for x in row] for row in d.K],
        "u_trim": [float(x) for x in d.u_trim],
        "poles": [_pole(p) for p in d.poles],
        "poles_plane": "z" if d.discrete else "s",
        "controllable": d.controllability.controllable,
        "controllability_rank": d.controllability.rank,
        "uncontrollable_directions": [dict(x) for x in d.controllability.lost_directions],
        "loops": {name: loop_json(loop) for name, loop in d.loops.items()},
        "warnings": list(d.warnings),
    }


def _fmt(x: float, spec: str = ".3g") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _fmt_pole(p: complex) -> str:
    if abs(p.imag) < 1e-12:
        return f"{p.real:.4g}"
    return f"{p.real:.4g}{p.imag:+.4g}i"


def second_order_overshoot_pct(zeta: float) -> float:
    """A pure second-order loop's step overshoot (%) for damping ratio ``zeta``."""
    if not math.isfinite(zeta) or zeta >= 1.0:
        return 0.0
    return 100.0 * math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))


# Overshoot this many points above what the slowest mode's zeta predicts gets the table's mark:
# the zero of an integral state, or a faster mode, shapes the step too.
OVERSHOOT_MARK_POINTS = 2.0


def flown_gains(d: Design, loop: LoopReport) -> np.ndarray:
    """The gains the full K flies on ``loop``'s states through ``loop``'s input row."""
    row = d.input_order.index(loop.input)
    return np.array([d.K[row, d.state_order.index(s)] if s in d.state_order else math.nan
                     for s in loop.states])


def design_table(config: Config, d: Design) -> str:
    plane = "z-plane" if d.discrete else "s-plane"
    lines = [f"{config.path}: {config.raw['vehicle'].get('name', '') or 'vehicle'}, design {d.kind}"
             f"{' (stored gains)' if d.from_gains else ''}, loop {d.rate_hz:g} Hz"
             f"{f', discrete dt {d.dt_s * 1e3:g} ms' if d.discrete else ''}",
             f"  {d.controllability.describe()}", ""]
    hdr = f"  {'loop':<13}{'states':<24}{'input':<6}{'zeta':>6}{'wn rad/s':>10}{'tau s':>8}" \
          f"{'overshoot':>10}{'settle s':>9}  poles ({plane})"
    lines += [hdr, "  " + "-" * (len(hdr) + 8)]
    marked = False
    for name, loop in d.loops.items():
        poles = ", ".join(_fmt_pole(complex(p)) for p in loop.poles)
        mark = " "
        if (math.isfinite(loop.overshoot_pct)
                and loop.overshoot_pct > second_order_overshoot_pct(loop.zeta) + OVERSHOOT_MARK_POINTS):
            mark, marked = "*", True
        lines.append(f"  {name:<13}{' '.join(loop.states):<24}{loop.input:<6}{_fmt(loop.zeta, '.3f'):>6}"
                     f"{_fmt(loop.wn_rad_s):>10}{_fmt(loop.dominant.tau_s):>8}"
                     f"{_fmt(loop.overshoot_pct, '.1f') + ' %':>10}{mark}{_fmt(loop.settling_s):>8}  {poles}")
    lines.append("  zeta, wn, tau: the loop's slowest mode; overshoot, settle: its closed-loop step response")
    if marked:
        lines.append("  * more overshoot than the slowest mode's zeta gives: the integral state's zero or a "
                     "faster mode shapes the step")
    if d.discrete:
        lines.append("  poles are z-plane eigenvalues (|z| < 1 is stable); s = ln(z) / dt gives zeta and wn")
    lines += ["", "  loop gains (u = u_trim - K e):"]
    for name, loop in d.loops.items():
        gains = "  ".join(f"{s}={k:.5g}" for s, k in zip(loop.states, loop.K))
        lines.append(f"    {name:<13}{loop.input:<4} {gains}")
        flown = flown_gains(d, loop)
        if not np.allclose(flown, loop.K, rtol=1e-9, atol=0.0):
            owner = next((n for n, other in d.loops.items() if n != name and other.input == loop.input
                          and np.allclose(flown_gains(d, other), other.K, rtol=1e-9, atol=0.0)), None)
            flies = "  ".join(f"{s}={k:.5g}" for s, k in zip(loop.states, flown))
            lines.append(f"    {'':<13}{'':<4} (this loop alone; K flies {flies}"
                         f"{f', the {owner} row' if owner else ''})")
    lines += ["", f"  K ({len(d.input_order)} x {len(d.state_order)}), rows {' '.join(d.input_order)} (the gains flown):",
              "    " + "".join(f"{s:>11}" for s in d.state_order)]
    for name, row in zip(d.input_order, d.K):
        lines.append(f"  {name:<4}" + "".join(f"{x:>11.4g}" for x in row))
    if d.warnings:
        lines += [""] + [f"  warning: {w}" for w in d.warnings]
    return "\n".join(lines)


def analysis(d: Design, initial: dict[str, float]) -> dict[str, Any]:
    """Seed 001's modal analysis of every loop: x(t) = e^{A t} x0 = sum k_i e^{lambda_i t} v_i."""
    out = {}
    for name, loop in d.loops.items():
        x0 = np.array([initial.get(s, 0.0) for s in loop.states])
        if not initial:
            x0[0] = 1.0
        if not np.any(x0):
            continue
        idx = [d.state_order.index(s) for s in loop.states]
        A_open = d.A[np.ix_(idx, idx)]
        horizon = 3.0 * max(loop.settling_s if math.isfinite(loop.settling_s) else 5.0, 0.5)
        t = np.linspace(0.0, horizon, 400)
        if d.discrete:
            t = np.arange(0, int(horizon / d.dt_s) + 1) * d.dt_s
            closed_end = np.linalg.matrix_power(loop.A_cl, len(t) - 1) @ x0
            open_end = np.linalg.matrix_power(A_open, len(t) - 1) @ x0
            lam, V = np.linalg.eig(loop.A_cl)
            k = np.linalg.solve(V, x0.astype(complex))
        else:
            m = modal_response(loop.A_cl, x0, t)
            closed_end, lam, V, k = m.x[:, -1], m.eigenvalues, m.eigenvectors, m.coefficients
            open_end = expm(A_open * t[-1]) @ x0
        out[name] = {
            "states": list(loop.states), "x0": x0.tolist(), "t_end_s": float(t[-1]),
            "A_cl": loop.A_cl.tolist(),
            "eigenvalues": [_pole(l) for l in lam],
            "eigenvectors": [[_pole(v) for v in V[:, i]] for i in range(V.shape[1])],
            "modal_coefficients": [_pole(c) for c in k],
            "closed_loop_x_end": [float(x) for x in closed_end],
            "open_loop_x_end": [float(x) for x in open_end],
        }
    return out


def analysis_table(result: dict[str, Any]) -> str:
    lines = ["", "  modal analysis (x(t) = sum_i k_i e^(lambda_i t) v_i):"]
    for name, a in result.items():
        lines.append(f"    {name}: x0 = {dict(zip(a['states'], a['x0']))}")
        for lam, v, k in zip(a["eigenvalues"], a["eigenvectors"], a["modal_coefficients"]):
            vec = ", ".join(_fmt_pole(complex(*c)) for c in v)
            lines.append(f"      lambda = {_fmt_pole(complex(*lam)):<18} k = {_fmt_pole(complex(*k)):<18} v = [{vec}]")
        ce = ", ".join(f"{x:.3g}" for x in a["closed_loop_x_end"])
        oe = ", ".join(f"{x:.3g}" for x in a["open_loop_x_end"])
        lines.append(f"      at t = {a['t_end_s']:.2f} s: closed loop [{ce}], open loop (K = 0) [{oe}]")
    return "\n".join(lines)
