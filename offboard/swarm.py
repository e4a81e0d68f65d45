"""Several vehicles from one process: one rig each (:class:`offboard.rig.Rig`: its own link,
state, controller, log and :class:`~offboard.flight.Flight` with its failsafes), one thread
stepping them all.

Each vehicle connects on a thread of its own (connecting waits on ACKs), then joins the one
stepping thread, which waits in ``select`` (epoll) on every vehicle's socket at once and, for
each socket that has data, reads it in this thread, and steps that vehicle's flight on its fresh
state at once (the state -> setpoint path of ``offboard run``, vehicle by vehicle). Every
CHECK_EVERY_S it also looks for stale states and checks the separation between vehicles. One
vehicle's failsafe (its own commands on a thread of its own) lands or holds that vehicle only;
the others fly on. On the ground (waiting for ACKs and HEARTBEATs) a vehicle is stepped at most at
the loop rate, so a lockstep simulator's clock does not race ahead meanwhile. Measured against a
process per vehicle (``offboard run``, a MAVSDK server each): bench/swarm_scale.py.

Formation: vehicle i stands at its slot (``line:S``: S metres east of its neighbour, as
``sim-bridge --instances N --spacing S`` and PX4 multi-vehicle SITL spawn them), its local NED
frame starts where it stands, and it flies the same trajectory from there: offset by its slot.
The formation's frame puts each vehicle's local position at its slot; the separation rule
(:func:`offboard.envelope.separation_breach`) is checked there between every two vehicles whose
state is fresh, and a breach fails both of them safe (ENVELOPE).
"""
from __future__ import annotations

import csv
import math
import queue
import selectors
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from .config import ConfigError
from .envelope import closest_pair, separation_breach
from .flight import ExitReason, FlightResult, Interrupt
from .link import LinkError
from .loop import GarbageOffPath

CHECK_EVERY_S = 0.01          # stale states and separation, between the steps (s)
SELECT_TIMEOUT_S = 0.005      # the longest the stepping thread sleeps with nothing to read (s)
FORMATION_LINE = "line:"


def parse_formation(spec: str, n: int) -> list[tuple[float, float, float]]:
    """The slots (NED m, relative to vehicle 0's start) of ``n`` vehicles: ``line:S`` (S metres
    east of each other), or a file: TOML ``[[slot]]`` tables or CSV rows with ``north_m,east_m``
    (and optionally ``down_m``), one per vehicle in order. ConfigError naming the flag or file."""
    if spec.startswith(FORMATION_LINE):
        try:
            spacing = float(spec[len(FORMATION_LINE):])
        except ValueError:
            raise ConfigError("--formation", "", f"line:S needs a spacing in metres, got {spec!r}") from None
        if not (0.0 <= spacing <= 1000.0):
            raise ConfigError("--formation", "", f"line spacing must be in [0, 1000] m, got {spacing:g}")
        return [(0.0, i * spacing, 0.0) for i in range(n)]
    path = Path(spec)
    if not path.is_file():
        raise ConfigError("--formation", "", f"{spec!r} is neither line:SPACING_M nor a slots file (.toml, .csv)")
    try:
        if path.suffix == ".toml":
            import tomllib
            rows = tomllib.loads(path.read_text(encoding="utf-8")).get("slot", [])
        elif path.suffix == ".csv":
            with open(path, encoding="utf-8", newline="") as f:
                rows = list(csv.DictReader(line for line in f if not line.lstrip().startswith("#")))
        else:
            raise ConfigError(path, "", "a slots file is .toml ([[slot]] north_m, east_m) or .csv")
        slots = [(float(r["north_m"]), float(r["east_m"]), float(r.get("down_m") or 0.0)) for r in rows]
    except ConfigError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(path, "slot", f"each slot needs numbers north_m and east_m (optional down_m): {e}") from None
    if len(slots) < n:
        raise ConfigError(path, "slot", f"{len(slots)} slots for {n} vehicles")
    if not all(math.isfinite(x) for s in slots for x in s):
        raise ConfigError(path, "slot", "slots must be finite numbers")
    return slots[:n]


@dataclass
class SwarmVehicle:
    """One vehicle of the swarm: where it is found, its slot, its rig and flight, how it ended."""

    index: int                    # 0-based, PX4's instance number
    system_id: int
    connect: str
    slot_ned_m: tuple[float, float, float]
    rig: object = None            # offboard.rig.Rig
    flight: object = None         # offboard.flight.Flight
    first: object = None          # its first state (None: the flight ended before it began)
    mark: object = None
    over: bool = False            # stepping done (DONE, or its failsafe started)
    ground_due_s: float = 0.0     # monotonic s before which a ground step waits (the loop rate)
    deferred: bool = False        # a ground step waits for ground_due_s
    result: object = None         # offboard.flight.FlightResult once concluded

    @property
    def name(self) -> str:
        return f"vehicle {self.index} (system {self.system_id})"

    def as_dict(self) -> dict:
        d = {"index": self.index, "system_id": self.system_id, "connect": self.connect,
             "slot_ned_m": list(self.slot_ned_m), "log_dir": str(self.rig.log_dir) if self.rig else None}
        if self.result is not None:
            d.update(self.result.as_dict())
        return d


