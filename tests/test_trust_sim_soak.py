"""A soak of sim-bridge: lockstep (faster than real time), signed, minutes of simulated flight
through the fault relay with periodic loss, jitter, duplication, reordering and cuts. Memory
(VmRSS) and open files (/proc/PID/fd) at start and end must not grow.

Short form in CI (SOAK_SECONDS, simulated seconds, default 120: about 10-15 s of wall time);
the long form is the same test with a longer simulated flight, e.g.

    SOAK_SECONDS=3600 .venv/bin/pytest -s tests/test_trust_sim_soak.py    # a simulated hour
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

from fault_relay import FaultRelay, Faults
from offboard.signing import enable_signing, load_key, write_new_key
from sim_bridge.client import MavClient
from test_sim_link import ROOT, X500
from test_trust_sim_fuzz import vm_rss_kb
from waiting import until

SOAK_SIM_S = float(os.environ.get("SOAK_SECONDS", "120"))
STEP_MS = 50                # a 20 Hz position-setpoint stream
RESEND_FIRST_S = 0.01       # wall time to wait for a step's state before sending the setpoint again
RESEND_LAST_S = 0.5         # the longest such wait after several in a row
CYCLE_S = 30.0              # the fault schedule repeats every CYCLE_S of simulated time
WARM_S = 10.0               # memory and files are measured from here on


def target_ned(t_s: float) -> tuple[float, float, float]:
    """Climb to 3 m, then a circle of 2 m radius every 20 s (NED, m)."""
    if t_s < 5.0:
        return 0.0, 0.0, -3.0
    w = 2 * math.pi / 20.0 * (t_s - 5.0)
    return 2.0 * math.sin(w), 2.0 * (1 - math.cos(w)), -3.0


def faults_at(t_s: float) -> str:
    phase = t_s % CYCLE_S
    if phase < 8.0:
        return "loss"
    if phase < 16.0:
        return "dup"
    if phase < 24.0:
        return "clean"
    return "cut"


def apply_faults(relay: FaultRelay, kind: str) -> None:
    relay.heal()
    if kind == "loss":
        relay.to_vehicle = Faults(loss=0.1, jitter_s=0.003)
        relay.to_client = Faults(loss=0.1, jitter_s=0.003)
    elif kind == "dup":
        relay.to_vehicle = Faults(duplicate=0.2, reorder=0.1)
        relay.to_client = Faults(duplicate=0.2, reorder=0.1)
    elif kind == "cut":
        relay.cut(0.3)


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


STEP_STATE = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE")


def wait_step(c: MavClient, after_ms: int, timeout_s: float):
    """The newest state message of a step after ``after_ms``, with all that was already queued
    read. Any of the step's messages will do: on a signed link a reordered one is refused as a
    replay (MAVLink signing wants timestamps to grow), so with jitter some of the four are lost.

    The newest, not the first: each setpoint is a lockstep step, so a setpoint sent again while
    the simulator waited for a core makes one more step and one more state. Taking these one by
    one, a setpoint each, would keep the extra steps in flight for good, and the vehicle would
    follow targets that many steps old (2 m behind on the circle, seen on a busy machine)."""
    end = time.monotonic() + timeout_s
    newest = None
    while newest is None and time.monotonic() < end:
        newest = _newest_step(c.read_once(), after_ms, None)
    if newest is None:
        return None
    wait_s = c.sock.gettimeout()
    c.sock.setblocking(False)
    try:
        while msgs := c.read_once():
            newest = _newest_step(msgs, after_ms, newest)
    finally:
        c.sock.settimeout(wait_s)
    return newest


def _newest_step(msgs: list, after_ms: int, newest):
    for m in msgs:
        if m.get_type() in STEP_STATE and m.time_boot_ms > after_ms and (
                newest is None or m.time_boot_ms > newest.time_boot_ms):
            newest = m
    return newest


def test_soak_lockstep_with_periodic_faults(tmp_path):
    keyfile = tmp_path / "soak.key"
    write_new_key(keyfile)
    c = MavClient()
    enable_signing(c.mav, load_key(keyfile))
    relay = FaultRelay(c.port, seed=11).start()
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text(X500 + "\n[sim]\nestimator_settle = 0.0\n[sim.params]\nMPC_XY_VEL_MAX = 3.0\n")
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--json-status", "--lockstep",
                             "--step-ms", str(STEP_MS), "--signing-key", str(keyfile),
                             "--mavlink", f"udpout:127.0.0.1:{relay.vehicle_port}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    status: list[dict] = []
    reader = threading.Thread(target=lambda: [status.append(json.loads(x)) for x in proc.stdout], daemon=True)
    reader.start()
    try:
        # Bounds for a busy machine: each is a wait for a condition, over as soon as it holds.
        assert c.wait_heartbeat(60.0) is not None and c.wait("SYS_STATUS", timeout_s=60.0) is not None
        assert c.set_mode(6, timeout_s=30.0) == 0
        c.position_setpoint(*target_ned(0.0))
        assert wait_step(c, -1, 30.0) is not None
        assert c.arm(timeout_s=30.0) == 0
        last_ms, sent, resent, worst_m = -1, 0, 0, 0.0
        kind, start = None, None
        wall0 = time.monotonic()
        t_s = 0.0
        patience_s = RESEND_FIRST_S
        while t_s < SOAK_SIM_S:
            k = faults_at(t_s)
            if k != kind:
                apply_faults(relay, k)
                kind = k
            c.position_setpoint(*target_ned(t_s))
            sent += 1
            m = wait_step(c, last_ms, patience_s)
            if m is None:
                # The setpoint or its state was lost, or the simulator waits for a core: send
                # again. Each setpoint is a lockstep step holding this target, so re-sends piled
                # up behind a slow simulator would fly it ahead of its targets (2.5 m seen on a
                # busy machine with a fixed 10 ms): wait twice as long before each further one.
                resent += 1
                patience_s = min(2 * patience_s, RESEND_LAST_S)
                continue
            patience_s = RESEND_FIRST_S
            last_ms, t_s = m.time_boot_ms, m.time_boot_ms / 1000.0
            lp = c.last.get("LOCAL_POSITION_NED")
            if t_s > 8.0 and kind == "clean" and lp is not None:
                worst_m = max(worst_m, math.dist((lp.x, lp.y, lp.z), target_ned(lp.time_boot_ms / 1000.0)))
            if start is None and t_s >= WARM_S:
                start = (vm_rss_kb(proc.pid), open_fds(proc.pid))
        wall_s = time.monotonic() - wall0
        relay.heal()
        end = (vm_rss_kb(proc.pid), open_fds(proc.pid))
        # Still flying the circle in OFFBOARD, signed, nothing refused but duplicates and reorders:
        # the vehicle's 1 Hz HEARTBEAT and its once-a-second status line after the soak, looked for
        # while the setpoints go on (each one a lockstep step holding the last target), so the
        # check sees the flight as it is, not as it is left.
        n_status = len(status)

        def stream() -> None:
            c.position_setpoint(*target_ned(t_s))

        offboard_hb = lambda: c.wait("HEARTBEAT", lambda m: m.base_mode & 128 and m.custom_mode == 6 << 16, 0.05)  # noqa: E731
        assert until(offboard_hb, 60.0, every_s=0.0, poke=stream) is not None
        assert until(lambda: len(status) > n_status, 60.0, every_s=0.0, poke=lambda: (stream(), c.pump(0.05)))
        st = status[-1]
        assert st["armed"] and not st["failsafe"] and not st["crashed"]
        refused = st["refused"]
        assert refused["unsigned"] == refused["bad_signature"] == refused["wrong_peer"] == 0
        assert relay.stats.to_vehicle.duplicated > 0 and refused["replayed"] > 0   # duplicates never stepped twice
        print(f"\nsoak: {t_s:.0f} s simulated in {wall_s:.1f} s wall (x{t_s / wall_s:.1f}); {sent} setpoints, "
              f"{resent} resent after loss; worst tracking error on clean stretches {worst_m:.3f} m; "
              f"VmRSS {start[0]} -> {end[0]} kB; open fds {start[1]} -> {end[1]}; relay {relay.stats}; "
              f"refused {json.dumps(refused)}")
        assert worst_m < 1.0
        assert end[1] <= start[1]
        assert end[0] - start[0] < 4096
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        relay.close()
        c.close()
