"""The parameters' values in a running `offboard run`, and what setting one does.

:class:`LiveParams` holds the fixed table (:func:`offboard.params.params_for`) and the values in
force, taken from the design that flies (its ``spec``: what it was designed from, defaults
resolved) and the [controller] limits. :meth:`LiveParams.set` checks a value (the vehicle file's
own checks for that key, and the checks across keys), designs anew with it (in the caller's
thread: the parameter server's, never the loop's), refuses a design that
:func:`offboard.design.closed_loop_problems` finds fault with, and stages the rest in the
controller, which swaps it in at its next step without a jump in the command
(:meth:`offboard.controller.Controller.stage`). :meth:`LiveParams.save` writes what was set to
the vehicle file, atomically, every other line and comment kept.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Mapping

import tomlkit

from .config import Config, ConfigError, LoopSpec, check_controller
from .controller import Controller, StagedGains
from .design import (DEFAULT_MAX_INTEGRAL, DEFAULT_MAX_STATE, DEFAULT_POLES, Design, closed_loop_problems, design,
                     default_max_input)
from .gains_file import atomic_write_text, write_gains
from .params import ACTION, DESIGN, ENVELOPE, FIGURE, FIGURES, LIMIT, ParamSpec, params_for


@dataclass(frozen=True)
class SetResult:
    """What a PARAM_SET came to: ``ok`` (the value is in force, or staged for the next step),
    the value in force now, why it was refused, and the staged gains (None unless a design)."""

    ok: bool
    value: float
    why: str = ""
    staged: StagedGains | None = None
    design_s: float = 0.0              # wall time the design and its checks took


class LiveParams:
    """The served parameters of one process: ``cfg`` (the vehicle file as flown), ``controller``
    (its design and limits are the values in force), ``figures()`` (the flight's figures by the
    names :data:`offboard.params.FIGURES` gives, :meth:`offboard.flight.Flight.figures`).
    Thread-safe: one set or save at a time."""

    def __init__(self, cfg: Config, controller: Controller,
                 figures: Callable[[], Mapping[str, float]] | None = None, flight_config=None,
                 on_flight_config: Callable[[object], str | None] | None = None):
        self.cfg = cfg
        # The [flight] table in force (offboard.envelope.FlightConfig) and where a new one goes:
        # on_flight_config(fc) puts it in force, or says why not (the planned path would leave it).
        if flight_config is None:
            from .envelope import FlightConfig
            flight_config = FlightConfig.from_config(cfg)
        self.fc = flight_config
        self.on_flight_config = on_flight_config or (lambda fc: None)
        self.controller = controller
        self.kind = controller.design.kind
        self.ccfg = controller.ccfg
        self.design: Design = controller.design
        self.figures = figures or (lambda: {})
        self.table: tuple[ParamSpec, ...] = params_for(self.kind, tuple(controller.error_names),
                                                       tuple(controller.command_names))
        self.index = {p.id: i for i, p in enumerate(self.table)}
        self.changed: set[str] = set()      # ids set in flight (what save writes)
        self._lock = threading.Lock()

    # --- reading --------------------------------------------------------------------------------

    def value(self, i: int) -> float:
        """The value in force of parameter ``i`` (a figure: as of now; NaN when it has none yet)."""
        p = self.table[i]
        if p.group == FIGURE:
            return float(self.figures().get(FIGURES[p.id][2], math.nan))
        if p.group == ACTION:
            return 0.0
        if p.group == ENVELOPE:
            return float(getattr(self.fc, p.path[0]))
        return float(_lookup(p, self.design, self.ccfg, self.cfg))

    # --- setting --------------------------------------------------------------------------------

    def set(self, pid: str, value: float) -> SetResult:
        """Set parameter ``pid`` to ``value``: in force (a design: staged for the loop's next
        step), or refused with why, the old value kept."""
        with self._lock:
            i = self.index[pid]
            p = self.table[i]
            if p.read_only:
                return SetResult(False, self.value(i), f"{pid} is read-only")
            problem = p.check(value)
            if problem:
                return SetResult(False, self.value(i), f"{pid} {problem}")
            if p.group == ACTION:
                if value:
                    try:
                        self._save()
                    except (OSError, ConfigError) as e:
                        return SetResult(False, 0.0, f"save failed: {e}")
                return SetResult(True, value)
            if p.group == ENVELOPE:
                fc = dataclasses.replace(self.fc, **{p.path[0]: float(value)})
                why = self.on_flight_config(fc)
                if why:
                    return SetResult(False, self.value(i), f"{pid}={value:g} refused: {why}")
                self.fc = fc
                self.changed.add(pid)
                return SetResult(True, self.value(i))
            t0 = time.perf_counter()
            ccfg = _with(self.ccfg, p, value)
            try:
                check_controller(self.cfg.path, dataclasses.asdict(ccfg))
            except ConfigError as e:
                return SetResult(False, self.value(i), f"{pid}: {e.problem}")
            try:
                d = design(self.cfg.vehicle, ccfg, self.kind, analyse=False)
            except (ValueError, ArithmeticError, RuntimeError) as e:   # a solver that gives up
                return SetResult(False, self.value(i), f"{pid}: no design: {e}")
            problems = closed_loop_problems(d)
            design_s = time.perf_counter() - t0
            if problems:
                return SetResult(False, self.value(i), f"{pid}={value:g} refused: {problems[0]}",
                                 design_s=design_s)
            staged = self.controller.stage(d, ccfg)
            self.ccfg, self.design = ccfg, d
            self.changed.add(pid)
            return SetResult(True, self.value(i), staged=staged, design_s=design_s)

    # --- saving ---------------------------------------------------------------------------------

    def save(self) -> str:
        """Write the values set in flight to the vehicle file; returns what it did."""
        with self._lock:
            return self._save()

    def _save(self) -> str:
        if not self.changed:
            return "nothing set in flight: the vehicle file is left as it is"
        path = self.cfg.path
        doc = tomlkit.parse(path.read_text(encoding="utf-8"))
        controller = doc.setdefault("controller", tomlkit.table())
        for pid in sorted(self.changed):
            p = self.table[self.index[pid]]
            v = self.value(self.index[pid])
            if p.group == ENVELOPE:
                doc.setdefault("flight", tomlkit.table())[p.source.split(".")[-1]] = v
            elif p.path[0] == "poles":
                loop = p.path[1]
                spec = self.ccfg.poles[loop]
                poles = controller.setdefault("poles", tomlkit.table())
                t = tomlkit.inline_table()
                t.update({"zeta": float(spec.zeta), "wn": float(spec.wn_rad_s)})
                poles[loop] = t
            elif p.group == DESIGN:
                lqr = controller.setdefault("lqr", tomlkit.table())
                table = lqr.setdefault(p.source.split(".")[2], tomlkit.inline_table())
                table[p.path[1]] = v
            elif p.group == LIMIT:
                controller.setdefault("limits", tomlkit.table())[p.source.split(".")[-1]] = v
        atomic_write_text(path, tomlkit.dumps(doc))
        said = f"wrote {', '.join(sorted(self.changed))} to {path}"
        if "gains" in doc:
            # Stored gains would now be stale: store the design that flies, for the file as written.
            from .config import load_config
            write_gains(load_config(path), self.design)
            said += " (and its [gains] table, the design in force)"
        return said


def _resolved_poles(d: Design, ccfg) -> dict[str, LoopSpec]:
    spec = d.spec.get("poles") or {}
    out = {}
    for loop, default in DEFAULT_POLES.items():
        s = spec.get(loop)
        out[loop] = LoopSpec(float(s["zeta"]), float(s["wn"])) if s else ccfg.poles.get(loop, default)
    return out


def _lookup(p: ParamSpec, d: Design, ccfg, cfg: Config) -> float:
    """The value in force of a design or limit parameter: what design ``d`` was made from (its
    spec, every default resolved), else the [controller] value or the design's default."""
    head = p.path[0]
    if head == "poles":
        return getattr(_resolved_poles(d, ccfg)[p.path[1]], p.path[2])
    if head in ("max_state", "max_integral"):
        name = p.path[1] if head == "max_state" else f"int_{p.path[1]}"
        got = (d.spec.get("max_state") or {}).get(name)
        if got is not None:
            return got
        explicit = getattr(ccfg, head).get(p.path[1])
        return explicit if explicit is not None else (DEFAULT_MAX_STATE if head == "max_state"
                                                      else DEFAULT_MAX_INTEGRAL)[p.path[1]]
    if head == "max_input":
        got = (d.spec.get("max_input") or {}).get(p.path[1])
        if got is not None:
            return got
        return ccfg.max_input.get(p.path[1], default_max_input(cfg.vehicle, (p.path[1],), ccfg)[p.path[1]])
    return getattr(ccfg, head)


def _with(ccfg, p: ParamSpec, value: float):
    """``ccfg`` with parameter ``p`` at ``value`` (a pole: the loop's pair as in force, one of
    them new; a Bryson limit: that entry made explicit; a limit: the field)."""
    head = p.path[0]
    if head == "poles":
        poles = dict(ccfg.poles)
        for loop, default in DEFAULT_POLES.items():
            poles.setdefault(loop, default)
        poles[p.path[1]] = dataclasses.replace(poles[p.path[1]], **{p.path[2]: float(value)})
        return dataclasses.replace(ccfg, poles=poles)
    if head in ("max_state", "max_input", "max_integral"):
        return dataclasses.replace(ccfg, **{head: {**getattr(ccfg, head), p.path[1]: float(value)}})
    return dataclasses.replace(ccfg, **{head: float(value)})
