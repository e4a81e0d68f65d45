"""Reference trajectories: hover, waypoints, circle, figure-8, with analytic derivatives.

Every trajectory is sampled at time ``t_s`` (s since the trajectory started) and returns a
:class:`Reference` in the world NED frame: position (m), velocity (m/s), acceleration (m/s^2),
jerk (m/s^3), yaw (rad) and yaw rate (rad/s). The derivatives are analytic (no finite
differences); velocity and acceleration are continuous everywhere: moving trajectories ramp
their speed in and out with a quintic smooth step, so the feedforward the acceleration implies
(thrust and tilt) never jumps, and the jerk gives the tilt rate to feed forward.

Before ``t = 0`` a trajectory holds its first point, after ``duration_s`` its last one, at rest.

Shapes are built by :func:`load_trajectory` from a name (``hover``, ``circle``, ``figure8``)
or a waypoint file (``.toml`` or ``.csv``, format in :func:`load_waypoint_file`).
"""
from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from .config import ConfigError, Field, check_table, non_negative, one_of, positive, read_toml
from .frames import wrap_pi

TRAJECTORY_NAMES = ("hover", "circle", "figure8")
# Quintic smooth step: s(0) = 0, s(1) = 1, s' and s'' vanish at both ends, so a ramped rate
# has continuous first and second derivative.
PEAK_SMOOTHSTEP_SLOPE = 1.875
DEFAULT_MAX_YAW_RATE_RAD_S = math.radians(45.0)

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


@dataclass(frozen=True)
class Reference:
    """Where the vehicle should be at one instant; world NED frame, SI units."""

    position_ned_m: np.ndarray          # (3,)
    velocity_ned_m_s: np.ndarray        # (3,)
    accel_ned_m_s2: np.ndarray          # (3,)
    yaw_rad: float
    yaw_rate_rad_s: float = 0.0
    jerk_ned_m_s3: np.ndarray | None = None   # (3,) or None for zero: gives the feedforward tilt rate


class Trajectory(Protocol):
    """A reference as a function of time; ``duration_s`` is when it comes to rest at its end."""

    duration_s: float

    def sample(self, t_s: float) -> Reference: ...


# --- the quintic smooth step and its integral ----------------------------------------------------


def smoothstep(u: float) -> float:
    """s(u) = 10u^3 - 15u^4 + 6u^5 on [0, 1], clamped outside."""
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def smoothstep_d1(u: float) -> float:
    """ds/du = 30u^2 (1 - u)^2."""
    if u <= 0.0 or u >= 1.0:
        return 0.0
    return 30.0 * u * u * (1.0 - u) * (1.0 - u)


def smoothstep_d2(u: float) -> float:
    """d2s/du2 = 60u - 180u^2 + 120u^3."""
    if u <= 0.0 or u >= 1.0:
        return 0.0
    return u * (60.0 + u * (-180.0 + 120.0 * u))


def smoothstep_d3(u: float) -> float:
    """d3s/du3 = 60 - 360u + 360u^2."""
    if u <= 0.0 or u >= 1.0:
        return 0.0
    return 60.0 + u * (-360.0 + 360.0 * u)


def smoothstep_integral(u: float) -> float:
    """S(u) = integral of s from 0 to u = 2.5u^4 - 3u^5 + u^6 (S(1) = 1/2)."""
    u = min(max(u, 0.0), 1.0)
    return u ** 4 * (2.5 + u * (-3.0 + u))


# --- hover ------------------------------------------------------------------------------------------


class Hover:
    """Hold one point and heading for ``duration_s``."""

    def __init__(self, point_ned_m: Sequence[float], yaw_rad: float = 0.0, duration_s: float = 10.0):
        if not duration_s >= 0.0:
            raise ValueError(f"hover duration_s must be >= 0, got {duration_s}")
        self.point_ned_m = _vec3(point_ned_m, "point_ned_m")
        self.yaw_rad = wrap_pi(float(yaw_rad))
        self.duration_s = float(duration_s)
        self._ref = Reference(self.point_ned_m, _ZERO3, _ZERO3, self.yaw_rad, 0.0)

    def sample(self, t_s: float) -> Reference:
        return self._ref


# --- curves flown along a ramped phase: circle and figure-8 ------------------------------------------


