"""Every TOML key of every table and the default it takes, pinned here as literals.

These numbers were dumped from the code before the schemas were built from the dataclasses (issue
13): the refactor provably changes no key and no default. Three views, each independent of how the
schema is built: the keys a table knows (read from the "unknown key" message a user sees), the
parsed values of a file that sets nothing optional, and that writing each default out explicitly
parses to the same thing as leaving the key out.
"""
import pytest

from offboard.config import ConfigError, load_config
from offboard.envelope import FlightConfig
from sim_bridge.sim_config import parse_sim_table
from test_config import GOOD

# test_config's good vehicle without its one optional key: only the required ones.
MINIMAL = GOOD.replace('geometry = "x"\n', "")
assert "geometry" not in MINIMAL

KEYS = {
    "vehicle": ("arm_length", "drag_linear", "drag_rotational", "geometry", "gravity", "inertia", "mass",
                "max_rotor_thrust", "motor_time_constant", "name", "rotors", "torque_coefficient"),
    "controller": ("attitude_lag_s", "design", "estimate_jump_m", "hover_thrust_estimate", "integral", "limits",
                   "lqr", "poles", "rate_hz", "rate_lag_s", "velocity_bias_tau_s"),
    "controller.lqr": ("max_input", "max_integral", "max_state", "q", "r"),
    "controller.limits": ("max_rate_dps", "max_thrust_frac", "max_tilt_deg", "min_thrust_frac"),
    "controller.poles": ("lateral", "longitudinal", "pitch", "roll", "vertical", "yaw"),
    "flight": ("altitude_band_m", "arm_timeout_s", "busy_poll_us", "check_path_before_arming", "connect_timeout_s",
               "failsafe", "geofence_east_m", "geofence_north_m", "heartbeat_timeout_s", "land_speed_m_s",
               "max_speed_m_s", "max_tilt_deg", "mode", "pre_stream_s", "settle_s", "state_max_age_s",
               "takeoff_altitude_m", "takeoff_speed_m_s", "trajectory", "trajectory_options"),
    "sim": ("arm_scale", "attitude_drift", "attitude_noise", "battery_cells", "control_rate_hz", "crash_speed", "crash_tilt_deg",
            "drag_linear", "drag_quadratic", "drag_rotational", "drift_time_constant", "estimate_delay",
            "estimator_settle", "external_force", "external_moment", "gust_std", "gust_time_constant", "home",
            "inertia_scale", "mass_scale", "max_stream_rate_hz", "motor_scale", "motor_time_constant", "params",
            "physics_rate_hz", "position_bias", "position_drift", "position_noise", "rate_noise", "rotor_scale",
            "torque_coefficient_scale", "velocity_drift", "velocity_noise", "wind"),
}

