"""sim-bridge trust over real UDP: a signed link obeys only signed senders, a non-signing GCS sees
but cannot command, replays and wrong keys are refused and counted, the key is never printed;
without signing only the configured peer, and only the owner of the offboard stream, steers.
"""
from __future__ import annotations

import json
import time

from sim_bridge.client import M, MavClient
from test_sim_link import saw_text, start_sim, stream, stream_until, wait_arm  # noqa: F401 - start_sim: fixture

from offboard.signing import enable_signing, key_fingerprint, load_key, write_new_key

ACK_WAIT_S = 3.0


def drain(c: MavClient) -> None:
    """Drop what queued up while this client was not read: a backlog of streams would otherwise
    crowd the answer we wait for out of the socket buffer."""
    c.sock.setblocking(False)
    try:
        while True:
            c.sock.recv(65535)
    except BlockingIOError:
        pass
    finally:
        c.sock.settimeout(0.01)


def param_value(c: MavClient, name: str) -> float | None:
    c.mav.param_request_read_send(c.target_system, 1, name.encode(), -1)
    m = c.wait("PARAM_VALUE", lambda m: m.param_id == name, 3.0)
    return None if m is None else m.param_value


def test_signed_link_obeys_only_signed_senders(start_sim, tmp_path):
    keyfile = tmp_path / "link.key"
    write_new_key(keyfile)
    key = load_key(keyfile)
    owner = MavClient(sysid=245, compid=190)
    owner_counters = enable_signing(owner.mav, key)
    gcs = MavClient(sysid=255, compid=190)                     # does not sign
    rogue = MavClient(sysid=250, compid=190)
    forger = M.MAVLink(rogue, srcSystem=250, srcComponent=190)
    enable_signing(forger, bytes(32))                          # signs what rogue sends with the wrong key
    log = tmp_path / "log"
    sim = start_sim("[sim]\nestimator_settle = 0.3\n[sim.params]\nCOM_DISARM_PRFLT = 60.0\n", client=owner,
                    args=["--speed", "2", "--signing-key", str(keyfile), "--log", str(log)],
                    extra_urls=[f"udpout:127.0.0.1:{gcs.port}", f"udpout:127.0.0.1:{rogue.port}"])
    try:
        # The owner's link verifies: what the vehicle sends is signed with the key.
        assert owner.wait("SYS_STATUS") is not None and owner_counters.good > 0
        # A non-signing GCS sees the vehicle and gets answers to requests ...
        drain(gcs)
        assert gcs.wait_heartbeat() is not None and gcs.wait("LOCAL_POSITION_NED") is not None
        assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
        assert param_value(gcs, "COM_OF_LOSS_T") == 1.0
        # ... but cannot command it: commands DENIED, parameter writes and setpoints dropped.
        assert gcs.arm() == M.MAV_RESULT_DENIED
        assert gcs.set_mode(6) == M.MAV_RESULT_DENIED
        gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 9.0, M.MAV_PARAM_TYPE_REAL32)
        for _ in range(5):
            gcs.rates_setpoint(0.8)
        # The wrong key gets nothing at all, not even a DENIED.
        drain(rogue)
        assert rogue.wait_heartbeat() is not None
        forger.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert rogue.wait("COMMAND_ACK", timeout_s=1.0) is None
        forger.param_set_send(1, 1, b"COM_OF_LOSS_T", 9.0, M.MAV_PARAM_TYPE_REAL32)
        # The signed owner is obeyed.
        drain(owner)
        owner.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1.5, M.MAV_PARAM_TYPE_REAL32)
        assert owner.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", 3.0).param_value == 1.5
        drain(gcs)
        assert param_value(gcs, "COM_OF_LOSS_T") == 1.5
        assert wait_arm(owner) == 0
        # A captured signed frame sent again is a replay: dropped, the vehicle stays armed.
        disarm = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        frame = bytes(disarm.pack(owner.mav))
        request = bytes(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0,
                                                       0).pack(owner.mav))
        owner.send_raw(request)
        assert owner.wait("AUTOPILOT_VERSION", timeout_s=3.0) is not None
        for _ in range(3):
            owner.send_raw(request)                            # replays of an old (request) frame
        owner.send_raw(frame)                                  # a never-seen disarm, but older: replay
        st = sim.wait_status(lambda s: s["refused"]["replayed"] >= 4 and s["refused"]["unsigned"] >= 8
                             and s["refused"]["bad_signature"] >= 2)
        assert st is not None, sim.status[-1:]
        assert st["armed"]
        print("\nsigned-link refused:", json.dumps(st["refused"]))
        assert saw_text(owner, "Refused", 3.0)
        assert owner.disarm(force=True) == 0
    finally:
        rc = sim.stop()
        gcs.close()
        rogue.close()
    assert rc == 0
    err = sim.proc.stderr.read()
    assert key_fingerprint(key) in err
    written = err + (log / "events.jsonl").read_text() + (log / "state.csv").read_text()
    assert key.hex() not in written.lower() and key.hex()[:16] not in written.lower()