@dataclass(frozen=True)
class PhaseProfile:
    """Phase angle theta(t) from 0 to ``total_rad``: the rate ramps from 0 to ``rate_rad_s`` in
    ``ramp_s`` (quintic), cruises, and ramps back to 0 in the last ``ramp_s``."""

    rate_rad_s: float
    total_rad: float
    ramp_s: float

    @classmethod
    def make(cls, rate_rad_s: float, total_rad: float, ramp_s: float) -> "PhaseProfile":
        if not (rate_rad_s > 0 and total_rad > 0 and ramp_s >= 0):
            raise ValueError(f"phase profile needs rate > 0, total > 0, ramp >= 0; got "
                             f"{rate_rad_s}, {total_rad}, {ramp_s}")
        # The two ramps cover rate * ramp_s of angle; a short path gets shorter ramps.
        return cls(rate_rad_s, total_rad, min(ramp_s, total_rad / rate_rad_s))

    @property
    def cruise_s(self) -> float:
        return self.total_rad / self.rate_rad_s - self.ramp_s

    @property
    def duration_s(self) -> float:
        return 2.0 * self.ramp_s + self.cruise_s

    def at(self, t_s: float) -> tuple[float, float, float, float]:
        """(theta rad, dtheta/dt rad/s, d2theta/dt2 rad/s^2, d3theta/dt3 rad/s^3)."""
        w, tr = self.rate_rad_s, self.ramp_s
        end = self.duration_s
        if t_s <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if t_s >= end:
            return self.total_rad, 0.0, 0.0, 0.0
        if t_s < tr:
            u = t_s / tr
            return (w * tr * smoothstep_integral(u), w * smoothstep(u), w * smoothstep_d1(u) / tr,
                    w * smoothstep_d2(u) / (tr * tr))
        if t_s <= tr + self.cruise_s:
            return 0.5 * w * tr + w * (t_s - tr), w, 0.0, 0.0
        u = (end - t_s) / tr
        return (self.total_rad - w * tr * smoothstep_integral(u), w * smoothstep(u),
                -w * smoothstep_d1(u) / tr, w * smoothstep_d2(u) / (tr * tr))


class _PhaseCurve:
    """A planar curve p(theta) at constant altitude flown along a :class:`PhaseProfile`."""

    def __init__(self, center_ned_m: np.ndarray, profile: PhaseProfile, yaw_rad: float):
        self.center_ned_m = center_ned_m
        self.profile = profile
        self.yaw_rad = wrap_pi(float(yaw_rad))
        self.duration_s = profile.duration_s

    def _shape(self, theta: float) -> tuple[float, ...]:
        """(n, e, dn, de, d2n, d2e, d3n, d3e): position relative to the center and its
        derivatives with respect to theta."""
        raise NotImplementedError

    def sample(self, t_s: float) -> Reference:
        th, w1, w2, w3 = self.profile.at(t_s)
        n, e, dn, de, ddn, dde, d3n, d3e = self._shape(th)
        c = self.center_ned_m
        pos = np.array([c[0] + n, c[1] + e, c[2]])
        vel = np.array([dn * w1, de * w1, 0.0])
        acc = np.array([ddn * w1 * w1 + dn * w2, dde * w1 * w1 + de * w2, 0.0])
        # Chain rule on p(theta(t)): p3 w1^3 + 3 p2 w1 w2 + p1 w3.
        jerk = np.array([d3n * w1 ** 3 + 3 * ddn * w1 * w2 + dn * w3,
                         d3e * w1 ** 3 + 3 * dde * w1 * w2 + de * w3, 0.0])
        return Reference(pos, vel, acc, self.yaw_rad, 0.0, jerk)


