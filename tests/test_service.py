"""`offboard service install`: the systemd unit, and its ExecStart stopped by SIGTERM as systemd
stops it (the flight lands and disarms, as after Ctrl-C)."""
from __future__ import annotations

import json
import shlex
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from offboard.cli import main
from offboard.service import NO_RESTART_EXIT_CODES
from test_flight_sim import Sim, free_udp_port, quick_config
from scenarios import signal_when


def unit_lines(text: str) -> dict[str, str]:
    return dict(line.split("=", 1) for line in text.splitlines() if "=" in line and not line.startswith("#"))


def install(tmp_path: Path, cfg: Path, connect: str, *run_flags: str) -> Path:
    assert main(["service", "install", "--config", str(cfg), "--connect", connect, "--log-root",
                 str(tmp_path / "logs"), "--unit-dir", str(tmp_path / "units"), "--", *run_flags]) == 0
    return tmp_path / "units" / "quad-offboard.service"


def test_the_unit_restarts_only_after_link_failures(tmp_path, capsys):
    cfg = quick_config(tmp_path)
    unit = install(tmp_path, cfg, "udpin:0.0.0.0:14540", "--mode", "rates")
    assert "systemctl enable --now quad-offboard" in capsys.readouterr().out
    u = unit_lines(unit.read_text())
    assert u["Restart"] == "on-failure" and u["KillSignal"] == "SIGTERM"
    assert set(u["RestartPreventExitStatus"].split()) == {str(c) for c in NO_RESTART_EXIT_CODES}
    for code in ("3", "5", "6"):        # no vehicle yet, stale state, vehicle lost: fly again
        assert code not in u["RestartPreventExitStatus"].split()
    argv = shlex.split(u["ExecStart"])
    assert argv[1:] == ["run", "--config", str(cfg.resolve()), "--connect", "udpin:0.0.0.0:14540",
                        "--log-root", str((tmp_path / "logs").resolve()), "--mode", "rates"]
    assert (tmp_path / "logs").is_dir() and oct(unit.stat().st_mode & 0o777) == "0o644"
    if shutil.which("systemd-analyze"):
        check = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        assert check.returncode == 0, check.stderr


def test_service_install_refuses_a_bad_connection_or_its_own_flags(tmp_path, capsys):
    cfg = quick_config(tmp_path)
    assert main(["service", "install", "--config", str(cfg), "--connect", "/dev/ttyNOPE", "--print"]) == 2
    assert "serial device /dev/ttyNOPE does not exist" in capsys.readouterr().err
    assert main(["service", "install", "--config", str(cfg), "--connect", "udpin:0.0.0.0:14540", "--print",
                 "--", "--log-dir", "x"]) == 2


def test_sigterm_to_the_service_command_lands_and_disarms(tmp_path):
    cfg = quick_config(tmp_path, options={"hover": {"duration_s": 60.0}})
    port = free_udp_port()
    unit = install(tmp_path, cfg, f"udpin:127.0.0.1:{port}", "--trajectory", "hover", "--mode", "rates",
                   "--sync", "state", "--json")
    argv = shlex.split(unit_lines(unit.read_text())["ExecStart"])
    sim = Sim(cfg, port, log_path=tmp_path / "sim.log")
    try:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=tmp_path / "logs")
        def tracking():
            logs = list((tmp_path / "logs").glob("flight-*/events.csv"))
            return bool(logs) and ",track," in logs[0].read_text()
        # SIGTERM is what systemctl stop sends
        out, err = signal_when(proc, tracking, signal.SIGTERM, 60.0, "in the track phase")
        assert proc.returncode == 130, err
        result = json.loads(out)
        phases = [p["phase"] for p in result["phases"]]
        # The vehicle lands the last metre itself (AUTO.LAND) and may disarm before we ask.
        assert phases[-4:] == ["land", "touchdown", "disarm", "done"] or phases[-3:] == ["land", "touchdown", "done"]
        assert "landed and disarmed after the interrupt" in result["detail"]
        assert sim.wait_status(lambda d: d["landed"] and not d["armed"], 30.0), sim.last
        flights = list((tmp_path / "logs").glob("flight-*"))
        assert len(flights) == 1 and (flights[0] / "result.json").exists()
    finally:
        sim.stop()


def test_log_dir_and_log_root_exclude_each_other(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--config", "x.toml", "--log-dir", "a", "--log-root", "b"])
    assert "not allowed with argument" in capsys.readouterr().err
