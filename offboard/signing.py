"""MAVLink 2 message signing: the key, and a verifier that counts what it refuses.

The key is 32 bytes, kept as 64 hex digits in a file of mode 0600 (``offboard keygen`` writes one)
or in the environment variable ``MAVLINK_SIGNING_KEY``. It is never logged or printed.

Verification follows the MAVLink signing rules (a SHA-256 signature over the frame, a 48-bit
timestamp in 10 us units since 2015-01-01 that must grow per (link id, system, component) stream,
a new stream at most a minute behind), with one change from pymavlink's own check: the stream's
timestamp only moves after the signature is found good, so a forged frame with a far-future
timestamp cannot lock the real sender out.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

KEY_ENV = "MAVLINK_SIGNING_KEY"
KEY_BYTES = 32
# 10 us units between the Unix epoch and MAVLink's signing epoch, 2015-01-01.
SIGNING_EPOCH_S = 1420070400
NEW_STREAM_WINDOW = 6000 * 1000     # one minute in 10 us units


class SigningKeyError(ValueError):
    """A key that cannot be used: missing, malformed, or readable by others."""


def parse_key(text: str, source: str) -> bytes:
    hexdigits = text.strip()
    try:
        key = bytes.fromhex(hexdigits)
    except ValueError:
        raise SigningKeyError(f"{source}: not a hex key (expected {2 * KEY_BYTES} hex digits)") from None
    if len(key) != KEY_BYTES:
        raise SigningKeyError(f"{source}: key must be {KEY_BYTES} bytes ({2 * KEY_BYTES} hex digits), "
                              f"got {len(key)} bytes")
    return key


def load_key(path: str | Path | None = None, env: str = KEY_ENV) -> bytes | None:
    """The signing key from ``path`` (must be mode 0600 or stricter) or from ``$env``; None if
    neither is given."""
    if path is not None:
        path = Path(path)
        try:
            st = path.stat()
        except FileNotFoundError:
            raise SigningKeyError(f"{path}: no such key file (make one with: offboard keygen {path})") from None
        if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SigningKeyError(f"{path}: key file is readable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                                  f"run: chmod 600 {path}")
        return parse_key(path.read_text(), str(path))
    value = os.environ.get(env)
    if value:
        return parse_key(value, f"${env}")
    return None


def write_new_key(path: str | Path, force: bool = False) -> None:
    """Write a fresh random key to ``path`` with mode 0600, created that way (no window where
    the key is readable), and atomically: a reader sees no key or the whole key. A missing
    folder is made (mode 0700, as for ~/.ssh): ``~/.config/quad/link.key`` on a fresh machine."""
    path = Path(path).expanduser()
    if path.exists() and not force:
        raise SigningKeyError(f"{path}: exists; pass --force to replace it (both ends need the new key)")
    if path.is_dir():
        raise SigningKeyError(f"{path}: is a folder; name the key file, e.g. {path / 'link.key'}")
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as e:
        raise SigningKeyError(f"{path}: cannot make its folder {path.parent}: {e.strerror}") from None
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:    # name the file asked for, not the temporary one beside it
        raise SigningKeyError(f"{path}: cannot write in {path.parent}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def key_fingerprint(key: bytes) -> str:
    """A short, non-reversible name for a key, safe to print so both ends can compare."""
    return hashlib.sha256(b"quad-offboard key id" + key).hexdigest()[:12]


def signing_timestamp_now() -> int:
    return int((max(time.time(), SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 100_000)


@dataclass
class SigningCounters:
    """Frames refused by kind, and frames accepted with a good signature."""

    good: int = 0
    unsigned: int = 0          # no signature where one is required
    bad_signature: int = 0     # wrong key or altered frame
    replayed: int = 0          # timestamp not newer than the stream's last (or too old a new stream)
    unsigned_allowed: int = 0  # unsigned frames let through by policy (e.g. a GCS's HEARTBEAT)

    @property
    def refused(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed

    def as_dict(self) -> dict[str, int]:
        return {"good": self.good, "unsigned": self.unsigned, "bad_signature": self.bad_signature,
                "replayed": self.replayed, "unsigned_allowed": self.unsigned_allowed}


_SIGN_UNPACK = struct.Struct("<IH")


def enable_signing(mav, key: bytes, link_id: int = 0,
                   allow_unsigned: Callable[[int], bool] | None = None) -> SigningCounters:
    """Sign everything ``mav`` (a pymavlink MAVLink object, ``conn.mav``) sends, and verify what
    it decodes. ``allow_unsigned(msg_id)`` decides which unsigned frames are still accepted
    (default: none). Refused frames make pymavlink's parser report BAD_DATA, which the callers
    count and drop. Returns the live counters."""
    counters = SigningCounters()
    signing = mav.signing
    signing.secret_key = key
    signing.sign_outgoing = True
    signing.link_id = link_id
    signing.timestamp = max(signing.timestamp, signing_timestamp_now())

    def allow(_mav, msg_id: int) -> bool:
        if allow_unsigned is not None and allow_unsigned(msg_id):
            counters.unsigned_allowed += 1
            return True
        counters.unsigned += 1
        return False

    def check_signature(self, msgbuf, src_system: int, src_component: int) -> bool:
        tlow, thigh = _SIGN_UNPACK.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        link = msgbuf[-13]
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            counters.bad_signature += 1
            return False
        stream = (link, src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if (last is not None and timestamp <= last) or \
                (last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp):
            counters.replayed += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        counters.good += 1
        return True

    signing.allow_unsigned_callback = _unsigned_only(allow, counters)
    mav.check_signature = types.MethodType(check_signature, mav)
    return counters


def _unsigned_only(allow, counters: SigningCounters):
    """pymavlink asks the unsigned-callback also after a signature check failed; such a frame was
    already counted as bad or replayed, and must not be let through as 'unsigned'."""
    state = {"bad": 0}

    def callback(mav, msg_id: int) -> bool:
        failed_now = counters.bad_signature + counters.replayed
        if failed_now != state["bad"]:
            state["bad"] = failed_now
            return False
        return allow(mav, msg_id)

    return callback