class Circle(_PhaseCurve):
    """A horizontal circle of ``radius_m`` about ``center_ned_m`` (its down is the altitude),
    flown north -> east (clockwise seen from above) for ``laps`` turns.

    Give the cruise ``speed_m_s`` or the ``period_s`` of one lap. The vehicle starts at phase
    ``start_phase_rad`` (0 = north of the center) and ramps in and out over ``ramp_s``.
    """

    def __init__(self, center_ned_m: Sequence[float], radius_m: float, speed_m_s: float | None = None,
                 period_s: float | None = None, laps: float = 1.0, ramp_s: float = 3.0,
                 yaw_rad: float = 0.0, start_phase_rad: float = 0.0):
        if not radius_m > 0:
            raise ValueError(f"circle radius_m must be > 0, got {radius_m}")
        rate = _phase_rate(speed_m_s, period_s, radius_m, "circle")
        super().__init__(_vec3(center_ned_m, "center_ned_m"), PhaseProfile.make(rate, 2 * math.pi * laps, ramp_s),
                         yaw_rad)
        self.radius_m = float(radius_m)
        self.start_phase_rad = float(start_phase_rad)

    def _shape(self, theta: float):
        a = theta + self.start_phase_rad
        r = self.radius_m
        c, s = math.cos(a), math.sin(a)
        return r * c, r * s, -r * s, r * c, -r * c, -r * s, r * s, -r * c


class Figure8(_PhaseCurve):
    """A horizontal figure-8 (lemniscate of Gerono) through ``center_ned_m``:
    north = L/2 sin(theta), east = W/2 sin(2 theta), for ``laps`` loops of period ``period_s``
    (or cruise ``speed_m_s`` at the crossing, its fastest point). Starts and ends at the center.
    """

    def __init__(self, center_ned_m: Sequence[float], length_m: float = 4.0, width_m: float = 2.0,
                 period_s: float | None = None, speed_m_s: float | None = None, laps: float = 1.0,
                 ramp_s: float = 3.0, yaw_rad: float = 0.0):
        if not (length_m > 0 and width_m > 0):
            raise ValueError(f"figure8 length_m and width_m must be > 0, got {length_m}, {width_m}")
        self.a_m = 0.5 * float(length_m)
        self.b_m = 0.5 * float(width_m)
        # Speed at the crossing: |dp/dtheta| = sqrt(a^2 + (2b)^2) per rad/s.
        lever = math.hypot(self.a_m, 2.0 * self.b_m)
        if period_s is None and speed_m_s is None:
            period_s = 12.0
        rate = _phase_rate(speed_m_s, period_s, lever, "figure8")
        super().__init__(_vec3(center_ned_m, "center_ned_m"), PhaseProfile.make(rate, 2 * math.pi * laps, ramp_s),
                         yaw_rad)

    def _shape(self, theta: float):
        a, b = self.a_m, self.b_m
        s1, c1 = math.sin(theta), math.cos(theta)
        s2, c2 = math.sin(2 * theta), math.cos(2 * theta)
        return a * s1, b * s2, a * c1, 2 * b * c2, -a * s1, -4 * b * s2, -a * c1, -8 * b * c2


def _phase_rate(speed_m_s: float | None, period_s: float | None, lever_m: float, what: str) -> float:
    if (speed_m_s is None) == (period_s is None):
        raise ValueError(f"{what}: give exactly one of speed_m_s and period_s")
    if speed_m_s is not None:
        if not speed_m_s > 0:
            raise ValueError(f"{what}: speed_m_s must be > 0, got {speed_m_s}")
        return float(speed_m_s) / lever_m
    if not period_s > 0:
        raise ValueError(f"{what}: period_s must be > 0, got {period_s}")
    return 2.0 * math.pi / float(period_s)


# --- waypoints ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Waypoint:
    """A point to fly to (NED, m) at up to ``speed_m_s``, the heading to reach there (``None``:
    keep the previous one) and how long to hold it."""

    position_ned_m: tuple[float, float, float]
    speed_m_s: float = 1.0
    yaw_rad: float | None = None
    hold_s: float = 0.0


@dataclass(frozen=True)
class _Segment:
    t0_s: float
    duration_s: float
    p0: np.ndarray
    dp: np.ndarray
    yaw0_rad: float
    dyaw_rad: float


