"""Killed processes, sim side: kill -9 of the controller flying OFFBOARD makes sim-bridge fail safe
after COM_OF_LOSS_T and land; SIGTERM of sim-bridge stops it in order (exit 0, logs complete).

Real time x2 (not lockstep: there sim time would stand still once the controller is gone).
"""
from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time

from sim_bridge.client import M
from test_trust_sim import drain
from test_sim_link import ROOT, free_udp_port, start_sim  # noqa: F401 - start_sim: fixture

SPEED = 2.0
# A stand-alone controller: position hold at 3 m in OFFBOARD, 50 Hz, forever; READY once there.
CONTROLLER = """
import sys, time
from sim_bridge.client import MavClient
c = MavClient(port=int(sys.argv[1]), sysid=245, compid=190)
assert c.wait_heartbeat(20.0) is not None
assert c.wait("SYS_STATUS", timeout_s=20.0) is not None   # the simulator proper, not the boot HEARTBEAT
hold = lambda: c.position_setpoint(0.0, 0.0, -3.0)
t = time.monotonic()
for _ in range(15):
    hold(); c.pump(0.02)
assert c.set_mode(6) == 0
for _ in range(50):
    hold()
    if c.arm(timeout_s=0.5) == 0:
        break
    c.pump(0.1)          # a rejection comes back at once: give the estimator time to settle
ready = False
while True:
    hold()
    for m in c.pump(0.02):
        if not ready and m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.7:
            ready = True
            print("READY", flush=True)
"""


def read_line(proc: subprocess.Popen, timeout_s: float) -> str | None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 0.1)
        if r:
            return proc.stdout.readline()
        if proc.poll() is not None:
            return None
    return None


def test_controller_kill9_fails_safe_and_lands_then_sigterm(start_sim, tmp_path):
    port = free_udp_port()
    ctl = subprocess.Popen([sys.executable, "-c", CONTROLLER, str(port)], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        log = tmp_path / "log"
        sim = start_sim("[sim]\nestimator_settle = 0.3\n[sim.params]\nCOM_OF_LOSS_T = 1.0\nMPC_LAND_SPEED = 2.0\n"
                        "SIM_OBL_HOLD_T = 0.5\nCOM_DISARM_LAND = 0.5\n",
                        args=["--speed", str(SPEED), "--log", str(log)], extra_urls=[f"udpout:127.0.0.1:{port}"])
        obs = sim.client
        assert read_line(ctl, 20.0) == "READY\n", ctl.stderr.read() if ctl.poll() is not None else "no READY"
        drain(obs)
        hb = obs.wait("HEARTBEAT", timeout_s=3.0)
        assert hb.base_mode & 128 and hb.custom_mode == 6 << 16           # armed, OFFBOARD
        lp = obs.wait("LOCAL_POSITION_NED")
        t_kill_wall, t_kill_sim = time.monotonic(), lp.time_boot_ms / 1000.0
        os.kill(ctl.pid, signal.SIGKILL)
        ctl.wait(5)
        assert obs.wait("STATUSTEXT", lambda m: "offboard signal lost" in m.text, 10.0) is not None
        detect_wall_s = time.monotonic() - t_kill_wall
        # It lands where it is and disarms.
        assert obs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING, 10.0)
        hb = obs.wait("HEARTBEAT", lambda m: not m.base_mode & 128, 20.0)
        assert hb is not None
        st = sim.wait_status(lambda s: s["landed"] and not s["armed"])
        assert st is not None and not st["crashed"] and st["position_ned_m"][2] == 0.0
        # SIGTERM: an orderly stop, logs closed and whole.
        sim.proc.send_signal(signal.SIGTERM)
        assert sim.proc.wait(10) == 0
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait(5)
    events = [json.loads(line) for line in (log / "events.jsonl").read_text().splitlines()]
    failsafe = next(e for e in events if "offboard signal lost" in e.get("text", ""))
    rows = (log / "state.csv").read_text()
    assert rows.endswith("\n")
    lines = rows.splitlines()
    assert all(len(r.split(",")) == 16 for r in lines)
    assert lines[-1].split(",")[15] == "0"                       # the last row: disarmed, on the ground
    detect_sim_s = failsafe["t_sim_s"] - t_kill_sim
    print(f"\nkill -9 of the controller: failsafe after {detect_sim_s:.3f} s sim "
          f"(COM_OF_LOSS_T 1.0 s; {detect_wall_s:.3f} s wall at x{SPEED:g}), landed and disarmed")
    assert detect_sim_s > 0
