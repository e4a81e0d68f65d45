"""Broken links and killed processes between offboard and sim-bridge (real UDP, real processes).

Scenarios, flown side by side by one module fixture (each has its own simulator, ports and log)
and checked by one test each:

* ``lossy``: the FaultRelay loses 20 % of the datagrams each way and adds up to 20 ms jitter
  (which reorders the 100 Hz streams); the figure-8 is flown to the end within a stated bound.
* ``cut``: a 3 s cut mid-flight; sim-bridge fails safe after its offboard-loss timeout, offboard
  stops and reports, and with ``--reconnect`` flies the whole sequence again once the link is back.
* ``killed``: ``offboard run --reconnect 1`` as a user runs it; sim-bridge is killed with SIGKILL
  mid-flight and restarted on the same port; offboard finds it again and flies; then SIGTERM of
  offboard during that flight: an orderly landing, exit 130, logs that parse (tlog, CSV).
* ``offboard_killed``: kill -9 of ``offboard run`` mid-flight: its tlog and CSV parse, losing
  at most about a second.

The simulators run in real time: the vehicle must act on its own while the link is down, and a
lockstep simulator stops with the setpoint stream. Bounds are measured figures with margin.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from fault_relay import FaultRelay, Faults
from offboard.flight import ExitReason
from offboard.logs import read_log
from scenarios import result_of, run_concurrently
from test_flight_sim import FAST_FAILSAFE, REPO, check_logs, free_udp_port, quick_config, wait_phase
from test_trust_offboard_helpers import TrustSim, events, result_json
from waiting import until

# What reading a log file that is still being written may raise: look again.
PARTIAL_FILE = (FileNotFoundError, ValueError, IndexError)

# The four scenarios run in the first test's setup; each of their waits is bounded for a busy
# machine, so the module's time limit is their sum, not pytest's default.
pytestmark = pytest.mark.timeout(600)

LOSS, JITTER_S = 0.20, 0.020
# Measured on this machine over repeated runs (see the report): rms about 0.03 m, max about 0.09 m
# on the lossy figure-8; the bounds leave a wide margin for a loaded CI runner.
LOSSY_RMS_BOUND_M, LOSSY_MAX_BOUND_M = 0.15, 0.40


def _wait_event(log_dir: Path, kind: str, timeout_s: float, after: int = 0) -> bool:
    """Until events.csv has more than ``after`` rows of ``kind``."""
    return bool(until(lambda: sum(1 for e in events(log_dir) if e[1] == kind) > after, timeout_s,
                      every_s=0.01, retry_on=PARTIAL_FILE))


def _status_after(sim, start: int, pred, timeout_s: float) -> dict | None:
    """The first status line from index ``start`` on that satisfies ``pred`` (None at the deadline)."""
    return until(lambda: next((d for d in sim.lines[start:] if pred(d)), None), timeout_s)


def _offboard(cfg: Path, port: int, log_dir: Path, *extra: str) -> subprocess.Popen:
    """``offboard run --json`` in a process of its own. Two real-time flights in this test's
    interpreter would share one GIL with each other and with the relays: on a busy machine one
    loop then waits for the other while its simulated vehicle flies on (a 90 deg tilt was seen)."""
    return subprocess.Popen([sys.executable, "-m", "offboard", "run", "--config", str(cfg),
                             "--connect", f"udpin:127.0.0.1:{port}", "--mode", "rates", "--sync", "state",
                             "--log-dir", str(log_dir), "--json", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def _finished(proc: subprocess.Popen, timeout_s: float) -> dict:
    """The flight's --json result once the process exits (its stderr on the way if it did not)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert out.strip(), err[-3000:]
    return {**json.loads(out), "stderr": err}


def _lossy(tmp: Path) -> dict:
    # A lost HEARTBEAT is 20 % likely: at 1 Hz, 6 s without one is 0.2^6 = 6e-5 likely per second.
    cfg = quick_config(tmp, heartbeat_timeout_s=6.0)
    client_port = free_udp_port()
    relay = FaultRelay(client_port, seed=6).start()
    relay.to_client = Faults(loss=LOSS, jitter_s=JITTER_S)
    relay.to_vehicle = Faults(loss=LOSS, jitter_s=JITTER_S)
    sim = TrustSim(cfg, relay.vehicle_port, [], lockstep=False, log_path=tmp / "sim.log")
    try:
        r = _finished(_offboard(cfg, client_port, tmp / "log", "--trajectory", "figure8"), 120.0)
        down = sim.wait_status(lambda d: d["landed"] and not d["armed"], 30.0)
        return {"r": r, "down": down, "relay": relay.stats, "log": tmp / "log"}
    finally:
        sim.stop()
        relay.close()


