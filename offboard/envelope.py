"""The ``[flight]`` table of a vehicle file and the flight envelope it defines.

``FlightConfig.from_config(cfg)`` validates the table (unknown keys, types and ranges raise
ConfigError naming file, key and problem) and fills defaults. ``check_envelope`` is the pure
per-step test the flight sequence runs: it returns why the state is outside the envelope, or
None. Positions are local NED (m); altitude is height above the take-off point (m, up).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .config import Config, ConfigError, in_range, key, non_negative, one_of, parse_table, positive
from .state import MODES
from .trajectory import TRAJECTORY_NAMES, trajectory_kind

FAILSAFE_ACTIONS = ("hold", "land")


def _interval(v: Any) -> str | None:
    if len(v) != 2 or not v[0] < v[1]:
        return f"must be [min, max] with min < max, got {list(v)}"
    return None


def _trajectory_name(v: str) -> str | None:
    try:
        trajectory_kind(v)
    except ValueError as e:
        return str(e)
    return None


def _trajectory_options(path, full: str, raw: Mapping[str, Any] | None) -> dict[str, dict[str, Any]]:
    opts = raw or {}
    for shape, table in opts.items():
        if not isinstance(table, Mapping):
            raise ConfigError(path, f"{full}.{shape}", "must be a table of options for that trajectory, e.g. "
                              "figure8 = { period_s = 12.0 }")
    return {k: dict(v) for k, v in opts.items()}


@dataclass(frozen=True)
class FlightConfig:
    """The validated ``[flight]`` table (units in the names; altitudes above the start point).
    Each field is its TOML key: kind, default and checks (offboard.config.key)."""

    mode: str = key("str", "thrust-torque", one_of(*MODES))
    trajectory: str = key("str", "figure8", _trajectory_name)     # a name or a waypoint file
    # Options per shape: { figure8 = { period_s = 12.0 }, file = { ... } }.
    trajectory_options: Mapping[str, Any] = key("table", {}, parse=_trajectory_options)
    takeoff_altitude_m: float = key("float", 2.0, in_range(0.2, 100.0))
    takeoff_speed_m_s: float = key("float", 1.0, positive)
    land_speed_m_s: float = key("float", 0.5, positive)
    settle_s: float = key("float", 1.0, non_negative)
    pre_stream_s: float = key("float", 1.0, in_range(0.0, 30.0))
    max_tilt_deg: float = key("float", 45.0, in_range(1.0, 89.0))
    max_speed_m_s: float = key("float", 5.0, positive)
    altitude_band_m: tuple[float, float] = key("floats", (0.3, 10.0), _interval)
    geofence_north_m: tuple[float, float] = key("floats", (-10.0, 10.0), _interval)
    geofence_east_m: tuple[float, float] = key("floats", (-10.0, 10.0), _interval)
    failsafe: str = key("str", "land", one_of(*FAILSAFE_ACTIONS))
    state_max_age_s: float = key("float", 0.1, in_range(0.001, 5.0))
    heartbeat_timeout_s: float = key("float", 3.0, in_range(0.5, 60.0))
    connect_timeout_s: float = key("float", 15.0, positive)
    arm_timeout_s: float = key("float", 10.0, positive)
    # Poll the link without sleeping from this long (µs) before each state is due (pymavlink
    # link); 0 sleeps until a datagram comes, polling only around each state for what a quarter
    # core leaves after the loop's work (link.arrival.PollBudget). Costs about busy_poll_us x
    # rate of a core.
    busy_poll_us: float = key("float", 0.0, in_range(0.0, 1e6))
    # The reference path is checked against the envelope before anything arms. false flies a
    # path that leaves it, for the in-flight envelope failsafe to stop (its tests): said loudly.
    check_path_before_arming: bool = key("bool", True)

    def options_for(self, trajectory: str) -> dict[str, Any]:
        """The options ``trajectory_options`` gives the named shape (a file: its "file" entry)."""
        shape = trajectory.lower() if trajectory.lower() in TRAJECTORY_NAMES else "file"
        return dict(self.trajectory_options.get(shape, {}))

    @classmethod
    def from_config(cls, cfg: Config) -> "FlightConfig":
        t = parse_table(cls, cfg.path, "flight", cfg.raw.get("flight", {}))
        lo, hi = t["altitude_band_m"]
        if not lo < t["takeoff_altitude_m"] < hi:
            raise ConfigError(cfg.path, "flight.takeoff_altitude_m",
                              f"must lie inside altitude_band_m ({lo:g}, {hi:g}), got {t['takeoff_altitude_m']:g}")
        for fence in ("geofence_north_m", "geofence_east_m"):
            a, b = t[fence]
            if not a < 0.0 < b:
                raise ConfigError(cfg.path, f"flight.{fence}",
                                  f"must contain the start point (0), got {[a, b]}")
        return cls(**t)


@dataclass(frozen=True)
class Home:
    """Where the flight started: the box and the altitude band are relative to it."""

    position_ned_m: np.ndarray
    # The same as plain floats, for the per-step check (check_envelope).
    ned_m: tuple[float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n, e, d = (float(x) for x in self.position_ned_m)
        object.__setattr__(self, "ned_m", (n, e, d))


def tilt_from_quat(q: np.ndarray) -> float:
    """Angle (rad) between body down and world down, from a unit quaternion (w, x, y, z)."""
    c = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
    return math.acos(max(-1.0, min(1.0, c)))


def check_envelope(fc: FlightConfig, home: Home, position_ned_m: np.ndarray,
                   velocity_ned_m_s: np.ndarray, attitude_quat: np.ndarray,
                   check_min_altitude: bool) -> str | None:
    """Why this state is outside the envelope (one sentence with the numbers), or None.

    The lower altitude bound applies only while ``check_min_altitude`` (on the trajectory, not
    during take-off and landing)."""
    # Plain floats: this runs once per step (after the setpoint left), and for every sample of the
    # pre-flight check, where numpy's per-call cost on 3-vectors was all of it.
    tilt = math.degrees(tilt_from_quat(attitude_quat))
    if tilt > fc.max_tilt_deg:
        return f"tilt {tilt:.1f} deg exceeds max_tilt_deg {fc.max_tilt_deg:g}"
    vn, ve, vd = velocity_ned_m_s
    speed = math.sqrt(vn * vn + ve * ve + vd * vd)
    if speed > fc.max_speed_m_s:
        return f"speed {speed:.2f} m/s exceeds max_speed_m_s {fc.max_speed_m_s:g}"
    hn, he, hd = home.ned_m
    n, e, d = position_ned_m
    rel = (float(n) - hn, float(e) - he, float(d) - hd)
    alt = -rel[2]
    lo, hi = fc.altitude_band_m
    if alt > hi or (check_min_altitude and alt < lo):
        return f"altitude {alt:.2f} m outside altitude_band_m [{lo:g}, {hi:g}]"
    for i, (name, (a, b)) in enumerate((("north", fc.geofence_north_m), ("east", fc.geofence_east_m))):
        if not a <= rel[i] <= b:
            return f"{name} {rel[i]:.2f} m from home outside geofence_{name}_m [{a:g}, {b:g}]"
    return None


# The pre-flight check samples the trajectory this often (s of trajectory time): at 5 m/s a
# breach shorter than 10 cm could slip between two samples, which the in-flight check catches.
TRAJECTORY_CHECK_STEP_S = 0.02
LEVEL_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def trajectory_outside(fc: FlightConfig, home: Home, trajectory) -> str | None:
    """Why the reference ``trajectory`` (``duration_s``, ``sample(t)``) would leave the envelope
    if flown from ``home`` (the geofence box, the altitude band, max_speed_m_s), or None: the
    pre-flight check, before anything arms."""
    n = max(1, int(math.ceil(trajectory.duration_s / TRAJECTORY_CHECK_STEP_S)))
    for k in range(n + 1):
        t = min(k * TRAJECTORY_CHECK_STEP_S, trajectory.duration_s)
        ref = trajectory.sample(t)
        why = check_envelope(fc, home, ref.position_ned_m, ref.velocity_ned_m_s, LEVEL_QUAT, True)
        if why:
            return f"the trajectory at t = {t:.2f} s: {'reference ' if why.startswith('speed') else ''}{why}"
    return None


# Between the vehicles of a swarm (offboard swarm --min-separation-m): the least distance (m)
# two vehicles may come to, in the formation's frame.
MIN_SEPARATION_M = 1.0


def closest_pair(positions_ned_m: Mapping[int, tuple[float, float, float]]) -> tuple[int, int, float] | None:
    """The two vehicles closest to each other, as (i, j, distance m) with i < j, or None for
    fewer than two. ``positions_ned_m``: vehicle number -> position (NED m) in one shared frame."""
    items = sorted(positions_ned_m.items())
    best = None
    for a in range(len(items)):
        i, (n1, e1, d1) = items[a]
        for b in range(a + 1, len(items)):
            j, (n2, e2, d2) = items[b]
            dn, de, dd = n1 - n2, e1 - e2, d1 - d2
            dist2 = dn * dn + de * de + dd * dd
            if best is None or dist2 < best[2]:
                best = (i, j, dist2)
    return None if best is None else (best[0], best[1], math.sqrt(best[2]))


def separation_breach(closest: tuple[int, int, float] | None, min_separation_m: float) -> str | None:
    """Why the closest pair (:func:`closest_pair`) breaks the separation rule between vehicles
    (offboard.swarm), or None."""
    if closest is None or closest[2] >= min_separation_m:
        return None
    i, j, dist = closest
    return f"vehicles {i} and {j} are {dist:.2f} m apart, closer than the minimum separation {min_separation_m:g} m"
