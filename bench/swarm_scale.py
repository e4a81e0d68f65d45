"""Swarm scale: how many vehicles one process flies at a rate each, and at what latency and CPU.

N bench vehicles (bench/vehicle.py: ATTITUDE_QUATERNION + LOCAL_POSITION_NED at the rate, system
ids 1..N, their phases spread over the period), all served by one thread of this process around
``epoll``, each timestamping its own states and the setpoints that come back (kernel receive
time, SO_TIMESTAMPNS), against:

- ``swarm``: one ``offboard swarm`` process flying all N (one thread stepping every vehicle);
- ``run-per-drone``: N ``offboard run --sync state`` processes, one per vehicle;
- ``mavsdk-per-drone``: N MAVSDK-Python echoes (bench/mavsdk_echo.py), each with its own
  mavsdk_server, as MAVSDK users fly several vehicles today (a server binds to the first system
  it sees).

All fly ``--mode rates`` on a hover that lasts the run. Per vehicle: latency p50 / p99 (state
sent -> its setpoint received, µs) and deadline misses: states in the window whose setpoint came
later than one period, or never. CPU: the contender's processes (and their children: MAVSDK's
servers) over the window, in cores. The host's steal time says how noisy the VM was.

    python -m bench.swarm_scale                                  # 1, 4, 8, 16 vehicles, 250 Hz, 60 s
    python -m bench.swarm_scale --vehicles 16 --duration 10 --contenders swarm
    python -m bench.swarm_scale --smoke
"""
from __future__ import annotations

import math
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from offboard.cli.demo import free_udp_port

from .common import cpu_steal, parser, process_cpu_s, progress, steal_percent, summarize, table, write_result
from .loop_latency import bench_config
from .vehicle import BenchVehicle, match_by_stamp, match_by_tag

CONTENDERS = ("swarm", "run-per-drone", "mavsdk-per-drone")
START_TIMEOUT_S = 90.0        # all N engaged (armed in OFFBOARD) by then, or the run fails
WARMUP_S = 2.0


def contender_argvs(name: str, ports: list[int], rate_hz: float, config: Path, log_dir: Path) -> list[list[str]]:
    """The command line(s) of a contender for vehicles on ``ports`` (system ids 1..N)."""
    py = sys.executable
    common = ["--config", str(config), "--mode", "rates", "--rate-hz", f"{rate_hz:g}", "--trajectory", "hover"]
    if name == "swarm":
        argv = [py, "-m", "offboard", "swarm", *common, "--no-report", "--log-dir", str(log_dir)]
        for i, port in enumerate(ports):
            argv += ["--connect", f"udpin:127.0.0.1:{port}", "--system-id", str(i + 1)]
        return [argv]
    if name == "run-per-drone":
        return [[py, "-m", "offboard", "run", *common, "--sync", "state", "--connect", f"udpin:127.0.0.1:{port}",
                 "--target-system", str(i + 1), "--log-dir", str(log_dir / f"vehicle-{i}")]
                for i, port in enumerate(ports)]
    if name == "mavsdk-per-drone":
        return [[py, "-m", "bench.mavsdk_echo", str(port)] for port in ports]
    raise ValueError(name)


