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
    drift_time_constant = 1.3        # s, of both drifts
    max_stream_rate_hz = 125.0       # the most any stream is sent at, whatever is asked
    home = [47.397742, 8.545594, 488.0]   # lat deg, lon deg, alt m AMSL
    [sim.params]
    COM_OF_LOSS_T = 1.0

Validated with offboard.config.check_table: a wrong key or value is a ConfigError naming the
file, ``sim.KEY`` and the problem.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.config import ConfigError, Field, check_table, in_range, non_negative, positive


def _all_positive(v: Any) -> str | None:
    return None if all(x > 0 for x in v) else f"every entry must be > 0, got {list(v)}"


def _home(v: Any) -> str | None:
    if len(v) != 3:
        return f"must be [lat_deg, lon_deg, alt_m], got {len(v)} entries"
    if not (-90.0 < v[0] < 90.0 and -180.0 <= v[1] <= 180.0):
        return f"latitude must be in (-90, 90) and longitude in [-180, 180], got {list(v)}"
    return None


SIM_SCHEMA = {
    "mass_scale": Field("float", default=1.0, checks=(positive,)),
    "inertia_scale": Field("vec3", default=(1.0, 1.0, 1.0), checks=(_all_positive,)),
    "motor_scale": Field("float", default=1.0, checks=(positive,)),
    "motor_time_constant": Field("float", default=None, checks=(non_negative,)),
    "rotor_scale": Field("floats", default=None, checks=(_all_positive,)),
    "arm_scale": Field("float", default=1.0, checks=(positive,)),
    "torque_coefficient_scale": Field("float", default=1.0, checks=(positive,)),
    "drag_linear": Field("float", default=None, checks=(non_negative,)),
    "drag_quadratic": Field("float", default=0.0, checks=(non_negative,)),
    "drag_rotational": Field("float", default=None, checks=(non_negative,)),
    "external_force": Field("vec3", default=(0.0, 0.0, 0.0)),
    "external_moment": Field("vec3", default=(0.0, 0.0, 0.0)),
    "wind": Field("vec3", default=(0.0, 0.0, 0.0)),
    "gust_std": Field("float", default=0.0, checks=(non_negative,)),
    "gust_time_constant": Field("float", default=2.0, checks=(positive,)),
    "physics_rate_hz": Field("float", default=1000.0, checks=(in_range(100.0, 10000.0),)),
    "control_rate_hz": Field("float", default=250.0, checks=(in_range(50.0, 1000.0),)),
    "crash_speed": Field("float", default=3.0, checks=(positive,)),
    "crash_tilt_deg": Field("float", default=70.0, checks=(in_range(1.0, 180.0),)),
    "position_noise": Field("float", default=0.0, checks=(non_negative,)),
    "velocity_noise": Field("float", default=0.0, checks=(non_negative,)),
    "attitude_noise": Field("float", default=0.0, checks=(non_negative,)),
    "rate_noise": Field("float", default=0.0, checks=(non_negative,)),
    "position_bias": Field("vec3", default=(0.0, 0.0, 0.0)),
    "position_drift": Field("float", default=0.0, checks=(non_negative,)),
    "velocity_drift": Field("float", default=0.0, checks=(non_negative,)),
    "drift_time_constant": Field("float", default=1.0, checks=(positive,)),
    "max_stream_rate_hz": Field("float", default=1000.0, checks=(in_range(1.0, 1000.0),)),
    "estimate_delay": Field("float", default=0.0, checks=(in_range(0.0, 1.0),)),
    "estimator_settle": Field("float", default=1.0, checks=(non_negative,)),
    "home": Field("floats", default=(47.397742, 8.545594, 488.0), checks=(_home,)),
    "battery_cells": Field("int", default=4, checks=(in_range(1, 14),)),
    "params": Field("table", default=None),
}


