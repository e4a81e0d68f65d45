"""The ``[sim]`` table of a vehicle file: how the simulated vehicle differs from the design model.

Every key is optional; a vehicle file without ``[sim]`` simulates exactly the design model on
flat ground at PX4's default home. Example::

    [sim]
    mass_scale = 1.1                 # the real vehicle is 10 % heavier than the design says
    inertia_scale = [1.2, 1.2, 1.0]
    motor_scale = 0.95               # rotors give 95 % of the commanded thrust
    rotor_scale = [1.0, 0.8, 1.0, 1.0]   # and rotor 2 only 80 % of that
    arm_scale = 1.05                 # rotor levers 5 % longer than the file says
    drag_linear = 0.3                # N/(m/s); default: the vehicle's drag_linear
    wind = [2.0, 0.0, 0.0]           # m/s NED, blowing towards north
    gust_std = 0.5                   # m/s, 1 sigma per axis
    position_noise = 0.02            # m, 1 sigma, on the reported estimate
    position_drift = 0.08            # m, 1 sigma: slow estimate error (an EKF's, not white)
    velocity_drift = 0.15            # m/s, 1 sigma, independent of the position's
    drift_time_constant = 1.3        # s, of the drifts
    attitude_drift = [0.02, 0.015, 0.07]   # rad, 1 sigma: slow attitude error about N, E, D (world)
    max_stream_rate_hz = 125.0       # the most any stream is sent at, whatever is asked
    home = [47.397742, 8.545594, 488.0]   # lat deg, lon deg, alt m AMSL
    [sim.params]
    COM_OF_LOSS_T = 1.0

Validated with offboard.config.check_table: a wrong key or value is a ConfigError naming the
file, ``sim.KEY`` and the problem.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offboard.config import ConfigError, all_positive, in_range, key, non_negative, parse_table, positive

from .ardupilot_stack import COPTER_PARAMS
from .flight_stack import DEFAULT_CONTROL_RATE_HZ, HOVER_THRUST_PARAM, PARAM_DEFAULTS
from .plant import CRASH_TILT_DEG, EstimateParams, PlantParams, plant_params_from_vehicle


def _home(v: Any) -> str | None:
    if len(v) != 3:
        return f"must be [lat_deg, lon_deg, alt_m], got {len(v)} entries"
    if not (-90.0 < v[0] < 90.0 and -180.0 <= v[1] <= 180.0):
        return f"latitude must be in (-90, 90) and longitude in [-180, 180], got {list(v)}"
    return None


def _all_non_negative(v: Any) -> str | None:
    return None if all(x >= 0 for x in v) else f"every entry must be >= 0, got {list(v)}"


# ArduCopter's parameter names the simulator reads with --flight-stack ardupilot (sim_bridge.ardupilot_stack).
COPTER_PARAM_NAMES = frozenset(COPTER_PARAMS) | {"MOT_THST_HOVER"}


def _params(path: Path, full: str, raw: Any) -> dict[str, float]:
    params: dict[str, float] = {}
    for name, value in (raw or {}).items():
        if name not in PARAM_DEFAULTS and name not in COPTER_PARAM_NAMES and name != HOVER_THRUST_PARAM:
            raise ConfigError(path, f"{full}.{name}",
                              f"unknown parameter (known: {', '.join(sorted({*PARAM_DEFAULTS, HOVER_THRUST_PARAM}))}; with "
                              f"--flight-stack ardupilot also {', '.join(sorted(COPTER_PARAM_NAMES))})")
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ConfigError(path, f"{full}.{name}", f"must be a finite number, got {value!r}")
        params[name] = float(value)
    return params


_PLANT, _EST = PlantParams, EstimateParams   # their defaults are the plant's and the estimate's own


@dataclass(frozen=True)
class SimConfig:
    """The validated ``[sim]`` table. Units in the names (SI, degrees only where named). Each
    field is its TOML key (offboard.config.key); a default that is the plant's, the estimate's
    or the flight stack's own is taken from there."""

    mass_scale: float = key("float", 1.0, positive)
    inertia_scale: tuple[float, float, float] = key("vec3", (1.0, 1.0, 1.0), all_positive)
    motor_scale: float = key("float", 1.0, positive)
    motor_time_constant_s: float | None = key("float", None, non_negative, toml="motor_time_constant")  # None: the vehicle's
    rotor_scale: tuple[float, ...] | None = key("floats", None, all_positive)  # thrust scale of each rotor (times motor_scale)
    arm_scale: float = key("float", 1.0, positive)                            # true rotor levers / the vehicle file's
    torque_coefficient_scale: float = key("float", 1.0, positive)             # true rotor drag torque / the file's
    drag_linear_n_per_m_s: float | None = key("float", None, non_negative, toml="drag_linear")      # None: the vehicle's
    drag_quadratic_n_per_m2_s2: float = key("float", _PLANT.drag_quadratic_n_per_m2_s2, non_negative,
                                            toml="drag_quadratic")
    drag_rotational_nm_per_rad_s: float | None = key("float", None, non_negative, toml="drag_rotational")  # None: the vehicle's
    external_force_body_n: tuple[float, float, float] = key("vec3", _PLANT.external_force_body_n, toml="external_force")
    external_moment_body_nm: tuple[float, float, float] = key("vec3", _PLANT.external_moment_body_nm,
                                                              toml="external_moment")
    wind_ned_m_s: tuple[float, float, float] = key("vec3", _PLANT.wind_ned_m_s, toml="wind")
    gust_std_m_s: float = key("float", _PLANT.gust_std_m_s, non_negative, toml="gust_std")
    gust_time_constant_s: float = key("float", _PLANT.gust_time_constant_s, positive, toml="gust_time_constant")
    physics_rate_hz: float = key("float", _PLANT.physics_rate_hz, in_range(100.0, 10000.0))
    control_rate_hz: float = key("float", DEFAULT_CONTROL_RATE_HZ, in_range(50.0, 1000.0))
    crash_speed_m_s: float = key("float", _PLANT.crash_speed_m_s, positive, toml="crash_speed")
    crash_tilt_deg: float = key("float", CRASH_TILT_DEG, in_range(1.0, 180.0))
    position_noise_m: float = key("float", _EST.position_noise_m, non_negative, toml="position_noise")
    velocity_noise_m_s: float = key("float", _EST.velocity_noise_m_s, non_negative, toml="velocity_noise")
    attitude_noise_rad: float = key("float", _EST.attitude_noise_rad, non_negative, toml="attitude_noise")
    rate_noise_rad_s: float = key("float", _EST.rate_noise_rad_s, non_negative, toml="rate_noise")
    position_bias_m: tuple[float, float, float] = key("vec3", _EST.position_bias_m, toml="position_bias")
    position_drift_m: float = key("float", _EST.position_drift_m, non_negative, toml="position_drift")
    velocity_drift_m_s: float = key("float", _EST.velocity_drift_m_s, non_negative, toml="velocity_drift")
    drift_time_constant_s: float = key("float", _EST.drift_time_constant_s, positive, toml="drift_time_constant")
    attitude_drift_rad: tuple[float, float, float] = key("vec3", _EST.attitude_drift_rad, _all_non_negative,
                                                         toml="attitude_drift")
    max_stream_rate_hz: float = key("float", 1000.0, in_range(1.0, 1000.0))   # the most any stream is sent at
    estimate_delay_s: float = key("float", _EST.delay_s, in_range(0.0, 1.0), toml="estimate_delay")
    estimator_settle_s: float = key("float", PARAM_DEFAULTS["SIM_EST_SETTLE_T"], non_negative,
                                    toml="estimator_settle")
    # lat deg, lon deg, alt m AMSL: PX4 SITL's default home (Zurich).
    home: tuple[float, float, float] = key("floats", (47.397742, 8.545594, 488.0), _home)
    battery_cells: int = key("int", 4, in_range(1, 14))
    params: dict[str, float] = key("table", {}, parse=_params)          # [sim.params]: flight stack parameters

    @property
    def home_lat_deg(self) -> float:
        return self.home[0]

    @property
    def home_lon_deg(self) -> float:
        return self.home[1]

    @property
    def home_alt_m(self) -> float:
        return self.home[2]


