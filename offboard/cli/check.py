"""`offboard check`: what the vehicle is and whether it is ready for offboard, before anyone arms."""
from __future__ import annotations

import argparse
import json
import sys

from ..config import ConfigError

DESCRIPTION = """\
Connect to a vehicle, listen, and say what it is: autopilot and version (AUTOPILOT_VERSION),
the offboard output modes it takes, the streams it sends and their measured rates, the
parameters that decide an offboard flight (COM_OF_LOSS_T, COM_OBL_RC_ACT, COM_RCL_EXCEPT,
COM_RC_IN_MODE, COM_DISARM_PRFLT, read with PARAM_REQUEST_READ), its pre-arm state; then whether
it is ready for `offboard run`. It commands nothing: no arming, no mode change, no stream request
(the rates are the vehicle's own).
"""

EPILOG = """\
examples:
  offboard check --connect udpin:0.0.0.0:14540
  offboard check --connect /dev/ttyUSB0,921600 --json | jq .ready
  offboard check --connect udpin:0.0.0.0:14540 --listen-s 10

exit status: 0 ready for offboard, 1 not ready (the problems are listed), 2 bad arguments,
3 no vehicle heartbeat.
"""


def register(sub: argparse._SubParsersAction) -> None:
    from .run import add_vehicle_address_argument
    p = sub.add_parser("check", help="describe a vehicle and whether it is ready for offboard (commands nothing)",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", default="udpin:0.0.0.0:14540",
                   help="pymavlink connection string, as offboard run (default udpin:0.0.0.0:14540)")
    p.add_argument("--baud", type=int, default=57600, help="serial baud rate when the string gives none")
    p.add_argument("--target-system", type=int, help="vehicle system id (default: the first vehicle heard)")
    add_vehicle_address_argument(p)
    p.add_argument("--listen-s", type=float, default=3.0, metavar="S",
                   help="how long to measure the streams (default 3 s)")
    p.add_argument("--timeout-s", type=float, default=15.0, metavar="S",
                   help="how long to wait for the vehicle's HEARTBEAT (default 15 s)")
    sig = p.add_mutually_exclusive_group()
    sig.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file, as offboard run")
    sig.add_argument("--signing", action="store_true", help="the key from $MAVLINK_SIGNING_KEY")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from ..check import inspect_vehicle
    from ..link import NoHeartbeatError
    from ..signing import SigningKeyError
    from .run import check_connect, signing_key_from_args
    check_connect(args.connect, args.baud, args.vehicle_address)
    if not args.listen_s > 0 or not args.timeout_s > 0:
        raise ConfigError("--listen-s", "", "--listen-s and --timeout-s must be > 0")
    try:
        key = signing_key_from_args(args)
    except (SigningKeyError, OSError) as e:
        print(f"offboard: signing key: {e}", file=sys.stderr)
        return 2
    print(f"offboard check: listening on {args.connect} for {args.listen_s:g} s ...", file=sys.stderr, flush=True)
    try:
        report = inspect_vehicle(args.connect, args.listen_s, args.timeout_s, args.baud, args.target_system, key,
                                 vehicle_address=args.vehicle_address)
    except NoHeartbeatError as e:
        print(f"offboard check: {e}", file=sys.stderr)
        return 3
    if args.json:
        print(json.dumps(report.as_dict()))
    else:
        print(report.text())
    return 0 if report.ready else 1
