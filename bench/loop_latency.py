"""Loop latency: from the vehicle sending a state to it receiving the setpoint computed from it.

On loopback, against the bench vehicle (bench/vehicle.py: ATTITUDE_QUATERNION +
LOCAL_POSITION_NED at the rate, one thread, timestamps on its own clock), for:

- ``floor``: a bare pymavlink echo (bench/echo_floor.py): decode the state, encode a fixed setpoint;
- ``lean-busy``: the least a Python loop with our controller can do (bench/echo_lean.py): one
  busy-polling thread, the lean decoder, the rates controller, the lean encoder, nothing else; a
  lower bound for ``offboard-busy``;
- ``offboard``: ``offboard run --mode rates --sync state`` (pymavlink link, the real controller,
  the flight sequence and its logs), setpoints taken while armed in OFFBOARD;
- ``offboard-busy``: the same with ``--busy-poll-us`` (default: one period, i.e. the loop polls
  its socket all the time instead of sleeping in select: a core);
- ``offboard-mavsdk``: the same with ``--link mavsdk``;
- ``mavsdk-echo``: a plain MAVSDK-Python script doing the echo (bench/mavsdk_echo.py).

Times: a state is sent when the vehicle's sendto returns; a setpoint is received when the kernel
queued it at the vehicle's socket (SO_TIMESTAMPNS; see bench/vehicle.py), so the bench vehicle's
own wake-up is not counted against the contender (it is reported apart, ``vehicle_wake_us``).

Each run records the contender's CPU use over the measured window
(``cpu_cores``, from /proc/PID/stat: 1.0 is one core all the time; for ``mavsdk-echo`` the
Python process only, not its mavsdk_server) and the host's steal time (``host_steal_percent``, from /proc/stat: the share of
CPU time the hypervisor gave to other guests while ours wanted it), so a figure carries how
noisy the machine was while it was taken.

Matching: the floor, the lean echo and ``offboard`` echo the state's time_boot_ms in SET_ATTITUDE_TARGET. MAVSDK
stamps its own: the MAVSDK echo computes its thrust from the altitude, in which the vehicle
encodes a tag of the state (exact match); for ``offboard-mavsdk`` each setpoint is matched to the
latest state sent before it (the first setpoint after each state; later ones count as re-sends),
which credits a setpoint later than one period to a newer state: an optimistic figure.

    python -m bench.loop_latency                  # 100, 250, 500, 1000 Hz, 3 runs of 8 s each
    python -m bench.loop_latency --rates 1000 --runs 5 --duration 10
    python -m bench.loop_latency --smoke
    python -m bench.loop_latency --rates 1000 --before /tmp/before   # a change against its base,
                                                                     # side by side in one run
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tomlkit

from offboard.cli.demo import free_udp_port

from .common import RESULTS_DIR, cpu_steal, parser, process_cpu_s, progress, steal_percent, summarize, table, write_result
from .vehicle import BenchVehicle, match_by_stamp, match_by_tag, match_latest_before, states_in_window

ROOT = Path(__file__).resolve().parent.parent
BASE_CONFIG = ROOT / "configs" / "x500.toml"
CONTENDERS = ("floor", "lean-busy", "offboard", "offboard-busy", "offboard-mavsdk", "mavsdk-echo")
ECHOES = ("floor", "lean-busy")          # answer every state from the start: no arming, no OFFBOARD
BUSY_POLL_US: float | None = None         # offboard-busy's --busy-poll-us; None: one period (always)
RATES_HZ = (100.0, 250.0, 500.0, 1000.0)
START_TIMEOUT_S = 40.0


def bench_config(directory: Path) -> Path:
    """x500 with a [flight] table for a vehicle that sits still: hover for an hour, and an
    altitude band that tolerates staying on the ground, so the loop runs the controller for as
    long as the benchmark wants."""
    doc = tomlkit.parse(BASE_CONFIG.read_text())
    fl = doc["flight"]
    fl["trajectory"] = "hover"
    fl["pre_stream_s"] = 0.2
    fl["settle_s"] = 0.5
    fl["takeoff_altitude_m"] = 1.0
    fl["land_speed_m_s"] = 2.0            # an interrupt's landing (loop_steadiness) ends soon
    fl["altitude_band_m"] = [-1.0, 10.0]
    fl["trajectory_options"]["hover"] = {"duration_s": 3600.0}
    path = directory / "bench_x500.toml"
    path.write_text(tomlkit.dumps(doc))
    return path


def busy_poll_arg(busy_poll_us: float | None, rate_hz: float) -> str:
    """The busy-poll window (µs) of the busy contenders: as given, or one period (poll always)."""
    return f"{busy_poll_us if busy_poll_us is not None else 1e6 / rate_hz:g}"


def contender_argv(name: str, port: int, rate_hz: float, config: Path, log_dir: Path,
                   busy_poll_us: float | None = BUSY_POLL_US) -> list[str]:
    py = sys.executable
    if name == "floor":
        return [py, "-m", "bench.echo_floor", str(port)]
    if name == "lean-busy":
        return [py, "-m", "bench.echo_lean", str(port), busy_poll_arg(busy_poll_us, rate_hz)]
    if name == "mavsdk-echo":
        return [py, "-m", "bench.mavsdk_echo", str(port)]
    argv = [py, "-m", "offboard", "run", "--config", str(config), "--connect", f"udpin:127.0.0.1:{port}",
            "--mode", "rates", "--sync", "state", "--rate-hz", f"{rate_hz:g}", "--trajectory", "hover",
            "--log-dir", str(log_dir)]
    if name == "offboard-mavsdk":
        argv += ["--link", "mavsdk"]
    if name == "offboard-busy":
        argv += ["--busy-poll-us", busy_poll_arg(busy_poll_us, rate_hz)]
    return argv


def engaged_only(name: str) -> bool:
    return name not in ECHOES


def matcher(name: str):
    if name in ("floor", "lean-busy", "offboard", "offboard-busy"):
        return match_by_stamp
    return match_by_tag if name == "mavsdk-echo" else match_latest_before


BEFORE_SUFFIX = "@before"


def base_name(name: str) -> str:
    """The contender a name stands for: ``offboard-busy@before`` is ``offboard-busy`` run from the
    ``--before`` source tree."""
    return name.removesuffix(BEFORE_SUFFIX)


def run_one(name: str, rate_hz: float, duration_s: float, warmup_s: float, workdir: Path,
            busy_poll_us: float | None = BUSY_POLL_US, before_tree: Path | None = None) -> dict:
    """One contender at one rate: start it, serve the state, measure, stop it. A name ending in
    ``@before`` runs the same contender from ``before_tree`` (another checkout of the project, on
    this Python: the code before a change, measured in the same run as the code after it)."""
    port = free_udp_port()
    log_dir = workdir / f"log-{name}-{rate_hz:g}-{time.monotonic_ns()}"
    err_path = workdir / f"{name}.stderr"
    config = workdir / "bench_x500.toml"
    cwd, env = ROOT, None
    if name.endswith(BEFORE_SUFFIX):
        cwd = before_tree
        env = {**os.environ, "PYTHONPATH": str(before_tree)}
    with open(err_path, "w") as err:
        proc = subprocess.Popen(contender_argv(base_name(name), port, rate_hz, config, log_dir, busy_poll_us), cwd=cwd,
                                env=env, stdout=subprocess.DEVNULL, stderr=err)
    veh = BenchVehicle(port, rate_hz, stream_after_peer=base_name(name) not in ECHOES)
    t_start = time.perf_counter_ns()
    window: dict[str, int] = {}
    cpu: dict[str, tuple[int, float | None]] = {}     # the contender's CPU time at the window's ends

    def until(rec, now_ns: int) -> bool:
        if "from" in window and "from" not in cpu and now_ns >= window["from"]:
            cpu["from"] = (now_ns, process_cpu_s(proc.pid))
        if "from" not in window:
            ready = rec.engaged_t_ns if engaged_only(base_name(name)) else rec.first_sp_t_ns
            if ready is not None:
                window["from"] = ready + int(warmup_s * 1e9)
                window["to"] = window["from"] + int(duration_s * 1e9)
            elif now_ns - t_start > START_TIMEOUT_S * 1e9 or proc.poll() is not None:
                return True
            return False
        if now_ns >= window["to"]:
            cpu["to"] = (now_ns, process_cpu_s(proc.pid))
            return True
        return False

    steal0 = cpu_steal()
    try:
        veh.run(until)
    finally:
        veh.close()
        proc.kill()
        proc.wait(10)
    if "from" not in window:
        tail = err_path.read_text()[-1500:]
        raise RuntimeError(f"{name} at {rate_hz:g} Hz never {'engaged' if engaged_only(base_name(name)) else 'answered'} "
                           f"(exit {proc.returncode}); its stderr ends:\n{tail}")
    rec = veh.rec
    kind = base_name(name)
    lat, other = matcher(kind)(rec, window["from"], engaged_only(kind))
    n_states = states_in_window(rec, window["from"])
    out = {"contender": name, "rate_hz": rate_hz, "states": n_states, "answered": len(lat),
           "unanswered": max(0, n_states - len(lat)),
           ("resends" if matcher(kind) is match_latest_before else "unmatched"): other,
           "vehicle_late_ticks": rec.late_ticks, "latency_us": summarize(lat), "_samples": lat,
           "time_source": rec.time_source, "host_steal_percent": steal_percent(steal0, cpu_steal()),
           "vehicle_wake_us": summarize((u - k) / 1e3 for u, k in zip(rec.sp_user_t_ns, rec.sp_t_ns)),
           "cpu_cores": cpu_cores(cpu)}
    if kind in ("lean-busy", "offboard", "offboard-busy", "mavsdk-echo"):
        # The echo match and the latest-state match must agree when the echo is right.
        alt, _ = match_latest_before(rec, window["from"], True)
        out["latest_before_p50_us"] = float(np.median(alt)) if alt else None
    return out


def cpu_cores(cpu: dict) -> float | None:
    """The contender's CPU use over the measured window, in cores (1.0: one core all the time)."""
    if "from" not in cpu or "to" not in cpu or None in (cpu["from"][1], cpu["to"][1]):
        return None
    wall_s = (cpu["to"][0] - cpu["from"][0]) / 1e9
    return (cpu["to"][1] - cpu["from"][1]) / wall_s if wall_s > 0 else None


