"""MAVLink connection strings: parsed and checked before anything opens a socket or a port.

The forms taken are pymavlink's, plus MAVSDK's URLs:

- ``udpin:HOST:PORT`` (listen; PX4 SITL sends to 14540), ``udpout:HOST:PORT`` (send there),
  ``udp:`` (= udpin), ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``; ``udpin://HOST:PORT`` and the like;
- a serial device: ``/dev/ttyUSB0`` (baud from ``--baud``), pymavlink's ``/dev/ttyUSB0,921600``,
  or MAVSDK's ``serial:///dev/ttyUSB0:921600`` (also ``serial:/dev/ttyUSB0:921600``).

A string that is none of these, a port outside 1..65535, a baud rate that is not a positive
integer, or a serial device that does not exist or cannot be opened for reading and writing is a
:class:`ConnectionStringError` (a ValueError): a configuration error, exit 2, not "no heartbeat".
"""
from __future__ import annotations

import os
from dataclasses import dataclass

NET_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
FORMS = ("udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, a serial device "
         "/dev/ttyUSB0 or /dev/ttyUSB0,BAUD, or serial:///dev/ttyUSB0:BAUD")


class ConnectionStringError(ValueError):
    """A connection string that cannot name a link; the message says what is wrong with it."""


@dataclass(frozen=True)
class Connection:
    """A checked connection: ``scheme`` is one of NET_SCHEMES or ``serial``."""

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def is_serial(self) -> bool:
        return self.scheme == "serial"

    @property
    def pymavlink_url(self) -> str:
        """What ``mavutil.mavlink_connection`` takes (the baud of a serial link goes apart)."""
        if self.is_serial:
            return self.device
        return f"{self.scheme}:{self.host}:{self.port}"


def _port(text: str, url: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise ConnectionStringError(f"{url!r}: port {text!r} is not a number in 1..65535")
    return int(text)


def _baud(text: str, url: str) -> int:
    if not text.isdigit() or int(text) <= 0:
        raise ConnectionStringError(f"{url!r}: baud rate {text!r} is not a positive integer")
    return int(text)


def parse_connection(url: str, baud: int = 57600, check_device: bool = True) -> Connection:
    """The :class:`Connection` that ``url`` names; ``baud`` is the serial rate (bit/s) when the
    string gives none. With ``check_device`` a serial device must exist and be readable and writable."""
    url = url.strip()
    if not url:
        raise ConnectionStringError(f"empty connection string (use {FORMS})")
    scheme, sep, rest = url.partition(":")
    if scheme == "serial" and sep:
        # MAVSDK: serial:///dev/ttyUSB0:57600; also serial:/dev/ttyUSB0:57600
        path = rest[2:] if rest.startswith("//") else rest
        device, colon, rate = path.rpartition(":")
        if not colon:
            device, rate = path, ""
        if not device.startswith("/"):
            raise ConnectionStringError(f"{url!r}: a serial URL names a device path: serial:///dev/ttyUSB0:921600")
        conn = Connection("serial", device=device, baud=_baud(rate, url) if rate else baud)
    elif sep and scheme in NET_SCHEMES:
        rest = rest[2:] if rest.startswith("//") else rest
        host, colon, port = rest.rpartition(":")
        if not colon or not host:
            raise ConnectionStringError(f"{url!r}: expected {scheme}:HOST:PORT, e.g. {scheme}:127.0.0.1:14540")
        conn = Connection("udpin" if scheme == "udp" else scheme, host=host, port=_port(port, url))
    elif url.startswith("/") or url.upper().startswith("COM"):
        device, comma, rate = url.partition(",")
        conn = Connection("serial", device=device, baud=_baud(rate, url) if comma else baud)
    else:
        raise ConnectionStringError(f"{url!r}: not a MAVLink connection string (use {FORMS})")
    if conn.is_serial and check_device:
        check_serial_device(conn.device)
    return conn


def check_serial_device(device: str) -> None:
    """A serial device that is there and that this user may open (ConnectionStringError if not)."""
    if not os.path.exists(device):
        raise ConnectionStringError(f"serial device {device} does not exist (is the flight controller "
                                    "plugged in? ls /dev/serial/by-id/ lists what is)")
    if not os.access(device, os.R_OK | os.W_OK):
        raise ConnectionStringError(f"serial device {device}: permission denied (add the user to the "
                                    "dialout group: sudo usermod -aG dialout $USER, then log in again)")


def normalize_url(url: str) -> str:
    """The pymavlink form of a connection string (MAVSDK's ``udpin://``, ``serial://`` too);
    a string it cannot parse is returned as given, for pymavlink to refuse."""
    try:
        conn = parse_connection(url, baud=0, check_device=False)   # baud 0: the string gives none
    except ConnectionStringError:
        return url
    if conn.is_serial:
        # pymavlink splits DEVICE,BAUD itself; a bare device takes the link's --baud
        return f"{conn.device},{conn.baud}" if conn.baud else conn.device
    return conn.pymavlink_url
