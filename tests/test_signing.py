"""MAVLink 2 signing: keys, and the verifier's refusals by kind."""
import os
import stat

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from offboard.signing import (SigningKeyError, enable_signing, key_fingerprint, load_key, parse_key,
                              write_new_key)

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def endpoint(key=None, sysid=1, allow=None):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.robust_parsing = True
    counters = enable_signing(mav, key, allow_unsigned=allow) if key else None
    return mav, counters


def frame(mav, msg=None):
    msg = msg or mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3)
    return bytes(msg.pack(mav))


def decode(mav, data):
    return [m.get_type() for m in mav.parse_buffer(data) or []]


def test_good_signature_accepted_and_replay_refused():
    tx, _ = endpoint(KEY)
    rx, c = endpoint(KEY, sysid=2)
    data = frame(tx)
    assert decode(rx, data) == ["HEARTBEAT"]
    assert decode(rx, data) == ["BAD_DATA"]            # the same frame again: a replay
    assert (c.good, c.replayed) == (1, 1)


def test_wrong_key_and_unsigned_refused():
    tx_bad, _ = endpoint(OTHER)
    tx_plain, _ = endpoint(None)
    rx, c = endpoint(KEY, sysid=2)
    assert decode(rx, frame(tx_bad)) == ["BAD_DATA"]
    assert decode(rx, frame(tx_plain)) == ["BAD_DATA"]
    assert (c.bad_signature, c.unsigned, c.good) == (1, 1, 0)


def test_policy_may_let_some_unsigned_messages_through():
    tx, _ = endpoint(None)
    rx, c = endpoint(KEY, sysid=2, allow=lambda msg_id: msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT)
    assert decode(rx, frame(tx)) == ["HEARTBEAT"]
    cmd = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert decode(rx, frame(tx, cmd)) == ["BAD_DATA"]
    assert (c.unsigned_allowed, c.unsigned) == (1, 1)


def test_a_forged_future_timestamp_does_not_lock_out_the_real_sender():
    tx, _ = endpoint(KEY)
    forger, _ = endpoint(OTHER)
    forger.signing.timestamp = tx.signing.timestamp + 10**9
    forger.signing.link_id = tx.signing.link_id
    rx, c = endpoint(KEY, sysid=2)
    assert decode(rx, frame(forger)) == ["BAD_DATA"]
    assert decode(rx, frame(tx)) == ["HEARTBEAT"]
    assert (c.bad_signature, c.good) == (1, 1)


def test_keygen_writes_a_private_key(tmp_path):
    path = tmp_path / "signing.key"
    write_new_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_key(path)
    assert len(key) == 32 and key.hex() not in key_fingerprint(key)
    with pytest.raises(SigningKeyError, match="exists"):
        write_new_key(path)
    write_new_key(path, force=True)
    assert load_key(path) != key


def test_key_readable_by_others_is_refused(tmp_path):
    path = tmp_path / "k"
    path.write_text(KEY.hex())
    os.chmod(path, 0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_key(path)


def test_key_from_environment_and_bad_keys(monkeypatch):
    monkeypatch.setenv("MAVLINK_SIGNING_KEY", KEY.hex())
    assert load_key() == KEY
    monkeypatch.delenv("MAVLINK_SIGNING_KEY")
    assert load_key() is None
    with pytest.raises(SigningKeyError, match="32 bytes"):
        parse_key("abcd", "x")
    with pytest.raises(SigningKeyError, match="not a hex key"):
        parse_key("zz" * 32, "x")
