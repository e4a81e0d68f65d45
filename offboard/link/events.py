"""PX4's EVENT messages (the MAVLink events protocol) put into the words QGroundControl shows.

An EVENT carries an id and up to 40 bytes of packed arguments; the text lives in the vehicle's
event metadata (libevents JSON: ``components`` -> component id -> ``event_groups`` -> ``events``
-> sub id -> ``message`` with ``{N}`` placeholders, argument types, and ``enums``). The id on the
wire is ``(component id << 24) | sub id`` (component 0 "common", 1 "px4"). The vehicle serves the
metadata itself (offboard.link.metadata fetches it over MAVLink FTP); a local copy can stand in.
Text markup follows libevents: ``<param>X</param>`` and other tags are dropped, ``<profile
name="dev">...</profile>`` parts are left out (QGC's default profile is "normal"), ``\\<`` is ``<``.
"""
from __future__ import annotations

import json
import lzma
import re
import struct
from dataclasses import dataclass
from pathlib import Path

# libevents' log levels (the low 4 bits of EVENT.log_levels are the external level).
LEVELS = ("emergency", "alert", "critical", "error", "warning", "notice", "info", "debug", "protocol", "disabled")
_BASE_TYPES = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i",
               "uint64_t": "Q", "int64_t": "q", "float": "f"}
_PLACEHOLDER = re.compile(r"\{(\d+)(?::([^}]*))?\}")
_PROFILE = re.compile(r"<profile name=\"(?!normal)[^\"]*\">.*?</profile>", re.S)
_TAG = re.compile(r"</?[a-z]+(?: [^>]*)?>")


@dataclass(frozen=True)
class EventText:
    """One EVENT in words: its level name, text and metadata name (``check_...``), or the raw id."""

    level: str
    text: str
    name: str = ""
    id: int = 0
    group: str = ""        # the metadata's event group: "default", "arming_check", "health", ...


class EventMetadata:
    """Event definitions from a libevents JSON document (``all_events.json``, optionally .xz)."""

    def __init__(self, doc: dict):
        self.events: dict[int, dict] = {}
        self.groups: dict[int, str] = {}
        self.enums: dict[tuple[int, str], dict] = {}
        self.namespaces: dict[str, int] = {}
        for cid, comp in doc.get("components", {}).items():
            c = int(cid)
            self.namespaces[comp.get("namespace", "")] = c
            for name, enum in comp.get("enums", {}).items():
                self.enums[(c, name)] = enum
            for gname, group in comp.get("event_groups", {}).items():
                for sub, ev in group.get("events", {}).items():
                    self.events[(c << 24) | int(sub)] = ev
                    self.groups[(c << 24) | int(sub)] = gname

    @classmethod
    def from_bytes(cls, data: bytes) -> "EventMetadata":
        if data[:6] == b"\xfd7zXZ\x00":
            data = lzma.decompress(data)
        return cls(json.loads(data))

    @classmethod
    def from_file(cls, path: str | Path) -> "EventMetadata":
        return cls.from_bytes(Path(path).read_bytes())

    def _enum(self, component: int, type_name: str) -> dict | None:
        ns, _, name = type_name.rpartition("::")
        c = self.namespaces.get(ns, component) if ns else component
        return self.enums.get((c, name))

    def _values(self, component: int, ev: dict, args: bytes) -> list[str]:
        out, off = [], 0
        for a in ev.get("arguments", []):
            t = a["type"]
            enum = None if t in _BASE_TYPES else self._enum(component, t)
            base = _BASE_TYPES.get(t) or _BASE_TYPES.get((enum or {}).get("type", ""), "")
            if not base:
                out.append("?")
                continue
            size = struct.calcsize("<" + base)
            if off + size > len(args):
                out.append("?")
                continue
            (v,) = struct.unpack_from("<" + base, args, off)
            off += size
            out.append(_enum_text(enum, v) if enum is not None else v)
        return out

    def describe(self, event_id: int, log_levels: int, arguments) -> EventText:
        level = LEVELS[log_levels & 0x0F] if (log_levels & 0x0F) < len(LEVELS) else str(log_levels & 0x0F)
        ev = self.events.get(int(event_id))
        if ev is None:
            return EventText(level, f"event {event_id >> 24}:{event_id & 0xFFFFFF} (not in the vehicle's metadata)",
                             id=int(event_id))
        values = self._values(int(event_id) >> 24, ev, bytes(arguments))
        return EventText(level, format_message(ev.get("message", ev.get("name", "")), values), ev.get("name", ""),
                         int(event_id), self.groups.get(int(event_id), ""))


def _enum_text(enum: dict, value: int) -> str:
    entries = enum.get("entries", {})
    if enum.get("is_bitfield"):
        names = [e.get("description") or e.get("name", k) for k, e in sorted(entries.items(), key=lambda kv: int(kv[0]))
                 if value & int(k)]
        return ", ".join(names) if names else "none"
    e = entries.get(str(value))
    return (e.get("description") or e.get("name", str(value))) if e else str(value)


def _format_value(v, spec: str | None) -> str:
    if isinstance(v, str) or not spec:
        return f"{v:g}" if isinstance(v, float) else str(v)
    m = re.match(r"\.(\d+)(.*)", spec)
    if not m:
        return str(v)
    digits, unit = int(m.group(1)), m.group(2)
    unit = {"m_v": "m", "m": "m", "m/s": "m/s"}.get(unit, unit)
    return f"{float(v):.{digits}f}" + (f" {unit}" if unit else "")


def format_message(template: str, values: list) -> str:
    """``template`` with ``{N}`` / ``{N:.1m}`` (1-based) filled from ``values``, markup removed."""
    text = _PROFILE.sub("", template)

    def fill(m: re.Match) -> str:
        i = int(m.group(1)) - 1
        return _format_value(values[i], m.group(2)) if 0 <= i < len(values) else m.group(0)

    text = _PLACEHOLDER.sub(fill, text)
    text = _TAG.sub("", text)
    return text.replace("\\<", "<").replace("\\>", ">").strip()
