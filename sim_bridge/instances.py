"""``sim-bridge --instances N``: N simulated vehicles laid out like PX4 multi-instance SITL.

The layout is PX4's own (``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``, also in
``../shared/px4-sitl/etc/init.d-posix/px4-rc.mavlink`` and its README): instance i has system id
i+1, sends its offboard/API link to 127.0.0.1:14540+i and its ground-station link to
127.0.0.1:14550. PX4 sends every instance above 9 to 14549 ("use the same ports for more than
10 instances to avoid port overlaps"), and so does this: instances 10 and up share one offboard
port (base + 9), told apart by their system ids.

One process per vehicle, this one supervising them: each vehicle is a whole ``sim-bridge`` (its
own plant, estimate, flight stack, parameters, noise seed, log), as each PX4 instance is its own
process. Why: the bridge's loop is one thread that sleeps in ``select`` until its next physics
step; N of them in one interpreter would share one GIL, hence one core, and wake each other's
steps late, while N processes spread over the cores, and a vehicle that dies (killed, crashed)
takes no other with it (the tests kill one mid-flight). What it costs, measured on this 2-core VM
(x500, default streams, no controller; 2026-12-18): 0.07-0.09 of a core and 140 MB resident per
vehicle, 33 MB for this supervisor; a one-process form was not built to compare.

Vehicle i stands ``spacing`` metres east of vehicle 0 (its ``[sim] home`` moved so; its local
NED frame starts where it stands, as a PX4 instance's does), seed ``--seed + i``; the vehicle
file's ``[[sim.instance]]`` tables, one per instance in order, override ``[sim]`` keys for that
instance (e.g. a heavier vehicle 2, or its own ``[sim.instance.params]``).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from offboard.link.px4 import GCS_PORT, OFFBOARD_PORT_BASE, instance_offboard_port as offboard_port  # PX4's layout

DEFAULT_SPACING_M = 2.0         # east between neighbouring vehicles at start (m)
EARTH_RADIUS_M = 6_378_137.0    # WGS-84 equatorial radius, for the home offsets
MAX_INSTANCES = 254             # system ids 1..255, one per vehicle
STOP_TIMEOUT_S = 5.0


def home_east_of(home: tuple[float, float, float], east_m: float) -> tuple[float, float, float]:
    """``home`` (lat deg, lon deg, alt m) moved ``east_m`` metres east (flat-earth, exact enough
    for tens of metres)."""
    lat, lon, alt = home
    return (lat, lon + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat)))), alt)


@dataclass
class Instance:
    """One vehicle's process and where it talks."""

    index: int
    sysid: int
    offboard_port: int
    vehicle_file: Path
    proc: subprocess.Popen | None = None
    reported_exit: bool = False


def instance_files(config: str, n: int, spacing_m: float, outdir: Path) -> list[Path]:
    """One vehicle file per instance in ``outdir``: the file given, its ``[sim] home`` moved east
    by ``i * spacing_m`` and its ``[[sim.instance]]`` entry i (if any) merged into ``[sim]``.
    Raises ConfigError (file, key) on a bad entry."""
    import tomlkit

    from offboard.config import ConfigError

    from .sim_config import parse_sim_table

    path = Path(config)
    base = tomlkit.parse(path.read_text(encoding="utf-8"))
    sim = base.get("sim") or tomlkit.table()
    overrides = sim.get("instance", [])
    if not isinstance(overrides, list) or not all(isinstance(t, dict) for t in overrides):
        raise ConfigError(path, "sim.instance", "must be an array of tables ([[sim.instance]])")
    if len(overrides) > n:
        raise ConfigError(path, "sim.instance", f"{len(overrides)} tables for {n} instances")
    home = tuple(parse_sim_table(path, {k: v for k, v in sim.items() if k != "instance"}).home)
    out = []
    for i in range(n):
        doc = tomlkit.parse(tomlkit.dumps(base))
        table = doc.get("sim")
        if table is None:
            table = doc["sim"] = tomlkit.table()
        table.pop("instance", None)
        for k, v in (dict(overrides[i]) if i < len(overrides) else {}).items():
            table[k] = v
        if "home" not in (overrides[i] if i < len(overrides) else {}):
            table["home"] = list(home_east_of(home, i * spacing_m))
        try:
            parse_sim_table(path, dict(table))
        except ConfigError as e:
            raise ConfigError(path, f"sim.instance[{i}]", str(e)) from None
        p = outdir / f"instance-{i}.toml"
        p.write_text(tomlkit.dumps(doc), encoding="utf-8")
        out.append(p)
    return out


