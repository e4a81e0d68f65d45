"""Pure parts of the flight code: the [flight] table, the envelope test, the drift-free pacer,
the encoders, and the assembler's freshness rule."""
from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.config import ConfigError, load_config
from offboard.envelope import FlightConfig, Home, check_envelope, tilt_from_quat
from offboard.frames import euler_to_quat
from offboard.link.assembler import StateAssembler
from offboard.loop import LoopStats, Pacer
from test_flight_sim import REPO, quick_config

HOME = Home(np.array([0.0, 0.0, 0.0]))
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
FC = FlightConfig()


def test_config_files_carry_a_valid_flight_table():
    for name in ("seed", "x500", "sih_quadx"):
        fc = FlightConfig.from_config(load_config(REPO / "configs" / f"{name}.toml"))
        assert fc.failsafe in ("hold", "land") and fc.state_max_age_s > 0
        assert fc.options_for("figure8")["period_s"] > 0
    assert FlightConfig.from_config(load_config(REPO / "configs" / "sih_quadx.toml")).mode == "rates"


@pytest.mark.parametrize("key, value, problem", [
    ("failsafe", "panic", "must be one of 'hold', 'land'"),
    ("geofence_north_m", [1.0, 5.0], "must contain the start point"),
    ("altitude_band_m", [3.0, 1.0], "min < max"),
    ("takeoff_altitude_m", 20.0, "inside altitude_band_m"),
    ("state_max_age_s", 0.0, "must be in"),
    ("trajectory", "spiral", "'spiral' is not a trajectory: give one of hover, circle, figure8"),
])
def test_bad_flight_table_names_file_key_and_problem(tmp_path, key, value, problem):
    cfg = load_config(quick_config(tmp_path, **{key: value}))
    with pytest.raises(ConfigError) as e:
        FlightConfig.from_config(cfg)
    assert f"flight.{key}" in str(e.value) and problem in str(e.value) and str(cfg.path) in str(e.value)


def test_envelope_limits():
    p, v = np.array([0.0, 0.0, -2.0]), np.zeros(3)
    assert check_envelope(FC, HOME, p, v, LEVEL, True) is None
    assert "tilt 50.0" in check_envelope(FC, HOME, p, v, euler_to_quat(math.radians(50), 0, 0), True)
    assert tilt_from_quat(euler_to_quat(0.3, 0.4, 2.0)) == pytest.approx(math.acos(math.cos(0.3) * math.cos(0.4)))
    assert "speed" in check_envelope(FC, HOME, p, np.array([4.0, 4.0, 0.0]), LEVEL, True)
    assert "altitude 11.00" in check_envelope(FC, HOME, np.array([0, 0, -11.0]), v, LEVEL, False)
    low = np.array([0.0, 0.0, -0.1])
    assert check_envelope(FC, HOME, low, v, LEVEL, False) is None       # take-off / landing
    assert "altitude" in check_envelope(FC, HOME, low, v, LEVEL, True)  # on the trajectory
    assert "east 10.50" in check_envelope(FC, HOME, np.array([0, 10.5, -2.0]), v, LEVEL, True)
    away = Home(np.array([100.0, 0.0, 5.0]))
    assert check_envelope(FC, away, np.array([100.0, 0.0, 3.0]), v, LEVEL, True) is None


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_pacer_does_not_drift_and_counts_late_ticks():
    clock = FakeClock()
    pacer = Pacer(250.0, clock=clock, sleep=clock.sleep)
    t0 = clock.t
    for k in range(1, 1001):
        clock.t += 0.0013            # work inside the period
        assert pacer.wait() == 0
        assert clock.t == pytest.approx(t0 + k * 0.004, abs=1e-9)
    clock.t += 0.0105                # a stall of 2.6 periods
    assert pacer.wait() == 2
    assert (clock.t - t0) / 0.004 == pytest.approx(round((clock.t - t0) / 0.004), abs=1e-6)
    with pytest.raises(ValueError):
        Pacer(2000.0)


def test_loop_stats_summary():
    st = LoopStats(period_s=0.004)
    for i in range(100):
        st.add(0.001, 0.0002, 0.0001 if i else 0.01)
    s = st.summary()
    assert s["steps"] == 100 and s["deadline_misses"] == 1
    assert s["latency_ms_p50"] == pytest.approx(1.3)


def test_state_is_fresh_only_when_both_parts_are_new():
    a = StateAssembler()
    assert a.latest() is None
    a.attitude(LEVEL, (0, 0, 0), 1.0)
    assert a.wait_fresh(None, 0.0) is None           # no position yet
    a.position((1, 2, 3), (0, 0, 0), 1.0)
    s = a.wait_fresh(None, 0.0)
    assert s is not None and s.vehicle_time_s == 1.0
    a.attitude(LEVEL, (0, 0, 0), 1.01)
    assert a.wait_fresh(s.mark, 0.0) is None         # attitude alone is not a new state
    a.position((1, 2, 3), (0, 0, 0), 1.01)
    assert a.wait_fresh(s.mark, 0.0).vehicle_time_s == pytest.approx(1.01)
    a.position((math.nan, 0, 0), (0, 0, 0), 1.02)    # garbage: counted, dropped
    assert a.rejected == 1 and np.all(np.isfinite(a.latest().state.position_ned_m))


def test_attitude_message_only_when_no_quaternion_arrives():
    a = StateAssembler()
    a.attitude(LEVEL, (0, 0, 0), 1.0)
    a.attitude_euler(0.5, 0.0, 0.0, (0, 0, 0), 1.0)  # ATTITUDE beside ATTITUDE_QUATERNION: ignored
    a.position((0, 0, 0), (0, 0, 0), 1.0)
    assert a.latest().state.euler_rad[0] == pytest.approx(0.0)
