"""`offboard plot`: the report PNG and the summary of a flight log (from a simulated flight)."""
from __future__ import annotations

import json
import numpy as np
import pytest

from offboard.cli import main
from offboard.logs import FlightLog, read_log, summarize
from offboard.plots import plot_flight
from offboard.trajectory import load_trajectory

import test_controller as sim      # the closed-loop simulation (conftest puts tests/ on sys.path)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module", params=[("lqr", "thrust-torque"), ("rates", "rates"), ("attitude", "attitude")],
                ids=lambda p: p[1])
def flight_log(request, tmp_path_factory):
    kind, mode = request.param
    ctrl = sim.make("sih_quadx.toml", kind, mode)
    traj = load_trajectory("figure8", np.zeros(3), 2.0, period_s=6.0, ramp_s=1.0)
    res = sim.simulate(ctrl, traj, traj.duration_s + 1.0, sim.hover_state(north=0.2))
    d = tmp_path_factory.mktemp(f"log-{mode}")
    with FlightLog(d, controller=ctrl, meta={"trajectory": "figure8"}) as log:
        for k, (t, z, info) in enumerate(zip(res.t_s, res.z, res.infos)):
            log.record_step(t, sim.measure(t, z), traj.sample(t), info, 0.002 + 0.001 * (k % 3), 3e-5 + 1e-6 * (k % 7),
                            1e-5, k % 500 == 0, "track" if t < traj.duration_s else "land")
    return d, res


def test_plot_writes_a_png_and_prints_the_summary(flight_log, tmp_path, capsys):
    d, res = flight_log
    out = tmp_path / "report.png"
    assert main(["plot", str(d), "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 50_000
    assert line.startswith("position error RMS") and str(out) in line
    assert "\n" not in line


def test_plot_json_matches_the_log(flight_log, tmp_path, capsys):
    d, res = flight_log
    out = tmp_path / "r.png"
    assert main(["plot", str(d), "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps"] == len(res.t_s)                    # every row is airborne (track, land)
    assert s["phases"] == ["track", "land"] and s["track_phases"] == ["track"]
    data = read_log(d)
    sel = data.phase == "track"                          # the position error covers the track phase only
    err = np.sqrt(sum((data.col(f"{a}_m")[sel] - data.col(f"ref_{a}_m")[sel]) ** 2 for a in "xyz"))
    assert s["rms_position_error_m"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-9)
    assert s["max_position_error_m"] == pytest.approx(float(err.max()), rel=1e-9)
    tilt = np.degrees(np.arccos(np.cos(res.z[:, 3]) * np.cos(res.z[:, 4]))).max()
    assert s["max_tilt_deg"] == pytest.approx(tilt, rel=1e-4)
    assert s["deadline_misses"] == int(np.ceil(len(res.t_s) / 500))
    assert 30.0 <= s["compute_p50_us"] <= 36.0
    assert s["age_p99_ms"] == pytest.approx(4.0, rel=1e-3)
    assert s["report"] == str(out) and out.exists()


def test_phase_filter(flight_log, capsys):
    d, res = flight_log
    assert main(["plot", str(d), "--no-png", "--json", "--phase", "land"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["phases"] == ["land"] and s["steps"] < len(res.t_s) and s["report"] is None
    assert summarize(read_log(d), ["land"]).steps == s["steps"]
    assert main(["plot", str(d), "--no-png", "--phase", "nope"]) == 2


def test_plot_flight_is_what_demo_calls(flight_log, tmp_path):
    d, _ = flight_log
    summary = plot_flight(d, tmp_path / "sub" / "x.png")
    assert (tmp_path / "sub" / "x.png").read_bytes()[:8] == PNG_MAGIC
    assert summary.steps > 0


def test_not_a_log_directory(tmp_path, capsys):
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "no controller log" in capsys.readouterr().err
    (tmp_path / "controller.csv").write_text("a,b\n1,2\n")
    assert main(["plot", str(tmp_path)]) == 2
    assert "missing columns" in capsys.readouterr().err


def test_help_teaches(capsys):
    with pytest.raises(SystemExit):
        main(["plot", "--help"])
    text = capsys.readouterr().out
    assert "LOG_DIR" in text and "--json" in text and "examples" in text
