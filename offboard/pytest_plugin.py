"""pytest plugin (installed with the package, entry point ``pytest11``): fixtures that fly real
flight stacks.

- ``px4_sitl``: a fresh PX4 SITL instance, ready to arm, on a free instance number, stopped by
  PID after the test. ``px4_sitl.connection`` is the controller's connection string,
  ``px4_sitl.ulogs()`` PX4's flight logs (with SIH's ground truth).
- ``px4_sitl_factory``: ``px4_sitl_factory(params={"SIH_MASS": 1.25})`` for parameters at boot or
  several vehicles in one test; each is stopped after the test.
- ``ardupilot_sitl``: one ArduCopter SITL (GUID_OPTIONS = 8) shared by the session's tests (it
  needs ~24 s before it arms), ready to arm; its tests leave it landed and disarmed.
- ``sim_vehicle``: our simulator (``sim-bridge``, a separate process) on a free loopback port,
  running when the test starts. ``sim_vehicle.connection`` is the controller's connection
  string, ``sim_vehicle.vehicle_file`` the vehicle file both ends read, ``sim_vehicle.sync`` the
  ``sync`` a flight against it takes, ``sim_vehicle.truth()`` where the simulated vehicle really
  was. Real time by default; the marker ``@pytest.mark.sim_vehicle(vehicle=PATH, sim={...},
  flight={...}, lockstep=True, speed=N, seed=N)`` chooses the vehicle file, its ``[sim]`` table
  (mass_scale, wind, noise...: the simulated vehicle's differences from the design), keys of its
  ``[flight]`` table (take-off altitude, envelope, state_max_age_s...) and the clock.
- ``sim_vehicle_factory``: ``sim_vehicle_factory(vehicle=..., sim={...}, lockstep=True)`` for
  several simulators in one test or options chosen in the test body; each stopped after it.

The plugin starts sim-bridge as ``python -m sim_bridge``; it never imports it.

PX4 is found through ``OFFBOARD_PX4_SITL``, ArduCopter through ``OFFBOARD_ARDUPILOT_SITL`` (see
`offboard.sitl`); without it these tests skip with
one line saying so, except under ``CI`` (set by CI services and by ``.ci/run``), where a PX4 test
that cannot run fails: CI must fly them.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from .sitl import ARDUPILOT, PX4, SitlInstance, SitlUnavailable, sitl_command


def _require(layout) -> None:
    try:
        sitl_command(layout)
    except SitlUnavailable as e:
        if os.environ.get("CI"):
            pytest.fail(f"{e}: under CI the {layout.name} SITL tests must run", pytrace=False)
        pytest.skip(str(e))


@pytest.fixture
def px4_sitl_factory(tmp_path_factory):
    """``start(params=None, instance=None)``: a fresh PX4 SITL, ready to arm, stopped after the
    test. Its folder (ULogs, ``sitl.log``) is under pytest's basetemp, kept as pytest keeps those."""
    _require(PX4)
    started: list[SitlInstance] = []

    def start(params: dict | None = None, instance: int | None = None) -> SitlInstance:
        inst = SitlInstance(PX4, instance=instance, params=params,
                            workdir=tmp_path_factory.mktemp("px4-sitl")).start()
        started.append(inst)
        try:
            inst.wait_ready()
        except BaseException:
            inst.stop()
            raise
        return inst

    yield start
    for inst in started:
        inst.stop()


@pytest.fixture
def px4_sitl(px4_sitl_factory) -> SitlInstance:
    return px4_sitl_factory()


#: ArduCopter's parameters at boot for the shared vehicle: SET_ATTITUDE_TARGET thrust is thrust.
ARDUPILOT_TEST_PARAMS = {"GUID_OPTIONS": 8}


