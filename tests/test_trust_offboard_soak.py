"""A flood on offboard's port during a flight, and a soak: a long lockstep flight with periodic faults.

Flood: a separate process sends datagrams to offboard's UDP port as fast as it can (random bytes,
3-byte truncated headers, valid frames from another system) while a lockstep flight runs; the
flight completes inside its envelope; the loop's deadline-miss rate is printed.

Soak: ``offboard run`` (a subprocess, so /proc shows its own memory and files) flies figure-8
laps for SOAK_SECONDS of simulated time (default 24: the CI form, about 10 s of wall time; set
SOAK_SECONDS=3600 for a simulated hour) in lockstep through the FaultRelay, which every few
seconds cuts the link for 0.15 s or loses 5 % for a second. VmRSS and open files of the offboard
process are sampled; they must not grow, and the loop timing of the first and last laps is printed.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from fault_relay import FaultRelay, Faults
from offboard.flight import ExitReason
from offboard.logs import read_log
from test_flight_sim import REPO, check_logs, free_udp_port, quick_config, wait_phase
from test_trust_offboard_helpers import TrustSim, fly

FLOODER = r"""
import os, random, socket, struct, sys, time
from pymavlink.dialects.v20 import common as m
port, seconds = int(sys.argv[1]), float(sys.argv[2])
mav = m.MAVLink(None, srcSystem=42, srcComponent=1)
frames = [m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav),
          m.MAVLink_local_position_ned_message(0, 9, 9, -9, 0, 0, 0).pack(mav),
          m.MAVLink_attitude_quaternion_message(0, 1, 0, 0, 0, 9, 9, 9).pack(mav)]
rng = random.Random(1)
junk = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(64)]
pool = frames * 8 + junk + [b"\xfd\xff\x00"] * 16
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
n, i, end = 0, 0, time.monotonic() + seconds
while time.monotonic() < end:
    for _ in range(200):
        s.sendto(pool[i % len(pool)], ("127.0.0.1", port))
        i += 1
    n += 200
