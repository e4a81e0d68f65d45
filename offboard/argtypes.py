"""argparse value types both console scripts use (``offboard``, ``sim-bridge``): one line saying
what is wrong, exit 2, from argparse itself."""
from __future__ import annotations

import argparse
import ipaddress
import math


def positive_float(text: str) -> float:
    """A finite number > 0 (a speed factor, a step in ms)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def vehicle_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` of the vehicle's UDP sender (``--vehicle-address``): (IPv4 address, port),
    the host resolved here so that it compares with the address datagrams come from."""
    import socket

    host, sep, port = str(text).strip().rpartition(":")
    if not sep or not host or not port:
        raise argparse.ArgumentTypeError(f"not HOST:PORT: {text!r} (e.g. 127.0.0.1:14580)")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: port {port!r} is not a number in 1..65535")
    if all(c.isdigit() or c == "." for c in host):     # an address, not a name: no lookup
        try:
            return str(ipaddress.IPv4Address(host)), int(port)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: {host!r} is not an IPv4 address") from None
    try:
        ip = socket.gethostbyname(host)
    except (OSError, UnicodeError):
        raise argparse.ArgumentTypeError(f"{text!r}: cannot resolve host {host!r}") from None
    return ip, int(port)