class Waypoints:
    """Straight segments from ``start_ned_m`` through each waypoint, stopping at each one.

    Each segment is a minimum-jerk (quintic) move: zero velocity and acceleration at both ends,
    peak speed ``speed_m_s`` at mid-segment (duration 1.875 d / v), yaw turned the short way at
    no more than ``max_yaw_rate_rad_s``.
    """

    def __init__(self, start_ned_m: Sequence[float], waypoints: Sequence[Waypoint], start_yaw_rad: float = 0.0,
                 max_yaw_rate_rad_s: float = DEFAULT_MAX_YAW_RATE_RAD_S):
        if not waypoints:
            raise ValueError("waypoints: need at least one waypoint")
        p = _vec3(start_ned_m, "start_ned_m")
        yaw = wrap_pi(float(start_yaw_rad))
        t = 0.0
        segments: list[_Segment] = []
        for i, wp in enumerate(waypoints):
            if not wp.speed_m_s > 0:
                raise ValueError(f"waypoint {i}: speed_m_s must be > 0, got {wp.speed_m_s}")
            if not wp.hold_s >= 0:
                raise ValueError(f"waypoint {i}: hold_s must be >= 0, got {wp.hold_s}")
            target = _vec3(wp.position_ned_m, f"waypoint {i} position")
            dp = target - p
            dyaw = 0.0 if wp.yaw_rad is None else wrap_pi(wp.yaw_rad - yaw)
            dur = max(PEAK_SMOOTHSTEP_SLOPE * float(np.linalg.norm(dp)) / wp.speed_m_s,
                      PEAK_SMOOTHSTEP_SLOPE * abs(dyaw) / max_yaw_rate_rad_s)
            if dur > 0.0:
                segments.append(_Segment(t, dur, p, dp, yaw, dyaw))
                t += dur
            p, yaw = target, wrap_pi(yaw + dyaw)
            if wp.hold_s > 0.0:
                segments.append(_Segment(t, wp.hold_s, p, np.zeros(3), yaw, 0.0))
                t += wp.hold_s
        if not segments:
            segments.append(_Segment(0.0, 0.0, p, np.zeros(3), yaw, 0.0))
        self.segments = tuple(segments)
        self._starts = [s.t0_s for s in segments]
        self.duration_s = t
        self._end = Reference(p, _ZERO3, _ZERO3, yaw, 0.0)

    def sample(self, t_s: float) -> Reference:
        if t_s >= self.duration_s:
            return self._end
        seg = self.segments[max(0, bisect.bisect_right(self._starts, t_s) - 1)]
        u = (t_s - seg.t0_s) / seg.duration_s if seg.duration_s > 0 else 1.0
        s, ds, dds, d3s = smoothstep(u), smoothstep_d1(u), smoothstep_d2(u), smoothstep_d3(u)
        T = seg.duration_s
        return Reference(seg.p0 + seg.dp * s, seg.dp * (ds / T), seg.dp * (dds / (T * T)),
                         wrap_pi(seg.yaw0_rad + seg.dyaw_rad * s), seg.dyaw_rad * ds / T,
                         seg.dp * (d3s / (T * T * T)))


# --- waypoint files ------------------------------------------------------------------------------------

WAYPOINT_FILE_SCHEMA = {
    "frame": Field("str", default="start", checks=(one_of("start", "local"),)),
    "speed_m_s": Field("float", default=1.0, checks=(positive,)),
    "waypoints": Field("any", required=True),
}
WAYPOINT_SCHEMA = {
    "north_m": Field("float", required=True),
    "east_m": Field("float", required=True),
    "altitude_m": Field("float"),
    "speed_m_s": Field("float", checks=(positive,)),
    "yaw_deg": Field("float"),
    "hold_s": Field("float", default=0.0, checks=(non_negative,)),
}
CSV_COLUMNS = tuple(WAYPOINT_SCHEMA)


