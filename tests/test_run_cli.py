"""`offboard run` as a user runs it: a subprocess, real UDP, the real simulator."""
from __future__ import annotations

import json
import signal
import subprocess
import sys

from offboard.cli import main
from scenarios import signal_when
from test_flight_sim import REPO, Sim, check_logs, free_udp_port, quick_config, wait_phase

OFFBOARD = [sys.executable, "-m", "offboard"]


def hover_argv(cfg, port: int, log_dir, *extra: str) -> list[str]:
    """`offboard run` flying rates-mode hover against sim-bridge on ``port``, --json."""
    return OFFBOARD + ["run", "--config", str(cfg), "--connect", f"udpin:127.0.0.1:{port}", "--trajectory",
                       "hover", "--mode", "rates", "--sync", "state", "--log-dir", str(log_dir), "--json", *extra]


def test_sigint_lands_disarms_and_flushes_the_logs(tmp_path):
    cfg = quick_config(tmp_path, options={"hover": {"duration_s": 60.0}})
    port = free_udp_port()
    sim = Sim(cfg, port, log_path=tmp_path / "sim.log")
    log_dir = tmp_path / "log"
    try:
        proc = subprocess.Popen(hover_argv(cfg, port, log_dir), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, cwd=REPO)
        out, err = signal_when(proc, lambda: wait_phase(log_dir, "track", 90.0), signal.SIGINT, 90.0,
                               "in the track phase")
        assert proc.returncode == 130, err
        result = json.loads(out)
        assert result["reason"] == "INTERRUPTED"
        phases = [p["phase"] for p in result["phases"]]
        # The vehicle lands the last metre itself (AUTO.LAND) and may disarm before we ask.
        assert phases[-4:] == ["land", "touchdown", "disarm", "done"] or phases[-3:] == ["land", "touchdown", "done"]
        assert "track" in phases and "landing here" in err
        # Status lines come once a wall second from a process that may wait for a core meanwhile.
        assert sim.wait_status(lambda d: d["landed"] and not d["armed"], 30.0), sim.last
        check_logs(log_dir)
    finally:
        sim.stop()


def test_bad_flight_table_is_a_config_error(tmp_path, capsys):
    cfg = quick_config(tmp_path, max_tilt_deg=120.0)
    assert main(["run", "--config", str(cfg), "--connect", "udpin:127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "flight.max_tilt_deg" in err and "must be in [1.0, 89.0]" in err


def test_unknown_trajectory_is_a_config_error(tmp_path, capsys):
    cfg = quick_config(tmp_path)
    assert main(["run", "--config", str(cfg), "--trajectory", "spiral"]) == 2
    err = capsys.readouterr().err.strip()
    # The file the flight was set up from, the flag, the problem (the name is not a path).
    assert err == f"offboard: error: {cfg}: --trajectory: 'spiral' is not a trajectory: give one of " \
                  "hover, circle, figure8, a waypoint file ending in .toml or .csv, or waypoints:N,E,ALT;N,E,ALT...", err


def test_an_unknown_trajectory_in_the_file_names_the_file_and_its_key(tmp_path, capsys):
    # Issue 13: the trajectory name was taken for the path of the file at fault.
    cfg = quick_config(tmp_path, trajectory="spiral")
    assert main(["run", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"offboard: error: {cfg}: flight.trajectory: 'spiral' is not a trajectory"), err
    assert "\n" not in err


def test_no_vehicle_is_a_clear_message(tmp_path, capsys):
    cfg = quick_config(tmp_path, connect_timeout_s=0.5)
    port = free_udp_port()
    code = main(["run", "--config", str(cfg), "--connect", f"udpin:127.0.0.1:{port}", "--log-dir",
                 str(tmp_path / "log"), "--json"])
    assert code == 3
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["reason"] == "NO_HEARTBEAT" and "udpin:0.0.0.0:14540" in out["detail"]
    assert "no HEARTBEAT" in cap.err


def test_busy_polling_flies_the_same_sequence(tmp_path):
    """--busy-poll-us: the loop polls the socket from 0.5 ms before each 100 Hz state is due
    instead of sleeping in select; the flight is the same. The simulator runs in lockstep: a
    poller on a loaded 2-core test machine can starve a real-time simulator of CPU, which then
    falls behind and flies late setpoints (docs/flight.md says so)."""
    cfg = quick_config(tmp_path)
    port = free_udp_port()
    sim = Sim(cfg, port, log_path=tmp_path / "sim.log")
    log_dir = tmp_path / "log"
    try:
        run = subprocess.run(hover_argv(cfg, port, log_dir, "--busy-poll-us", "500"),
                             capture_output=True, text=True, cwd=REPO, timeout=90)
        assert run.returncode == 0, run.stderr
        result = json.loads(run.stdout)
        assert result["reason"] == "COMPLETE" and result["track_rms_position_error_m"] < 0.05
        assert result["timing"]["steps"] > 100
        assert json.loads((log_dir / "flight.json").read_text())["busy_poll_us"] == 500.0
        check_logs(log_dir)
    finally:
        sim.stop()


def test_busy_polling_options_are_checked(tmp_path, capsys):
    cfg = quick_config(tmp_path)
    assert main(["run", "--config", str(cfg), "--busy-poll-us", "-5"]) == 2
    assert "--busy-poll-us: must be in [0, 1e6]" in capsys.readouterr().err
    assert main(["run", "--config", str(cfg), "--busy-poll-us", "500", "--link", "mavsdk"]) == 2
    err = capsys.readouterr().err
    assert "flight.busy_poll_us" in err and "--link pymavlink" in err
    bad = quick_config(tmp_path, busy_poll_us=-1.0)
    assert main(["run", "--config", str(bad)]) == 2
    assert "flight.busy_poll_us" in capsys.readouterr().err