def pooled(runs: list[dict]) -> dict:
    """All samples of a contender at a rate, with the spread of each run's p50 and p99."""
    samples = [x for r in runs for x in r["_samples"]]
    p50s = [r["latency_us"]["p50"] for r in runs if r["latency_us"]["n"]]
    p99s = [r["latency_us"]["p99"] for r in runs if r["latency_us"]["n"]]
    s = summarize(samples)
    return {"contender": runs[0]["contender"], "rate_hz": runs[0]["rate_hz"], "runs": len(runs),
            "latency_us": s, "run_p50_us": {"min": min(p50s), "max": max(p50s), "median": float(np.median(p50s))},
            "run_p99_us": {"min": min(p99s), "max": max(p99s), "median": float(np.median(p99s))},
            "answered_fraction": sum(r["answered"] for r in runs) / max(1, sum(r["states"] for r in runs)),
            "cpu_cores": (float(np.median([r["cpu_cores"] for r in runs if r["cpu_cores"] is not None]))
                          if any(r["cpu_cores"] is not None for r in runs) else None),
            "host_steal_percent_max": max((r["host_steal_percent"] for r in runs
                                           if r["host_steal_percent"] is not None), default=None),
            "per_run": [{k: v for k, v in r.items() if k != "_samples"} for r in runs]}


