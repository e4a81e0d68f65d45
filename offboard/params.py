"""The parameters `offboard run` serves over the MAVLink parameter protocol: ids, units, ranges,
meanings, wire types; derived from the [controller] schema of :mod:`offboard.config` and the
[flight] envelope's (:class:`offboard.envelope.FlightConfig`).

Each tunable parameter stands for one TOML key of the vehicle file (``source``): its kind and
checks, hence its range, are that key's (:func:`offboard.config.key` metadata, the bounds its
checks carry), so the file and the ground station refuse the same values. Besides those:
read-only figures of the running flight, and ``OFB_SAVE`` (write the values set in flight to the
vehicle file).

Which parameters a process serves is fixed when it starts (:func:`params_for`): those of the
design kind it flies, over that design's states and inputs; the parameter protocol wants a set
that does not change for the life of the component. Ids are at most 16 characters, all with
the prefix :data:`PREFIX`. INT32 values travel bytewise in PARAM_VALUE's float field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, as PX4 does): offboard.link.param_server's
``encode`` and ``decode``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .config import (DESIGN_KINDS, INPUT_NAMES, INTEGRAL_NAMES, POLE_LOOPS, STATE_NAMES, Check, ControllerConfig,
                     LoopSpec, bounds, keys_of)
from .controller import UNITS
from .envelope import FlightConfig
from .link.param_server import INT32, REAL32, TYPE_NAMES

PREFIX = "OFB_"
MAX_ID_LEN = 16

# What each parameter group is (ParamSpec.group).
DESIGN, LIMIT, ENVELOPE, FIGURE, ACTION = "design", "limit", "envelope", "figure", "action"
POLE_KINDS = ("poles",)
LQR_KINDS = tuple(k for k in DESIGN_KINDS if k != "poles")

_LOOP_IDS = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW", "vertical": "VER", "lateral": "LAT",
             "longitudinal": "LON"}
_LOOP_WORDS = {"roll": "roll attitude loop", "pitch": "pitch attitude loop", "yaw": "yaw loop",
               "vertical": "height loop", "lateral": "sideways position loop (outer pair of the roll block)",
               "longitudinal": "forward position loop (outer pair of the pitch block)"}
_STATE_WORDS = {"x": "forward position", "y": "right position", "z": "down position", "phi": "roll",
                "theta": "pitch", "psi": "yaw", "vx": "forward speed", "vy": "right speed",
                "vz": "down speed", "p": "roll rate", "q": "pitch rate", "r": "yaw rate",
                "T": "collective thrust", "Mx": "roll torque", "My": "pitch torque", "Mz": "yaw torque"}
_PRETTY_UNITS = {"m": "m", "rad": "rad", "m_s": "m/s", "rad_s": "rad/s", "n": "N", "n_m": "N m"}
_INTEGRAL_UNITS = {"x": "m s", "y": "m s", "z": "m s", "psi": "rad s"}
# Unit of a ControllerConfig attribute, from its name's suffix (the project's units-in-names rule).
_SUFFIX_UNITS = (("_deg", "deg"), ("_dps", "deg/s"), ("_frac", "of max collective"), ("_rad_s", "rad/s"),
                 ("_m_s", "m/s"), ("_hz", "Hz"), ("_s", "s"))
_LIMIT_IDS = {"max_tilt_deg": "TILT_MAX", "max_rate_dps": "RATE_MAX", "min_thrust_frac": "THR_MIN",
              "max_thrust_frac": "THR_MAX"}
_ENVELOPE_IDS = {"max_tilt_deg": "ENV_TILT", "max_speed_m_s": "ENV_SPEED"}
_ENVELOPE_WORDS = {"max_tilt_deg": "flight envelope: a tilt beyond this stops the flight (failsafe)",
                   "max_speed_m_s": "flight envelope: a speed beyond this stops the flight (failsafe)"}
_LIMIT_WORDS = {"max_tilt_deg": "largest tilt the controller commands",
                "max_rate_dps": "largest body rate the controller commands",
                "min_thrust_frac": "least collective thrust commanded in flight",
                "max_thrust_frac": "most collective thrust commanded"}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its id, unit, range (``min`` excluded when ``min_exclusive``), meaning, wire
    type, the vehicle-file key it stands for (``source``, empty for figures and actions), the
    design kinds that have it, its group, and the checks a value must pass (the key's own)."""

    id: str
    unit: str
    min: float
    max: float
    meaning: str
    type: int = REAL32
    source: str = ""
    designs: tuple[str, ...] = DESIGN_KINDS
    group: str = DESIGN
    checks: tuple[Check, ...] = ()
    # Where the value sits in ControllerConfig: ("poles", loop, "zeta" | "wn_rad_s"),
    # (map attribute, name) for the Bryson limits, (attribute,) for a limit.
    path: tuple[str, ...] = ()

    @property
    def read_only(self) -> bool:
        return self.group == FIGURE

    def check(self, value: float) -> str | None:
        """Why ``value`` is refused (range, type, the key's checks), or None."""
        if not math.isfinite(value):
            return f"must be finite, got {value}"
        if self.type == INT32 and value != int(value):
            return f"must be an integer, got {value}"
        for c in self.checks:
            problem = c(value)
            if problem:
                return problem
        if value > self.max or value < self.min or (self.min_exclusive and value == self.min):
            return f"must be in {'(' if self.min_exclusive else '['}{self.min:g}, {self.max:g}], got {value:g}"
        return None

    min_exclusive: bool = False

    def as_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return x if math.isfinite(x) else None
        return {"id": self.id, "type": TYPE_NAMES[self.type], "unit": self.unit, "min": num(self.min),
                "max": num(self.max), "min_exclusive": self.min_exclusive, "meaning": self.meaning,
                "source": self.source, "designs": list(self.designs), "group": self.group,
                "read_only": self.read_only}


