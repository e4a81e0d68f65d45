"""Parameter values and ids as the MAVLink PARAM_* messages carry them: the one place the
bytewise integer encoding lives (https://mavlink.io/en/services/parameter.html#parameter-encoding).

PARAM_VALUE and PARAM_SET carry every value in a float field. An integer parameter goes there
either bytewise (its four bytes read as a float: MAVLink's rule, PX4's and offboard's own
parameter server) or cast to a float (ArduPilot's "C-cast" encoding).
"""
from __future__ import annotations

import struct
from typing import Any

INT_PARAM_TYPES = frozenset({1, 2, 3, 4, 5, 6})      # MAV_PARAM_TYPE_(U)INT8/16/32


def int_to_wire(value: int) -> float:
    """An integer's four bytes (little-endian int32) read as the float field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def wire_to_int(wire: float) -> int:
    """The integer a bytewise float field holds."""
    return struct.unpack("<i", struct.pack("<f", wire))[0]


def decode_param_value(value: float, param_type: int, bytewise: bool = True) -> float:
    """A PARAM_VALUE's value: integer types bytewise in the float field (``bytewise``, PX4) or
    cast (ArduPilot)."""
    if bytewise and param_type in INT_PARAM_TYPES:
        return float(wire_to_int(value))
    return float(value)


def param_id(raw: Any) -> str:
    """A PARAM_* message's param_id as text (pymavlink gives str or bytes, NUL-padded)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]