def _cut(tmp: Path) -> dict:
    cfg = quick_config(tmp, options={"hover": {"duration_s": 3.0}}, sim=FAST_FAILSAFE)
    client_port = free_udp_port()
    relay = FaultRelay(client_port, seed=3).start()
    sim = TrustSim(cfg, relay.vehicle_port, [], lockstep=False, log_path=tmp / "sim.log")
    log_dir = tmp / "log"
    try:
        proc = _offboard(cfg, client_port, log_dir, "--trajectory", "hover", "--reconnect", "1",
                         "--reconnect-wait-s", "30")
        tracking = wait_phase(log_dir, "track", 60.0)
        t_cut = time.monotonic()
        n_lines = len(sim.lines)
        relay.cut(3.0)
        noticed = _wait_event(log_dir, "failsafe", 30.0)
        t_noticed = time.monotonic() - t_cut
        sim_failsafe = _status_after(sim, n_lines, lambda d: d["failsafe"], 30.0)
        t_sim_failsafe = time.monotonic() - t_cut
        r = _finished(proc, 120.0)
        return {"r": r, "tracking": tracking, "noticed": noticed, "t_noticed_s": t_noticed,
                "sim_failsafe": sim_failsafe, "t_sim_failsafe_s": t_sim_failsafe, "code": proc.returncode,
                "down": sim.wait_status(lambda d: d["landed"] and not d["armed"], 30.0), "log": log_dir,
                "relay": relay.stats}
    finally:
        sim.stop()
        relay.close()


def _killed(tmp: Path) -> dict:
    cfg = quick_config(tmp, options={"hover": {"duration_s": 30.0}})
    port = free_udp_port()
    log_dir = tmp / "log"
    sims = [TrustSim(cfg, port, [], lockstep=False, log_path=tmp / "sim0.log")]
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "run", "--config", str(cfg),
                             "--connect", f"udpin:127.0.0.1:{port}", "--trajectory", "hover", "--mode", "rates",
                             "--sync", "state", "--reconnect", "1", "--reconnect-wait-s", "30",
                             "--log-dir", str(log_dir), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    out = {"log": log_dir}
    try:
        out["tracking"] = wait_phase(log_dir, "track", 90.0)
        sims[0].kill()                                   # SIGKILL
        t_kill = time.monotonic()
        out["noticed"] = _wait_event(log_dir, "failsafe", 30.0)
        out["t_noticed_s"] = time.monotonic() - t_kill
        # The logs as they are while offboard runs on: everything up to the kill parses.
        out["csv_rows_after_kill"] = len(read_log(log_dir))
        sims.append(TrustSim(cfg, port, [], lockstep=False, log_path=tmp / "sim1.log"))
        t_restart = time.monotonic()
        out["refound"] = _wait_track_again(log_dir, 90.0)
        out["t_refound_s"] = time.monotonic() - t_restart
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=90)
        out.update(code=proc.returncode, stdout=stdout, stderr=stderr)
        out["down"] = sims[1].wait_status(lambda d: d["landed"] and not d["armed"], 30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for s in sims:
            s.stop()
    return out


def _csv_has_phase(log_dir: Path, phase: str, timeout_s: float) -> bool:
    """Until the flushed controller.csv holds rows of ``phase``."""
    # A CSV being written may end mid-line: look again.
    return bool(until(lambda: phase in set(read_log(log_dir).phase), timeout_s, every_s=0.05,
                      retry_on=(Exception,)))


def _offboard_killed(tmp: Path) -> dict:
    """kill -9 of `offboard run` mid-flight: its tlog and CSV, as the kill left them, parse."""
    cfg = quick_config(tmp, options={"hover": {"duration_s": 30.0}})
    port = free_udp_port()
    log_dir = tmp / "log"
    sim = TrustSim(cfg, port, [], lockstep=False, log_path=tmp / "sim.log")
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "run", "--config", str(cfg),
                             "--connect", f"udpin:127.0.0.1:{port}", "--trajectory", "hover", "--mode", "rates",
                             "--sync", "state", "--log-dir", str(log_dir)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        tracking = wait_phase(log_dir, "track", 90.0) and _csv_has_phase(log_dir, "track", 30.0)
        proc.kill()
        t_kill = time.time()
        proc.wait(30)
        mlog = mavutil.mavlink_connection(str(log_dir / "flight.tlog"), dialect="common")
        n, last_t = 0, 0.0
        while (m := mlog.recv_match()) is not None:
            n += 1
            last_t = max(last_t, m._timestamp)
        mlog.close()
        data = read_log(log_dir)
        return {"tracking": tracking, "tlog_messages": n, "tlog_lost_s": t_kill - last_t, "csv_rows": len(data),
                "csv_phases": set(data.phase)}
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sim.stop()


def _wait_track_again(log_dir: Path, timeout_s: float) -> bool:
    """Until the second flight is on its trajectory (two 'track' phases in events.csv)."""
    return bool(until(lambda: sum(1 for e in events(log_dir) if e[1] == "phase" and e[2] == "track") >= 2,
                      timeout_s, retry_on=PARTIAL_FILE))


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory):
    return run_concurrently({"lossy": _lossy, "cut": _cut, "killed": _killed, "offboard_killed": _offboard_killed},
                            tmp_path_factory, join_s=400.0)