def parse_sim_table(path: str | Path, table: Any) -> SimConfig:
    """Validate the raw ``[sim]`` table (None when absent). Raises ConfigError."""
    return SimConfig(**parse_table(SimConfig, path, "sim", table or {}))


def plant_params(vehicle, sim: SimConfig):
    """The plant's truth: the vehicle file's parameters with the [sim] deviations applied."""

    ix, iy, iz = vehicle.inertia_kg_m2
    sx, sy, sz = sim.inertia_scale
    tau = vehicle.motor_time_constant_s if sim.motor_time_constant_s is None else sim.motor_time_constant_s
    kv = vehicle.drag_linear_n_per_m_s if sim.drag_linear_n_per_m_s is None else sim.drag_linear_n_per_m_s
    kw = (vehicle.drag_rotational_nm_per_rad_s if sim.drag_rotational_nm_per_rad_s is None
          else sim.drag_rotational_nm_per_rad_s)
    from offboard.model import allocation_matrix

    G = allocation_matrix(vehicle)
    G[1:3] *= sim.arm_scale
    G[3] *= sim.torque_coefficient_scale
    if sim.rotor_scale is not None:
        if len(sim.rotor_scale) != G.shape[1]:
            raise ConfigError("sim", "sim.rotor_scale", f"needs one entry per rotor ({G.shape[1]}), "
                              f"got {len(sim.rotor_scale)}")
        G = G * np.asarray(sim.rotor_scale)
    return plant_params_from_vehicle(
        vehicle, alloc=tuple(tuple(float(x) for x in row) for row in G), mass_kg=vehicle.mass_kg * sim.mass_scale, inertia_kg_m2=(ix * sx, iy * sy, iz * sz),
        motor_time_constant_s=tau, motor_scale=sim.motor_scale,
        drag_linear_n_per_m_s=kv,
        drag_quadratic_n_per_m2_s2=sim.drag_quadratic_n_per_m2_s2,
        drag_rotational_nm_per_rad_s=kw,
        external_force_body_n=sim.external_force_body_n,
        external_moment_body_nm=sim.external_moment_body_nm, wind_ned_m_s=sim.wind_ned_m_s,
        gust_std_m_s=sim.gust_std_m_s, gust_time_constant_s=sim.gust_time_constant_s,
        crash_speed_m_s=sim.crash_speed_m_s, crash_tilt_rad=math.radians(sim.crash_tilt_deg),
        physics_rate_hz=sim.physics_rate_hz)


def estimate_params(sim: SimConfig):
    return EstimateParams(position_noise_m=sim.position_noise_m, velocity_noise_m_s=sim.velocity_noise_m_s,
                          attitude_noise_rad=sim.attitude_noise_rad, rate_noise_rad_s=sim.rate_noise_rad_s,
                          position_bias_m=sim.position_bias_m, delay_s=sim.estimate_delay_s,
                          position_drift_m=sim.position_drift_m, velocity_drift_m_s=sim.velocity_drift_m_s,
                          drift_time_constant_s=sim.drift_time_constant_s, attitude_drift_rad=sim.attitude_drift_rad)