def load_waypoint_file(path: str | Path, start_ned_m: Sequence[float], altitude_m: float) -> list[Waypoint]:
    """Read waypoints from TOML or CSV. Raises :class:`ConfigError` (file, key, problem).

    TOML::

        frame = "start"        # "start": north/east relative to the start point, altitude above it
                               # "local": north/east in the local NED frame, altitude above its origin
        speed_m_s = 1.0        # default for every waypoint
        [[waypoints]]
        north_m = 2.0
        east_m = 0.0
        altitude_m = 2.0       # optional, default: the flight altitude
        speed_m_s = 0.5        # optional: peak speed of the segment that ends here
        yaw_deg = 90           # optional: heading on arrival (default: keep)
        hold_s = 1.0           # optional: wait here

    CSV: a header row naming some of ``north_m,east_m,altitude_m,speed_m_s,yaw_deg,hold_s``
    (north_m and east_m required), one waypoint per row, frame "start", lines starting with #
    ignored, empty cells take the default.
    """
    start = _vec3(start_ned_m, "start_ned_m")
    if str(path).lower().startswith(INLINE_WAYPOINTS):
        keyed, frame, speed = parse_inline_waypoints(str(path)), "start", 1.0
        path = Path("--trajectory")
    elif Path(path).suffix.lower() == ".toml":
        path = Path(path)
        table = check_table(path, "trajectory", read_toml(path), WAYPOINT_FILE_SCHEMA)
        rows = table["waypoints"]
        if not isinstance(rows, list) or not rows:
            raise ConfigError(path, "waypoints", "must be a non-empty array of tables [[waypoints]]")
        keyed = [(f"waypoints[{i}]", r) for i, r in enumerate(rows)]
        frame, speed = table["frame"], table["speed_m_s"]
    elif Path(path).suffix.lower() == ".csv":
        path = Path(path)
        keyed = _read_waypoint_csv(path)
        frame, speed = "start", 1.0
    else:
        raise ConfigError(path, "", "a waypoint file must end in .toml or .csv")
    out = []
    for key, row in keyed:
        w = check_table(path, key, row, WAYPOINT_SCHEMA)
        alt = altitude_m if w["altitude_m"] is None else w["altitude_m"]
        if frame == "start":
            pos = (start[0] + w["north_m"], start[1] + w["east_m"], start[2] - alt)
        else:
            pos = (w["north_m"], w["east_m"], -alt)
        out.append(Waypoint(pos, speed if w["speed_m_s"] is None else w["speed_m_s"],
                            None if w["yaw_deg"] is None else math.radians(w["yaw_deg"]), w["hold_s"]))
    return out


# Waypoints on the command line: "waypoints:N,E,ALT[,HOLD_S];N,E,ALT..." (m north, m east, m above
# the start point, s to hold), the start frame, default speed.
INLINE_WAYPOINTS = "waypoints:"
INLINE_COLUMNS = ("north_m", "east_m", "altitude_m", "hold_s")


def parse_inline_waypoints(spec: str) -> list[tuple[str, dict[str, Any]]]:
    """The rows of ``waypoints:N,E,ALT[,HOLD_S];...`` as a waypoint file's (key, row) pairs."""
    body = spec[len(INLINE_WAYPOINTS):]
    points = [p for p in body.replace(" ", "").split(";") if p]
    if not points:
        raise ConfigError("--trajectory", "", f"no waypoints in {spec!r}: give {INLINE_WAYPOINTS}N,E,ALT;N,E,ALT")
    out = []
    for i, point in enumerate(points, 1):
        cells = point.split(",")
        if not 3 <= len(cells) <= 4:
            raise ConfigError("--trajectory", f"waypoint {i}", f"{point!r}: need north_m,east_m,altitude_m[,hold_s]")
        row = {}
        for name, cell in zip(INLINE_COLUMNS, cells):
            try:
                row[name] = float(cell)
            except ValueError:
                raise ConfigError("--trajectory", f"waypoint {i}.{name}", f"must be a number, got {cell!r}") from None
        out.append((f"waypoint {i}", row))
    return out


def inline_waypoints(points: Sequence[Sequence[float]]) -> str:
    """The ``waypoints:...`` spec of points (north_m, east_m, altitude_m[, hold_s]) from the start."""
    parts = []
    for i, p in enumerate(points, 1):
        vals = [float(x) for x in p]
        if not 3 <= len(vals) <= 4 or not all(math.isfinite(v) for v in vals):
            raise ConfigError("waypoints", f"waypoint {i}", f"{p!r}: need 3 or 4 finite numbers "
                              "(north_m, east_m, altitude_m[, hold_s])")
        parts.append(",".join(f"{v:.17g}" for v in vals))
    return INLINE_WAYPOINTS + ";".join(parts)