# The parsed values of MINIMAL (attribute -> value).
PARSED = {
    "vehicle": {"mass_kg": 2.0, "inertia_kg_m2": (0.0217, 0.0217, 0.04), "arm_length_m": 0.25,
                "torque_coefficient_m": 0.016, "max_rotor_thrust_n": 8.0, "geometry": "x", "gravity_m_s2": 9.80665,
                "motor_time_constant_s": 0.02, "rotors": (), "drag_linear_n_per_m_s": 0.0,
                "drag_rotational_nm_per_rad_s": 0.0},
    "controller": {"design": "lqr", "rate_hz": 250.0, "integral": False, "rate_lag_s": 0.0, "attitude_lag_s": 0.0,
                   "velocity_bias_tau_s": 0.0, "estimate_jump_m": 0.0, "hover_thrust_estimate": False, "poles": {},
                   "max_state": {}, "max_input": {}, "max_integral": {}, "q": {}, "r": {}, "max_tilt_deg": 35.0,
                   "max_rate_dps": 220.0, "min_thrust_frac": 0.05, "max_thrust_frac": 0.95},
    "flight": {"mode": "thrust-torque", "trajectory": "figure8", "trajectory_options": {}, "takeoff_altitude_m": 2.0,
               "takeoff_speed_m_s": 1.0, "land_speed_m_s": 0.5, "settle_s": 1.0, "pre_stream_s": 1.0,
               "max_tilt_deg": 45.0, "max_speed_m_s": 5.0, "altitude_band_m": (0.3, 10.0),
               "geofence_north_m": (-10.0, 10.0), "geofence_east_m": (-10.0, 10.0), "failsafe": "land",
               "state_max_age_s": 0.1, "heartbeat_timeout_s": 3.0, "connect_timeout_s": 15.0, "arm_timeout_s": 10.0,
               "busy_poll_us": 0.0, "check_path_before_arming": True},
    "sim": {"mass_scale": 1.0, "inertia_scale": (1.0, 1.0, 1.0), "motor_scale": 1.0, "motor_time_constant_s": None,
            "rotor_scale": None, "arm_scale": 1.0, "torque_coefficient_scale": 1.0, "drag_linear_n_per_m_s": None,
            "drag_quadratic_n_per_m2_s2": 0.0, "drag_rotational_nm_per_rad_s": None,
            "external_force_body_n": (0.0, 0.0, 0.0), "external_moment_body_nm": (0.0, 0.0, 0.0),
            "wind_ned_m_s": (0.0, 0.0, 0.0), "gust_std_m_s": 0.0, "gust_time_constant_s": 2.0,
            "physics_rate_hz": 1000.0, "control_rate_hz": 250.0, "crash_speed_m_s": 3.0, "crash_tilt_deg": 70.0,
            "position_noise_m": 0.0, "velocity_noise_m_s": 0.0, "attitude_noise_rad": 0.0, "rate_noise_rad_s": 0.0,
            "position_bias_m": (0.0, 0.0, 0.0), "position_drift_m": 0.0, "velocity_drift_m_s": 0.0,
            "drift_time_constant_s": 1.0, "attitude_drift_rad": (0.0, 0.0, 0.0), "max_stream_rate_hz": 1000.0,
            "estimate_delay_s": 0.0,
            "estimator_settle_s": 1.0, "home_lat_deg": 47.397742, "home_lon_deg": 8.545594, "home_alt_m": 488.0,
            "battery_cells": 4, "params": {}},
}

# Each optional key written out with its default (TOML text), per table.
EXPLICIT = {
    "vehicle": {"name": '""', "geometry": '"x"', "gravity": "9.80665", "motor_time_constant": "0.02",
                "drag_linear": "0.0", "drag_rotational": "0.0"},
    "controller": {"design": '"lqr"', "rate_hz": "250.0", "integral": "false", "rate_lag_s": "0.0",
                   "attitude_lag_s": "0.0", "velocity_bias_tau_s": "0.0", "estimate_jump_m": "0.0",
                   "hover_thrust_estimate": "false", "poles": "{}", "lqr": "{}", "limits": "{}"},
    "controller.limits": {"max_tilt_deg": "35.0", "max_rate_dps": "220.0", "min_thrust_frac": "0.05",
                          "max_thrust_frac": "0.95"},
    "controller.lqr": {k: "{}" for k in ("max_state", "max_input", "max_integral", "q", "r")},
    "flight": {"mode": '"thrust-torque"', "trajectory": '"figure8"', "trajectory_options": "{}",
               "takeoff_altitude_m": "2.0", "takeoff_speed_m_s": "1.0", "land_speed_m_s": "0.5", "settle_s": "1.0",
               "pre_stream_s": "1.0", "max_tilt_deg": "45.0", "max_speed_m_s": "5.0", "altitude_band_m": "[0.3, 10.0]",
               "geofence_north_m": "[-10.0, 10.0]", "geofence_east_m": "[-10.0, 10.0]", "failsafe": '"land"',
               "state_max_age_s": "0.1", "heartbeat_timeout_s": "3.0", "connect_timeout_s": "15.0",
               "arm_timeout_s": "10.0", "busy_poll_us": "0.0", "check_path_before_arming": "true"},
    "sim": {"mass_scale": "1.0", "inertia_scale": "[1.0, 1.0, 1.0]", "motor_scale": "1.0", "arm_scale": "1.0",
            "torque_coefficient_scale": "1.0", "drag_quadratic": "0.0", "external_force": "[0.0, 0.0, 0.0]",
            "external_moment": "[0.0, 0.0, 0.0]", "wind": "[0.0, 0.0, 0.0]", "gust_std": "0.0",
            "gust_time_constant": "2.0", "physics_rate_hz": "1000.0", "control_rate_hz": "250.0",
            "crash_speed": "3.0", "crash_tilt_deg": "70.0", "position_noise": "0.0", "velocity_noise": "0.0",
            "attitude_noise": "0.0", "rate_noise": "0.0", "position_bias": "[0.0, 0.0, 0.0]",
            "position_drift": "0.0", "velocity_drift": "0.0", "drift_time_constant": "1.0",
            "attitude_drift": "[0.0, 0.0, 0.0]",
            "max_stream_rate_hz": "1000.0", "estimate_delay": "0.0", "estimator_settle": "1.0",
            "home": "[47.397742, 8.545594, 488.0]", "battery_cells": "4", "params": "{}"},
}


