"""A small MAVLink FTP client (FILE_TRANSFER_PROTOCOL, 110) over a :class:`Transport`: read one file.

Enough of the protocol for the vehicle's component metadata: OpenFileRO, ReadFile until EOF,
TerminateSession. Each request waits for the reply whose ``req_opcode`` and sequence answer it,
resent on silence (UDP loses datagrams). The payload layout (MAVLink's FTP spec): seq uint16,
session uint8, opcode uint8, size uint8, req_opcode uint8, burst_complete uint8, padding uint8,
offset uint32, data[239].
"""
from __future__ import annotations

import struct
import threading
import time

from .dialect import mavlink

OP_TERMINATE, OP_RESET, OP_OPEN_RO, OP_READ = 1, 2, 4, 5
OP_ACK, OP_NAK = 128, 129
ERR_EOF = 6
ERRORS = {1: "fail", 2: "fail (errno)", 3: "invalid data size", 4: "invalid session", 5: "no sessions available",
          6: "end of file", 7: "unknown command", 8: "file exists", 9: "file protected", 10: "file not found"}
DATA_MAX = 239
HEADER = struct.Struct("<HBBBBBBI")
REPLY_TIMEOUT_S = 0.5
TRIES = 4


class FtpError(RuntimeError):
    pass


def pack_payload(seq: int, session: int, opcode: int, offset: int = 0, data: bytes = b"", req_opcode: int = 0,
                 size: int | None = None) -> list[int]:
    """The 251 payload bytes; ``size`` defaults to len(data) (a read asks for ``size`` bytes)."""
    body = HEADER.pack(seq & 0xFFFF, session, opcode, len(data) if size is None else size, req_opcode, 0, 0,
                       offset) + data
    return list(body.ljust(251, b"\0"))


def unpack_payload(payload) -> tuple[int, int, int, int, int, int, bytes]:
    """(seq, session, opcode, size, req_opcode, offset, data) of a FILE_TRANSFER_PROTOCOL payload."""
    raw = bytes(payload)
    seq, session, opcode, size, req_opcode, _burst, _pad, offset = HEADER.unpack_from(raw)
    return seq, session, opcode, size, req_opcode, offset, raw[HEADER.size:HEADER.size + size]


class FtpClient:
    """Reads files from the vehicle the transport talks to (its target system, component 1)."""

    def __init__(self, transport):
        self.tr = transport
        self._seq = 0
        self._replies: list = []
        self._cond = threading.Condition()
        transport.handlers.append(self._on_message)

    def _on_message(self, msg) -> None:
        if msg.get_type() == "FILE_TRANSFER_PROTOCOL" and self.tr.from_vehicle(msg):
            with self._cond:
                self._replies.append(unpack_payload(msg.payload))
                self._cond.notify_all()

    def _request(self, opcode: int, session: int = 0, offset: int = 0, data: bytes = b"", size: int | None = None):
        for _ in range(TRIES):
            self._seq = (self._seq + 1) & 0xFFFF
            seq = self._seq
            with self._cond:
                self._replies.clear()
            self.tr.send(mavlink.MAVLink_file_transfer_protocol_message(
                0, self.tr.target_system or 1, self.tr.target_component or 1,
                pack_payload(seq, session, opcode, offset, data, size=size)))
            deadline = time.monotonic() + REPLY_TIMEOUT_S
            with self._cond:
                while (left := deadline - time.monotonic()) > 0:
                    for r in self._replies:
                        if r[4] == opcode and r[0] == (seq + 1) & 0xFFFF:
                            return r
                    self._cond.wait(left)
        raise FtpError(f"no FTP reply to opcode {opcode} after {TRIES} tries")

    def read_file(self, path: str, max_bytes: int = 4 << 20) -> bytes:
        """The whole file at ``path`` on the vehicle; FtpError saying why not."""
        r = self._request(OP_OPEN_RO, data=path.encode())
        if r[2] == OP_NAK:
            raise FtpError(f"open {path!r}: {ERRORS.get(r[6][0] if r[6] else 0, 'refused')}")
        session = r[1]
        size = struct.unpack_from("<I", r[6].ljust(4, b"\0"))[0]
        out = bytearray()
        try:
            while len(out) < min(size, max_bytes):
                r = self._request(OP_READ, session, len(out), b"", size=DATA_MAX)
                if r[2] == OP_NAK:
                    if r[6] and r[6][0] == ERR_EOF:
                        break
                    raise FtpError(f"read {path!r} at {len(out)}: {ERRORS.get(r[6][0] if r[6] else 0, 'refused')}")
                if r[5] != len(out) or not r[6]:
                    continue                       # a late reply to an earlier resend
                out += r[6]
        finally:
            try:
                self._request(OP_TERMINATE, session)
            except FtpError:
                pass
        return bytes(out)
