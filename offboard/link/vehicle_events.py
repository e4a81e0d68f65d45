"""The vehicle's EVENT messages in words, with the event metadata the vehicle itself serves.

How the metadata is found (as QGroundControl does): MAV_CMD_REQUEST_MESSAGE for COMPONENT_METADATA
(397; COMPONENT_INFORMATION, 395, for older PX4) gives the general metadata's ``mftp://`` URI; that
file (JSON, .xz) lists the events metadata (``type`` 4) with its own ``mftp://`` URI; both are read
over MAVLink FTP (:mod:`offboard.link.ftp`). Only a vehicle whose AUTOPILOT_VERSION claims FTP is
asked. Events that come before the metadata are kept and put into words once it is there; without
metadata an event is shown by its id.
"""
from __future__ import annotations

import json
import lzma
import threading
from typing import Callable

from .dialect import PX4_MESSAGES
from .events import EventMetadata, EventText
from .ftp import FtpClient, FtpError

REQUEST_EVENT = PX4_MESSAGES[412]
MSG_ID_COMPONENT_INFORMATION = 395
MSG_ID_COMPONENT_METADATA = 397
COMP_METADATA_TYPE_EVENTS = 4
MAX_EARLY_EVENTS = 64
# Events from before we connected asked again (REQUEST_EVENT) once the metadata is there: the
# vehicle's last arming-check report among them (PX4 sends one only when a check changes).
RECENT_EVENTS = 40
# Event groups of PX4's arming-check and health reports: QGroundControl lists them in its
# arming-check view, not as messages; here they go to the event log and into a refusal's reason.
CHECK_GROUPS = frozenset({"arming_check", "health"})


def _text(v) -> str:
    return (v.rstrip(b"\0").decode("utf-8", "replace") if isinstance(v, (bytes, bytearray)) else str(v)).rstrip("\0")


def mftp_path(uri: str) -> str:
    """The FTP path of an ``mftp://[;comp=N]path`` URI."""
    if not uri.startswith("mftp://"):
        raise FtpError(f"not a MAVLink FTP URI: {uri!r}")
    path = uri[len("mftp://"):]
    if path.startswith("[") and "]" in path:
        path = path[path.index("]") + 1:]
    return path


class VehicleEvents:
    """Turns the vehicle's EVENT messages into :class:`EventText` for ``on_text``."""

    def __init__(self, transport, commander):
        self.tr, self.commander = transport, commander
        self.ftp = FtpClient(transport)
        self.metadata: EventMetadata | None = None
        self.source = ""
        self.on_text: Callable[[EventText], None] | None = None
        self._early: list = []
        self._lock = threading.Lock()
        self._seen: set[int] = set()       # sequences already told (PX4 may resend an event)
        self._checks: dict[str, str] = {}  # the latest report of each arming/health check, name -> text
        self._current_seq: int | None = None
        transport.event_handlers.append(self._on_event)

    def _on_event(self, msg) -> None:
        if msg.get_type() == "CURRENT_EVENT_SEQUENCE":
            self._current_seq = int(msg.sequence)
            return
        with self._lock:
            if msg.sequence in self._seen:
                return
            self._seen.add(msg.sequence)
            if self.metadata is None:
                if len(self._early) < MAX_EARLY_EVENTS:
                    self._early.append(msg)
                return
        self._tell(msg)

    def _tell(self, msg) -> None:
        md = self.metadata or EventMetadata({})
        text = md.describe(int(msg.id), int(msg.log_levels), msg.arguments)
        if text.name == "commander_arming_check_summary":
            self._checks.clear()               # a new round of checks follows
        if text.group in CHECK_GROUPS:
            self._checks[text.name] = f"{text.level}: {text.text}"
        elif text.level not in ("protocol", "debug", "disabled"):
            self.tr.set_last_text(text.text)
        if self.on_text is not None:
            self.on_text(text)

    def checks(self) -> list[str]:
        """The vehicle's latest arming and health check reports that are warnings or worse."""
        return [t for t in self._checks.values() if t.split(":")[0] in ("emergency", "alert", "critical", "error",
                                                                         "warning")]

    def load(self, timeout_s: float) -> str:
        """Fetch the events metadata from the vehicle; what was loaded, or why not (a line)."""
        try:
            uri = None
            for name, msg_id, field in (("COMPONENT_METADATA", MSG_ID_COMPONENT_METADATA, "uri"),
                                        ("COMPONENT_INFORMATION", MSG_ID_COMPONENT_INFORMATION, "general_metadata_uri")):
                m = self.commander.request_about(name, msg_id, timeout_s)
                if m is not None and _text(getattr(m, field)):
                    uri = _text(getattr(m, field))
                    break
            if uri is None:
                raise FtpError("the vehicle sent neither COMPONENT_METADATA nor COMPONENT_INFORMATION")
            general = json.loads(lzma.decompress(raw) if (raw := self.ftp.read_file(mftp_path(uri)))[:1] == b"\xfd"
                                 else raw)
            events_uri = next((t["uri"] for t in general.get("metadataTypes", [])
                               if t.get("type") == COMP_METADATA_TYPE_EVENTS), None)
            if events_uri is None:
                raise FtpError(f"{uri} lists no events metadata")
            md = EventMetadata.from_bytes(self.ftp.read_file(mftp_path(events_uri)))
        except (FtpError, ValueError, KeyError, lzma.LZMAError) as e:
            self._flush(None)
            return f"no event texts from the vehicle ({e}): its EVENTs are shown by id"
        self.source = events_uri
        self._flush(md)
        self._request_recent()
        return f"event texts from the vehicle over MAVLink FTP ({events_uri}, {len(md.events)} events)"

    def _request_recent(self) -> None:
        """Ask the vehicle to send again its last RECENT_EVENTS events (sequence numbers wrap at
        2^16); it sends those it still holds, the rest it answers with RESPONSE_EVENT_ERROR."""
        last = self._current_seq
        if last is None:
            return
        self.tr.send(REQUEST_EVENT(self.tr.target_system or 1, self.tr.target_component or 1,
                                   (last - RECENT_EVENTS) & 0xFFFF, last))

    def without_metadata(self, why: str) -> str:
        """No metadata will be fetched (``why``); EVENTs are shown by id."""
        self._flush(None)
        return f"no event texts: {why}; its EVENTs are shown by id"

    def _flush(self, md: EventMetadata | None) -> None:
        with self._lock:
            self.metadata = md or EventMetadata({})
            early, self._early = self._early, []
        for msg in early:
            self._tell(msg)
