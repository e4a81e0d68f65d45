"""Vehicle and controller configuration: TOML files, validated.

One file describes one vehicle and how to control it. Sections:

- ``[vehicle]``: the physical parameters the model and the simulator share (SI units, FRD body).
- ``[controller]``: design kind, loop rate, pole specs or Bryson limits, command limits.
- ``[gains]``: gains stored by ``offboard tune --write`` (optional).
- Any other top-level table (``[sim]``, ``[flight]``, ...) belongs to the program that reads it
  and is validated there with the same helpers (:func:`check_table`).

Every problem is reported as one :class:`ConfigError` naming the file, the key and what is wrong;
the CLI prints it and exits with status 2.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (Ubuntu 22.04, Jetson companions): the same parser, from PyPI
    import tomli as tomllib

# The design kinds each output mode (offboard.state.MODES) flies: the wrench designs give thrust
# and torques, the reduced designs their own setpoints. The one list of kinds.
DESIGN_FOR_MODE = {"thrust-torque": ("poles", "lqr", "dlqr", "lqi"), "rates": ("rates",),
                   "attitude": ("attitude",)}
DESIGN_KINDS = tuple(k for kinds in DESIGN_FOR_MODE.values() for k in kinds)
GEOMETRIES = ("plus", "x")
# Bounds of the loop rate (Hz): the link and the simulator are built for 1 kHz.
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1000.0
# Top-level tables a vehicle file may hold; each is validated by the module that reads it.
SECTIONS = ("vehicle", "controller", "gains", "flight", "sim", "robust")


class ConfigError(Exception):
    """A configuration problem: which file, which key, what is wrong."""

    def __init__(self, path: str | Path, key: str, problem: str):
        self.path = str(path)
        self.key = key
        self.problem = problem
        super().__init__(f"{self.path}: {key}: {problem}" if key else f"{self.path}: {problem}")


# --- a small schema checker -------------------------------------------------------------------

Check = Callable[[Any], "str | None"]
# A parser for a key whose value needs more than a kind and checks: (file, full key, value as
# check_table left it, None when absent) -> the dataclass attribute's value.
Parse = Callable[[Path, str, Any], Any]


@dataclass(frozen=True)
class Field:
    """One key of a table: its kind, whether it is required, its default, and extra checks."""

    kind: str  # "float", "int", "str", "bool", "vec3", "floats", "table", "any"
    required: bool = False
    default: Any = None
    checks: tuple[Check, ...] = ()


# The metadata entry of a dataclass field that is a TOML key (see :func:`key`).
KEY_METADATA = "offboard.config.key"


@dataclass(frozen=True)
class Key:
    """What a dataclass field says about its TOML key: the key's name in the file (``toml``), the
    sub-table it sits in (``section``, e.g. ``limits`` for ``[controller.limits]``), how it is
    checked (``field``) and, when a kind is not enough, how it is parsed (``parse``)."""

    field: Field
    toml: str | None = None
    section: str | None = None
    parse: Parse | None = None


def key(kind: str, default: Any = dataclasses.MISSING, *checks: Check, toml: str | None = None,
        section: str | None = None, parse: Parse | None = None) -> Any:
    """A dataclass field that is also a TOML key: its kind, default, checks, TOML name (default:
    the attribute's) and sub-table, in one place. No default: the key is required. A dict default
    is copied for each instance. ``parse`` is given None for an absent key and returns the
    attribute's value. :func:`table_schema` and :func:`parse_table` read it back."""
    required = default is dataclasses.MISSING
    mutable = isinstance(default, dict)
    in_file = None if required or mutable or parse is not None else default
    spec = Key(Field(kind, required, in_file, tuple(checks)), toml, section, parse)
    extra: dict[str, Any] = {}
    if mutable:
        extra["default_factory"] = lambda: dict(default)
    elif not required:
        extra["default"] = default
    return dataclasses.field(metadata={KEY_METADATA: spec}, **extra)


def keys_of(cls: type) -> list[tuple[dataclasses.Field, Key]]:
    """The (dataclass field, :class:`Key`) pairs of ``cls``'s TOML keys, in field order."""
    return _keys(cls)


def _keys(cls: type) -> list[tuple[dataclasses.Field, Key]]:
    return [(f, f.metadata[KEY_METADATA]) for f in dataclasses.fields(cls) if KEY_METADATA in f.metadata]


def table_schema(cls: type, section: str | None = None, extra: Mapping[str, Field] | None = None
                 ) -> dict[str, Field]:
    """The schema (TOML key -> :class:`Field`) of the table ``cls`` is parsed from, built from its
    fields' :func:`key` metadata: the keys of ``section`` (None: the table itself, where each
    sub-table is one ``table`` key), after the ``extra`` keys the file may hold but ``cls`` does
    not keep."""
    out: dict[str, Field] = dict(extra or {})
    for f, k in _keys(cls):
        if k.section == section:
            out[k.toml or f.name] = k.field
        elif section is None and k.section not in out:
            out[k.section] = Field("table")
    return out


def parse_table(cls: type, path: str | Path, prefix: str, table: Any,
                extra: Mapping[str, Field] | None = None) -> dict[str, Any]:
    """Check ``table`` (the file's ``[prefix]``) against ``cls``'s :func:`table_schema`, its
    sub-tables against theirs; return the attribute values of ``cls``: defaults filled in, each
    ``parse`` applied. Cross-key checks and building ``cls`` are the caller's."""
    path = Path(path)
    top = check_table(path, prefix, table, table_schema(cls, None, extra))
    sections: dict[str | None, dict[str, Any]] = {None: top}
    for _, k in _keys(cls):
        if k.section not in sections:
            sections[k.section] = check_table(path, f"{prefix}.{k.section}", top[k.section] or {},
                                              table_schema(cls, k.section))
    values: dict[str, Any] = {}
    for f, k in _keys(cls):
        name = k.toml or f.name
        value = sections[k.section][name]
        if k.parse is not None:
            value = k.parse(path, f"{prefix}.{k.section}.{name}" if k.section else f"{prefix}.{name}", value)
        elif value is None and f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        values[f.name] = value
    return values


def _bounded(check: Check, lo: float, hi: float, open_lo: bool = False) -> Check:
    """``check`` with the interval it admits kept on it (``bounds``: (lo, hi, lo excluded)), so
    that what reads the schema (offboard.params: ranges for a ground station) takes the limits
    from the check itself instead of a second copy."""
    check.bounds = (lo, hi, open_lo)
    return check


def positive(v: Any) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def non_negative(v: Any) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"


_bounded(positive, 0.0, math.inf, open_lo=True)
_bounded(non_negative, 0.0, math.inf)


def one_of(*choices: str) -> Check:
    def check(v: Any) -> str | None:
        return None if v in choices else f"must be one of {', '.join(map(repr, choices))}, got {v!r}"

    return check


def all_positive(v: Any) -> str | None:
    return None if all(x > 0 for x in v) else f"every entry must be > 0, got {list(v)}"


def in_range(lo: float, hi: float) -> Check:
    def check(v: Any) -> str | None:
        return None if lo <= v <= hi else f"must be in [{lo}, {hi}], got {v}"

    return _bounded(check, lo, hi)


def bounds(checks: tuple[Check, ...]) -> tuple[float, float, bool]:
    """The interval a value passing all ``checks`` lies in: (lo, hi, lo excluded); unbounded
    sides are -inf / inf."""
    lo, hi, open_lo = -math.inf, math.inf, False
    for c in checks:
        b = getattr(c, "bounds", None)
        if b is not None:
            if b[0] > lo or (b[0] == lo and b[2]):
                lo, open_lo = b[0], b[2]
            hi = min(hi, b[1])
    return lo, hi, open_lo


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _coerce(path: Path, key: str, kind: str, v: Any) -> Any:
    if kind == "float":
        if not _is_number(v):
            raise ConfigError(path, key, f"must be a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(v):
            raise ConfigError(path, key, f"must be finite, got {v}")
        return float(v)
    if kind == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(path, key, f"must be an integer, got {type(v).__name__} {v!r}")
        return v
    if kind == "str":
        if not isinstance(v, str):
            raise ConfigError(path, key, f"must be a string, got {type(v).__name__} {v!r}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(path, key, f"must be true or false, got {type(v).__name__} {v!r}")
        return v
    if kind in ("vec3", "floats"):
        if not isinstance(v, list) or not all(_is_number(x) for x in v):
            raise ConfigError(path, key, f"must be a list of numbers, got {v!r}")
        if kind == "vec3" and len(v) != 3:
            raise ConfigError(path, key, f"must have 3 entries, got {len(v)}")
        if not all(math.isfinite(x) for x in v):
            raise ConfigError(path, key, f"entries must be finite, got {v}")
        return tuple(float(x) for x in v)
    if kind == "table":
        if not isinstance(v, Mapping):
            raise ConfigError(path, key, f"must be a table, got {type(v).__name__} {v!r}")
        return dict(v)
    return v


def check_table(path: str | Path, prefix: str, table: Any, schema: Mapping[str, Field]) -> dict[str, Any]:
    """Validate ``table`` against ``schema``; return a dict with defaults filled in.

    Unknown keys, missing required keys, wrong types and failed checks raise :class:`ConfigError`
    naming ``prefix.key``.
    """
    path = Path(path)
    if not isinstance(table, Mapping):
        raise ConfigError(path, prefix, f"must be a table, got {type(table).__name__}")
    for key in table:
        if key not in schema:
            known = ", ".join(sorted(schema))
            raise ConfigError(path, f"{prefix}.{key}", f"unknown key (known keys: {known})")
    out: dict[str, Any] = {}
    for key, spec in schema.items():
        full = f"{prefix}.{key}"
        if key not in table:
            if spec.required:
                raise ConfigError(path, full, "missing (required)")
            out[key] = spec.default
            continue
        value = _coerce(path, full, spec.kind, table[key])
        for check in spec.checks:
            problem = check(value)
            if problem:
                raise ConfigError(path, full, problem)
        out[key] = value
    return out


def check_number_map(path: str | Path, prefix: str, table: Any, names: tuple[str, ...],
                     check: Check = positive) -> dict[str, float]:
    """A table of ``name = number`` whose names must come from ``names``."""
    schema = {n: Field("float", checks=(check,)) for n in names}
    raw = check_table(path, prefix, table or {}, schema)
    return {k: v for k, v in raw.items() if v is not None}


# --- the typed result: each dataclass field is its TOML key (kind, default, checks in one place) ----

POLE_LOOPS = ("roll", "pitch", "yaw", "vertical", "lateral", "longitudinal")
# Names accepted in max_state / q (12-state design, plus the reduced designs' states), in the
# order of the 12-state model z = [x y z, phi theta psi, vx vy vz, p q r] (offboard.model).
STATE_NAMES = ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "p", "q", "r")
INPUT_NAMES = ("T", "Mx", "My", "Mz", "p", "q", "r", "phi", "theta")
# The states an integral design integrates, and the names of their integrals.
INTEGRAL_NAMES = ("x", "y", "z", "psi")
INTEGRAL_STATES = tuple(f"int_{n}" for n in INTEGRAL_NAMES)


def _spin(s: Any) -> str | None:
    return None if s in (-1, 1) else f"must be 1 (CCW) or -1 (CW), got {s}"


def _as_given(path: Path, full: str, value: Any) -> Any:
    """Keep the value as the file gives it (None when absent): the table's parser decides."""
    return value


def number_map(names: tuple[str, ...], check: Check = positive) -> Parse:
    """A key holding a table of ``name = number`` with names from ``names`` (absent: empty); the
    parser keeps ``names`` and ``check`` for what reads the schema (offboard.params)."""
    def parse(path, full, value):
        return check_number_map(path, full, value, names, check)

    parse.names, parse.check = names, check
    return parse


@dataclass(frozen=True)
class Rotor:
    """One rotor: position in the body FRD frame (m) and spin (+1 CCW seen from above, -1 CW)."""

    forward_m: float = key("float", toml="forward")
    right_m: float = key("float", toml="right")
    spin: int = key("int", dataclasses.MISSING, _spin)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters, SI units, body frame FRD: the ``[vehicle]`` table."""

    mass_kg: float = key("float", dataclasses.MISSING, positive, toml="mass")
    inertia_kg_m2: tuple[float, float, float] = key("vec3", dataclasses.MISSING, all_positive, toml="inertia")
    arm_length_m: float = key("float", dataclasses.MISSING, positive, toml="arm_length")
    torque_coefficient_m: float = key("float", dataclasses.MISSING, non_negative, toml="torque_coefficient")
    max_rotor_thrust_n: float = key("float", dataclasses.MISSING, positive, toml="max_rotor_thrust")
    geometry: str = key("str", "x", one_of(*GEOMETRIES, "custom"))
    gravity_m_s2: float = key("float", 9.80665, positive, toml="gravity")
    motor_time_constant_s: float = key("float", 0.02, non_negative, toml="motor_time_constant")
    # Only with geometry = "custom" (parse_vehicle checks that and builds the Rotors).
    rotors: tuple[Rotor, ...] = key("any", (), parse=_as_given)
    # Linear drag (seed 000's external r and n): force -k v on the world velocity, torque -k omega
    # on the body rates. Zero (the seed's drag-free model) when the file has no drag keys.
    drag_linear_n_per_m_s: float = key("float", 0.0, non_negative, toml="drag_linear")
    drag_rotational_nm_per_rad_s: float = key("float", 0.0, non_negative, toml="drag_rotational")

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2


# Keys of [vehicle] that no VehicleParams field keeps (read from Config.raw where needed).
VEHICLE_EXTRA_KEYS = {"name": Field("str", default="")}


@dataclass(frozen=True)
class LoopSpec:
    """One second-order loop of the pole-placement design: ``{ zeta = .., wn = rad/s }``."""

    zeta: float = key("float", dataclasses.MISSING, positive)
    wn_rad_s: float = key("float", dataclasses.MISSING, positive, toml="wn")


def _poles(path: Path, full: str, raw: Any) -> dict[str, LoopSpec]:
    poles: dict[str, LoopSpec] = {}
    if raw is not None:
        loops = check_table(path, full, raw, {n: Field("table") for n in POLE_LOOPS})
        for name, spec in loops.items():
            if spec is not None:
                poles[name] = LoopSpec(**parse_table(LoopSpec, path, f"{full}.{name}", spec))
    return poles


@dataclass(frozen=True)
class ControllerConfig:
    """What to design and how fast the loop runs: the ``[controller]`` table and its
    ``[controller.lqr]`` and ``[controller.limits]`` sub-tables."""

    design: str = key("str", "lqr", one_of(*DESIGN_KINDS))
    rate_hz: float = key("float", 250.0, in_range(MIN_RATE_HZ, MAX_RATE_HZ))
    # The rates and attitude designs with integral action (LQI) on x, y, z (and psi for rates);
    # the thrust-torque family has its own kind for that ("lqi").
    integral: bool = key("bool", False)
    # The flight stack's inner loop as a first-order lag (s) in the rates / attitude design: how
    # long its measured body rates (attitude) take to follow a setpoint. 0: ideal (the seed's).
    rate_lag_s: float = key("float", 0.0, in_range(0.0, 1.0))
    attitude_lag_s: float = key("float", 0.0, in_range(0.0, 1.0))
    # The estimate as fed back (offboard.estimate): the time constant (s) that takes the reported
    # velocity's slow part from the position (0: off), and the position jump (m) that counts as
    # an estimator reset (0: off).
    velocity_bias_tau_s: float = key("float", 0.0, non_negative)
    estimate_jump_m: float = key("float", 0.0, non_negative)
    # Estimate the normalised hover thrust in flight (offboard.hover_thrust) and map newtons to
    # the wire's thrust through it (rates and attitude modes). On PX4 it is learnt from
    # MPC_THR_HOVER whatever this says (offboard.link.px4: that figure is only a setting).
    hover_thrust_estimate: bool = key("bool", False)
    poles: Mapping[str, LoopSpec] = key("table", {}, parse=_poles)
    max_state: Mapping[str, float] = key("table", {}, section="lqr", parse=number_map(STATE_NAMES))
    max_input: Mapping[str, float] = key("table", {}, section="lqr", parse=number_map(INPUT_NAMES))
    max_integral: Mapping[str, float] = key("table", {}, section="lqr", parse=number_map(INTEGRAL_NAMES))
    q: Mapping[str, float] = key("table", {}, section="lqr", parse=number_map(STATE_NAMES + INTEGRAL_STATES,
                                                                             non_negative))
    r: Mapping[str, float] = key("table", {}, section="lqr", parse=number_map(INPUT_NAMES))
    # PX4's own defaults (MPC_TILTMAX_AIR-like tilt, MC_*RATE_MAX): the one owner of these numbers
    # (sim_bridge's cascade takes them from here).
    max_tilt_deg: float = key("float", 35.0, in_range(1.0, 89.0), section="limits")
    max_rate_dps: float = key("float", 220.0, positive, section="limits")
    min_thrust_frac: float = key("float", 0.05, in_range(0.0, 1.0), section="limits")
    max_thrust_frac: float = key("float", 0.95, in_range(0.0, 1.0), section="limits")


@dataclass(frozen=True)
class Config:
    path: Path
    vehicle: VehicleParams
    controller: ControllerConfig
    gains: Mapping[str, Any] | None
    raw: Mapping[str, Any]


def _rotors(path: Path, raw: Any) -> tuple[Rotor, ...]:
    if not isinstance(raw, list) or len(raw) < 4:
        raise ConfigError(path, "vehicle.rotors", "must be a list of at least 4 tables "
                          "{ forward = m, right = m, spin = 1 | -1 }")
    return tuple(Rotor(**parse_table(Rotor, path, f"vehicle.rotors[{i}]", r)) for i, r in enumerate(raw))


def parse_vehicle(path: Path, table: Any) -> VehicleParams:
    v = parse_table(VehicleParams, path, "vehicle", table, VEHICLE_EXTRA_KEYS)
    if v["geometry"] == "custom":
        if v["rotors"] is None:
            raise ConfigError(path, "vehicle.rotors", 'missing (required when geometry = "custom")')
        v["rotors"] = _rotors(path, v["rotors"])
    elif v["rotors"] is not None:
        raise ConfigError(path, "vehicle.rotors", f'only allowed with geometry = "custom", '
                          f'not {v["geometry"]!r}')
    else:
        v["rotors"] = ()
    params = VehicleParams(**v)
    n_rotors = len(params.rotors) if params.rotors else 4
    total = n_rotors * params.max_rotor_thrust_n
    if total <= params.hover_thrust_n:
        raise ConfigError(path, "vehicle.max_rotor_thrust",
                          f"too small to hover: {n_rotors} x {params.max_rotor_thrust_n} N = {total:.3g} N "
                          f"<= weight m g = {params.hover_thrust_n:.3g} N")
    return params


def check_controller(path: Path, c: Mapping[str, Any]) -> None:
    """The checks across [controller] keys (``c``: attribute -> value), ConfigError on failure;
    also run on a value set in flight (offboard.params)."""
    if c["min_thrust_frac"] >= c["max_thrust_frac"]:
        raise ConfigError(path, "controller.limits.min_thrust_frac",
                          f"must be below max_thrust_frac ({c['max_thrust_frac']})")


def parse_controller(path: Path, table: Any) -> ControllerConfig:
    c = parse_table(ControllerConfig, path, "controller", table or {})
    check_controller(path, c)
    return ControllerConfig(**c)


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, "", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(path, "", "is a folder, not a vehicle file") from None
    except OSError as e:
        raise ConfigError(path, "", f"cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        line = e.object[:e.start].count(b"\n") + 1
        raise ConfigError(path, "", f"not UTF-8 text: byte 0x{e.object[e.start]:02x} on line {line} "
                          "(TOML files are UTF-8; save it as UTF-8)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "", f"not valid TOML: {e}") from None


def load_config(path: str | Path) -> Config:
    """Read and validate a vehicle file. Raises :class:`ConfigError`."""
    path = Path(path)
    raw = read_toml(path)
    for key in raw:
        if key not in SECTIONS:
            raise ConfigError(path, key, f"unknown table (known: {', '.join(SECTIONS)})")
    if "vehicle" not in raw:
        raise ConfigError(path, "vehicle", "missing (required table)")
    vehicle = parse_vehicle(path, raw["vehicle"])
    controller = parse_controller(path, raw.get("controller"))
    gains = raw.get("gains")
    if gains is not None and not isinstance(gains, Mapping):
        raise ConfigError(path, "gains", "must be a table")
    return Config(path=path, vehicle=vehicle, controller=controller, gains=gains, raw=raw)
