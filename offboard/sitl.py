"""A real flight stack in software-in-the-loop, started and stopped from Python.

`SitlInstance` runs one instance of a flight stack's SITL start command (PX4's `run-sih`, or a
command with the same flags: ``-i INSTANCE -w WORKDIR -p NAME=VALUE``) in a fresh working folder,
waits until it is ready, says where the controller connects, and stops it by PID. Tests, the
benchmarks and users' own scripts all start PX4 through here.

Which command: the environment variable ``OFFBOARD_PX4_SITL`` (PX4) or ``OFFBOARD_ARDUPILOT_SITL``
(ArduCopter, a ``run-copter`` taking the same flags). ``.ci/run`` sets them to the project's
shared builds; a user points them at their own (any script taking those flags).

Instance numbers are claimed with a lock file (``/tmp/offboard-sitl-<stack>-<N>.lock``) held for
the instance's life, so tests on several pytest-xdist workers each get their own ports.
"""
from __future__ import annotations

import fcntl
import os
import shlex
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from .children import die_with_parent


class SitlUnavailable(RuntimeError):
    """No SITL command is configured (the environment variable is unset or names nothing)."""


@dataclass(frozen=True)
class StackLayout:
    """Where one flight stack's SITL puts instance ``i`` (ports as its own start scripts do)."""
    name: str                    # "px4", "ardupilot"
    env_var: str                 # the environment variable naming the start command
    api_port_base: int           # the vehicle sends its offboard/API link to 127.0.0.1:(base + i)
    bound_port_bases: tuple[int, ...]   # UDP ports the vehicle itself binds for instance i
    ready_text: str | None       # printed once the vehicle can be armed (None: asked over MAVLink)
    ready_timeout_s: float
    tcp_port_bases_10: tuple[int, ...] = ()   # TCP ports it binds at base + 10 i (ArduPilot's -I)

    def api_port(self, instance: int) -> int:
        return self.api_port_base + instance

    def ports_free(self, instance: int) -> bool:
        """Nothing else holds the ports instance ``instance`` would use."""
        udp = (self.api_port(instance),) + tuple(b + instance for b in self.bound_port_bases)
        return all(_port_free(p) for p in udp) and all(
            _port_free(b + 10 * instance, socket.SOCK_STREAM) for b in self.tcp_port_bases_10)


# PX4's px4-rc.mavlink: offboard link 14580+i -> 14540+i, ground station 18570+i -> 14550, payload
# 14280+i, gimbal 13030+i, SIH display 19450+i. Above instance 9 every offboard link sends to 14549,
# so one machine has ten distinct offboard ports: instances 0..9.
PX4 = StackLayout(name="px4", env_var="OFFBOARD_PX4_SITL", api_port_base=14540,
                  bound_port_bases=(14580, 18570, 14280, 13030, 19450), ready_text="Ready for takeoff!",
                  ready_timeout_s=60.0)

# ArduPilot's run-copter: SERIAL0 sends to 127.0.0.1:14560+i (a UDP client); SERIAL1/2 listen on
# TCP 5762+10i, 5763+10i. ArduCopter prints nothing when it can arm: readiness is its SYS_STATUS
# pre-arm bit over MAVLink (its checks pass about 24 s after boot; LOCAL_POSITION_NED from ~19 s).
ARDUPILOT = StackLayout(name="ardupilot", env_var="OFFBOARD_ARDUPILOT_SITL", api_port_base=14560,
                        bound_port_bases=(), ready_text=None, ready_timeout_s=90.0,
                        tcp_port_bases_10=(5762, 5763))

#: Instances tests and scripts claim by default (0 is left to a developer's own manual run).
TEST_INSTANCES = range(1, 10)


def sitl_command(layout: StackLayout = PX4) -> list[str]:
    """The start command from ``layout.env_var``; raises `SitlUnavailable` naming the variable."""
    raw = os.environ.get(layout.env_var, "").strip()
    if not raw:
        raise SitlUnavailable(f"{layout.env_var} is not set (a command taking -i/-w/-p: PX4's run-sih, ArduPilot's run-copter)")
    argv = shlex.split(raw)
    exe = Path(argv[0])
    if not (exe.exists() or any((Path(d) / argv[0]).exists() for d in os.environ.get("PATH", "").split(os.pathsep))):
        raise SitlUnavailable(f"{layout.env_var}={raw!r}: {argv[0]} does not exist")
    return argv