def test_twenty_percent_loss_and_jitter_still_fly_the_figure8(scenarios):
    d = result_of(scenarios, "lossy")
    r = d["r"]
    assert r["reason"] == "COMPLETE", (r["detail"], r["stderr"][-2000:])
    c = r["counters"]
    rms, worst = r["track_rms_position_error_m"], r["track_max_position_error_m"]
    print(f"\nmeasured lossy figure-8 (loss {LOSS:.0%} each way, jitter {JITTER_S * 1e3:.0f} ms): rms "
          f"{rms:.4f} m max {worst:.4f} m tilt {r['max_tilt_deg']:.1f} deg; relay {d['relay']}; "
          f"out_of_order {c['out_of_order']} skipped {r['timing']['skipped_no_fresh_state']}")
    assert rms < LOSSY_RMS_BOUND_M and worst < LOSSY_MAX_BOUND_M
    assert r["in_envelope"]
    rs = d["relay"]
    assert rs.to_client.dropped > 100 and rs.to_vehicle.dropped > 100     # the faults were real
    assert c["out_of_order"] > 0                                            # and reordered the streams
    assert d["down"]
    check_logs(d["log"])


def test_a_three_second_cut_fails_safe_then_offboard_reconnects_and_flies_again(scenarios):
    d = result_of(scenarios, "cut")
    assert d["tracking"] and d["noticed"], d
    print(f"\nmeasured cut: offboard noticed after {d['t_noticed_s']:.2f} s; sim-bridge's status showed its "
          f"failsafe {d['t_sim_failsafe_s']:.2f} s after the cut (COM_OF_LOSS_T "
          f"{FAST_FAILSAFE['params']['COM_OF_LOSS_T']} s; status lines come once a second)")
    assert d["sim_failsafe"], "sim-bridge never failed safe"
    r = d["r"]
    assert d["code"] == 0 and r["reason"] == "COMPLETE", (r["detail"], r["stderr"][-2000:])   # the second flight
    assert len(r["attempts"]) == 1 and r["attempts"][0]["reason"] == "STALE_STATE", r["attempts"]
    assert "track" in r["attempts"][0]["phases"]
    assert [p["phase"] for p in r["phases"]][-1] == "done"
    kinds = [e[1] for e in events(d["log"])]
    assert kinds.count("reconnect") == 2 and kinds.count("exit") == 2   # lost, waited, back; two flights
    assert d["down"]
    res = result_json(d["log"])
    assert res["reason"] == "COMPLETE" and res["attempts"][0]["reason"] == "STALE_STATE"


def test_kill_9_of_sim_bridge_is_noticed_and_a_restarted_one_is_found_then_sigterm_lands(scenarios):
    d = result_of(scenarios, "killed")
    assert d["tracking"] and d["noticed"], d
    print(f"\nmeasured kill -9: noticed after {d['t_noticed_s']:.2f} s (heartbeat_timeout_s 3, "
          f"state_max_age_s 0.5); restarted sim-bridge flying again after {d['t_refound_s']:.2f} s")
    assert d["csv_rows_after_kill"] > 50                 # the log written up to the kill parses
    assert d["refound"], d.get("stderr")
    assert d["code"] == ExitReason.INTERRUPTED.code, d["stderr"]
    result = json.loads(d["stdout"])
    assert result["reason"] == "INTERRUPTED"
    assert result["attempts"][0]["reason"] in ("STALE_STATE", "VEHICLE_LOST")
    assert [p["phase"] for p in result["phases"]][-4:] == ["land", "touchdown", "disarm", "done"]
    assert d["down"]
    data = check_logs(d["log"])                          # tlog (pymavlink) and CSV parse whole
    assert len(data) > d["csv_rows_after_kill"]
    mlog = mavutil.mavlink_connection(str(d["log"] / "flight.tlog"), dialect="common")
    boots = []
    while (m := mlog.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() == 1 and m.type != 18:
            boots.append(m)
    mlog.close()
    assert len(boots) >= 4                                 # heartbeats of both simulator processes


def test_kill_9_of_offboard_leaves_logs_that_parse(scenarios):
    from offboard.logs import FLUSH_INTERVAL_S
    d = result_of(scenarios, "offboard_killed")
    assert d["tracking"]
    print(f"\nmeasured kill -9 of offboard: tlog {d['tlog_messages']} messages, last one {d['tlog_lost_s']:.2f} s "
          f"before the kill (flushed every {FLUSH_INTERVAL_S} s); CSV {d['csv_rows']} rows")
    assert d["tlog_messages"] > 200 and d["csv_rows"] > 50 and "track" in d["csv_phases"]
    # The flusher runs every FLUSH_INTERVAL_S: what the kill lost is about that, "at most a second".
    assert d["tlog_lost_s"] < FLUSH_INTERVAL_S + 1.0
