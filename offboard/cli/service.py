"""`offboard service install`: run `offboard run` as a systemd service on the companion computer."""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from ..config import ConfigError, load_config

DESCRIPTION = """\
Write a systemd unit that runs `offboard run` with these settings when the companion computer
boots: logs under --log-root (one folder per flight), restarts after a broken link or a flight
controller that was not up yet, never after a completed, refused or breached flight, and a
`systemctl stop` that lands and disarms (SIGTERM, as Ctrl-C). docs/companion.md has the whole
set-up (serial port, PX4 parameters, mavlink-router / MAVProxy).
"""

EPILOG = """\
examples:
  sudo offboard service install --config /etc/quad/x500.toml --connect /dev/ttyAMA0,921600 \\
       --log-root /var/log/quad-offboard --user pi -- --mode rates
  offboard service install --config x500.toml --connect udpin:0.0.0.0:14540 --print

then:  sudo systemctl daemon-reload && sudo systemctl enable --now quad-offboard
       journalctl -u quad-offboard -f          # its progress lines
"""

DEFAULT_NAME = "quad-offboard"
DEFAULT_UNIT_DIR = Path("/etc/systemd/system")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("service", help="run offboard as a systemd service (install a unit file)",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ssub = p.add_subparsers(dest="service_command", metavar="ACTION", required=True)
    i = ssub.add_parser("install", help="write the unit file", description=DESCRIPTION, epilog=EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    i.add_argument("--config", required=True, help="vehicle file (made absolute in the unit)")
    i.add_argument("--connect", required=True, help="connection string, e.g. /dev/ttyAMA0,921600 or udpin:0.0.0.0:14540")
    i.add_argument("--log-root", default="/var/log/quad-offboard", help="one folder per flight inside (default %(default)s)")
    i.add_argument("--name", default=DEFAULT_NAME, help="unit name (default %(default)s)")
    i.add_argument("--user", help="run as this user (added to the dialout group for serial ports)")
    i.add_argument("--unit-dir", type=Path, default=DEFAULT_UNIT_DIR, help="where to write NAME.service (default %(default)s)")
    i.add_argument("--print", action="store_true", help="print the unit instead of writing it")
    i.add_argument("run_args", nargs=argparse.REMAINDER, metavar="-- RUN_FLAGS",
                   help="further `offboard run` flags after --, e.g. -- --mode rates --reconnect 3")
    i.set_defaults(func=install)


def install(args: argparse.Namespace) -> int:
    from ..logs import write_atomic
    from ..service import ServiceSettings, unit_text
    from .run import check_connect
    config = Path(args.config).expanduser().resolve()
    load_config(config)                      # a bad vehicle file fails now, not at boot
    check_connect(args.connect)
    run_args = tuple(a for a in args.run_args if a != "--") if args.run_args else ()
    if any(a in ("--log-dir", "--config", "--connect") for a in run_args):
        raise ConfigError("service install", "", "--config, --connect and the log folder are the unit's own options")
    exe = shutil.which("offboard") or str(Path(sys.executable).with_name("offboard"))
    settings = ServiceSettings(args.name, str(Path(exe).resolve()), config, args.connect,
                               Path(args.log_root).expanduser().resolve(), run_args, args.user)
    text = unit_text(settings)
    if args.print:
        print(text, end="")
        return 0
    unit = args.unit_dir / f"{args.name}.service"
    try:
        settings.log_root.mkdir(parents=True, exist_ok=True)
        args.unit_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(unit, text)
        unit.chmod(0o644)
    except OSError as e:
        raise ConfigError(unit, "", f"cannot write: {e.strerror} (as root: sudo offboard service install ...)") from None
    print(f"wrote {unit}; logs will go to {settings.log_root}\n"
          f"start it: sudo systemctl daemon-reload && sudo systemctl enable --now {args.name}")
    return 0
