"""`offboard params`: the parameters `offboard run` serves over MAVLink, with unit, range and meaning."""
from __future__ import annotations

import argparse
import json
import math

from ..state import MODES

EPILOG = """\
examples:
  offboard params
  offboard params --json
  offboard params --config configs/sih_quadx.toml --mode rates --json

`offboard run` answers the MAVLink parameter protocol as component 191 (MAV_COMP_ID_ONBOARD_COMPUTER)
on the vehicle's system id, on the vehicle link (a ground station the flight stack forwards) and on
--gcs URL. A PARAM_SET of a design or limit parameter designs anew off the control loop, refuses a
closed loop that is unstable, too fast for the loop rate or short of phase margin (PARAM_VALUE with
the value still in force and a STATUSTEXT saying why), and swaps the gains in at a control step
without a step in the command. OFB_SAVE = 1 (or run --save-params-on-exit) writes what was set to
the vehicle file.
"""


def register(sub) -> None:
    p = sub.add_parser("params", help="list the parameters offboard run serves over MAVLink (unit, range, meaning)",
                       description="List the MAVLink parameters `offboard run` serves: every one, or with "
                                   "--config those a flight of that file serves, with their values.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="vehicle file: list the parameters its flight serves, with values")
    p.add_argument("--mode", choices=MODES, help="output mode of that flight (default: the file's [flight] mode)")
    p.add_argument("--json", action="store_true", help="one JSON object: {\"params\": [...]}")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..params import all_params
    rows = [p.as_dict() for p in all_params()]
    if args.config:
        from ..controller import Controller
        from ..envelope import FlightConfig
        from ..gains_file import load_or_design
        from ..params_tuner import LiveParams
        from .run import pick_design_kind
        from ..config import load_config
        cfg = load_config(args.config)
        mode = args.mode or FlightConfig.from_config(cfg).mode
        d = load_or_design(cfg, pick_design_kind(cfg, mode))
        live = LiveParams(cfg, Controller(d, cfg.vehicle, cfg.controller, mode), flight_config=FlightConfig.from_config(cfg))
        rows = []
        for i, p in enumerate(live.table):
            row = p.as_dict()
            v = live.value(i)
            row["value"] = v if math.isfinite(v) else None
            row["index"] = i
            rows.append(row)
    if args.json:
        print(json.dumps({"params": rows}))
        return 0
    for r in rows:
        lo = "-inf" if r["min"] is None else f"{r['min']:g}"
        hi = "inf" if r["max"] is None else f"{r['max']:g}"
        rng = f"{'(' if r['min_exclusive'] else '['}{lo}, {hi}{')' if hi == 'inf' else ']'}"
        value = f" = {r['value']:.6g}" if r.get("value") is not None else ""
        print(f"{r['id']:<16} {r['type']:<6} {r['unit'] or '-':<18} {rng:<14} {r['meaning']}{value}")
    return 0
