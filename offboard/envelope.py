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

from .config import Config, ConfigError, Field, check_table, in_range, non_negative, one_of, positive
from .state import MODES

FAILSAFE_ACTIONS = ("hold", "land")


def _interval(v: Any) -> str | None:
    if len(v) != 2 or not v[0] < v[1]:
        return f"must be [min, max] with min < max, got {list(v)}"
    return None


FLIGHT_SCHEMA = {
    "mode": Field("str", default="thrust-torque", checks=(one_of(*MODES),)),
    "trajectory": Field("str", default="figure8"),
    "trajectory_options": Field("table", default=None),
    "takeoff_altitude_m": Field("float", default=2.0, checks=(in_range(0.2, 100.0),)),
    "takeoff_speed_m_s": Field("float", default=1.0, checks=(positive,)),
    "land_speed_m_s": Field("float", default=0.5, checks=(positive,)),
    "settle_s": Field("float", default=1.0, checks=(non_negative,)),
    "pre_stream_s": Field("float", default=1.0, checks=(in_range(0.0, 30.0),)),
    "max_tilt_deg": Field("float", default=45.0, checks=(in_range(1.0, 89.0),)),
    "max_speed_m_s": Field("float", default=5.0, checks=(positive,)),
    "altitude_band_m": Field("floats", default=(0.3, 10.0), checks=(_interval,)),
    "geofence_north_m": Field("floats", default=(-10.0, 10.0), checks=(_interval,)),
    "geofence_east_m": Field("floats", default=(-10.0, 10.0), checks=(_interval,)),
    "failsafe": Field("str", default="land", checks=(one_of(*FAILSAFE_ACTIONS),)),
    "state_max_age_s": Field("float", default=0.1, checks=(in_range(0.001, 5.0),)),
    "heartbeat_timeout_s": Field("float", default=3.0, checks=(in_range(0.5, 60.0),)),
    "connect_timeout_s": Field("float", default=15.0, checks=(positive,)),
    "arm_timeout_s": Field("float", default=10.0, checks=(positive,)),
    "busy_poll_us": Field("float", default=0.0, checks=(in_range(0.0, 1e6),)),
    "check_path_before_arming": Field("bool", default=True),
}


@dataclass(frozen=True)
class FlightConfig:
    """The validated ``[flight]`` table (units in the names; altitudes above the start point)."""

    mode: str = "thrust-torque"
    trajectory: str = "figure8"
    trajectory_options: Mapping[str, Any] = field(default_factory=dict)
    takeoff_altitude_m: float = 2.0
    takeoff_speed_m_s: float = 1.0
    land_speed_m_s: float = 0.5
    settle_s: float = 1.0
    pre_stream_s: float = 1.0
    max_tilt_deg: float = 45.0
    max_speed_m_s: float = 5.0
    altitude_band_m: tuple[float, float] = (0.3, 10.0)
    geofence_north_m: tuple[float, float] = (-10.0, 10.0)
    geofence_east_m: tuple[float, float] = (-10.0, 10.0)
    failsafe: str = "land"
    state_max_age_s: float = 0.1
    heartbeat_timeout_s: float = 3.0
    connect_timeout_s: float = 15.0
    arm_timeout_s: float = 10.0
    # Poll the link without sleeping from this long (µs) before each state is due (pymavlink
    # link); 0 sleeps until a datagram comes. Costs about busy_poll_us x rate of a core.
    busy_poll_us: float = 0.0
    # The reference path is checked against the envelope before anything arms. false flies a
    # path that leaves it, for the in-flight envelope failsafe to stop (its tests): said loudly.
    check_path_before_arming: bool = True

    def options_for(self, trajectory: str) -> dict[str, Any]:
        """The options ``trajectory_options`` gives the named shape (a file: its "file" entry)."""
        key = trajectory.lower() if trajectory.lower() in ("hover", "circle", "figure8") else "file"
        return dict(self.trajectory_options.get(key, {}))

    @classmethod
    def from_config(cls, cfg: Config) -> "FlightConfig":
        t = check_table(cfg.path, "flight", cfg.raw.get("flight", {}), FLIGHT_SCHEMA)
        opts = dict(t["trajectory_options"] or {})
        for shape, table in opts.items():
            if not isinstance(table, Mapping):
                raise ConfigError(cfg.path, f"flight.trajectory_options.{shape}",
                                  "must be a table of options for that trajectory, e.g. "
                                  "figure8 = { period_s = 12.0 }")
        t["trajectory_options"] = {k: dict(v) for k, v in opts.items()}
        lo, hi = t["altitude_band_m"]
        if not lo < t["takeoff_altitude_m"] < hi:
            raise ConfigError(cfg.path, "flight.takeoff_altitude_m",
                              f"must lie inside altitude_band_m ({lo:g}, {hi:g}), got {t['takeoff_altitude_m']:g}")
        for key in ("geofence_north_m", "geofence_east_m"):
            a, b = t[key]
            if not a < 0.0 < b:
                raise ConfigError(cfg.path, f"flight.{key}",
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
