"""Beside a router: MAVProxy between the vehicle (sim-bridge) and offboard, as on a companion
computer whose flight-controller link a router shares (docs/companion.md). The vehicle sends to
the router, the router forwards over UDP to offboard (as to a ground station); offboard flies
through it, and `offboard check` describes the vehicle through it."""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

import offboard
from offboard.cli import main
from offboard.cli.demo import SimProcess
from test_flight_sim import Sim, free_udp_port, quick_config


def router(vehicle_port: int, out_ports: list[int], workdir: Path) -> SimProcess:
    """MAVProxy as a headless router (--master where the vehicle sends, --out to offboard), a
    child process like the simulator (the demo's SimProcess: stopped by SIGTERM, then killed)."""
    exe = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    if not Path(exe).exists():
        pytest.skip("MAVProxy is not installed (pip install mavproxy; the [test] extra has it)")
    argv = [sys.executable, exe, f"--master=udpin:127.0.0.1:{vehicle_port}", "--daemon", "--non-interactive",
            "--default-modules=link", f"--state-basedir={workdir}", "--nowait"]
    argv += [f"--out=udpout:127.0.0.1:{p}" for p in out_ports]
    return SimProcess(argv, workdir / "mavproxy.log")


@pytest.fixture
def routed(tmp_path):
    """routed(lockstep): sim-bridge -> MAVProxy -> offboard's port, as (config, offboard port, sim, router)."""
    made = []

    def start(lockstep: bool):
        # In lockstep the vehicle waits for our setpoint: a stale state only means that one of
        # three processes (simulator, MAVProxy, offboard) waited for a core; a 1 s bound was
        # seen to break on a busy machine (1014 ms).
        cfg = quick_config(tmp_path, state_max_age_s=2.0) if lockstep else quick_config(tmp_path)
        vehicle_port, offboard_port = free_udp_port(), free_udp_port()
        sim = Sim(cfg, vehicle_port, lockstep=lockstep, log_path=tmp_path / "sim.log")
        made.append(sim)
        mp = router(vehicle_port, [offboard_port], tmp_path)
        made.append(mp)
        return cfg, offboard_port, sim, mp

    yield start
    for thing in reversed(made):
        thing.stop()


def test_offboard_flies_through_mavproxy(routed, tmp_path):
    cfg, port, sim, mp = routed(lockstep=True)
    result = offboard.fly(cfg, f"udpin:127.0.0.1:{port}", mode="rates", trajectory="hover", sync="state",
                          log_dir=tmp_path / "log", echo=lambda line: None)
    assert result.exit_code == 0, result.detail
    assert mp.proc.poll() is None                   # the router carried the whole flight
    assert sim.wait_status(lambda d: d["landed"] and not d["armed"], 10.0), sim.last
    # offboard took the state only from the vehicle (system 1, component 1), not from the router's
    # own HEARTBEAT (MAVProxy is a ground station, system 255)
    events = (tmp_path / "log" / "events.csv").read_text()
    assert "vehicle system 1 component 1" in events


def test_check_through_mavproxy(routed, capsys):
    _, port, sim, _ = routed(lockstep=False)       # real time: the vehicle streams by itself
    assert sim.wait_status(lambda d: True, 60.0)    # running
    assert main(["check", "--connect", f"udpin:127.0.0.1:{port}", "--json", "--listen-s", "2"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert (r["system_id"], r["component_id"], r["autopilot"]) == (1, 1, "PX4")
    assert r["params"]["COM_OF_LOSS_T"] == pytest.approx(1.0)        # PARAM_REQUEST_READ went through
    assert r["ready"] is True