def _die_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when this supervisor dies, even by SIGKILL, so no
    vehicle outlives it (elsewhere the supervisor's own stop is all there is)."""
    try:
        import ctypes
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def child_argv(args, inst: Instance, gcs_port: int) -> list[str]:
    """The ``sim-bridge`` command line of one instance: the flags given, its own ports, system
    id, seed and log folder."""
    argv = [sys.executable, "-m", "sim_bridge", "--config", str(inst.vehicle_file),
            "--sysid", str(inst.sysid), "--compid", str(args.compid), "--seed", str(args.seed + inst.index),
            "--mavlink", f"udpout:127.0.0.1:{inst.offboard_port}"]
    if gcs_port:
        argv += ["--mavlink", f"udpout:127.0.0.1:{gcs_port}"]
    if args.lockstep:
        argv += ["--lockstep"] + (["--step-ms", f"{args.step_ms:g}"] if args.step_ms else [])
    elif args.speed:
        argv += ["--speed", f"{args.speed:g}"]
    if args.wind is not None:
        argv += ["--wind", ",".join(f"{x:g}" for x in args.wind)]
    if args.signing_key:
        argv += ["--signing-key", args.signing_key]
    elif args.signing:
        argv += ["--signing"]
    if args.peer_sysid is not None:
        argv += ["--peer-sysid", str(args.peer_sysid)]
        if args.peer_compid is not None:
            argv += ["--peer-compid", str(args.peer_compid)]
    if args.log:
        argv += ["--log", str(Path(args.log) / f"instance-{inst.index}")]
    if args.json_status:
        argv += ["--json-status"]
    if args.duration:
        argv += ["--duration", f"{args.duration:g}"]
    return argv


def _relay(inst: Instance, json_status: bool, lock: threading.Lock) -> None:
    """Each status line of one instance on our stdout, tagged with its instance number."""
    for line in inst.proc.stdout:
        line = line.rstrip("\n")
        if json_status and line.startswith("{"):
            try:
                d = json.loads(line)
            except ValueError:
                continue
            line = json.dumps({"instance": inst.index, "sysid": inst.sysid, **d})
        else:
            line = f"[{inst.index}] {line}"
        with lock:
            print(line, flush=True)


def run(args) -> int:
    """Start the instances, relay their status, stop them all on SIGINT / SIGTERM / --duration.
    A vehicle whose process ends is reported once; the others keep flying. Exit 0, or 2 on bad
    input (one line)."""
    from offboard.config import ConfigError

    n = args.instances
    if not 1 <= n <= MAX_INSTANCES or args.sysid + n - 1 > 255:
        print(f"sim-bridge: --instances must be in 1..{min(MAX_INSTANCES, 256 - args.sysid)} "
              f"(system ids {args.sysid}..255), got {n}", file=sys.stderr)
        return 2
    if args.mavlink:
        print("sim-bridge: --mavlink with --instances: the ports are PX4's layout; move it with --base-port "
              "and --gcs-port", file=sys.stderr)
        return 2
    if not (0 <= args.spacing <= 1000 and math.isfinite(args.spacing)):
        print(f"sim-bridge: --spacing must be in [0, 1000] m, got {args.spacing:g}", file=sys.stderr)
        return 2
    workdir = Path(tempfile.mkdtemp(prefix="sim-bridge-instances-"))
    try:
        files = instance_files(args.config, n, args.spacing, workdir)
    except ConfigError as e:
        print(f"sim-bridge: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        print(f"sim-bridge: {args.config}: {e}", file=sys.stderr)
        return 2
    base_port = OFFBOARD_PORT_BASE if args.base_port is None else args.base_port
    gcs_port = GCS_PORT if args.gcs_port is None else args.gcs_port
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    insts = [Instance(i, args.sysid + i, offboard_port(i, base_port), f) for i, f in enumerate(files)]
    lock = threading.Lock()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    for inst in insts:
        # Own session each: a Ctrl-C at the terminal reaches only us, and we stop them in order.
        inst.proc = subprocess.Popen(child_argv(args, inst, gcs_port), stdout=subprocess.PIPE, text=True,
                                     env=env, start_new_session=True,
                                     preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        threading.Thread(target=_relay, args=(inst, args.json_status, lock), daemon=True).start()
        with lock:
            print(f"sim-bridge: instance {inst.index} sysid {inst.sysid} pid {inst.proc.pid}: offboard link "
                  f"udpout:127.0.0.1:{inst.offboard_port}"
                  + (f", ground station udpout:127.0.0.1:{gcs_port}" if gcs_port else ""),
                  file=sys.stderr, flush=True)
    t_end = time.monotonic() + args.duration if args.duration else math.inf
    try:
        while not stop.is_set() and time.monotonic() < t_end + STOP_TIMEOUT_S:
            for inst in insts:
                rc = inst.proc.poll()
                if rc is not None and not inst.reported_exit:
                    inst.reported_exit = True
                    with lock:
                        print(f"sim-bridge: instance {inst.index} sysid {inst.sysid} exited (status {rc}); "
                              "the others keep running", file=sys.stderr, flush=True)
            if all(inst.reported_exit for inst in insts):
                break
            stop.wait(0.2)
    finally:
        for inst in insts:
            if inst.proc.poll() is None:
                inst.proc.terminate()
        for inst in insts:
            try:
                inst.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                inst.proc.kill()
                inst.proc.wait(STOP_TIMEOUT_S)
        for f in files:
            f.unlink(missing_ok=True)
        workdir.rmdir()
    return 0
