"""The rough edges a newcomer hit (issue 17), each pinned: what the user types, what comes back."""
from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.cli import main
from offboard.config import load_config
from offboard.logs import DEMO_FLIGHT_DIR, FlightLog

REPO = Path(__file__).resolve().parents[1]
X500 = REPO / "configs" / "x500.toml"
SEED = REPO / "configs" / "seed.toml"


def one_error_line(err: str, prog: str = "offboard") -> str:
    """The one line an error prints (no traceback)."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert lines and lines[-1].startswith(f"{prog}") and "error" in lines[-1], err
    return lines[-1]


# --- docs ----------------------------------------------------------------------------------------------

def test_readme_and_docs_link_only_to_files_in_the_clone():
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        text = doc.read_text(encoding="utf-8")
        assert "../shared" not in text and "/work/" not in text, doc
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
            if "://" in target:
                continue
            assert (doc.parent / target).exists(), f"{doc.name} links {target}, which is not in the clone"


# --- keygen --------------------------------------------------------------------------------------------

def test_keygen_makes_the_missing_folder(tmp_path, capsys):
    key = tmp_path / "home" / ".config" / "quad" / "link.key"
    assert main(["keygen", str(key)]) == 0
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert stat.S_IMODE(key.parent.stat().st_mode) == 0o700
    assert re.fullmatch(r"[0-9a-f]{64}\n", key.read_text())
    assert f"wrote signing key {key}" in capsys.readouterr().out


def test_keygen_names_the_key_not_a_temporary_file(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["keygen", str(tmp_path / "file" / "link.key")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "link.key" in line and ".tmp" not in line


# --- plot ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    """A folder laid out as `offboard demo` lays it out: STAMP/flight/controller.csv and friends."""
    import test_controller as sim
    from offboard.trajectory import load_trajectory
    ctrl = sim.make("x500.toml", "lqi", "thrust-torque")
    traj = load_trajectory("figure8", np.zeros(3), 2.0, period_s=6.0, ramp_s=1.0)
    res = sim.simulate(ctrl, traj, traj.duration_s, sim.hover_state(north=0.1))
    out = tmp_path_factory.mktemp("demo-out") / "20260101-120000"
    with FlightLog(out / DEMO_FLIGHT_DIR, controller=ctrl, meta={"trajectory": "figure8"}) as log:
        for k, (t, z, info) in enumerate(zip(res.t_s, res.z, res.infos)):
            phase = "takeoff" if t < 1.0 else "track" if t < traj.duration_s - 1.0 else "land"
            log.record_step(t, sim.measure(t, z), traj.sample(t), info, 0.002, 3e-5, 1e-5, False, phase)
    return out


def test_plot_takes_the_folder_the_demo_prints(demo_out, tmp_path, capsys):
    png = tmp_path / "fig8.png"
    assert main(["plot", str(demo_out), "--out", str(png), "--phase", "track"]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert capsys.readouterr().out.startswith("position error RMS")


def test_plot_help_shows_the_folders_run_and_demo_write(capsys):
    with pytest.raises(SystemExit):
        main(["plot", "--help"])
    out = capsys.readouterr().out
    assert "/logs" not in out and "demo-out/20260101-120000 --out" in out


# --- the report picture ------------------------------------------------------------------------------------

def test_every_flight_phase_has_its_own_shade():
    from offboard.flight import Phase
    from offboard.plots import phase_color
    colors = [phase_color(p.value) for p in Phase]
    assert len(set(colors)) == len(colors)


def test_the_torque_panel_is_drawn_as_its_running_mean():
    from offboard.plots import moving_mean
    t = np.arange(0, 2.0, 0.004)                           # 250 Hz
    rng = np.random.default_rng(1)
    slow = 0.01 * np.sin(2 * np.pi * 0.5 * t)
    y = slow + 0.02 * rng.standard_normal(t.size)         # a band of noise around a slow signal
    m = moving_mean(t, y, 0.2)
    n = 51                                                # 0.2 s at 250 Hz, centred
    ref = np.convolve(y, np.ones(n) / n, mode="same")
    assert np.allclose(m[n:-n], ref[n:-n], rtol=0, atol=1e-12)
    assert np.std(m - slow) < 0.25 * np.std(y - slow)     # the noise is averaged out, the signal kept


# --- tune ---------------------------------------------------------------------------------------------------

def test_seed_design_says_which_k_row_flies_roll(capsys):
    assert main(["tune", "--config", str(SEED), "--design", "poles"]) == 0
    out = capsys.readouterr().out
    roll = out.split("loop gains")[1].splitlines()
    i = next(k for k, line in enumerate(roll) if line.strip().startswith("roll"))
    assert "phi=0.00175  p=0.00049" in roll[i]
    assert "K flies phi=0.002702  p=0.000616, the lateral row" in roll[i + 1]
    mx = next(line for line in out.splitlines() if line.startswith("  Mx "))
    assert "0.002702" in mx and "0.000616" in mx


def test_lqi_marks_overshoot_its_zeta_does_not_explain(capsys):
    assert main(["tune", "--config", str(X500), "--design", "lqi"]) == 0
    out = capsys.readouterr().out
    lateral = next(line for line in out.splitlines() if line.strip().startswith("lateral"))
    assert "1.000" in lateral and "%*" in lateral
    assert "* more overshoot than the slowest mode's zeta gives" in out
    assert "zeta, wn, tau: the loop's slowest mode" in out


def test_dlqr_poles_are_labelled_z_plane(capsys):
    assert main(["tune", "--config", str(X500), "--design", "dlqr"]) == 0
    out = capsys.readouterr().out
    assert "poles (z-plane)" in out and "|z| < 1 is stable" in out
    assert main(["tune", "--config", str(X500), "--design", "dlqr", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["poles_plane"] == "z" and all(abs(complex(*p)) < 1 for p in doc["poles"])
    assert main(["tune", "--config", str(X500), "--design", "lqr", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["poles_plane"] == "s"


def test_tune_plot_into_a_missing_folder_is_one_line(capsys):
    assert main(["tune", "--config", str(X500), "--plot", "/no/such/dir/x.png"]) == 2
    assert "--plot: the folder /no/such/dir does not exist" in one_error_line(capsys.readouterr().err)


def test_tune_plot_says_what_it_draws(tmp_path, capsys):
    assert main(["tune", "--config", str(X500), "--design", "lqr", "--plot", str(tmp_path / "t.png")]) == 0
    assert "drawing the step responses and pole map" in capsys.readouterr().err


# --- stored gains ----------------------------------------------------------------------------------------

def test_the_gains_in_use_are_named_and_stale_ones_said_so(tmp_path):
    import shutil

    from offboard.cli.run import gains_in_use
    from offboard.gains_file import load_or_design
    path = tmp_path / "x500.toml"
    shutil.copy(X500, path)
    cfg = load_config(path)
    assert "designed now (lqi, from [controller])" in gains_in_use(cfg, load_or_design(cfg, "lqi"))
    assert main(["tune", "--config", str(path), "--design", "lqi", "--write"]) == 0
    cfg = load_config(path)
    assert "the stored [gains] table" in gains_in_use(cfg, load_or_design(cfg, "lqi"))
    assert "they are for design 'lqi', this flight needs 'rates'" in gains_in_use(cfg, load_or_design(cfg, "rates"))
    path.write_text(path.read_text().replace("\nmass = 2.0 ", "\nmass = 2.1 "))
    cfg = load_config(path)
    line = gains_in_use(cfg, load_or_design(cfg, "lqi"))
    assert "is NOT used: the [vehicle] table changed" in line and "rerun offboard tune --write" in line


# --- bad input -----------------------------------------------------------------------------------------------

def test_a_non_utf8_vehicle_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'[vehicle]\nname = "\xff\xfe"\n')
    assert main(["tune", "--config", str(bad)]) == 2
    assert "bad.toml: not UTF-8 text: byte 0xff on line 2" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("url, says", [
    ("foo:bar", "'foo:bar': not a MAVLink connection string"),
    ("udpin:1.2.3.4:notaport", "port 'notaport' is not a number in 1..65535"),
    ("udpout:127.0.0.1:99999", "port '99999' is not a number in 1..65535"),
    ("/dev/ttyNOPE", "serial device /dev/ttyNOPE does not exist"),
    ("serial:///dev/ttyNOPE:921600", "serial device /dev/ttyNOPE does not exist"),
    ("/dev/null,fast", "baud rate 'fast' is not a positive integer"),
])
def test_a_bad_connect_string_is_a_configuration_error(url, says, tmp_path, capsys):
    code = main(["run", "--config", str(X500), "--connect", url, "--log-dir", str(tmp_path / "log")])
    assert code == 2
    assert says in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "log").exists()       # refused before the log or the link opened


@pytest.mark.parametrize("url, says", [
    ("udpout:127.0.0.1:99999", "port '99999' is not a number in 1..65535"),
    ("foo:bar", "'foo:bar': not a MAVLink connection string"),
])
def test_sim_bridge_refuses_a_bad_endpoint_in_one_line(url, says):
    run = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(X500), "--mavlink", url],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    line = one_error_line(run.stderr, "sim-bridge")
    assert says in line and "invalid literal" not in line


@pytest.mark.parametrize("speed", ["-2", "0", "nan"])
def test_demo_refuses_a_speed_that_is_not_positive(speed, capsys):
    with pytest.raises(SystemExit) as e:
        main(["demo", "--speed", speed])
    assert e.value.code == 2
    assert "argument --speed: must be > 0" in capsys.readouterr().err


def test_demo_reports_a_simulator_that_exited_at_once(tmp_path, capsys):
    # A simulator that refuses its arguments (sysid 0): the demo says so instead of waiting for a heartbeat.
    sim = f"{sys.executable} -m sim_bridge --sysid 0"
    code = main(["demo", "--out", str(tmp_path / "out"), "--lockstep", "--sim-command", sim])
    assert code == 2
    err = capsys.readouterr().err
    assert "starting the simulator" in err
    line = one_error_line(err)
    assert "the simulator exited at once (status 2)" in line and "--sysid" in line
    assert not (tmp_path / "out" / DEMO_FLIGHT_DIR).exists()


# --- benchmarks ------------------------------------------------------------------------------------------

def test_bench_smoke_leaves_the_committed_results_alone(tmp_path):
    from bench.common import RESULTS_DIR, SMOKE_DIR, result_path
    assert result_path("x", None, smoke=True).parent == SMOKE_DIR
    assert result_path("x", None, smoke=False).parent == RESULTS_DIR
    # From a folder with a bench/results of its own: a smoke run must not write there.
    (tmp_path / "bench" / "results").mkdir(parents=True)
    run = subprocess.run([sys.executable, "-m", "bench.design_speed", "--smoke"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert run.returncode == 0, run.stderr
    assert list((tmp_path / "bench" / "results").iterdir()) == []
    assert f"wrote {SMOKE_DIR / 'design_speed.json'}" in run.stdout
    assert "bench: design_speed 1/" in run.stderr           # progress while it works


# --- signing ------------------------------------------------------------------------------------------------

def test_an_unsigned_controller_is_told_the_vehicle_signs(tmp_path):
    import secrets

    from test_flight_sim import free_udp_port, quick_config
    from test_trust_offboard_helpers import TrustSim, fly, write_key
    cfg = quick_config(tmp_path)
    key = write_key(tmp_path / "link.key", secrets.token_bytes(32))
    port = free_udp_port()
    sim = TrustSim(cfg, port, ["--signing-key", str(key)], log_path=tmp_path / "sim.log")
    try:
        result = fly(cfg, port, tmp_path / "log")
    finally:
        sim.stop()
    assert result.exit_code == 4
    assert "the vehicle signs its MAVLink and refuses unsigned commands" in result.detail
    assert "--signing-key FILE" in result.detail and "pre-arm" not in result.detail


# --- MAVSDK's own log -----------------------------------------------------------------------------------

def test_mavsdk_prints_no_send_failure_when_it_starts(tmp_path):
    from offboard.cli.demo import free_udp_port
    code = ("import sys\n"
            "from offboard.link import NoHeartbeatError\n"
            "from offboard.link.mavsdk_link import MavsdkLink\n"
            f"link = MavsdkLink('udpin:127.0.0.1:{free_udp_port()}')\n"
            "try:\n    link.connect(2.5)\nexcept NoHeartbeatError:\n    print('no vehicle, as meant', file=sys.stderr)\n"
            "link.close()\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "no vehicle, as meant" in run.stderr        # MAVSDK ran for the whole wait
    assert "Sending message failed" not in run.stderr


# --- serial links ----------------------------------------------------------------------------------------

def test_a_serial_device_with_its_baud_carries_mavlink_both_ways():
    """pymavlink's DEVICE,BAUD form through pyserial, on a pseudo-terminal standing in for the
    flight controller's UART: its HEARTBEAT reaches the link, the link's HEARTBEAT reaches it."""
    import threading

    from pymavlink.dialects.v20 import common as mavlink

    from offboard.link.pymavlink_link import PymavlinkLink
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)           # a UART passes bytes as they are: no echo, no line editing
    device = os.ttyname(slave)
    fc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()

    def flight_controller():
        while not stop.is_set():
            os.write(master, fc.heartbeat_encode(2, 12, 29, 0, 3).pack(fc))
            stop.wait(0.1)

    t = threading.Thread(target=flight_controller, daemon=True)
    t.start()
    link = PymavlinkLink(f"{device},921600")
    try:
        st = link.connect(10.0)
        assert (st.system_id, st.component_id) == (1, 1)
        heard = mavlink.MAVLink(None)
        heard.robust_parsing = True
        seen = []
        import select
        from waiting import until

        def companion_heartbeat():
            if select.select([master], [], [], 0.05)[0]:
                for m in heard.parse_buffer(os.read(master, 4096)) or ():
                    if m.get_type() == "HEARTBEAT":
                        seen.append(m)
            return seen
        assert until(companion_heartbeat, 10.0)
        m = seen[0]
        assert (m.get_srcComponent(), m.type, m.autopilot) == (191, 18, 8)   # an onboard controller
    finally:
        stop.set()
        link.close()
        t.join(2)
        os.close(master)
        os.close(slave)
