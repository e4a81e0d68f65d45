"""The MAVLink dialect offboard decodes with: pymavlink's ``development`` dialect plus the PX4
messages pymavlink 2.4.50 has in no dialect (``px4_messages.xml`` beside this file: LINK_NODE_STATUS
8, TIME_ESTIMATE_TO_TARGET 380, EVENT 410, CURRENT_EVENT_SEQUENCE 411, REQUEST_EVENT 412,
RESPONSE_EVENT_ERROR 413).

Without them PX4's own messages came out of pymavlink as ``UNKNOWN_<id>`` objects that carry no
header, read as system 0 and were counted as another sender's frames. The classes are built from
the XML by pymavlink's own parser (:mod:`pymavlink.generator.mavparse`: wire order, CRC extra) and
mavgen_python's rules for the struct format, so they decode and encode like generated ones.
Registering them in the development module's ``mavlink_map`` is what its parser looks up.
"""
from __future__ import annotations

import struct
from pathlib import Path

from pymavlink.dialects.v20 import development
from pymavlink.generator import mavparse
from pymavlink.generator.mavgen_python import mavfmt, native_mavfmt

NAME = "development"          # what mavutil.mavlink_connection(dialect=...) is given
XML = Path(__file__).with_name("px4_messages.xml")


def _message_class(m) -> type:
    """A ``MAVLink_message`` subclass for the parsed message ``m`` (a mavparse.MAVType)."""
    ordered = m.ordered_fields
    fmt = "<" + "".join(mavfmt(f) for f in ordered)
    orders = [m.ordered_fieldnames.index(n) for n in m.fieldnames]
    lengths = [0] * len(m.fieldnames)
    for i in range(len(m.fieldnames)):
        lengths[orders[i]] = m.fieldlengths[i]

    def __init__(self, *args):
        if len(args) != len(m.fieldnames):
            raise TypeError(f"{m.name} takes {len(m.fieldnames)} fields ({', '.join(m.fieldnames)})")
        development.MAVLink_message.__init__(self, m.id, m.name)
        self._fieldnames = m.fieldnames
        self._instance_field, self._instance_offset = None, -1
        for name, value in zip(m.fieldnames, args):
            setattr(self, name, value)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        values = []
        for f in ordered:
            v = getattr(self, f.name)
            values.extend(v if f.array_length and f.type != "char" else [v])
        return self._pack(mav, m.crc_extra, self.unpacker.pack(*values), force_mavlink1=force_mavlink1)

    return type(f"MAVLink_{m.name.lower()}_message", (development.MAVLink_message,), {
        "id": m.id, "msgname": m.name, "name": m.name, "fieldnames": list(m.fieldnames),
        "ordered_fieldnames": list(m.ordered_fieldnames), "fieldtypes": list(m.fieldtypes),
        "fielddisplays_by_name": {}, "fieldenums_by_name": {}, "fieldunits_by_name": {},
        "native_format": bytearray("<" + "".join(native_mavfmt(f) for f in ordered), "ascii"),
        "orders": orders, "lengths": lengths, "array_lengths": [f.array_length for f in m.fields],
        "crc_extra": m.crc_extra, "unpacker": struct.Struct(fmt), "instance_field": None,
        "instance_offset": -1, "__init__": __init__, "pack": pack})


def _px4_messages() -> dict[int, type]:
    xml = mavparse.MAVXML(str(XML), mavparse.PROTOCOL_2_0)
    return {m.id: _message_class(m) for m in xml.message}


PX4_MESSAGES = _px4_messages()
for _id, _cls in PX4_MESSAGES.items():
    development.mavlink_map.setdefault(_id, _cls)

#: The dialect module (pymavlink's development, PX4's messages added).
mavlink = development
