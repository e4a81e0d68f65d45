"""Loop steadiness: ``offboard run`` on its own timer at 1 kHz for a minute against the bench
vehicle streaming at 1 kHz.

Reported: the loop's own deadline misses and late ticks (its result.json, ``timing``), the
jitter of the setpoint stream as the vehicle sees it (|interval - period| between consecutive
setpoints while armed in OFFBOARD), the setpoints per second achieved, the CPU the offboard
process used (% of one core) and the busy share of each core of the machine over the window
(/proc/stat; other programs count too: the machine is shared; tick-sampled, so it under-reads
the short bursts of a 1 kHz loop on a VM: the per-process figures are the reliable ones).

    python -m bench.loop_steadiness                 # 60 s at 1000 Hz
    python -m bench.loop_steadiness --duration 20 --rate 500
    python -m bench.loop_steadiness --busy-poll-us 300   # poll from 300 µs before each tick
    python -m bench.loop_steadiness --smoke         # 2 s
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import parser, proc_stat_cpus, progress, summarize, table, write_result
from .loop_latency import ROOT, bench_config, contender_argv, free_udp_port
from .vehicle import BenchVehicle

SHUTDOWN_TIMEOUT_S = 30.0


def cpu_times() -> list[tuple[int, int]]:
    """(busy, total) jiffies per core from /proc/stat."""
    out = []
    for name, v in proc_stat_cpus().items():
        if name[3:].isdigit():
            idle = v[3] + (v[4] if len(v) > 4 else 0)
            out.append((sum(v) - idle, sum(v)))
    return out


def process_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    p.add_argument("--rate", type=float, default=1000.0, help="loop and stream rate, Hz (default 1000)")
    p.add_argument("--link", choices=("pymavlink", "mavsdk"), default="pymavlink")
    p.add_argument("--busy-poll-us", type=float, default=0.0,
                   help="offboard's --busy-poll-us (default 0: sleep until due)")
    args = p.parse_args(argv)
    if args.smoke:
        args.duration = 2.0
    progress(f"loop_steadiness: {args.link} at {args.rate:g} Hz for {args.duration:g} s")
    workdir = Path(tempfile.mkdtemp(prefix="bench-steady-"))
    try:
        config = bench_config(workdir)
        port = free_udp_port()
        log_dir = workdir / "log"
        argv_ = contender_argv("offboard-mavsdk" if args.link == "mavsdk" else "offboard", port, args.rate,
                               config, log_dir)
        argv_[argv_.index("--sync") + 1] = "timer"
        if args.busy_poll_us:
            argv_ += ["--busy-poll-us", f"{args.busy_poll_us:g}"]
        proc = subprocess.Popen(argv_, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        veh = BenchVehicle(port, args.rate, stream_after_peer=True)
        mark: dict = {}

        def until(rec, now_ns: int) -> bool:
            if "from" not in mark:
                if rec.engaged_t_ns is not None:
                    mark["from"] = rec.engaged_t_ns + int((0.3 if args.smoke else 1.0) * 1e9)
                elif now_ns - veh._boot_ns > 40e9 or proc.poll() is not None:
                    return True
                return False
            if "cpu0" not in mark and now_ns >= mark["from"]:
                mark["cpu0"], mark["proc0"], mark["t0"] = cpu_times(), process_cpu_s(proc.pid), time.perf_counter()
                mark["self0"] = time.process_time()
            if "to" not in mark and now_ns >= mark["from"] + int(args.duration * 1e9):
                mark["cpu1"], mark["proc1"], mark["t1"] = cpu_times(), process_cpu_s(proc.pid), time.perf_counter()
                mark["self1"] = time.process_time()
                mark["to"] = now_ns
                proc.send_signal(signal.SIGINT)      # lands and disarms under its own control
            return proc.poll() is not None or ("to" in mark and now_ns - mark["to"] > SHUTDOWN_TIMEOUT_S * 1e9)

        try:
            veh.run(until)
        finally:
            veh.close()
            if proc.poll() is None:
                proc.kill()
            _, err = proc.communicate(timeout=10)
        if "to" not in mark:
            raise RuntimeError(f"offboard never flew a full window (exit {proc.returncode}): {err[-1500:]}")
        result_path = log_dir / "result.json"
        flight = json.loads(result_path.read_text()) if result_path.exists() else {}
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    rec = veh.rec
    t = np.asarray(rec.sp_t_ns, dtype=np.int64)
    eng = np.asarray(rec.sp_engaged, dtype=bool)
    sel = (t >= mark["from"]) & (t <= mark["to"]) & eng
    ts = t[sel]
    period_us = 1e6 / args.rate
    intervals = np.diff(ts) / 1e3
    jitter = np.abs(intervals - period_us)
    wall = mark["t1"] - mark["t0"]
    per_core = [100.0 * (b1 - b0) / max(1, (t1 - t0)) for (b0, t0), (b1, t1) in zip(mark["cpu0"], mark["cpu1"])]
    timing = flight.get("timing", {})
    out = {"rate_hz": args.rate, "duration_s": args.duration, "link": args.link, "smoke": args.smoke,
           "busy_poll_us": args.busy_poll_us,
           "setpoints": int(ts.size), "setpoints_per_s": ts.size / wall,
           "interval_us": summarize(intervals), "jitter_us": summarize(jitter),
           "intervals_over_2_periods": int((intervals > 2 * period_us).sum()),
           "offboard_cpu_percent_of_one_core": 100.0 * (mark["proc1"] - mark["proc0"]) / wall,
           "bench_vehicle_cpu_percent_of_one_core": 100.0 * (mark["self1"] - mark["self0"]) / wall,
           # /proc/stat is sampled at the kernel tick; a 1 kHz loop beats against it, so on this
           # kind of VM it under-reads short bursts (compare the per-process figures above).
           "machine_cpu_busy_percent_per_core": per_core,
           "machine_cpu_jiffies_per_core": [[b1 - b0, t1 - t0] for (b0, t0), (b1, t1) in zip(mark["cpu0"], mark["cpu1"])], "load_average": os.getloadavg(),
           "flight_exit": flight.get("reason"), "flight_timing": timing,
           "vehicle_late_ticks": rec.late_ticks}
    rows = [{"k": "setpoints/s", "v": out["setpoints_per_s"]},
            {"k": "deadline misses (offboard)", "v": timing.get("deadline_misses")},
            {"k": "late ticks (offboard)", "v": timing.get("late_ticks")},
            {"k": "ticks without a fresh state", "v": timing.get("skipped_no_fresh_state")},
            {"k": "jitter p50 (µs)", "v": out["jitter_us"].get("p50")},
            {"k": "jitter p99 (µs)", "v": out["jitter_us"].get("p99")},
            {"k": "jitter max (µs)", "v": out["jitter_us"].get("max")},
            {"k": "gaps > 2 periods", "v": out["intervals_over_2_periods"]},
            {"k": "offboard CPU (% of a core)", "v": out["offboard_cpu_percent_of_one_core"]},
            {"k": "bench vehicle CPU (% of a core)", "v": out["bench_vehicle_cpu_percent_of_one_core"]},
            *({"k": f"core {i} busy (%, /proc/stat)", "v": c} for i, c in enumerate(per_core))]
    title = f"{args.duration:g} s at {args.rate:g} Hz ({args.link}" + (
        f", busy poll {args.busy_poll_us:g} µs)" if args.busy_poll_us else ")")
    print(table(rows, [("k", title, "s"), ("v", "", ".1f")]))
    path = write_result("loop_steadiness", out, args.out, args.smoke)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