def test_peer_sysid_only_that_peer_commands(start_sim):
    other = MavClient(sysid=246, compid=190)
    sim = start_sim("[sim]\nestimator_settle = 0.3\n", args=["--speed", "2", "--peer-sysid", "245"],
                    extra_urls=[f"udpout:127.0.0.1:{other.port}"])
    c = sim.client
    try:
        drain(other)
        assert other.wait_heartbeat() is not None
        assert other.arm() == M.MAV_RESULT_DENIED
        assert other.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
        other.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 9.0, M.MAV_PARAM_TYPE_REAL32)
        drain(other)
        assert other.set_mode(6) == M.MAV_RESULT_DENIED
        drain(c)
        assert c.set_mode(6) == 0
        assert param_value(c, "COM_OF_LOSS_T") == 1.0
        st = sim.wait_status(lambda s: s["refused"]["wrong_peer"] >= 3 and s["mode"] == "OFFBOARD")
        assert st is not None, sim.status[-1:]
        print("\npeer-sysid refused:", json.dumps(st["refused"]))
    finally:
        other.close()


def test_offboard_stream_belongs_to_its_first_sender(start_sim):
    """Two senders, no --peer-sysid: the one whose setpoints started the stream flies; the
    other's (thrust 0, which would drop the vehicle) are ignored and counted."""
    intruder = MavClient(sysid=245, compid=191)                # same system, other component
    sim = start_sim("[sim]\nestimator_settle = 0.3\n[sim.params]\nMPC_LAND_SPEED = 2.0\n", args=["--speed", "2"],
                    extra_urls=[f"udpout:127.0.0.1:{intruder.port}"])
    c = sim.client
    try:
        assert intruder.wait_heartbeat() is not None
        hold = lambda: c.position_setpoint(0.0, 0.0, -3.0)  # noqa: E731
        stream(c, hold, 0.3)
        assert c.set_mode(6) == 0 and c.arm() == 0

        def hold_under_attack():
            hold()
            intruder.rates_setpoint(0.0)
            intruder.read_once()

        up = stream_until(c, hold_under_attack, "LOCAL_POSITION_NED", lambda m: m.z < -2.5, 10.0)
        assert up is not None
        # A status line of the vehicle after it was up there (its simulated time, not the order
        # in which lines arrive), with the intruder refused meanwhile: the intruder's setpoints
        # also went out during the climb, so an earlier line would show the climb, not the hold
        # (seen at -1.14 m on a busy machine).
        up_s = up.time_boot_ms / 1000.0
        st, end = None, time.monotonic() + 15.0
        while st is None and time.monotonic() < end:
            stream(c, hold_under_attack, 0.05)
            st = next((s for s in sim.status if s["t_sim_s"] >= up_s and s["refused"]["wrong_peer"] >= 20), None)
        assert st is not None and st["mode"] == "OFFBOARD" and st["armed"]
        assert st["position_ned_m"][2] < -2.0
        print("\noffboard-owner refused:", json.dumps(st["refused"]))
        # The owner stops: the failsafe frees the stream; the intruder's commands were never
        # refused (a GCS must be able to take over), so it can land the vehicle.
        assert saw_text(c, "offboard signal lost", 5.0)
        drain(intruder)
        assert intruder.command(M.MAV_CMD_NAV_LAND) == 0
        hb = c.wait("HEARTBEAT", lambda m: not m.base_mode & 128, 20.0)
        assert hb is not None
    finally:
        intruder.close()


def test_signing_flags_and_key_errors(tmp_path):
    import subprocess
    import sys

    from test_sim_link import ROOT, X500

    cfg = tmp_path / "v.toml"
    cfg.write_text(X500)
    loose = tmp_path / "loose.key"
    loose.write_text("00" * 32)
    loose.chmod(0o644)
    base = [sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--mavlink", "udpout:127.0.0.1:9"]
    env = {k: v for k, v in __import__("os").environ.items() if k != "MAVLINK_SIGNING_KEY"}
    out = subprocess.run(base + ["--signing-key", str(loose)], cwd=ROOT, capture_output=True, text=True,
                         timeout=30, env=env)
    assert out.returncode == 2 and "chmod 600" in out.stderr and "00" * 32 not in out.stderr
    out = subprocess.run(base + ["--signing"], cwd=ROOT, capture_output=True, text=True, timeout=30, env=env)
    assert out.returncode == 2 and "MAVLINK_SIGNING_KEY" in out.stderr
    out = subprocess.run(base + ["--signing", "--duration", "0.5"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30, env={**env, "MAVLINK_SIGNING_KEY": "ab" * 32})
    assert out.returncode == 0, out.stderr
    assert key_fingerprint(bytes.fromhex("ab" * 32)) in out.stderr and "ab" * 32 not in out.stderr + out.stdout