def plot(samples: dict[str, list[float]], rate_hz: float, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, xs in samples.items():
        if not xs:
            continue
        a = np.sort(np.asarray(xs))
        ax.plot(a, 1.0 - np.arange(a.size) / a.size, label=f"{name} (p50 {np.median(a):.0f} µs)")
    ax.set_xscale("log")
    ax.set_xlim(left=10.0)       # below 10 µs only the optimistic latest-state matching lands
    ax.set_yscale("log")
    ax.set_xlabel("state sent → setpoint received (µs), loopback")
    ax.set_ylabel("fraction of steps slower")
    ax.set_title(f"Loop latency at {rate_hz:g} Hz (complementary CDF)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--rates", type=float, nargs="+", default=list(RATES_HZ), metavar="HZ")
    p.add_argument("--runs", type=int, default=3, help="runs per contender and rate (default 3)")
    p.add_argument("--duration", type=float, default=8.0, help="measured seconds per run (default 8)")
    p.add_argument("--warmup", type=float, default=1.0, help="seconds ignored after engaging (default 1)")
    p.add_argument("--contenders", nargs="+", choices=CONTENDERS, default=list(CONTENDERS))
    p.add_argument("--busy-poll-us", type=float, default=BUSY_POLL_US,
                   help="offboard-busy's --busy-poll-us, and lean-busy's (default: one period, i.e. poll all the time)")
    p.add_argument("--before", type=Path, default=None, metavar="TREE",
                   help="also run each offboard contender from TREE, another checkout of this project "
                        "(e.g. `git worktree add /tmp/before main`), as NAME@before in the same run")
    p.add_argument("--plot", type=Path, default=None, help=f"PNG (default {RESULTS_DIR}/latency.png)")
    args = p.parse_args(argv)
    if args.smoke:
        args.rates, args.runs, args.duration, args.warmup = [1000.0], 1, 0.5, 0.3
        if args.busy_poll_us is None:
            args.busy_poll_us = 100.0     # a tenth of a core, not a whole one: CI runs tests beside it
    contenders = list(args.contenders)
    if args.before is not None:
        if not (args.before / "offboard" / "__init__.py").is_file():
            p.error(f"--before {args.before}: not a checkout of this project (no offboard/__init__.py)")
        contenders += [c + BEFORE_SUFFIX for c in args.contenders if c.startswith("offboard")]
    workdir = Path(tempfile.mkdtemp(prefix="bench-latency-"))
    try:
        bench_config(workdir)
        rows, plot_samples = [], {}
        for rate in args.rates:
            runs: dict[str, list[dict]] = {c: [] for c in contenders}
            for run in range(args.runs):      # interleaved, so drift in the machine hits all alike
                for c in contenders:
                    progress(f"loop_latency {rate:g} Hz, run {run + 1}/{args.runs}: {c} ({args.duration:g} s)")
                    runs[c].append(run_one(c, rate, args.duration, args.warmup, workdir, args.busy_poll_us,
                                           args.before))
            for c in contenders:
                rows.append(pooled(runs[c]))
                if rate == max(args.rates):
                    plot_samples[c] = [x for r in runs[c] for x in r["_samples"]]
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    by = {(r["rate_hz"], r["contender"]): r for r in rows}
    for r in rows:
        ref = by.get((r["rate_hz"], "mavsdk-echo"))
        ours = r["latency_us"]
        if ref and ours["n"] and ref["latency_us"]["n"]:
            r["mavsdk_echo_over_this_p50"] = ref["latency_us"]["p50"] / ours["p50"]
            r["mavsdk_echo_over_this_p99"] = ref["latency_us"]["p99"] / ours["p99"]
    flat = [{"rate": r["rate_hz"], "contender": r["contender"], "n": r["latency_us"]["n"],
             "p50": r["latency_us"]["p50"], "p99": r["latency_us"]["p99"], "p99_9": r["latency_us"]["p99_9"],
             "max": r["latency_us"]["max"], "spread": f"{r['run_p50_us']['min']:.0f}-{r['run_p50_us']['max']:.0f}",
             "x50": r.get("mavsdk_echo_over_this_p50"), "x99": r.get("mavsdk_echo_over_this_p99"),
             "ans": r["answered_fraction"], "cpu": r["cpu_cores"], "steal": r["host_steal_percent_max"]} for r in rows]
    print(table(flat, [("rate", "Hz", "g"), ("contender", "contender", "s"), ("n", "n", "d"),
                       ("p50", "p50 µs", ".0f"), ("p99", "p99 µs", ".0f"), ("p99_9", "p99.9 µs", ".0f"),
                       ("max", "max µs", ".0f"), ("spread", "run p50 range", "s"),
                       ("x50", "MAVSDK/this p50", ".1f"), ("x99", "MAVSDK/this p99", ".1f"),
                       ("ans", "answered", ".3f"), ("cpu", "CPU (cores)", ".2f"), ("steal", "steal % (max)", ".1f")]))
    result = {"vehicle": "bench/vehicle.py (one thread, select; ATTITUDE_QUATERNION + LOCAL_POSITION_NED "
                         "per tick; t0 = after the sendto of LOCAL_POSITION_NED, t1 = recvfrom of the setpoint)",
              "matching": {"floor": "time_boot_ms echo", "lean-busy": "time_boot_ms echo",
                           "offboard": "time_boot_ms echo",
                           "offboard-mavsdk": "latest state sent before the setpoint (optimistic: a setpoint "
                                              "later than one period is credited to a newer state)",
                           "mavsdk-echo": "state tag carried in the altitude and echoed in the thrust"},
              "offboard_command": "offboard run --mode rates --sync state --trajectory hover (bench config: "
                                  "x500, still vehicle); setpoints while armed in OFFBOARD",
              "runs": args.runs, "duration_s": args.duration, "warmup_s": args.warmup,
              "smoke": args.smoke, "rows": rows}
    if args.before is not None:
        rev = subprocess.run(["git", "-C", str(args.before), "rev-parse", "HEAD"], capture_output=True, text=True)
        result["before"] = {"tree": str(args.before), "commit": rev.stdout.strip() or None}
    path = write_result("loop_latency", result, args.out, args.smoke)
    if plot_samples:
        png = args.plot or (path.parent / "latency.png")
        plot(plot_samples, max(args.rates), png)
        print(f"wrote {png}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