@dataclass
class SwarmResult:
    """How each vehicle ended; the separation seen; the stepping thread's counts."""

    vehicles: list[SwarmVehicle]
    min_separation_m: float
    closest_m: float = math.inf               # the least separation seen between fresh vehicles (m)
    closest_pair: tuple[int, int] | None = None
    rounds: int = 0                           # select wake-ups of the stepping thread
    steps: int = 0                            # flight steps it ran
    wall_s: float = 0.0
    cpu_s: float = 0.0                        # this process's CPU time over the flight (s)
    report: str | None = None

    @property
    def exit_code(self) -> int:
        """0 when every vehicle completed, else the exit status of the lowest-numbered one that
        did not (each vehicle's own is in :meth:`as_dict`)."""
        for v in self.vehicles:
            code = v.result.exit_code if v.result is not None else ExitReason.INTERRUPTED.code
            if code:
                return code
        return 0

    def as_dict(self) -> dict:
        return {"exit_code": self.exit_code, "vehicles": [v.as_dict() for v in self.vehicles],
                "separation": {"min_m": self.min_separation_m,
                               "closest_m": None if not math.isfinite(self.closest_m) else self.closest_m,
                               "closest_pair": list(self.closest_pair) if self.closest_pair else None},
                "loop": {"rounds": self.rounds, "steps": self.steps, "wall_s": self.wall_s, "cpu_s": self.cpu_s,
                         "cpu_cores": self.cpu_s / self.wall_s if self.wall_s > 0 else None},
                "report": self.report}


def _begin(v: SwarmVehicle, ready: queue.Queue) -> None:
    try:
        v.first = v.flight.begin()
    finally:
        ready.put(v)