def _unit_of(attr: str) -> str:
    for suffix, unit in _SUFFIX_UNITS:
        if attr.endswith(suffix):
            return unit
    return ""


def _spec(pid: str, checks: tuple[Check, ...], **kw) -> ParamSpec:
    assert pid.startswith(PREFIX) and len(pid) <= MAX_ID_LEN, pid
    lo, hi, open_lo = bounds(checks)
    return ParamSpec(pid, min=lo, max=hi, min_exclusive=open_lo, checks=checks, **kw)


def _pole_params() -> list[ParamSpec]:
    out = []
    fields = {f.name: k for f, k in keys_of(LoopSpec)}
    for loop in POLE_LOOPS:
        for attr, suffix, word in (("zeta", "ZETA", "damping ratio"), ("wn_rad_s", "WN", "natural frequency")):
            k = fields[attr]
            out.append(_spec(f"{PREFIX}{_LOOP_IDS[loop]}_{suffix}", k.field.checks, unit=_unit_of(attr),
                             meaning=f"{word} of the {_LOOP_WORDS[loop]} (pole placement)",
                             source=f"controller.poles.{loop}.{k.toml or attr}", designs=POLE_KINDS,
                             path=("poles", loop, attr)))
    return out


def _bryson_params() -> list[ParamSpec]:
    out = []
    keys = {f.name: k for f, k in keys_of(ControllerConfig)}
    for attr, tag, names, what in (("max_state", "MAXS", STATE_NAMES, "largest acceptable excursion of the"),
                                   ("max_input", "MAXU", INPUT_NAMES, "largest acceptable deviation of the"),
                                   ("max_integral", "MAXI", INTEGRAL_NAMES, "largest acceptable integral of the")):
        k = keys[attr]
        assert tuple(k.parse.names) == tuple(names)
        for name in names:
            if attr == "max_integral":
                unit, word = _INTEGRAL_UNITS[name], f"{_STATE_WORDS[name]} error"
            elif name in ("phi", "theta") and attr == "max_input":
                unit, word = "rad", f"{_STATE_WORDS[name]} setpoint"
            elif name in ("p", "q", "r") and attr == "max_input":
                unit, word = "rad/s", f"{_STATE_WORDS[name]} setpoint"
            else:
                unit, word = _PRETTY_UNITS[UNITS[name]], _STATE_WORDS[name]
            out.append(_spec(f"{PREFIX}{tag}_{name.upper()}", (k.parse.check,), unit=unit,
                             meaning=f"LQR weight (Bryson's rule): {what} {word}",
                             source=f"controller.{k.section}.{k.toml or attr}.{name}", designs=LQR_KINDS,
                             path=(attr, name)))
    return out


