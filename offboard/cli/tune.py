"""`offboard tune`: design, analyse and store the gains for a vehicle file."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from ..config import (MAX_RATE_HZ, MIN_RATE_HZ, DESIGN_KINDS, INPUT_NAMES, INTEGRAL_NAMES, INTEGRAL_STATES, POLE_LOOPS,
                      STATE_NAMES, Config, ConfigError, LoopSpec, load_config)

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
        if not MIN_RATE_HZ <= args.rate_hz <= MAX_RATE_HZ:
            raise ConfigError(config.path, "--rate-hz", f"must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}], got {args.rate_hz}")
        changes["rate_hz"] = args.rate_hz
    for flag, attr, names in (("max-state", "max_state", STATE_NAMES), ("max-input", "max_input", INPUT_NAMES),
                              ("max-integral", "max_integral", INTEGRAL_NAMES),
                              ("q", "q", STATE_NAMES + INTEGRAL_STATES),
                              ("r", "r", INPUT_NAMES)):
        given = _pairs(flag, getattr(args, attr), names, config)
        if given:
            changes[attr] = {**getattr(c, attr), **given}
    return dataclasses.replace(config, controller=dataclasses.replace(c, **changes))


def check_output_file(path: str, flag: str) -> None:
    """An output file whose folder exists and is writable (ConfigError naming the flag if not)."""
    folder = Path(path).expanduser().resolve().parent
    if not folder.is_dir():
        raise ConfigError(path, flag, f"the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise ConfigError(path, flag, f"the folder {folder} is not writable")


def run(args: argparse.Namespace) -> int:
    # The algebra (python-control, scipy) is imported here, not at start-up: `offboard --help`
    # and the other subcommands should not wait for it.
    from ..design import design_from_config
    from ..gains_file import write_gains
    from ..tune_report import analysis, analysis_table, design_json, design_table

    file_config = load_config(args.config)
    config = apply_overrides(file_config, args)
    if args.plot:
        check_output_file(args.plot, "--plot")
    d = design_from_config(config)
    initial = _pairs("initial", args.initial, d.state_order, config) if args.initial else {}
    result = design_json(config, d)
    if args.analysis:
        result["analysis"] = analysis(d, initial)
    if args.plot:
        from ..tune_plot import plot_design
        print(f"offboard tune: drawing the step responses and pole map to {args.plot} ...",
              file=sys.stderr, flush=True)
        try:
            plot_design(d, args.plot, title=f"{config.path.name}: {d.kind}")
        except OSError as e:
            raise ConfigError(args.plot, "--plot", f"cannot write: {e.strerror}") from None
        result["plot"] = args.plot
    if args.write:
        write_gains(file_config, d)     # fingerprinted as the file reads back, overrides apart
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
