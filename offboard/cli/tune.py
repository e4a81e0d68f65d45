"""`offboard tune`: design, analyse and store the gains for a vehicle file."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from typing import Any

import numpy as np
from scipy.linalg import expm

from ..config import (DESIGN_KINDS, INPUT_NAMES, INTEGRAL_NAMES, POLE_LOOPS, STATE_NAMES, Config,
                      ConfigError, LoopSpec, load_config)
from ..design import Design, LoopReport, design_from_config, modal_response
from ..gains_file import write_gains

EXAMPLES = """\
examples:
  offboard tune --config configs/seed.toml --design poles
  offboard tune --config configs/seed.toml --design poles --zeta roll=0.8 --wn roll=6
  offboard tune --config configs/x500.toml --design lqr --max-state x=0.2 --max-input T=8
  offboard tune --config configs/x500.toml --design dlqr --rate-hz 100 --json
  offboard tune --config configs/x500.toml --design lqi --plot tune.png --write
  offboard tune --config configs/seed.toml --design poles --analysis --initial phi=0.1

The control law is u = u_trim - K (state - reference): K has one row per input (input_order)
and one column per state (state_order). Units: m, rad, m/s, rad/s; N and N m.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune", help="design and analyse the state-feedback gains for a vehicle file",
        description="Design state-feedback gains on the hover linearization of the quadrotor model "
                    "(pole placement per seed 001, LQR, discrete LQR, LQR with integral action, or "
                    "the reduced rates / attitude designs) and show gains, closed-loop poles, damping, "
                    "natural frequency and step metrics per loop.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, metavar="FILE", help="vehicle file (TOML)")
    p.add_argument("--design", choices=DESIGN_KINDS, help="design kind (default: the file's controller.design)")
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="loop rate (default: controller.rate_hz)")
    p.add_argument("--zeta", action="append", default=[], metavar="LOOP=VALUE",
                   help=f"damping ratio of a pole-placement loop ({', '.join(POLE_LOOPS)}); repeatable")
    p.add_argument("--wn", action="append", default=[], metavar="LOOP=RAD_S",
                   help="natural frequency of a pole-placement loop (rad/s); repeatable")
    p.add_argument("--max-state", action="append", default=[], metavar="STATE=VALUE",
                   help="Bryson limit: largest acceptable excursion of a state (m, rad, m/s, rad/s)")
    p.add_argument("--max-input", action="append", default=[], metavar="INPUT=VALUE",
                   help="Bryson limit: largest acceptable input deviation (N, N m, rad/s, rad)")
    p.add_argument("--max-integral", action="append", default=[], metavar="AXIS=VALUE",
                   help="Bryson limit on an integral state of the lqi design (x, y, z, psi)")
    p.add_argument("--q", action="append", default=[], metavar="STATE=WEIGHT",
                   help="explicit diagonal entry of Q (replaces Bryson's for that state)")
    p.add_argument("--r", action="append", default=[], metavar="INPUT=WEIGHT",
                   help="explicit diagonal entry of R (replaces Bryson's for that input)")
    p.add_argument("--analysis", action="store_true",
                   help="also show each loop's closed-loop matrix, eigenvectors and the modal form of "
                        "an initial-condition response (seed 001), open loop beside closed loop")
    p.add_argument("--initial", action="append", default=[], metavar="STATE=VALUE",
                   help="initial condition for --analysis (default: a unit-size error on each loop's output)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", metavar="FILE.png", help="write step responses per axis and the pole map")
    p.add_argument("--write", action="store_true",
                   help="store the gains (and what they were designed from) in the file's [gains] table, "
                        "atomically, keeping comments")
    p.set_defaults(func=run)


def _pairs(flag: str, items: list[str], names: tuple[str, ...], config: Config) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(config.path, f"--{flag}", f"expected NAME=VALUE, got {item!r}")
        if name not in names:
            raise ConfigError(config.path, f"--{flag}", f"unknown name {name!r} (one of {', '.join(names)})")
        try:
            v = float(value)
        except ValueError:
            raise ConfigError(config.path, f"--{flag}", f"{name}: not a number: {value!r}") from None
        if not math.isfinite(v) or v < 0 or (v == 0 and flag not in ("q", "r")):
            raise ConfigError(config.path, f"--{flag}", f"{name}: must be > 0, got {value}")
        out[name] = v
    return out