@dataclass(frozen=True)
class SimConfig:
    """The validated ``[sim]`` table. Units in the names (SI, degrees only where named)."""

    mass_scale: float = 1.0
    inertia_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    motor_scale: float = 1.0
    motor_time_constant_s: float | None = None
    rotor_scale: tuple[float, ...] | None = None      # thrust scale of each rotor (times motor_scale)
    arm_scale: float = 1.0                            # true rotor levers / the vehicle file's
    torque_coefficient_scale: float = 1.0             # true rotor drag torque / the vehicle file's
    drag_linear_n_per_m_s: float | None = None          # None: the vehicle's
    drag_quadratic_n_per_m2_s2: float = 0.0
    drag_rotational_nm_per_rad_s: float | None = None   # None: the vehicle's
    external_force_body_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    external_moment_body_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 2.0
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 250.0
    crash_speed_m_s: float = 3.0
    crash_tilt_deg: float = 70.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    attitude_noise_rad: float = 0.0
    rate_noise_rad_s: float = 0.0
    position_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_drift_m: float = 0.0
    velocity_drift_m_s: float = 0.0
    drift_time_constant_s: float = 1.0
    max_stream_rate_hz: float = 1000.0
    estimate_delay_s: float = 0.0
    estimator_settle_s: float = 1.0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    battery_cells: int = 4
    params: dict[str, float] = field(default_factory=dict)


def parse_sim_table(path: str | Path, table: Any) -> SimConfig:
    """Validate the raw ``[sim]`` table (None when absent). Raises ConfigError."""
    from .flight_stack import PARAM_DEFAULTS

    t = check_table(path, "sim", table or {}, SIM_SCHEMA)
    params: dict[str, float] = {}
    if t["params"] is not None:
        for name, value in t["params"].items():
            if name not in PARAM_DEFAULTS:
                raise ConfigError(path, f"sim.params.{name}",
                                  f"unknown parameter (known: {', '.join(sorted(PARAM_DEFAULTS))})")
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ConfigError(path, f"sim.params.{name}", f"must be a finite number, got {value!r}")
            params[name] = float(value)
    lat, lon, alt = t["home"]
    return SimConfig(
        mass_scale=t["mass_scale"], inertia_scale=t["inertia_scale"], motor_scale=t["motor_scale"],
        motor_time_constant_s=t["motor_time_constant"], rotor_scale=t["rotor_scale"],
        arm_scale=t["arm_scale"], torque_coefficient_scale=t["torque_coefficient_scale"],
        drag_linear_n_per_m_s=t["drag_linear"], drag_quadratic_n_per_m2_s2=t["drag_quadratic"],
        drag_rotational_nm_per_rad_s=t["drag_rotational"],
        external_force_body_n=t["external_force"], external_moment_body_nm=t["external_moment"],
        wind_ned_m_s=t["wind"], gust_std_m_s=t["gust_std"], gust_time_constant_s=t["gust_time_constant"],
        physics_rate_hz=t["physics_rate_hz"], control_rate_hz=t["control_rate_hz"],
        crash_speed_m_s=t["crash_speed"], crash_tilt_deg=t["crash_tilt_deg"],
        position_noise_m=t["position_noise"], velocity_noise_m_s=t["velocity_noise"],
        attitude_noise_rad=t["attitude_noise"], rate_noise_rad_s=t["rate_noise"],
        position_bias_m=t["position_bias"], estimate_delay_s=t["estimate_delay"],
        position_drift_m=t["position_drift"], velocity_drift_m_s=t["velocity_drift"],
        drift_time_constant_s=t["drift_time_constant"], max_stream_rate_hz=t["max_stream_rate_hz"],
        estimator_settle_s=t["estimator_settle"], home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt,
        battery_cells=t["battery_cells"], params=params)


def plant_params(vehicle, sim: SimConfig):
    """The plant's truth: the vehicle file's parameters with the [sim] deviations applied."""
    from .plant import plant_params_from_vehicle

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
    from .plant import EstimateParams

    return EstimateParams(position_noise_m=sim.position_noise_m, velocity_noise_m_s=sim.velocity_noise_m_s,
                          attitude_noise_rad=sim.attitude_noise_rad, rate_noise_rad_s=sim.rate_noise_rad_s,
                          position_bias_m=sim.position_bias_m, delay_s=sim.estimate_delay_s,
                          position_drift_m=sim.position_drift_m, velocity_drift_m_s=sim.velocity_drift_m_s,
                          drift_time_constant_s=sim.drift_time_constant_s)