def _read_waypoint_csv(path: Path) -> list[tuple[str, dict[str, Any]]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(path, "", f"cannot read: {e}") from None
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ConfigError(path, "", f"empty: need a header ({','.join(CSV_COLUMNS)}) and one row per waypoint")
    reader = csv.reader([line for _, line in lines])
    header = [h.strip() for h in next(reader)]
    for h in header:
        if h not in CSV_COLUMNS:
            raise ConfigError(path, f"header.{h}", f"unknown column (known: {', '.join(CSV_COLUMNS)})")
    if len(lines) < 2:
        raise ConfigError(path, "", "no waypoint rows after the header")
    out = []
    for (lineno, _), cells in zip(lines[1:], reader):
        key = f"line {lineno}"
        if len(cells) != len(header):
            raise ConfigError(path, key, f"has {len(cells)} cells, the header has {len(header)}")
        row: dict[str, Any] = {}
        for h, cell in zip(header, cells):
            cell = cell.strip()
            if cell == "":
                continue
            try:
                row[h] = float(cell)
            except ValueError:
                raise ConfigError(path, f"{key}.{h}", f"must be a number, got {cell!r}") from None
        out.append((key, row))
    return out


# --- by name -----------------------------------------------------------------------------------------------

_OPTS: dict[str, tuple[str, ...]] = {
    "hover": ("yaw_rad", "duration_s"),
    "circle": ("yaw_rad", "radius_m", "speed_m_s", "period_s", "laps", "ramp_s"),
    "figure8": ("yaw_rad", "length_m", "width_m", "period_s", "speed_m_s", "laps", "ramp_s"),
    "file": ("yaw_rad", "max_yaw_rate_rad_s"),
}


def trajectory_kind(spec: str) -> str:
    """``hover``, ``circle``, ``figure8`` or ``file`` (a waypoint file) for a trajectory spec;
    ``ValueError`` for anything else (a name is no file: no path to report)."""
    name = spec.lower()
    if name in TRAJECTORY_NAMES:
        return name
    if name.startswith(INLINE_WAYPOINTS) or Path(spec).suffix.lower() in (".toml", ".csv"):
        return "file"
    raise ValueError(f"{spec!r} is not a trajectory: give one of {', '.join(TRAJECTORY_NAMES)}, "
                     f"a waypoint file ending in .toml or .csv, or {INLINE_WAYPOINTS}N,E,ALT;N,E,ALT...")


def load_trajectory(spec: str, start_ned_m: Sequence[float], altitude_m: float, **opts: Any) -> Trajectory:
    """Build the trajectory named by ``spec``, flown ``altitude_m`` above ``start_ned_m``.

    ``start_ned_m`` is where the vehicle stands (m, local NED); every shape starts (at t = 0)
    above it at down = start_down - altitude_m, and heading ``yaw_rad`` (default 0, north).

    - ``hover``: hold that point for ``duration_s`` (default 10 s).
    - ``circle``: ``radius_m`` (2), ``speed_m_s`` (1) or ``period_s``, ``laps`` (1), ``ramp_s`` (3);
      the circle passes through the start point, its center ``radius_m`` north of it.
    - ``figure8``: ``length_m`` (4, north), ``width_m`` (2, east), ``period_s`` (12) or
      ``speed_m_s``, ``laps`` (1), ``ramp_s`` (3); centered on the start point.
    - a path ending in ``.toml`` or ``.csv``: waypoints (:func:`load_waypoint_file`) from the start point.

    Options that are ``None`` take their default; an unknown name, or an option the shape does
    not take, is a ``ValueError``. A bad waypoint file raises :class:`ConfigError`.
    """
    opts = {k: v for k, v in opts.items() if v is not None}
    start = _vec3(start_ned_m, "start_ned_m")
    if not (math.isfinite(altitude_m) and altitude_m >= 0):
        raise ValueError(f"altitude_m must be >= 0, got {altitude_m}")
    top = np.array([start[0], start[1], start[2] - altitude_m])
    kind = trajectory_kind(spec)
    unknown = sorted(set(opts) - set(_OPTS[kind]))
    if unknown:
        raise ValueError(f"trajectory {spec!r} takes no option {', '.join(unknown)} "
                         f"(it takes {', '.join(_OPTS[kind])})")
    yaw = float(opts.pop("yaw_rad", 0.0))
    if kind == "hover":
        return Hover(top, yaw, opts.get("duration_s", 10.0))
    if kind == "circle":
        radius = opts.pop("radius_m", 2.0)
        if "speed_m_s" not in opts and "period_s" not in opts:
            opts["speed_m_s"] = 1.0
        # Phase pi puts the start point on the circle, the center north of it.
        return Circle(top + np.array([radius, 0.0, 0.0]), radius, yaw_rad=yaw, start_phase_rad=math.pi, **opts)
    if kind == "figure8":
        return Figure8(top, yaw_rad=yaw, **opts)
    waypoints = load_waypoint_file(spec, start, altitude_m)
    return Waypoints(top, waypoints, start_yaw_rad=yaw, **opts)


def takeoff(ground_ned_m: Sequence[float], altitude_m: float, speed_m_s: float = 0.5,
            yaw_rad: float = 0.0) -> Waypoints:
    """A smooth vertical climb from ``ground_ned_m`` to ``altitude_m`` above it (or a descent, with
    ``altitude_m`` negative: :func:`land`)."""
    g = _vec3(ground_ned_m, "ground_ned_m")
    return Waypoints(g, [Waypoint(tuple(g - np.array([0.0, 0.0, altitude_m])), speed_m_s, yaw_rad)],
                     start_yaw_rad=yaw_rad)


def land(from_ned_m: Sequence[float], ground_down_m: float, speed_m_s: float = 0.4,
         yaw_rad: float = 0.0) -> Waypoints:
    """A smooth vertical descent from ``from_ned_m`` to down = ``ground_down_m``."""
    p = _vec3(from_ned_m, "from_ned_m")
    return Waypoints(p, [Waypoint((p[0], p[1], float(ground_down_m)), speed_m_s, yaw_rad)], start_yaw_rad=yaw_rad)


def hold_reference(position_ned_m: Sequence[float], yaw_rad: float) -> Reference:
    """At rest at ``position_ned_m`` (NED, m) heading ``yaw_rad`` (rad): what the log records as
    the reference on a step where no trajectory is flown (on the ground)."""
    return Reference(np.array(position_ned_m, dtype=float), _ZERO3, _ZERO3, float(yaw_rad), 0.0)


class Brake:
    """A horizontal stop from ``velocity_ned_m_s`` (NED, m/s) at constant deceleration
    ``decel_m_s2`` (m/s^2), then rest at the stop point, the altitude held: so a vehicle
    crossing a figure-8 at speed is not asked to stop dead on the spot. Velocity is continuous;
    the acceleration steps to ``-decel`` at the start and back to 0 at ``duration_s``."""

    def __init__(self, position_ned_m: Sequence[float], velocity_ned_m_s: Sequence[float], yaw_rad: float,
                 decel_m_s2: float):
        if not decel_m_s2 > 0.0:
            raise ValueError(f"brake decel_m_s2 must be > 0, got {decel_m_s2}")
        self.p0 = np.array(position_ned_m, dtype=float)
        self.v0 = np.array(velocity_ned_m_s, dtype=float)
        self.v0[2] = 0.0          # the altitude is held; only the horizontal motion is stopped
        speed = float(np.linalg.norm(self.v0))
        self.duration_s = speed / decel_m_s2
        self.a = -self.v0 / self.duration_s if speed > 0 else np.zeros(3)
        self.yaw_rad = float(yaw_rad)

    def sample(self, t_s: float) -> Reference:
        t = min(max(t_s, 0.0), self.duration_s)
        accel = self.a if 0.0 <= t_s < self.duration_s else np.zeros(3)
        return Reference(self.p0 + self.v0 * t + 0.5 * self.a * t * t, self.v0 + self.a * t, accel.copy(),
                         self.yaw_rad, 0.0)


class Then:
    """``first`` then ``second`` (each a :class:`Trajectory`): ``second`` starts, at its own time 0,
    when ``first`` reaches its ``duration_s``."""

    def __init__(self, first: Trajectory, second: Trajectory):
        self.first, self.second = first, second
        self.duration_s = first.duration_s + second.duration_s

    def sample(self, t_s: float) -> Reference:
        if t_s < self.first.duration_s:
            return self.first.sample(t_s)
        return self.second.sample(t_s - self.first.duration_s)


def _vec3(v: Sequence[float], what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite numbers (north, east, down m), got {v!r}")
    a = a.copy()
    a.flags.writeable = False
    return a
