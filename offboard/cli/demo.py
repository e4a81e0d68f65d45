"""`offboard demo`: one command, a whole loopback flight against the simulator."""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..argtypes import positive_float
from ..config import ConfigError
from ..logs import DEMO_FLIGHT_DIR
from .run import add_flight_arguments, fly, setup_flight

DESCRIPTION = """\
Start the simulator (sim-bridge, as a separate process on free loopback UDP ports), fly it with
the controller from take-off through a figure-8 to landing, and print a summary: RMS and maximum
position error on the trajectory, maximum tilt, loop latency p50/p99 and deadline misses. Writes
the flight logs (flight.tlog, controller.csv, events.csv), the simulator's status lines and the
report picture (report.png) to --out. Exits 0 only when the flight stayed in its envelope and
ended landed and disarmed.
"""

EPILOG = """\
examples:
  offboard demo                                   # x500, thrust-torque, real time (~35 s)
  offboard demo --mode rates --lockstep           # as fast as the two processes go
  offboard demo --link mavsdk --mode attitude --speed 4
  offboard demo --px4-ports                       # sim on PX4 SITL's ports: QGroundControl sees it
"""

DEFAULT_CONFIG = "configs/x500.toml"
SIM_START_TIMEOUT_S = 20.0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="fly the loopback simulator: take-off, figure-8, landing, report",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"vehicle file (default {DEFAULT_CONFIG})")
    p.add_argument("--px4-ports", action="store_true",
                   help="use PX4 SITL's ports (the sim sends to 14540 and 14550) instead of free ones")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--speed", type=positive_float, metavar="N",
                       help="simulate N times faster than real time (N > 0; 1 = real time, 0.5 = half speed)")
    clock.add_argument("--lockstep", action="store_true",
                       help="advance the simulation one step per setpoint (as fast as possible)")
    p.add_argument("--seed", type=int, default=0, help="simulator noise seed (default 0)")
    p.add_argument("--wind", help="steady wind N,E,D[,GUST] in m/s for the simulator")
    p.add_argument("--out", help="output directory (default demo-out/YYYYmmdd-HHMMSS)")
    p.add_argument("--sim-command", default=None,
                   help="how to start the simulator (default: this Python's -m sim_bridge)")
    add_flight_arguments(p)
    p.set_defaults(func=main, trajectory=None)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def resolve_config(path: str) -> str:
    """The default config also works from outside the repository checkout."""
    p = Path(path)
    if p.exists() or path != DEFAULT_CONFIG:
        return path
    here = Path(__file__).resolve().parents[2] / DEFAULT_CONFIG
    return str(here) if here.exists() else path


class SimProcess:
    """sim-bridge as a child process; its --json-status lines are kept (the newest one too)."""

    def __init__(self, argv: list[str], log_path: Path):
        self.argv = argv
        self.lines: list[dict] = []
        self._err = open(log_path, "w", encoding="utf-8")
        # Its own session: a Ctrl-C at the terminal reaches only us, and we land before we stop it.
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.strip()
            if line.startswith("{"):
                try:
                    self.lines.append(json.loads(line))
                except ValueError:
                    pass

    def wait_running(self, timeout_s: float = SIM_START_TIMEOUT_S) -> float:
        """Block until the simulator prints its first status line (it runs) and return the wall
        time it took; raise RuntimeError with its last stderr line if it exits first or takes
        longer than ``timeout_s``."""
        t0 = time.monotonic()
        while not self.lines:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the simulator exited at once (status {self.proc.returncode}): "
                                   f"{self.last_error_line() or 'no message'}")
            if time.monotonic() - t0 > timeout_s:
                raise RuntimeError(f"the simulator printed no status within {timeout_s:g} s")
            time.sleep(0.02)
        return time.monotonic() - t0

    def last_error_line(self) -> str:
        """The last line the simulator wrote to its stderr log."""
        self._err.flush()
        try:
            text = Path(self._err.name).read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        lines = [line for line in text.splitlines() if line.strip()]
        return lines[-1] if lines else ""

    @property
    def last(self) -> dict | None:
        return self.lines[-1] if self.lines else None

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._reader.join(2.0)
        self._err.close()
        return self.proc.returncode


