"""`offboard swarm`: fly several vehicles from one process, each failing safe on its own."""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import signal
import sys
import time
from pathlib import Path

from ..config import ConfigError
from ..envelope import MIN_SEPARATION_M, closest_pair, separation_breach
from ..state import MODES
from ..trajectory import TRAJECTORY_NAMES

DESCRIPTION = """\
Fly N vehicles from one process: each its own link, state, controller, flight sequence, failsafes
and log (LOG_DIR/vehicle-I), one thread stepping them all on their fresh states. Vehicle I (0-based,
PX4's instance number) is found where PX4 multi-instance SITL and `sim-bridge --instances N` put
it: udpin:0.0.0.0:14540+I, system id I+1 (--connect, repeatable, overrides the places).

Each vehicle flies the same trajectory from where it stands, its slot of the formation (line:S:
S metres east of its neighbour, as `sim-bridge --instances N --spacing S` spaces them; or a slots
file). The separation between every two vehicles is checked in the formation's frame (each local
position moved to its slot); closer than --min-separation-m fails both safe. One vehicle's failsafe
(stale state, lost HEARTBEAT, envelope, NaN...) lands or holds that vehicle only; the others fly on.
"""

EPILOG = """\
examples:
  sim-bridge --config configs/x500.toml --instances 3 --spacing 2
  offboard swarm --config configs/x500.toml --vehicles 3 --formation line:2.0
  offboard swarm --config configs/sih_quadx.toml --vehicles 2 --mode rates --json
  offboard swarm --config configs/x500.toml --connect udpin:0.0.0.0:24540 --connect udpin:0.0.0.0:24541

slots file: TOML [[slot]] tables (north_m, east_m, optional down_m), or CSV with a header naming
north_m,east_m[,down_m]; one per vehicle in order, metres from vehicle 0's start.

exit status: 0 when every vehicle completed; else the exit status of the lowest-numbered vehicle
that did not (offboard run's: 3 no heartbeat, 4 refused, 5 stale state, 6 lost, 7 envelope or
separation, 8 NaN, 9 left OFFBOARD, 130 interrupted); 2 bad input. The summary (and --json's
"vehicles") says how each vehicle ended.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("swarm", help="fly several vehicles from one process (formation, per-vehicle failsafes)",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="vehicle file (TOML) every vehicle flies, e.g. configs/x500.toml")
    p.add_argument("--vehicles", type=int, metavar="N", help="how many vehicles (default: one per --connect)")
    p.add_argument("--connect", action="append", metavar="URL",
                   help="vehicle I's connection string, repeatable, in order (default udpin:0.0.0.0:14540+I)")
    p.add_argument("--system-id", type=int, action="append", metavar="ID",
                   help="vehicle I's MAVLink system id, repeatable, in order (default I+1, PX4 SITL's)")
    p.add_argument("--formation", default="line:2.0", metavar="line:S | FILE",
                   help="the slots: line:S (S m east of each other; default line:2.0) or a slots file")
    p.add_argument("--min-separation-m", type=float, default=MIN_SEPARATION_M, metavar="M",
                   help=f"closest two vehicles may come, in the formation's frame (default {MIN_SEPARATION_M:g} m)")
    p.add_argument("--mode", choices=MODES, help="output mode (default: [flight] mode of the config)")
    p.add_argument("--trajectory", help=f"{' | '.join(TRAJECTORY_NAMES)} | waypoint FILE (default: [flight] trajectory)")
    p.add_argument("--rate-hz", type=float, help="control loop rate (default: [controller] rate_hz)")
    p.add_argument("--log-dir", help="log directory, one vehicle-I folder each (default logs/swarm-YYYYmmdd-HHMMSS)")
    p.add_argument("--report", metavar="PNG", help="the picture of all paths (default LOG_DIR/report.png)")
    p.add_argument("--no-report", action="store_true", help="draw no picture")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.set_defaults(func=main)


def plan(args) -> tuple[list[str], list[int], list[tuple[float, float, float]]]:
    """The connections, system ids and slots (ConfigError, exit 2, on bad input)."""
    from ..swarm import default_connects, parse_formation
    from .run import check_connect

    n = args.vehicles
    if n is None:
        if not args.connect:
            raise ConfigError("--vehicles", "", "give --vehicles N (or one --connect per vehicle)")
        n = len(args.connect)
    if not 1 <= n <= 255:
        raise ConfigError("--vehicles", "", f"must be in 1..255, got {n}")
    if args.connect and len(args.connect) != n:
        raise ConfigError("--connect", "", f"{len(args.connect)} given for {n} vehicles: one per vehicle, or none")
    connects = list(args.connect) if args.connect else default_connects(n)
    for c in connects:
        check_connect(c)
    if len(set(connects)) != len(connects):
        raise ConfigError("--connect", "", "two vehicles on one connection: each vehicle needs its own")
    sysids = list(args.system_id) if args.system_id else [i + 1 for i in range(n)]
    if len(sysids) != n or not all(1 <= s <= 255 for s in sysids) or len(set(sysids)) != n:
        raise ConfigError("--system-id", "", f"one distinct id in 1..255 per vehicle ({n}), got {sysids}")
    if not args.min_separation_m >= 0:
        raise ConfigError("--min-separation-m", "", f"must be >= 0 m, got {args.min_separation_m:g}")
    slots = parse_formation(args.formation, n)
    why = separation_breach(closest_pair(dict(enumerate(slots))), args.min_separation_m)
    if why:
        raise ConfigError("--formation", "", f"the slots themselves: {why}")
    return connects, sysids, slots


def main(args) -> int:
    from ..rig import Rig
    from ..summary import result_line
    from ..swarm import Swarm, SwarmVehicle
    from .run import default_log_dir, setup_flight

    connects, sysids, slots = plan(args)
    setup = setup_flight(argparse.Namespace(config=args.config, mode=args.mode, trajectory=args.trajectory,
                                            rate_hz=args.rate_hz, busy_poll_us=None, link="pymavlink"))
    log_root = Path(args.log_dir) if args.log_dir else default_log_dir("logs").with_name(
        time.strftime("swarm-%Y%m%d-%H%M%S"))
    vehicles = []
    for i, (connect, slot) in enumerate(zip(connects, slots)):
        tag = f"vehicle {i}"

        def echo(line: str, tag: str = tag) -> None:
            print(line.replace("offboard: ", f"offboard: {tag}: ", 1), file=sys.stderr, flush=True)

        # Each vehicle its own controller (its integrator, its last step): a copy of the one designed.
        own = dataclasses.replace(setup, controller=copy.deepcopy(setup.controller))
        v = SwarmVehicle(i, sysids[i], connect, slot)
        v.rig = Rig(own, connect, "pymavlink", log_root / f"vehicle-{i}", sync_state=True,
                    link_kwargs={"target_system": v.system_id}, echo=echo,
                    meta={"swarm_vehicle": i, "slot_ned_m": list(slot)})
        vehicles.append(v)
    swarm = Swarm(vehicles, args.min_separation_m)

    def on_signal(signum, frame):
        swarm.request_stop()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = swarm.run()
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    if not args.no_report:
        from ..plots import plot_swarm
        out = Path(args.report) if args.report else log_root / "report.png"
        try:
            result.report = str(plot_swarm([(f"vehicle {v.index}", v.rig.log_dir, v.slot_ned_m) for v in vehicles], out,
                                           title=f"offboard swarm: {len(vehicles)} x {setup.trajectory}, "
                                                 f"{args.formation}, {setup.mode} mode"))
        except (OSError, ValueError) as e:
            print(f"offboard: swarm: no report picture: {e}", file=sys.stderr)
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        for v in vehicles:
            print(f"offboard: swarm: {v.name} via {v.connect}: {result_line(v.result)}")
        done = sum(1 for v in vehicles if v.result.exit_code == 0)
        sep = (f"closest {result.closest_m:.2f} m (vehicles {result.closest_pair[0]} and {result.closest_pair[1]})"
               if result.closest_pair else "closest n/a")
        print(f"offboard: swarm: {done} of {len(vehicles)} complete; {sep}, minimum {args.min_separation_m:g} m; "
              f"{result.steps} steps in one thread, {result.cpu_s / max(result.wall_s, 1e-9):.2f} cores; "
              f"exit {result.exit_code}" + (f"; report {result.report}" if result.report else ""))
        print(f"offboard: logs in {log_root}", file=sys.stderr)
    return result.exit_code