def _children(pid: int) -> list[int]:
    """``pid`` and its descendants (Linux /proc), so MAVSDK's servers count with their echoes."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def cpu_of(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        for p in _children(pid):
            s = process_cpu_s(p)
            total += s or 0.0
    return total


def serve(vehicles: list[BenchVehicle], until) -> None:
    """Serve every vehicle from this one thread: states when due, setpoints and commands as they
    come (BenchVehicle.run's loop, over all their sockets), until ``until(now_ns)``."""
    poller = select.epoll()
    by_fd = {}
    for v in vehicles:
        poller.register(v.sock.fileno(), select.EPOLLIN)
        by_fd[v.sock.fileno()] = v
    period = vehicles[0].period_ns
    t0 = time.perf_counter_ns()
    nexts = [t0 + (k * period) // len(vehicles) for k in range(len(vehicles))]   # phases spread
    hb_due = [0] * len(vehicles)
    try:
        while True:
            now = time.perf_counter_ns()
            for k, v in enumerate(vehicles):
                if now >= hb_due[k]:
                    v._heartbeat()
                    hb_due[k] = now + 1_000_000_000
            soonest = min(nexts)
            if soonest > now:
                for fd, _ in poller.poll((soonest - now) * 1e-9):
                    v = by_fd[fd]
                    while True:
                        try:
                            data, t_ns, t_user_ns = v._recv()
                        except (BlockingIOError, InterruptedError, OSError):
                            break
                        v._datagram(data, t_ns, t_user_ns)
                continue
            for k, v in enumerate(vehicles):
                if now >= nexts[k]:
                    if v.peer_heard or not v.stream_after_peer:
                        v._send_state(now)
                    nexts[k] += period
                    if now - nexts[k] > period:
                        skipped = (now - nexts[k]) // period
                        v.rec.late_ticks += int(skipped)
                        nexts[k] += skipped * period
            if until(now):
                return
    finally:
        poller.close()


def run_one(name: str, n: int, rate_hz: float, duration_s: float, workdir: Path) -> dict:
    ports = [free_udp_port() for _ in range(n)]
    log_dir = workdir / f"log-{name}-{n}-{time.monotonic_ns()}"
    procs = []
    errs = []
    for k, argv in enumerate(contender_argvs(name, ports, rate_hz, workdir / "bench_x500.toml", log_dir)):
        err = open(workdir / f"{name}-{n}-{k}.stderr", "w")
        errs.append(err)
        procs.append(subprocess.Popen(argv, cwd=Path(__file__).resolve().parents[1], stdout=subprocess.DEVNULL,
                                      stderr=err))
    vehicles = [BenchVehicle(p, rate_hz, sysid=i + 1, stream_after_peer=True) for i, p in enumerate(ports)]
    t_start = time.perf_counter_ns()
    window: dict[str, int] = {}
    cpu: dict[str, tuple[int, float]] = {}
    pids = [p.pid for p in procs]

    def until(now_ns: int) -> bool:
        if "from" not in window:
            engaged = [v.rec.engaged_t_ns for v in vehicles]
            if all(t is not None for t in engaged):
                window["from"] = max(engaged) + int(WARMUP_S * 1e9)
                window["to"] = window["from"] + int(duration_s * 1e9)
            elif now_ns - t_start > START_TIMEOUT_S * 1e9 or any(p.poll() is not None for p in procs):
                return True
            return False
        if "c0" not in cpu and now_ns >= window["from"]:
            cpu["c0"] = (now_ns, cpu_of(pids))
        if now_ns >= window["to"]:
            cpu["c1"] = (now_ns, cpu_of(pids))
            return True
        return False

    steal0 = cpu_steal()
    try:
        serve(vehicles, until)
    finally:
        for v in vehicles:
            v.close()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        for e in errs:
            e.close()
    if "from" not in window:
        engaged = sum(v.rec.engaged_t_ns is not None for v in vehicles)
        tail = (workdir / f"{name}-{n}-0.stderr").read_text()[-1500:]
        raise RuntimeError(f"{name} x {n}: only {engaged} of {n} vehicles engaged; its stderr ends:\n{tail}")
    period_us = 1e6 / rate_hz
    match = match_by_tag if name == "mavsdk-per-drone" else match_by_stamp
    per_vehicle, all_lat, misses_total = [], [], 0
    for i, v in enumerate(vehicles):
        lat, _ = match(v.rec, window["from"])
        # States in the window (before its end, so their answers had time to come).
        sent = [t for t in v.rec.state_t_ns if window["from"] <= t <= window["to"] - int(period_us * 1e3)]
        late = sum(1 for x in lat if x > period_us)
        misses = late + max(0, len(sent) - len(lat))
        misses_total += misses
        s = summarize(lat)
        per_vehicle.append({"vehicle": i, "states": len(sent), "answered": len(lat), "deadline_misses": misses,
                            "p50_us": s.get("p50"), "p99_us": s.get("p99"), "max_us": s.get("max"),
                            "vehicle_late_ticks": v.rec.late_ticks})
        all_lat += lat
    wall_s = (cpu["c1"][0] - cpu["c0"][0]) / 1e9
    agg = summarize(all_lat)
    return {"contender": name, "vehicles": n, "rate_hz": rate_hz, "duration_s": duration_s,
            "deadline_misses": misses_total, "latency_us": agg,
            "worst_vehicle_p99_us": max((pv["p99_us"] or math.inf) for pv in per_vehicle),
            "cpu_cores": (cpu["c1"][1] - cpu["c0"][1]) / wall_s if wall_s > 0 else None,
            "host_steal_percent": steal_percent(steal0, cpu_steal()), "per_vehicle": per_vehicle}


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, nargs="+", default=[1, 4, 8, 16], metavar="N")
    p.add_argument("--rate-hz", type=float, default=250.0)
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="measured window per run (s)")
    p.add_argument("--contenders", nargs="+", choices=CONTENDERS, default=list(CONTENDERS))
    args = p.parse_args(argv)
    if args.smoke:
        args.vehicles, args.duration = [2], 2.0
    rows = []
    with tempfile.TemporaryDirectory(prefix="swarm-scale-") as tmp:
        workdir = Path(tmp)
        bench_config(workdir)
        for n in args.vehicles:
            for name in args.contenders:
                progress(f"{name} x {n} at {args.rate_hz:g} Hz for {args.duration:g} s")
                rows.append(run_one(name, n, args.rate_hz, args.duration, workdir))
                r = rows[-1]
                progress(f"  misses {r['deadline_misses']}, p50 {r['latency_us'].get('p50', math.nan):.0f} "
                         f"p99 {r['latency_us'].get('p99', math.nan):.0f} us, worst vehicle p99 "
                         f"{r['worst_vehicle_p99_us']:.0f} us, {r['cpu_cores']:.2f} cores")
    flat = [{"contender": r["contender"], "vehicles": r["vehicles"], "misses": r["deadline_misses"],
             "p50": r["latency_us"].get("p50"), "p99": r["latency_us"].get("p99"),
             "worst_p99": r["worst_vehicle_p99_us"], "cpu": r["cpu_cores"], "steal": r["host_steal_percent"]}
            for r in rows]
    print(table(flat, [("contender", "contender", "s"), ("vehicles", "N", "d"), ("misses", "misses", "d"),
                       ("p50", "p50 us", ".0f"), ("p99", "p99 us", ".0f"), ("worst_p99", "worst vehicle p99 us", ".0f"),
                       ("cpu", "cores", ".2f"), ("steal", "steal %", ".1f")]))
    ok = [r["vehicles"] for r in rows if r["contender"] == "swarm" and r["deadline_misses"] == 0]
    path = write_result("swarm_scale", {"smoke": args.smoke, "rate_hz": args.rate_hz, "duration_s": args.duration,
                                        "swarm_most_vehicles_without_misses": max(ok) if ok else 0, "rows": rows},
                        args.out, args.smoke)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