class Swarm:
    """The stepping thread over ``vehicles`` (their rigs made, not opened): :meth:`run` opens each
    rig, makes its flight and flies them all."""

    def __init__(self, vehicles: list[SwarmVehicle], min_separation_m: float,
                 on_step: Callable[[SwarmVehicle], None] | None = None):
        self.vehicles = vehicles
        self.result = SwarmResult(vehicles, float(min_separation_m))
        self._stop_requests = 0
        self._stops_applied = 0
        self._on_step = on_step

    def request_stop(self) -> None:
        """A first call lands every vehicle and disarms; a second stops commanding at once
        (a signal handler may call it)."""
        self._stop_requests += 1

    def _apply_stops(self, stepping: list[SwarmVehicle]) -> None:
        while self._stops_applied < self._stop_requests:
            self._stops_applied += 1
            for v in stepping:
                try:
                    v.flight.request_stop()
                except Interrupt:
                    v.flight.stop_now()

    def run(self) -> SwarmResult:
        r = self.result
        t0, c0 = time.monotonic(), time.process_time()
        ready: queue.Queue = queue.Queue()
        waiting = 0
        for v in self.vehicles:
            try:
                v.rig.open()
            except LinkError as e:          # its port taken, say: that vehicle never connects
                v.result = FlightResult(ExitReason.NO_HEARTBEAT, str(e))
                v.rig.close(v.result)
                continue
            v.flight = v.rig.make_flight()
            threading.Thread(target=_begin, args=(v, ready), daemon=True, name=f"begin-{v.index}").start()
            waiting += 1
        stepping: list[SwarmVehicle] = []
        ending: list[SwarmVehicle] = []
        sel = selectors.DefaultSelector()
        unpumped: list[SwarmVehicle] = []      # links this thread cannot read (not UDP): looked at each check
        next_check = time.monotonic()
        try:
            with GarbageOffPath() as garbage:
                while waiting or stepping or ending:
                    while True:
                        try:
                            v = ready.get_nowait()
                        except queue.Empty:
                            break
                        waiting -= 1
                        if v.first is None:
                            ending.append(v)
                            continue
                        fd = v.flight.link.transport.fileno()
                        if fd is None:
                            unpumped.append(v)
                        else:
                            sel.register(fd, selectors.EVENT_READ, v)
                        stepping.append(v)
                        for _ in range(self._stops_applied):      # a stop asked while it connected
                            try:
                                v.flight.request_stop()
                            except Interrupt:
                                v.flight.stop_now()
                    self._apply_stops(stepping)
                    timeout = SELECT_TIMEOUT_S
                    due = [v.ground_due_s for v in stepping if v.deferred]
                    if due:
                        timeout = min(timeout, max(0.0, min(due) - time.monotonic()))
                    if sel.get_map():
                        events = sel.select(timeout)
                    else:           # no socket to wait on yet (all still connecting) or none at all
                        events = []
                        time.sleep(SELECT_TIMEOUT_S)
                    r.rounds += 1
                    for key, _ in events:
                        self._step(key.data)
                    now = time.monotonic()
                    for v in stepping:
                        if v.deferred and now >= v.ground_due_s and not v.over:
                            self._step(v)
                    if now >= next_check:
                        next_check = now + CHECK_EVERY_S
                        for v in unpumped:
                            if not v.over:
                                self._step(v)
                        for v in stepping:
                            if not v.over and v.flight.check_stale():
                                v.over = True
                        self._separation(stepping)
                    if waiting == 0 or events:
                        for v in [v for v in stepping if v.over]:
                            stepping.remove(v)
                            if v in unpumped:
                                unpumped.remove(v)
                            else:
                                sel.unregister(v.flight.link.transport.fileno())
                            ending.append(v)
                    for v in [v for v in ending if v.first is None or v.flight.stepped_over()]:
                        ending.remove(v)
                        self._conclude(v)
                    garbage.collect()
        finally:
            sel.close()
            for v in self.vehicles:
                if v.result is None and v.flight is not None:   # an error of ours mid-flight: each rig still closes
                    v.flight.stop_now()
                    self._conclude(v)
            r.wall_s = time.monotonic() - t0
            r.cpu_s = time.process_time() - c0
        return r

    def _step(self, v: SwarmVehicle) -> None:
        """Read what the vehicle's socket holds (in this thread) and step its flight on a fresh state."""
        flight = v.flight
        link = flight.link
        tr = link.transport
        if tr.can_pump:
            tr.poll()
        ground = flight.waiting_on_ground
        if ground:
            now = time.monotonic()
            if now < v.ground_due_s:
                v.deferred = True
                return
        v.deferred = False
        s = link.wait_fresh(v.mark, 0.0)
        if s is None:
            return
        if ground:
            v.ground_due_s = now + 1.0 / flight.rate_hz
        v.mark = s.mark
        self.result.steps += 1
        if v.flight.step(s):
            v.over = True
        if self._on_step is not None:
            self._on_step(v)

    def _separation(self, stepping: Sequence[SwarmVehicle]) -> None:
        """The separation rule between every two vehicles with a fresh state, in the formation
        frame (local position + slot); a breach fails both safe."""
        pos = {}
        for v in stepping:
            if v.over:
                continue
            s = v.flight.link.latest()
            if s is None or s.state.age_s > v.flight.fc.state_max_age_s:
                continue
            n, e, d = (float(x) for x in s.state.position_ned_m)
            sn, se, sd = v.slot_ned_m
            pos[v.index] = (n + sn, e + se, d + sd)
        r = self.result
        closest = closest_pair(pos)
        if closest is not None and closest[2] < r.closest_m:
            r.closest_m, r.closest_pair = closest[2], (closest[0], closest[1])
        why = separation_breach(closest, r.min_separation_m)
        if why is None:
            return
        by_index = {v.index: v for v in stepping}
        for k in closest[:2]:
            by_index[k].flight.fail_safe(ExitReason.ENVELOPE, why)

    def _conclude(self, v: SwarmVehicle) -> None:
        try:
            v.result = v.flight.end()
        finally:
            v.rig.close(v.result)


@dataclass
class SwarmPlan:
    """What `offboard swarm` flies: one (connection, system id, slot) per vehicle."""

    connects: list[str]
    system_ids: list[int]
    slots_ned_m: list[tuple[float, float, float]]
    extra: dict = field(default_factory=dict)


def default_connects(n: int) -> list[str]:
    """Where PX4 multi-instance SITL (and ``sim-bridge --instances``) sends vehicle i:
    ``udpin:0.0.0.0:14540+i``. PX4 puts every instance above 9 on one port (14549), which one
    UDP listener per vehicle cannot share: ConfigError, asking for --connect."""
    from .link.px4 import OFFBOARD_PORT_BASE, SHARED_PORT_ABOVE, instance_offboard_port
    if n > SHARED_PORT_ABOVE + 1:
        raise ConfigError("--vehicles", "", f"{n} vehicles: PX4 SITL sends every instance above {SHARED_PORT_ABOVE} "
                          f"to port {OFFBOARD_PORT_BASE + SHARED_PORT_ABOVE}, which one listener per vehicle cannot "
                          "share; give each vehicle's --connect (e.g. its own port)")
    return [f"udpin:0.0.0.0:{instance_offboard_port(i)}" for i in range(n)]
