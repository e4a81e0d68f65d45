"""`offboard demo`: the one-command loopback flight (sim-bridge started as a subprocess), and the
trajectory feedforward making a measurable difference on its figure-8."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from offboard.config import load_config
from offboard.flight import AIRBORNE, ExitReason
from offboard.logs import read_log
from test_flight_sim import REPO, Sim, check_logs, fly, free_udp_port, quick_config


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """The demo (a subprocess that starts its own simulator) and, side by side with it, the same
    figure-8 flown in this process without feedforward against a second simulator."""
    tmp = tmp_path_factory.mktemp("demo")
    cfg = quick_config(tmp)
    out = tmp / "out"
    demo = subprocess.Popen([sys.executable, "-m", "offboard", "demo", "--config", str(cfg), "--lockstep",
                             "--json", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)
    try:
        port = free_udp_port()
        sim = Sim(cfg, port, log_path=tmp / "sim.log")
        try:
            no_ff = fly(cfg, port, tmp / "no-ff", trajectory="figure8", feedforward=False)
        finally:
            sim.stop()
        stdout, stderr = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    return demo.returncode, stdout, stderr, out, no_ff


def test_demo_flies_figure8_and_reports(flights):
    code, stdout, stderr, out, _ = flights
    assert code == 0, stderr[-2000:]
    d = json.loads(stdout)
    print(f"\nmeasured demo: {d['summary']}")
    assert d["ok"] and d["reason"] == "COMPLETE" and d["trajectory"] == "figure8"
    assert [p["phase"] for p in d["phases"]][3:6] == ["takeoff", "track", "land"]
    assert d["track_rms_position_error_m"] < 0.05 and d["track_max_position_error_m"] < 0.10
    assert d["max_tilt_deg"] < 30.0
    assert d["timing"]["latency_ms_p50"] is not None
    # The steps timed are the logged steps in the air, and the deadline misses those whose compute
    # + send took longer than one loop period: counted here from the CSV's timing columns (not
    # from its deadline_miss flag).
    log = read_log(out / "flight")
    flying = np.isin(log.phase, [p.value for p in AIRBORNE])
    period_us = 1e6 / load_config(out.parent / "x500-quick.toml").controller.rate_hz
    late = int(np.sum((log.col("compute_us") + log.col("send_us") > period_us) & flying))
    assert d["timing"]["steps"] == int(flying.sum())
    assert d["timing"]["deadline_misses"] == late
    assert "position error RMS" in d["summary"] and "p99" in d["summary"]
    assert d["sim_last_status"] and not d["sim_last_status"]["crashed"]
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    check_logs(out / "flight")


def test_feedforward_makes_a_measurable_difference(flights):
    code, stdout, _, _, no_ff = flights
    assert code == 0
    with_ff = json.loads(stdout)["track_rms_position_error_m"]
    assert no_ff.reason is ExitReason.COMPLETE, no_ff.detail
    print(f"\nmeasured figure-8 RMS with feedforward {with_ff:.4f} m, without {no_ff.track_rms_m:.4f} m")
    assert no_ff.track_rms_m > 3.0 * with_ff


def test_demo_help_teaches(capsys):
    from offboard.cli import main
    with pytest.raises(SystemExit) as e:
        main(["demo", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--lockstep" in out and "report.png" in out