@pytest.fixture(scope="session")
def ardupilot_sitl(tmp_path_factory) -> SitlInstance:
    """One ArduCopter SITL (``OFFBOARD_ARDUPILOT_SITL``, GUID_OPTIONS = 8) for the whole session
    (an xdist worker's): it needs about 24 s before it will arm, so its tests share it, each
    leaving it landed and disarmed (and its parameters as they found them). Its instance is
    claimed by lock as the PX4 fixture's are; it is ready once its pre-arm checks pass and it
    streams a local position."""
    _require(ARDUPILOT)
    inst = SitlInstance(ARDUPILOT, params=ARDUPILOT_TEST_PARAMS, workdir=tmp_path_factory.mktemp("ardupilot-sitl")).start()
    try:
        inst.wait_ready()
    except BaseException:
        inst.stop()
        raise
    yield inst
    inst.stop()


# --- sim_vehicle: sim-bridge on a free port ------------------------------------------------------------

SIM_MARKER = "sim_vehicle"
SIM_READY_TIMEOUT_S = 60.0      # a busy 2-core machine starts Python, numpy and scipy slowly


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", f"{SIM_MARKER}(vehicle=None, sim=None, flight=None, lockstep=False, speed=None, seed=0, "
        "flight_stack='px4'): the sim_vehicle fixture's vehicle file, its [sim] table and [flight] keys, the "
        "clock, and the flight stack it behaves as (sim-bridge --flight-stack)")


@dataclass(frozen=True)
class Truth:
    """Where the simulated vehicle really was, one row per physics step of the simulator's log:
    ``t_s`` (simulated time s), ``position_ned_m`` (N x 3, local NED m), ``velocity_ned_m_s``
    (N x 3), ``attitude_quat`` (N x 4, w x y z, body FRD to NED), ``body_rates_rad_s`` (N x 3,
    FRD), ``armed`` (N bools), ``mode`` (N PX4 mode names)."""

    t_s: Any
    position_ned_m: Any
    velocity_ned_m_s: Any
    attitude_quat: Any
    body_rates_rad_s: Any
    armed: Any
    mode: list

    def altitude_m(self) -> Any:
        """Height above where the log starts (m, up)."""
        return self.position_ned_m[0, 2] - self.position_ned_m[:, 2]