print(n, flush=True)
"""


def test_flood_during_a_lockstep_flight(tmp_path):
    # The flooder takes a whole core of two: a state datagram the kernel drops from the full socket
    # buffer costs a lockstep pause until the simulator's idle state (10 Hz); 0.5 s of staleness
    # tolerated rather than 0.25 s keeps a loaded CI machine from failing safe on two such drops.
    cfg = quick_config(tmp_path, state_max_age_s=0.5)
    port = free_udp_port()
    sim = TrustSim(cfg, port, [], log_path=tmp_path / "sim.log")
    flood_s = 4.0
    flooder = None
    box: dict = {}
    th = threading.Thread(target=lambda: box.update(r=fly(cfg, port, tmp_path / "log", mode="rates",
                                                          trajectory="figure8")))
    try:
        th.start()
        # Once connected: before that, a flooder sending vehicle HEARTBEATs could be taken for the
        # vehicle (the first one heard is; --target-system or signing is the defence against that).
        assert wait_phase(tmp_path / "log", "prestream", 30.0)
        t0 = time.monotonic()
        flooder = subprocess.Popen([sys.executable, "-c", FLOODER, str(port), str(flood_s)],
                                   stdout=subprocess.PIPE, text=True, cwd=REPO)
        th.join(60.0)
        wall = time.monotonic() - t0
        sent = int(flooder.communicate(timeout=30)[0].strip() or 0)
    finally:
        if flooder is not None and flooder.poll() is None:
            flooder.kill()
            flooder.wait()
        sim.stop()
    r = box["r"]
    c, t = r.counters, r.timing
    assert r.reason is ExitReason.COMPLETE, (r.detail, sent, c)
    assert r.in_envelope
    miss_rate = t["deadline_misses"] / max(1, t["steps"])
    print(f"\nmeasured flood: {sent} datagrams in {flood_s:g} s ({sent / flood_s:.0f}/s) during {wall:.1f} s "
          f"of a lockstep flight; refused {c['refused']}, udp filter connects {c['udp_filter_connects']}; deadline misses {t['deadline_misses']} of {t['steps']} "
          f"({miss_rate:.2%}), late ticks {t['late_ticks']}, compute p99 {t['compute_ms_p99']:.2f} ms, "
          f"latency p99 {t['latency_ms_p99']:.1f} ms; tracking rms {r.track_rms_m:.4f} m max {r.track_max_m:.4f} m")
    assert sent > 10_000
    # Dropped by the kernel (the socket connected to the vehicle) or, before that, unparsed by us.
    assert c["udp_filter_connects"] >= 1 or c["wrong_address"] > 10_000
    assert r.track_max_m < 0.3                                        # flown as without the flood
    check_logs(tmp_path / "log")


def _proc_figures(pid: int) -> tuple[int, int]:
    """(VmRSS in kB, open file descriptors) of process ``pid``."""
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


def _faults(relay: FaultRelay, stop: threading.Event, counts: dict) -> None:
    """Every 0.3-0.5 s of wall time: a 0.1 s cut, or 0.2 s of 5 % loss each way. Wall time, short:
    lockstep flies as fast as the loop goes (24 s of flight in about 2.5 s here), and every
    flight must meet both kinds. The spacing is drawn, not fixed: every 0.4 s made a cut each
    1.0 s, in step with the vehicle's 1 Hz HEARTBEAT; on a loaded machine the relay took each
    HEARTBEAT inside a cut, six in a row, and the flight ended VEHICLE_LOST (exit 6)."""
    rng = random.Random(5)
    k = 0
    while not stop.wait(rng.uniform(0.3, 0.5)):
        k += 1
        if k % 2:
            relay.cut(0.1)
            counts["cuts"] += 1
        else:
            relay.to_client = relay.to_vehicle = Faults(loss=0.05)
            counts["loss_windows"] += 1
            if stop.wait(0.2):
                return
            relay.to_client = relay.to_vehicle = Faults()


def test_soak_lockstep_figure8_laps_with_periodic_faults(tmp_path):
    soak_s = float(os.environ.get("SOAK_SECONDS", "24"))
    period_s = 8.0
    laps = max(1, int(round(soak_s / period_s)))
    cfg = quick_config(tmp_path, state_max_age_s=0.5, heartbeat_timeout_s=6.0,
                       options={"figure8": {"laps": laps}})
    client_port = free_udp_port()
    relay = FaultRelay(client_port, seed=11).start()
    sim = TrustSim(cfg, relay.vehicle_port, [], log_path=tmp_path / "sim.log")
    log_dir = tmp_path / "log"
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "run", "--config", str(cfg),
                             "--connect", f"udpin:127.0.0.1:{client_port}", "--trajectory", "figure8",
                             "--mode", "rates", "--sync", "state", "--log-dir", str(log_dir), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    stop = threading.Event()
    counts = {"cuts": 0, "loss_windows": 0}
    samples: list[tuple[float, int, int]] = []
    faults = threading.Thread(target=_faults, args=(relay, stop, counts), daemon=True)
    try:
        assert wait_phase(log_dir, "track", 60.0), proc.stderr.read() if proc.poll() is not None else ""
        faults.start()
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < max(120.0, 3 * soak_s):
            try:
                samples.append((time.monotonic() - t0, *_proc_figures(proc.pid)))
            except (FileNotFoundError, ProcessLookupError, StopIteration):
                break
            try:
                proc.wait(timeout=0.25)      # a sample each 0.25 s until it exits: lockstep is quick
            except subprocess.TimeoutExpired:
                pass
        stop.set()
        out, err = proc.communicate(timeout=60)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        sim.stop()
        relay.close()
    assert proc.returncode == 0, err[-2000:]
    result = json.loads(out)
    data = read_log(log_dir)
    track = data.phase == "track"
    compute_us = data.col("compute_us")[track]
    age_ms = data.col("state_age_s")[track] * 1e3
    third = max(1, len(compute_us) // 3)
    first, last = slice(0, third), slice(-third, None)
    assert len(samples) >= 6, samples
    warm = samples[len(samples) // 4]          # after start-up allocations
    end = samples[-1]
    print(f"\nmeasured soak: {soak_s:g} s simulated ({laps} laps) in {samples[-1][0]:.1f} s wall of tracking; "
          f"faults {counts}; relay {relay.stats}; refused {result['counters']['refused']}")
    print(f"measured soak memory: VmRSS {samples[0][1]} kB at start, {warm[1]} kB after warm-up, {end[1]} kB at "
          f"the end; open fds {samples[0][2]} -> {end[2]}")
    print(f"measured soak loop timing, first vs last third: compute p50 {np.median(compute_us[first]):.0f} vs "
          f"{np.median(compute_us[last]):.0f} us, p99 {np.percentile(compute_us[first], 99):.0f} vs "
          f"{np.percentile(compute_us[last], 99):.0f} us; state age p50 {np.median(age_ms[first]):.2f} vs "
          f"{np.median(age_ms[last]):.2f} ms; deadline misses {result['timing']['deadline_misses']} of "
          f"{result['timing']['steps']}")
    assert result["reason"] == "COMPLETE" and result["in_envelope"]
    assert counts["cuts"] >= 1 and counts["loss_windows"] >= 1
    assert end[2] <= samples[0][2]                            # no file left open
    assert end[1] - warm[1] < 8 * 1024, samples               # flat memory: < 8 MB after warm-up
    check_logs(log_dir)