def _with(table: str, lines: str) -> str:
    if table == "vehicle":
        return MINIMAL + lines
    return f"{MINIMAL}[{table}]\n{lines}"


def _parse(path):
    cfg = load_config(path)
    return {"vehicle": cfg.vehicle, "controller": cfg.controller, "flight": FlightConfig.from_config(cfg),
            "sim": parse_sim_table(path, cfg.raw.get("sim"))}


def _dump(parsed) -> dict:
    return {table: {attr: getattr(parsed[table], attr) for attr in attrs} for table, attrs in PARSED.items()}


@pytest.mark.parametrize("table", sorted(KEYS))
def test_every_table_knows_exactly_its_keys(tmp_path, table):
    path = tmp_path / "v.toml"
    path.write_text(_with(table, "zz_unknown = 1\n"))
    with pytest.raises(ConfigError) as e:
        _parse(path)
    assert e.value.key == f"{table}.zz_unknown"
    assert str(e.value) == f"{path}: {table}.zz_unknown: unknown key (known keys: {', '.join(KEYS[table])})"


def test_a_file_that_sets_nothing_parses_to_the_pinned_defaults(tmp_path):
    path = tmp_path / "v.toml"
    path.write_text(MINIMAL)
    dump = _dump(_parse(path))
    for table, values in PARSED.items():
        for attr, value in values.items():
            got = dump[table][attr]
            assert type(got) is type(value) and got == value, f"{table}.{attr}: {got!r} != {value!r}"


@pytest.mark.parametrize("table", sorted(EXPLICIT))
def test_writing_each_default_out_changes_nothing(tmp_path, table):
    path = tmp_path / "v.toml"
    path.write_text(MINIMAL)
    implicit = _dump(_parse(path))
    for key, text in EXPLICIT[table].items():
        path.write_text(_with(table, f"{key} = {text}\n"))
        assert _dump(_parse(path)) == implicit, f"{table}.{key} = {text}"


def test_the_pinned_tables_cover_every_optional_key():
    required = {"vehicle": {"mass", "inertia", "arm_length", "torque_coefficient", "max_rotor_thrust", "rotors"},
                "controller.poles": set(KEYS["controller.poles"])}
    # rotors needs geometry = "custom"; the sim's None defaults (the vehicle's own value) have no TOML spelling.
    no_spelling = {"sim": {"motor_time_constant", "rotor_scale", "drag_linear", "drag_rotational"}}
    for table, keys in KEYS.items():
        assert set(EXPLICIT.get(table, {})) == set(keys) - required.get(table, set()) - no_spelling.get(table, set()), table