def apply_overrides(config: Config, args: argparse.Namespace) -> Config:
    """The file's controller settings with the command line's overrides applied."""
    c = config.controller
    poles = dict(c.poles)
    from ..design import DEFAULT_POLES
    zetas = _pairs("zeta", args.zeta, POLE_LOOPS, config)
    wns = _pairs("wn", args.wn, POLE_LOOPS, config)
    for loop in set(zetas) | set(wns):
        base = poles.get(loop, DEFAULT_POLES[loop])
        poles[loop] = LoopSpec(zetas.get(loop, base.zeta), wns.get(loop, base.wn_rad_s))
    changes: dict[str, Any] = {"poles": poles}
    if args.design:
        changes["design"] = args.design
    if args.rate_hz is not None:
        if not 1.0 <= args.rate_hz <= 1000.0:
            raise ConfigError(config.path, "--rate-hz", f"must be in [1, 1000], got {args.rate_hz}")
        changes["rate_hz"] = args.rate_hz
    for flag, attr, names in (("max-state", "max_state", STATE_NAMES), ("max-input", "max_input", INPUT_NAMES),
                              ("max-integral", "max_integral", INTEGRAL_NAMES),
                              ("q", "q", STATE_NAMES + tuple(f"int_{n}" for n in INTEGRAL_NAMES)),
                              ("r", "r", INPUT_NAMES)):
        given = _pairs(flag, getattr(args, attr), names, config)
        if given:
            changes[attr] = {**getattr(c, attr), **given}
    return dataclasses.replace(config, controller=dataclasses.replace(c, **changes))


# --- presentation ---------------------------------------------------------------------------------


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


def design_table(config: Config, d: Design) -> str:
    lines = [f"{config.path}: {config.raw['vehicle'].get('name', '') or 'vehicle'}, design {d.kind}"
             f"{' (stored gains)' if d.from_gains else ''}, loop {d.rate_hz:g} Hz"
             f"{f', discrete dt {d.dt_s * 1e3:g} ms' if d.discrete else ''}",
             f"  {d.controllability.describe()}", ""]
    hdr = f"  {'loop':<13}{'states':<24}{'input':<6}{'zeta':>6}{'wn rad/s':>10}{'tau s':>8}" \
          f"{'overshoot':>10}{'settle s':>9}  poles"
    lines += [hdr, "  " + "-" * (len(hdr) + 8)]
    for name, loop in d.loops.items():
        poles = ", ".join(_fmt_pole(complex(p)) for p in loop.poles)
        lines.append(f"  {name:<13}{' '.join(loop.states):<24}{loop.input:<6}{_fmt(loop.zeta, '.3f'):>6}"
                     f"{_fmt(loop.wn_rad_s):>10}{_fmt(loop.dominant.tau_s):>8}"
                     f"{_fmt(loop.overshoot_pct, '.1f') + ' %':>10}{_fmt(loop.settling_s):>9}  {poles}")
    lines += ["", f"  loop gains (u = u_trim - K e):"]
    for name, loop in d.loops.items():
        gains = "  ".join(f"{s}={k:.5g}" for s, k in zip(loop.states, loop.K))
        lines.append(f"    {name:<13}{loop.input:<4} {gains}")
    lines += ["", f"  K ({len(d.input_order)} x {len(d.state_order)}), rows {' '.join(d.input_order)}:",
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


def run(args: argparse.Namespace) -> int:
    config = apply_overrides(load_config(args.config), args)
    d = design_from_config(config)
    initial = _pairs("initial", args.initial, d.state_order, config) if args.initial else {}
    result = design_json(config, d)
    if args.analysis:
        result["analysis"] = analysis(d, initial)
    if args.plot:
        from ..tune_plot import plot_design
        plot_design(d, args.plot, title=f"{config.path.name}: {d.kind}")
        result["plot"] = args.plot
    if args.write:
        write_gains(config, d)
        result["written"] = str(config.path)
    if args.json:
        json.dump(result, sys.stdout, indent=2, allow_nan=False)
        print()
    else:
        print(design_table(config, d))
        if args.analysis:
            print(analysis_table(result["analysis"]))
        if args.plot:
            print(f"\n  plot written to {args.plot}")
        if args.write:
            print(f"\n  gains written to {config.path} [gains]")
    return 0
