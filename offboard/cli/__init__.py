"""`offboard`: the command-line tool. Each subcommand lives in its own module of this package
with ``register(subparsers)`` (adds its parser, sets ``func``) and its run function."""
from __future__ import annotations

import argparse
import importlib
import sys

from ..config import ConfigError

# Subcommand modules, in the order --help lists them.
SUBCOMMANDS = ("tune", "run", "swarm", "params", "check", "demo", "robust", "plot", "keygen", "service")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offboard",
        description="MAVLink offboard state-feedback controller for quadrotors: design and tune "
                    "gains, fly a vehicle (or the loopback simulator) from a companion computer.",
        epilog="Run 'offboard COMMAND --help' for the options of each command.")
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"offboard: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