def _limit_params() -> list[ParamSpec]:
    out = []
    for f, k in keys_of(ControllerConfig):
        if k.section == "limits":
            out.append(_spec(f"{PREFIX}{_LIMIT_IDS[f.name]}", k.field.checks, unit=_unit_of(f.name),
                             meaning=_LIMIT_WORDS[f.name], source=f"controller.limits.{k.toml or f.name}",
                             group=LIMIT, path=(f.name,)))
    return out


def _envelope_params() -> list[ParamSpec]:
    out = []
    for f, k in keys_of(FlightConfig):
        if f.name in _ENVELOPE_IDS:
            out.append(_spec(f"{PREFIX}{_ENVELOPE_IDS[f.name]}", k.field.checks, unit=_unit_of(f.name),
                             meaning=_ENVELOPE_WORDS[f.name], source=f"flight.{k.toml or f.name}", group=ENVELOPE,
                             path=(f.name,)))
    return out


# Read-only figures of the running flight: id -> (unit, meaning, offboard.flight.Flight.figures key).
FIGURES = {
    f"{PREFIX}LOOP_HZ": ("Hz", "control steps a second in flight, over the last second or more (read-only)",
                         "loop_hz"),
    f"{PREFIX}LAT_P99": ("ms", "state arrival to setpoint sent, 99th percentile of the last 2000 steps (read-only)",
                         "latency_ms_p99"),
    f"{PREFIX}POS_RMS": ("m", "RMS position error while tracking the trajectory (read-only)", "track_rms_m"),
}
SAVE_ID = f"{PREFIX}SAVE"


def _other_params() -> list[ParamSpec]:
    out = [ParamSpec(pid, unit, 0.0, math.inf, meaning, group=FIGURE) for pid, (unit, meaning, _) in FIGURES.items()]
    out.append(ParamSpec(SAVE_ID, "", 0.0, 1.0, "set to 1: write the values set in flight to the vehicle file "
                         "(atomically, comments kept); reads 0", type=INT32, group=ACTION))
    return out


def all_params() -> tuple[ParamSpec, ...]:
    """Every parameter any process may serve (each design kind's), in the served order."""
    return tuple(_pole_params() + _bryson_params() + _limit_params() + _envelope_params() + _other_params())


def params_for(kind: str, states: tuple[str, ...], inputs: tuple[str, ...]) -> tuple[ParamSpec, ...]:
    """The fixed set a process flying design ``kind`` over ``states`` (its integrators included)
    and ``inputs`` serves."""
    out = []
    for p in all_params():
        if kind not in p.designs:
            continue
        if p.path and p.path[0] == "max_state" and p.path[1] not in states:
            continue
        if p.path and p.path[0] == "max_integral" and f"int_{p.path[1]}" not in states:
            continue
        if p.path and p.path[0] == "max_input" and p.path[1] not in inputs:
            continue
        out.append(p)
    return tuple(out)


def markdown_table(params: tuple[ParamSpec, ...] | None = None) -> str:
    """The README's table of every parameter."""
    rows = ["| id | type | unit | range | meaning | designs |", "|---|---|---|---|---|---|"]
    for p in params or all_params():
        lo = f"{'(' if p.min_exclusive else '['}{p.min:g}"
        rng = f"{lo}, {p.max:g}]".replace("inf]", "inf)")
        designs = "all" if p.designs == DESIGN_KINDS else ", ".join(p.designs)
        rows.append(f"| `{p.id}` | {TYPE_NAMES[p.type]} | {p.unit} | {rng} | {p.meaning} | {designs} |")
    return "\n".join(rows)