def sim_argv(args, config: str, port: int | None) -> list[str]:
    base = args.sim_command.split() if args.sim_command else [sys.executable, "-m", "sim_bridge"]
    argv = base + ["--config", config, "--json-status", "--seed", str(args.seed)]
    if port is not None:
        argv += ["--mavlink", f"udpout:127.0.0.1:{port}"]
    if args.lockstep:
        argv += ["--lockstep", "--step-ms", f"{1000.0 / float(args.rate_hz or 250.0):g}"]
    elif args.speed:
        argv += ["--speed", f"{args.speed:g}"]
    if args.wind:
        argv += ["--wind", args.wind]
    return argv


def summary_line(result, setup, backend: str, report: Path | None) -> str:
    from ..summary import result_line
    return (f"demo: {setup.trajectory} in {setup.mode} mode via {backend}: {result_line(result)}"
            + (f"; report {report}" if report else ""))


def make_report(log_dir: Path, out_png: Path) -> Path | None:
    try:
        from .. import plots
    except ImportError:
        return None
    try:
        plots.plot_flight(log_dir, out_png)
    except (AttributeError, ValueError, FileNotFoundError, KeyError) as e:
        print(f"offboard demo: no report picture: {e}", file=sys.stderr)
        return None
    return out_png


def main(args) -> int:
    args.config = resolve_config(args.config)
    if args.trajectory is None and not args.waypoints:
        args.trajectory = "figure8"
    setup = setup_flight(args)
    out = Path(args.out) if args.out else Path("demo-out") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    port = None if args.px4_ports else free_udp_port()
    connect = "udpin:0.0.0.0:14540" if args.px4_ports else f"udpin:127.0.0.1:{port}"
    def say(line: str) -> None:      # progress on stderr, as the flight's own lines
        print(f"offboard demo: {line}", file=sys.stderr, flush=True)
    say(f"starting the simulator ({'PX4 SITL ports' if args.px4_ports else f'UDP port {port}'}, "
        f"{'lockstep' if args.lockstep else f'speed x{args.speed:g}' if args.speed else 'real time'}); "
        f"output in {out}")
    sim = SimProcess(sim_argv(args, args.config, port), out / "sim.log")
    # Faster than real time, a fixed wall-clock rate would be a slower rate on the vehicle's clock:
    # step once per fresh state instead.
    sync_state = args.sync == "state" or bool(args.lockstep) or bool(args.speed)
    try:
        try:
            took = sim.wait_running()
        except RuntimeError as e:
            raise ConfigError(args.config, "", f"{e} (see {out / 'sim.log'})") from None
        say(f"simulator running after {took:.1f} s; flying {setup.trajectory} in {setup.mode} mode")
        result = fly(setup, connect, args.link, out / DEMO_FLIGHT_DIR, sync_state)
    finally:
        rc = sim.stop()
    last = sim.last or {}
    (out / "sim-status.jsonl").write_text("".join(json.dumps(d) + "\n" for d in sim.lines), encoding="utf-8")
    crashed = bool(last.get("crashed"))
    report = make_report(out / DEMO_FLIGHT_DIR, out / "report.png")
    line = summary_line(result, setup, args.link, report)
    ok = result.exit_code == 0 and result.in_envelope and not crashed
    if args.json:
        d = result.as_dict()
        d.update({"summary": line, "out": str(out), "sim_last_status": last, "sim_exit": rc,
                  "ok": ok, "mode": setup.mode, "link": args.link, "trajectory": setup.trajectory})
        print(json.dumps(d))
    else:
        print(line)
        if crashed:
            print("offboard demo: the simulator reports a crash", file=sys.stderr)
    if not ok and result.exit_code == 0:
        return 1
    return 0 if ok else result.exit_code
