"""`offboard plot`: the report picture and summary of a flight log directory."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXAMPLES = """\
examples:
  offboard plot logs/flight-20260101-120000 --out report.png
  offboard plot demo-out/20260101-120000 --out fig8.png --phase track
  offboard plot LOG_DIR --out report.png --json | jq .rms_position_error_m

LOG_DIR is what `offboard run` wrote (logs/flight-...) or the folder `offboard demo` printed
(demo-out/..., whose flight/ subfolder is the log): controller.csv (one row per control
step), flight.tlog (every MAVLink frame, for mavlogdump.py), events.csv and flight.json.
The picture: north, east and altitude against their reference, the 3-D path, attitude with the
feedforward tilt and the tilt limit, position error, thrust and the attitude-channel commands
with their limits, and loop timing. The summary line: RMS and max position error (world frame,
|p - p_ref|), max tilt, compute time and state age p50/p99, deadline misses, share of saturated
steps.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="report picture and summary of a flight log",
                       description="Draw the flight report of a log directory and print a one-line summary "
                                   "of tracking error and loop timing.",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log_dir", metavar="LOG_DIR", help="flight log directory (holds controller.csv), or a demo's output folder")
    p.add_argument("--out", metavar="PNG", help="where to write the picture (default: LOG_DIR/report.png)")
    p.add_argument("--phase", action="append", default=[], metavar="NAME",
                   help="summarize only the steps of this flight phase (takeoff, track, land...); repeatable. "
                        "The picture always shows the whole flight")
    p.add_argument("--no-png", action="store_true", help="print the summary only")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from ..logs import read_log, summarize
    from ..plots import plot_flight

    log_dir = Path(args.log_dir)
    out = Path(args.out) if args.out else log_dir / "report.png"
    try:
        if args.no_png:
            summary = summarize(read_log(log_dir), args.phase or None)
        else:
            summary = plot_flight(log_dir, out, args.phase or None)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"offboard plot: error: {e}", file=sys.stderr)
        return 2
    if summary.steps == 0:
        which = f"in phase {', '.join(args.phase)}" if args.phase else "airborne (takeoff, track, land: the vehicle never took off)"
        print(f"offboard plot: error: no steps {which} in {log_dir}", file=sys.stderr)
        return 2
    if args.json:
        d = summary.as_dict()
        d["report"] = None if args.no_png else str(out)
        print(json.dumps(d))
    else:
        print(summary.line() + ("" if args.no_png else f"; report {out}"))
    return 0
