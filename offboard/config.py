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

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (Ubuntu 22.04, Jetson companions): the same parser, from PyPI
    import tomli as tomllib

DESIGN_KINDS = ("poles", "lqr", "dlqr", "lqi", "rates", "attitude")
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


@dataclass(frozen=True)
class Field:
    """One key of a table: its kind, whether it is required, its default, and extra checks."""

    kind: str  # "float", "int", "str", "bool", "vec3", "floats", "table", "any"
    required: bool = False
    default: Any = None
    checks: tuple[Check, ...] = ()


def positive(v: Any) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def non_negative(v: Any) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"


def one_of(*choices: str) -> Check:
    def check(v: Any) -> str | None:
        return None if v in choices else f"must be one of {', '.join(map(repr, choices))}, got {v!r}"

    return check


def all_positive(v: Any) -> str | None:
    return None if all(x > 0 for x in v) else f"every entry must be > 0, got {list(v)}"


def in_range(lo: float, hi: float) -> Check:
    def check(v: Any) -> str | None:
        return None if lo <= v <= hi else f"must be in [{lo}, {hi}], got {v}"

    return check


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


# --- the typed result -------------------------------------------------------------------------


@dataclass(frozen=True)
class Rotor:
    """One rotor: position in the body FRD frame (m) and spin (+1 CCW seen from above, -1 CW)."""

    forward_m: float
    right_m: float
    spin: int


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters, SI units, body frame FRD."""

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    arm_length_m: float
    torque_coefficient_m: float
    max_rotor_thrust_n: float
    geometry: str
    gravity_m_s2: float = 9.80665
    motor_time_constant_s: float = 0.02
    rotors: tuple[Rotor, ...] = ()
    # Linear drag (seed 000's external r and n): force -k v on the world velocity, torque -k omega
    # on the body rates. Zero (the seed's drag-free model) when the file has no drag keys.
    drag_linear_n_per_m_s: float = 0.0
    drag_rotational_nm_per_rad_s: float = 0.0

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2


@dataclass(frozen=True)
class LoopSpec:
    zeta: float
    wn_rad_s: float


@dataclass(frozen=True)
class ControllerConfig:
    """What to design and how fast the loop runs."""

    design: str = "lqr"
    rate_hz: float = 250.0
    # The rates and attitude designs with integral action (LQI) on x, y, z (and psi for rates);
    # the thrust-torque family has its own kind for that ("lqi").
    integral: bool = False
    # The flight stack's inner loop as a first-order lag (s) in the rates / attitude design: how
    # long its measured body rates (attitude) take to follow a setpoint. 0: ideal (the seed's).
    rate_lag_s: float = 0.0
    attitude_lag_s: float = 0.0
    # The estimate as fed back (offboard.estimate): the time constant (s) that takes the reported
    # velocity's slow part from the position (0: off), and the position jump (m) that counts as
    # an estimator reset (0: off).
    velocity_bias_tau_s: float = 0.0
    estimate_jump_m: float = 0.0
    # Estimate the normalised hover thrust in flight (offboard.hover_thrust) and map newtons to
    # the wire's thrust through it (rates and attitude modes).
    hover_thrust_estimate: bool = False
    poles: Mapping[str, LoopSpec] = field(default_factory=dict)
    max_state: Mapping[str, float] = field(default_factory=dict)
    max_input: Mapping[str, float] = field(default_factory=dict)
    max_integral: Mapping[str, float] = field(default_factory=dict)
    q: Mapping[str, float] = field(default_factory=dict)
    r: Mapping[str, float] = field(default_factory=dict)
    max_tilt_deg: float = 35.0
    max_rate_dps: float = 220.0
    min_thrust_frac: float = 0.05
    max_thrust_frac: float = 0.95


@dataclass(frozen=True)
class Config:
    path: Path
    vehicle: VehicleParams
    controller: ControllerConfig
    gains: Mapping[str, Any] | None
    raw: Mapping[str, Any]


POLE_LOOPS = ("roll", "pitch", "yaw", "vertical", "lateral", "longitudinal")
# Names accepted in max_state / q (12-state design, plus the reduced designs' states).
STATE_NAMES = ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "p", "q", "r")
INPUT_NAMES = ("T", "Mx", "My", "Mz", "p", "q", "r", "phi", "theta")
INTEGRAL_NAMES = ("x", "y", "z", "psi")

VEHICLE_SCHEMA = {
    "name": Field("str", default=""),
    "mass": Field("float", required=True, checks=(positive,)),
    "inertia": Field("vec3", required=True, checks=(all_positive,)),
    "arm_length": Field("float", required=True, checks=(positive,)),
    "torque_coefficient": Field("float", required=True, checks=(non_negative,)),
    "max_rotor_thrust": Field("float", required=True, checks=(positive,)),
    "geometry": Field("str", default="x", checks=(one_of(*GEOMETRIES, "custom"),)),
    "gravity": Field("float", default=9.80665, checks=(positive,)),
    "motor_time_constant": Field("float", default=0.02, checks=(non_negative,)),
    "drag_linear": Field("float", default=0.0, checks=(non_negative,)),         # N/(m/s)
    "drag_rotational": Field("float", default=0.0, checks=(non_negative,)),     # N m/(rad/s)
    "rotors": Field("any"),
}

CONTROLLER_SCHEMA = {
    "design": Field("str", default="lqr", checks=(one_of(*DESIGN_KINDS),)),
    "rate_hz": Field("float", default=250.0, checks=(in_range(MIN_RATE_HZ, MAX_RATE_HZ),)),
    "integral": Field("bool", default=False),
    "rate_lag_s": Field("float", default=0.0, checks=(in_range(0.0, 1.0),)),
    "attitude_lag_s": Field("float", default=0.0, checks=(in_range(0.0, 1.0),)),
    "velocity_bias_tau_s": Field("float", default=0.0, checks=(non_negative,)),
    "estimate_jump_m": Field("float", default=0.0, checks=(non_negative,)),
    "hover_thrust_estimate": Field("bool", default=False),
    "poles": Field("table", default=None),
    "lqr": Field("table", default=None),
    "limits": Field("table", default=None),
}

LQR_SCHEMA = {
    "max_state": Field("table", default=None),
    "max_input": Field("table", default=None),
    "max_integral": Field("table", default=None),
    "q": Field("table", default=None),
    "r": Field("table", default=None),
}

LIMITS_SCHEMA = {
    "max_tilt_deg": Field("float", default=35.0, checks=(in_range(1.0, 89.0),)),
    "max_rate_dps": Field("float", default=220.0, checks=(positive,)),
    "min_thrust_frac": Field("float", default=0.05, checks=(in_range(0.0, 1.0),)),
    "max_thrust_frac": Field("float", default=0.95, checks=(in_range(0.0, 1.0),)),
}

LOOP_SCHEMA = {
    "zeta": Field("float", required=True, checks=(positive,)),
    "wn": Field("float", required=True, checks=(positive,)),
}


def _rotors(path: Path, raw: Any) -> tuple[Rotor, ...]:
    if not isinstance(raw, list) or len(raw) < 4:
        raise ConfigError(path, "vehicle.rotors", "must be a list of at least 4 tables "
                          "{ forward = m, right = m, spin = 1 | -1 }")
    schema = {"forward": Field("float", required=True), "right": Field("float", required=True),
              "spin": Field("int", required=True, checks=(lambda s: None if s in (-1, 1) else
                                                          f"must be 1 (CCW) or -1 (CW), got {s}",))}
    out = []
    for i, r in enumerate(raw):
        t = check_table(path, f"vehicle.rotors[{i}]", r, schema)
        out.append(Rotor(t["forward"], t["right"], t["spin"]))
    return tuple(out)


def parse_vehicle(path: Path, table: Any) -> VehicleParams:
    v = check_table(path, "vehicle", table, VEHICLE_SCHEMA)
    rotors: tuple[Rotor, ...] = ()
    if v["geometry"] == "custom":
        if v["rotors"] is None:
            raise ConfigError(path, "vehicle.rotors", 'missing (required when geometry = "custom")')
        rotors = _rotors(path, v["rotors"])
    elif v["rotors"] is not None:
        raise ConfigError(path, "vehicle.rotors", f'only allowed with geometry = "custom", '
                          f'not {v["geometry"]!r}')
    params = VehicleParams(
        mass_kg=v["mass"], inertia_kg_m2=v["inertia"], arm_length_m=v["arm_length"],
        torque_coefficient_m=v["torque_coefficient"], max_rotor_thrust_n=v["max_rotor_thrust"],
        geometry=v["geometry"], gravity_m_s2=v["gravity"],
        motor_time_constant_s=v["motor_time_constant"], rotors=rotors,
        drag_linear_n_per_m_s=v["drag_linear"], drag_rotational_nm_per_rad_s=v["drag_rotational"])
    n_rotors = len(rotors) if rotors else 4
    total = n_rotors * params.max_rotor_thrust_n
    if total <= params.hover_thrust_n:
        raise ConfigError(path, "vehicle.max_rotor_thrust",
                          f"too small to hover: {n_rotors} x {params.max_rotor_thrust_n} N = {total:.3g} N "
                          f"<= weight m g = {params.hover_thrust_n:.3g} N")
    return params


def parse_controller(path: Path, table: Any) -> ControllerConfig:
    c = check_table(path, "controller", table or {}, CONTROLLER_SCHEMA)
    poles: dict[str, LoopSpec] = {}
    if c["poles"] is not None:
        loops = check_table(path, "controller.poles", c["poles"], {n: Field("table") for n in POLE_LOOPS})
        for name, spec in loops.items():
            if spec is not None:
                s = check_table(path, f"controller.poles.{name}", spec, LOOP_SCHEMA)
                poles[name] = LoopSpec(s["zeta"], s["wn"])
    lqr = check_table(path, "controller.lqr", c["lqr"] or {}, LQR_SCHEMA)
    limits = check_table(path, "controller.limits", c["limits"] or {}, LIMITS_SCHEMA)
    if limits["min_thrust_frac"] >= limits["max_thrust_frac"]:
        raise ConfigError(path, "controller.limits.min_thrust_frac",
                          f"must be below max_thrust_frac ({limits['max_thrust_frac']})")
    return ControllerConfig(
        design=c["design"], rate_hz=c["rate_hz"], integral=c["integral"],
        rate_lag_s=c["rate_lag_s"], attitude_lag_s=c["attitude_lag_s"],
        velocity_bias_tau_s=c["velocity_bias_tau_s"], estimate_jump_m=c["estimate_jump_m"],
        hover_thrust_estimate=c["hover_thrust_estimate"], poles=poles,
        max_state=check_number_map(path, "controller.lqr.max_state", lqr["max_state"], STATE_NAMES),
        max_input=check_number_map(path, "controller.lqr.max_input", lqr["max_input"], INPUT_NAMES),
        max_integral=check_number_map(path, "controller.lqr.max_integral", lqr["max_integral"],
                                      INTEGRAL_NAMES),
        q=check_number_map(path, "controller.lqr.q", lqr["q"], STATE_NAMES + tuple(
            f"int_{n}" for n in INTEGRAL_NAMES), non_negative),
        r=check_number_map(path, "controller.lqr.r", lqr["r"], INPUT_NAMES),
        **limits)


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