def _port_free(port: int, kind: int = socket.SOCK_DGRAM) -> bool:
    """Nothing holds ``port`` on any address (``kind``: UDP, or socket.SOCK_STREAM for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def mavlink_ready(connection: str, deadline: float, alive) -> bool:
    """Whether the vehicle at ``connection`` says, before ``deadline`` (monotonic s) and while
    ``alive()``, that its pre-arm checks pass (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK healthy) and
    it streams LOCAL_POSITION_NED (both asked for with SET_MESSAGE_INTERVAL)."""
    from pymavlink import mavutil
    prearm = 0x10000000
    m = mavutil.mavlink_connection(connection, source_system=255, source_component=190)
    try:
        asked = 0.0
        healthy = position = False
        while time.monotonic() < deadline and alive():
            msg = m.recv_match(type=["HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED"], blocking=True, timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and time.monotonic() - asked > 2.0:
                asked = time.monotonic()
                for msg_id, hz in ((1, 2.0), (32, 5.0)):     # SYS_STATUS, LOCAL_POSITION_NED
                    m.mav.command_long_send(msg.get_srcSystem(), msg.get_srcComponent(), 511, 0, msg_id,
                                            1e6 / hz, 0, 0, 0, 0, 0)
            elif msg.get_type() == "SYS_STATUS":
                healthy = bool(msg.onboard_control_sensors_present & prearm
                               and msg.onboard_control_sensors_health & prearm)
            elif msg.get_type() == "LOCAL_POSITION_NED":
                position = True
            if healthy and position:
                return True
        return False
    finally:
        m.close()


def _claim_instance(layout: StackLayout, candidates) -> tuple[int, object]:
    """A free instance number and its held lock file (released when the file is closed)."""
    for i in candidates:
        f = open(f"/tmp/offboard-sitl-{layout.name}-{i}.lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if layout.ports_free(i):
            return i, f
        f.close()                # someone outside our locks uses it (a developer's own PX4)
    raise RuntimeError(f"no free {layout.name} SITL instance in {candidates.start}..{candidates.stop - 1}")


class SitlInstance:
    """One running SITL vehicle: ``connection`` (for offboard), ``workdir``, ``log_path``,
    ``ulogs()``; ``stop()`` sends SIGTERM to its PID (SIGKILL after ``stop_timeout_s``).

    Without ``workdir`` it runs in a temporary folder that leaving the ``with`` block (or
    ``discard()``) deletes, its ULogs with it, unless ``keep_workdir``; a ``workdir`` given is the
    caller's and stays. ``stop()`` alone keeps the folder: PX4 completes its ULog as it exits.
    Use as a context manager, or call ``start()`` / ``stop()``."""

    def __init__(self, layout: StackLayout = PX4, instance: int | None = None, workdir: str | Path | None = None,
                 params: dict[str, float | int | str] | None = None, command: list[str] | None = None,
                 keep_workdir: bool = False):
        self.layout = layout
        self.command = command if command is not None else sitl_command(layout)
        self.params = dict(params or {})
        self._want_instance = instance
        self._workdir_arg = workdir
        # A PX4 folder is 10-20 MB: a test session or a benchmark that left each one in /tmp
        # filled it by gigabytes.
        self._remove_workdir = workdir is None and not keep_workdir
        self.instance: int | None = None
        self.workdir: Path | None = None
        self.proc: subprocess.Popen | None = None
        self._lock = None
        self._log = None

    # -- where things are ---------------------------------------------------------------------
    @property
    def api_port(self) -> int:
        return self.layout.api_port(self.instance)

    @property
    def connection(self) -> str:
        """pymavlink connection string for the companion side of the offboard/API link."""
        return f"udpin:0.0.0.0:{self.api_port}"

    @property
    def system_id(self) -> int:
        return self.instance + 1

    @property
    def log_path(self) -> Path:
        return self.workdir / "sitl.log"

    def output(self) -> str:
        """Everything the flight stack printed so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def ulogs(self) -> list[Path]:
        """PX4's flight logs (.ulg) in this instance's folder, oldest first."""
        return sorted((self.workdir / "rootfs" / "log").glob("**/*.ulg"), key=lambda p: p.stat().st_mtime)

    # -- life -----------------------------------------------------------------------------------
    def start(self) -> "SitlInstance":
        candidates = range(self._want_instance, self._want_instance + 1) if self._want_instance is not None \
            else TEST_INSTANCES
        self.instance, self._lock = _claim_instance(self.layout, candidates)
        self.workdir = Path(self._workdir_arg) if self._workdir_arg else \
            Path(tempfile.mkdtemp(prefix=f"{self.layout.name}-sitl-{self.instance}-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        argv = self.command + ["-i", str(self.instance), "-w", str(self.workdir)]
        for k, v in self.params.items():
            argv += ["-p", f"{k}={v}"]
        self._log = open(self.log_path, "wb")
        # Its own session: a Ctrl-C at the terminal is ours to handle; we stop it by PID. It dies
        # with the thread that started it, so start it from one that lives as long as it should.
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, preexec_fn=die_with_parent)
        return self

    def wait_ready(self, timeout_s: float | None = None) -> None:
        """Block until the flight stack prints that it can arm; RuntimeError with its output's tail
        if it exits or takes longer than ``timeout_s`` (default: the layout's)."""
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.layout.ready_timeout_s)
        if self.layout.ready_text is None:
            if mavlink_ready(self.connection, deadline, lambda: self.proc.poll() is None):
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.layout.name} SITL exited {self.proc.returncode} before it was ready:\n"
                                   + self.output()[-2000:])
            raise RuntimeError(f"{self.layout.name} SITL not ready (pre-arm checks, local position) after "
                               f"{timeout_s} s:\n" + self.output()[-2000:])
        while time.monotonic() < deadline:
            if self.layout.ready_text in self.output():
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.layout.name} SITL exited {self.proc.returncode} before it was ready:\n"
                                   + self.output()[-2000:])
            time.sleep(0.1)
        raise RuntimeError(f"{self.layout.name} SITL not ready after {timeout_s} s:\n" + self.output()[-2000:])

    def stop(self, stop_timeout_s: float = 10.0) -> int | None:
        """SIGTERM to the PID, then SIGKILL; returns its exit status. Idempotent."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._lock is not None:
            self._lock.close()
            self._lock = None
        return self.proc.returncode if self.proc is not None else None

    def discard(self) -> None:
        """Stop it and delete the temporary folder it made (nothing when the folder was given or
        ``keep_workdir``)."""
        self.stop()
        if self._remove_workdir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> "SitlInstance":
        self.start()
        try:
            self.wait_ready()
        except BaseException:
            self.discard()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.discard()


def main(argv: list[str] | None = None) -> int:
    """``python -m offboard.sitl [-p NAME=VALUE]...``: start one PX4 SITL on a free instance, print
    its connection string and folder, run until Ctrl-C."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m offboard.sitl", description=main.__doc__)
    ap.add_argument("-p", action="append", default=[], metavar="NAME=VALUE", help="PX4 parameter at boot")
    ap.add_argument("-i", type=int, default=None, help="instance number (default: a free one of 1..9)")
    a = ap.parse_args(argv)
    params = dict(kv.split("=", 1) for kv in a.p)

    def on_sigterm(signum, frame):
        # PX4 runs in its own session: without this a SIGTERM ends only this process and leaves
        # PX4 running, its ports bound, its instance lost to everyone else.
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_sigterm)
    try:
        with SitlInstance(PX4, instance=a.i, params=params, keep_workdir=True) as sitl:
            print(f"px4 instance {sitl.instance} ready: --connect {sitl.connection}  folder {sitl.workdir}", flush=True)
            sitl.proc.wait()
    except SitlUnavailable as e:
        print(f"offboard.sitl: error: {e}")
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