def read_truth(state_csv: Path) -> Truth:
    """The simulator's ``state.csv`` (``sim-bridge --log DIR``) as a :class:`Truth`; a torn last
    line (a simulator still writing) is left out."""
    import numpy as np
    rows = []
    with open(state_csv, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        for line in f:
            cells = line.rstrip("\n").split(",")
            if line.endswith("\n") and len(cells) == len(header):
                rows.append(cells)
    col = {name: i for i, name in enumerate(header)}

    def nums(*names):
        return np.array([[float(r[col[n]]) for n in names] for r in rows], dtype=float).reshape(len(rows), len(names))

    return Truth(t_s=nums("t_s")[:, 0], position_ned_m=nums("north_m", "east_m", "down_m"),
                 velocity_ned_m_s=nums("vn_m_s", "ve_m_s", "vd_m_s"), attitude_quat=nums("qw", "qx", "qy", "qz"),
                 body_rates_rad_s=nums("p_rad_s", "q_rad_s", "r_rad_s"),
                 armed=np.array([r[col["armed"]] in ("1", "True", "true") for r in rows], dtype=bool),
                 mode=[r[col["mode"]] for r in rows])


class SimVehicle:
    """A running sim-bridge for a test (see the module docstring)."""

    def __init__(self, vehicle_file: Path, workdir: Path, lockstep: bool = False, speed: float | None = None,
                 seed: int = 0, step_ms: float | None = None, flight_stack: str = "px4"):
        from .cli.demo import SimProcess, free_udp_port
        from .config import load_config
        self.vehicle_file = Path(vehicle_file)
        cfg = load_config(self.vehicle_file)        # a bad file fails here, with the file named
        self.port = free_udp_port()
        self.connection = f"udpin:127.0.0.1:{self.port}"
        self.lockstep = bool(lockstep)
        self.speed = speed
        # The controller steps once per state against a lockstep or faster simulator (offboard run --sync state).
        self.sync = "state" if (lockstep or (speed and speed != 1.0)) else "timer"
        self.log_dir = Path(workdir) / "sim-log"
        argv = [sys.executable, "-m", "sim_bridge", "--config", str(self.vehicle_file), "--json-status",
                "--mavlink", f"udpout:127.0.0.1:{self.port}", "--seed", str(int(seed)), "--log", str(self.log_dir)]
        if flight_stack != "px4":
            argv += ["--flight-stack", flight_stack]
        if lockstep:
            argv += ["--lockstep", "--step-ms", f"{step_ms or 1000.0 / cfg.controller.rate_hz:g}"]
        elif speed:
            argv += ["--speed", f"{float(speed):g}"]
        self._proc = SimProcess(argv, Path(workdir) / "sim-bridge.log")
        try:
            self._proc.wait_running(SIM_READY_TIMEOUT_S)
        except RuntimeError as e:
            self._proc.stop()
            raise RuntimeError(f"sim_vehicle: {e} (see {Path(workdir) / 'sim-bridge.log'})") from None

    def status(self) -> dict:
        """The simulator's newest --json-status line (mode, armed, position_ned_m, landed, crashed...)."""
        return dict(self._proc.last or {})

    @property
    def running(self) -> bool:
        return self._proc.proc.poll() is None

    def stop(self) -> int | None:
        """Stop the simulator (SIGTERM: it closes its logs); its exit status."""
        return self._proc.stop()

    def truth(self, stop: bool = True) -> Truth:
        """Where the vehicle really was. ``stop`` (default) stops the simulator first so its log
        is complete; ``stop=False`` reads what it has written so far (its log is buffered)."""
        if stop:
            self.stop()
        return read_truth(self.log_dir / "state.csv")


def _write_vehicle_file(vehicle: str | Path | None, sim: dict | None, flight: dict | None,
                        workdir: Path) -> Path:
    """The vehicle file to fly: ``vehicle`` (default the demo's x500) with ``sim`` as its [sim]
    table and the keys of ``flight`` set in its [flight] table."""
    from .cli.demo import DEFAULT_CONFIG, resolve_config
    path = Path(resolve_config(str(vehicle) if vehicle is not None else DEFAULT_CONFIG))
    if sim is None and not flight:
        return path
    import tomlkit
    doc = tomlkit.parse(path.read_text(encoding="utf-8"))
    if sim is not None:
        table = tomlkit.table()
        for key, value in sim.items():
            table[key] = value
        doc["sim"] = table
    if flight:
        if "flight" not in doc:
            doc["flight"] = tomlkit.table()
        for key, value in flight.items():
            doc["flight"][key] = value
    out = workdir / path.name
    out.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return out


@pytest.fixture
def sim_vehicle_factory(tmp_path):
    started: list[SimVehicle] = []

    def start(vehicle: str | Path | None = None, sim: dict | None = None, lockstep: bool = False,
              speed: float | None = None, seed: int = 0, step_ms: float | None = None,
              flight: dict | None = None, flight_stack: str = "px4") -> SimVehicle:
        workdir = tmp_path / f"sim_vehicle{len(started)}"
        workdir.mkdir(parents=True, exist_ok=True)
        v = SimVehicle(_write_vehicle_file(vehicle, sim, flight, workdir), workdir, lockstep=lockstep, speed=speed,
                       seed=seed, step_ms=step_ms, flight_stack=flight_stack)
        started.append(v)
        return v

    yield start
    for v in started:
        v.stop()


@pytest.fixture
def sim_vehicle(request, sim_vehicle_factory) -> SimVehicle:
    marker = request.node.get_closest_marker(SIM_MARKER)
    kwargs = dict(marker.kwargs) if marker is not None else {}
    return sim_vehicle_factory(**kwargs)
