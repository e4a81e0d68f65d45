"""`offboard keygen`: a MAVLink 2 signing key for both ends of a link."""
from __future__ import annotations

import argparse
import sys

from ..signing import KEY_ENV, SigningKeyError, key_fingerprint, load_key, write_new_key

HELP = f"""\
The key is 32 random bytes written as 64 hex digits to FILE with mode 0600. Give the same file to
both ends: `offboard run --signing-key FILE` and `sim-bridge --signing-key FILE` (or set
${KEY_ENV} to the hex digits). The key itself is never printed; the id printed is a short hash
of it, so two machines can check that they hold the same key.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file (mode 0600)",
                       description="Write a new MAVLink 2 message-signing key.", epilog=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="where to write the key (refuses to overwrite)")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        write_new_key(args.file, force=args.force)
        key = load_key(args.file)
    except (SigningKeyError, OSError) as e:
        print(f"offboard: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote signing key {args.file} (mode 0600, key id {key_fingerprint(key)})")
    return 0
