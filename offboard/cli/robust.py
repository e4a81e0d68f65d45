"""`offboard robust`: Monte-Carlo robustness of the design over the vehicles it might really meet."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from ..config import ConfigError, load_config
from ..state import MODES
from ..trajectory import TRAJECTORY_NAMES

EXAMPLES = """\
examples:
  offboard robust --config configs/x500.toml --trials 1000
  offboard robust --config configs/sih_quadx.toml --mode attitude --trials 10000 --workers 2
  offboard robust --config configs/x500.toml --range wind_speed_m_s=0:8 --range payload_frac=0 --json
  offboard robust --config configs/x500.toml --when2fail mass_scale --delay-margin
  offboard robust --config configs/x500.toml --trials 100000 --scheduler tcp://10.0.0.5:8786

Each trial is a vehicle drawn from the ranges ([robust] table, then --range), flown through the
same closed loop as `offboard run` against `sim-bridge`: the design and mode of the file, the
reference and feedforward of --trajectory, the limits and mixer, and the simulator's plant
(quaternion rigid body, motor lag, drag, wind and gusts, estimate noise and delay) and flight
stack, all vectorised over the trials. The flight starts in hover at the take-off altitude and
holds hold_s (default [flight] settle_s) at the end. Success: the [flight] envelope kept and
the ground never touched, the final position error within final_error_m, no saturation longer
than saturation_runaway_s. Same --seed, same results, whatever --workers or --scheduler.

factors (key = [lo, hi] in [robust] or --range KEY=LO:HI; one number fixes it):
""" + "\n".join("  {:<27} {:<12} {}".format(k, "[{:g}, {:g}]".format(*f.default) if not math.isnan(f.default[0])
                                            else "[sim]", f.help) for k, f in
                __import__("offboard.robust", fromlist=["FACTORS"]).FACTORS.items())


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "robust", help="Monte-Carlo robustness: success rate, errors and margins over many vehicles",
        description="Fly N trials of the real closed loop against vehicles drawn from declared "
                    "distributions (mass, inertia, arm, motors, rotors, payload, drag, wind, gusts, "
                    "delay, noise) and report how often the design flies the mission, how badly when "
                    "it does not, and how much margin there is.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, metavar="FILE", help="vehicle file (TOML)")
    p.add_argument("--mode", choices=MODES,
                   help="output mode (default: the file's flight.mode); rates and attitude fly the "
                        "simulated flight stack's inner loops")
    p.add_argument("--trials", type=int, metavar="N", help="number of vehicles (default: robust.trials, 1000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--trajectory", metavar="NAME|FILE",
                   help=f"{', '.join(TRAJECTORY_NAMES)} or a waypoint file (default: flight.trajectory)")
    p.add_argument("--range", action="append", default=[], metavar="KEY=LO:HI",
                   help="range of one factor (see below); KEY=VALUE fixes it; repeatable")
    p.add_argument("--when2fail", action="append", default=[], metavar="PARAM",
                   help="also ramp one factor alone (others nominal) until the design fails; repeatable")
    p.add_argument("--delay-margin", action="store_true",
                   help="also ramp the estimate delay (and, for the gain margin, the motor constant "
                        "down) until it fails, beside the linear design's margins")
    p.add_argument("--ramp-points", type=int, default=120, metavar="N",
                   help="points along each ramp (default 120)")
    p.add_argument("--workers", type=int, metavar="N", help="run the shards on a Dask LocalCluster of N processes")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="run the shards on an existing Dask cluster")
    p.add_argument("--shard-trials", type=int, metavar="N",
                   help="trials per task (default: robust.shard_trials, 500); part of what the seed fixes")
    p.add_argument("--backend", choices=("auto", "numpy", "numba", "fused"), default="auto",
                   help="simulator kernel: numpy, numba (the plant compiled), fused (the whole loop compiled); default auto: fused when numba is installed")
    p.add_argument("--out", default="robust-out", metavar="DIR",
                   help="where the picture, summary.json and the worst trials' vehicle files go "
                        "(default robust-out)")
    p.add_argument("--plot", metavar="FILE.png", help="the picture (default DIR/robust.png)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=main)


class ProgressBar:
    """One line on stderr, redrawn as shards finish."""

    def __init__(self, label: str, enabled: bool):
        self.label, self.enabled, self.t0 = label, enabled, time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        w = 30
        fill = int(w * done / max(total, 1))
        print(f"\r{self.label} [{'#' * fill}{'.' * (w - fill)}] {done}/{total} shards "
              f"{time.monotonic() - self.t0:6.1f} s", end="" if done < total else "\n", file=sys.stderr, flush=True)


def _parse_ranges(items: list[str]) -> dict[str, object]:
    from ..robust import FACTORS

    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in FACTORS:
            raise ConfigError("--range", item, f"must be KEY=LO:HI with KEY one of {', '.join(FACTORS)}")
        try:
            parts = [float(x) for x in value.split(":")]
        except ValueError:
            raise ConfigError("--range", item, "LO and HI must be numbers") from None
        if len(parts) not in (1, 2):
            raise ConfigError("--range", item, "must be KEY=LO:HI or KEY=VALUE")
        out[key] = parts if len(parts) == 2 else parts[0]
    return out


def build_spec(args):
    import dataclasses

    from ..batch_sim import Envelope, resolve_backend
    from ..gains_file import load_or_design
    from ..envelope import FlightConfig
    from ..robust import FACTORS, Criteria, SweepSpec, check_hover, resolve_ranges, robust_table, sim_centre
    from .run import pick_design_kind

    cfg = load_config(args.config)
    fc = FlightConfig.from_config(cfg)
    table = robust_table(cfg)
    mode = args.mode or fc.mode
    check_hover(cfg.path, cfg.vehicle, cfg.controller)
    design = load_or_design(cfg, pick_design_kind(cfg, mode))
    ranges = resolve_ranges(cfg, table, _parse_ranges(args.range))
    trials = args.trials if args.trials is not None else table["trials"]
    if trials < 1:
        raise ConfigError(cfg.path, "--trials", f"must be >= 1, got {trials}")
    shard = args.shard_trials if args.shard_trials is not None else table["shard_trials"]
    if shard < 1:
        raise ConfigError(cfg.path, "--shard-trials", f"must be >= 1, got {shard}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(cfg.path, "--workers", f"must be >= 1, got {args.workers}")
    for name in args.when2fail:
        if name not in FACTORS:
            raise ConfigError(cfg.path, "--when2fail", f"unknown factor {name!r} (one of {', '.join(FACTORS)})")
    try:
        resolve_backend(args.backend)
    except ValueError as e:
        raise ConfigError(cfg.path, "--backend", str(e)) from None
    trajectory = args.trajectory or fc.trajectory
    hold = table["hold_s"] if table["hold_s"] is not None else fc.settle_s
    spec = SweepSpec(vehicle=cfg.vehicle, ccfg=cfg.controller, design=design, mode=mode, trajectory=trajectory,
                     trajectory_options=fc.options_for(trajectory), altitude_m=fc.takeoff_altitude_m, hold_s=hold,
                     envelope=Envelope.from_flight_config(fc), ranges=ranges, centre=sim_centre(cfg),
                     criteria=Criteria(table["final_error_m"], table["saturation_runaway_s"]), trials=trials,
                     shard_trials=shard, seed=args.seed, backend=args.backend)
    try:  # a bad trajectory or option is a bad input, found before any worker starts
        from ..robust import controller_of, reference_table
        reference_table(spec)
        controller_of(spec)
    except ValueError as e:
        raise ConfigError(cfg.path, "--trajectory", str(e)) from None
    from ..batch_sim import BatchMixer
    if args.backend == "fused" and not BatchMixer(controller_of(spec).mixer).closed_form:
        raise ConfigError(cfg.path, "--backend", "fused needs a mixer whose rotors all lift; use numba or numpy")
    return cfg, spec, dataclasses


def main(args) -> int:
    from ..robust import (FACTORS, FAILURE_NAMES, linear_margins, ramp_summary, refly_file, run_sweep,
                          simulate_shard, summary, write_text_atomic)

    cfg, spec, dataclasses = build_spec(args)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    show = not args.no_progress
    run = lambda s, label: run_sweep(s, workers=args.workers, scheduler=args.scheduler,  # noqa: E731
                                     progress=ProgressBar(label, show))
    res = run(spec, f"robust {spec.trials} trials")
    report = summary(res)
    ramps = {}
    for name in args.when2fail:
        f = FACTORS[name]
        rs = dataclasses.replace(spec, trials=args.ramp_points, ramp=(name, *f.ramp))
        ramps[name] = ramp_summary(run(rs, f"when2fail {name}"))
    margins = {"linear": linear_margins(spec.design)}
    if args.delay_margin:
        d = ramp_summary(run(dataclasses.replace(spec, trials=args.ramp_points, ramp=("delay_s", 0.0, 0.3)),
                             "delay margin"))
        g = ramp_summary(run(dataclasses.replace(spec, trials=args.ramp_points, ramp=("motor_scale", 1.0, 0.2)),
                             "gain margin"))
        margins["measured"] = {
            "delay_margin_s": d["first_failure"], "delay_ramp": d,
            "gain_reduction_margin_db": (20 * math.log10(g["first_failure"]) if g["first_failure"] else None),
            "gain_ramp": g}
    report["when2fail"] = ramps
    report["margins"] = margins
    # The worst trials: their shards again, recording their states, for the picture and a re-fly file.
    worst = [w["trial"] for w in report["worst"]]
    for w in report["worst"]:
        path = refly_file(cfg, spec, res, w["trial"], out_dir)
        mode_flag = f" --mode {spec.mode}"
        w["refly"] = (f"sim-bridge --config {path} & offboard run --config {path} --connect udpin:0.0.0.0:14540"
                      f"{mode_flag} --trajectory {spec.trajectory}")
    traces = []
    for i in worst[:3]:
        k = i // spec.shard_trials
        sr = simulate_shard(spec, k, record=(i,))
        traces.append((i, sr.trace[:, :, 0], sr.trace_ref, int(sr.failure[i - sr.start])))
    png = Path(args.plot) if args.plot else out_dir / "robust.png"
    from ..robust_plot import plot_sweep
    plot_sweep(res, traces, png)
    report["plot"] = str(png)
    write_text_atomic(out_dir / "summary.json", json.dumps(report, indent=2, default=_num))
    if args.json:
        print(json.dumps(report, default=_num))
    else:
        print(format_report(report, FAILURE_NAMES))
    return 0


def _num(o):
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)


def _f(x, fmt="{:.3f}"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def format_report(r: dict, failure_names) -> str:
    lines = [f"robust: {r['trials']} trials, {r['mode']} mode, design {r['design']}, trajectory {r['trajectory']}, "
             f"seed {r['seed']}",
             f"success: {100 * r['success_fraction']:.1f} % (envelope kept, final error <= "
             f"{r['criteria']['final_error_m']:g} m, no saturation longer than "
             f"{r['criteria']['saturation_runaway_s']:g} s)"]
    for name, n in r["failures"].items():
        lines.append(f"  failed: {n:6d}  {name}")
    lines.append("position error of the successful trials (m):   p50     p90     p99     max")
    for key, label in (("rms_error_m", "RMS"), ("max_error_m", "max")):
        p = r[key]
        lines.append(f"  {label:<44}{_f(p['p50']):>7} {_f(p['p90']):>7} {_f(p['p99']):>7} {_f(p['max']):>7}")
    lines.append("worst trials:")
    for w in r["worst"]:
        fac = w["factors"]
        keys = ("mass_scale", "payload_frac", "motor_scale", "wind_speed_m_s", "gust_std_m_s", "delay_s")
        lines.append(f"  #{w['trial']:<6} {w['failure'] or 'succeeded':<34} RMS {_f(w['rms_error_m'])} m  "
                     + "  ".join(f"{k}={fac[k]:.3g}" for k in keys)
                     + f"  rotor_efficiency={[round(x, 2) for x in fac['rotor_efficiency']]}")
        lines.append(f"          re-fly: {w['refly']}")
    lin = r["margins"]["linear"]
    lines.append("margins of the linear design, per loop: gain (dB), phase (deg), delay (s)")
    for name, m in lin.items():
        lines.append(f"  {name:<13} {_f(m['gain_margin_db'], '{:.1f}'):>6} {_f(m['phase_margin_deg'], '{:.1f}'):>6} "
                     f"{_f(m['delay_margin_s'], '{:.4f}'):>8}")
    meas = r["margins"].get("measured")
    if meas:
        lines.append(f"measured on the nonlinear loop: delay margin {_f(meas['delay_margin_s'], '{:.4f}')} s "
                     f"(linear: {_f(min(m['delay_margin_s'] for m in lin.values()), '{:.4f}')} s), "
                     f"gain reduction margin {_f(meas['gain_reduction_margin_db'], '{:.1f}')} dB")
    for name, w in r["when2fail"].items():
        lines.append(f"when2fail {name}: first failure at {_f(w['first_failure'], '{:.4g}')} "
                     f"({w['first_failure_reason'] or '-'}), every trial fails from {_f(w['fails_from'], '{:.4g}')} "
                     f"(ramp {w['from']:g} -> {w['to']:g}, {w['points']} points)")
    lines.append(f"{r['vehicle_steps']:.3g} vehicle-steps in {r['wall_s']:.1f} s "
                 f"({r['vehicle_steps_per_s']:.3g}/s) on {r['where']}; picture {r['plot']}")
    return "\n".join(lines)
