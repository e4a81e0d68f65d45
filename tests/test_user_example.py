"""A user's own test file, written from docs/api.md alone: the API and the sim_vehicle fixture.

Nothing here reaches into the project's internals or the other tests' helpers: if docs/api.md
stops being true, this file fails.
"""
import pytest

import offboard


# state_max_age_s 2 s: the simulator is in lockstep, so it waits for our setpoint and a stale
# state only means a process waited for a core; on a busy 2-core machine that was seen to take
# 524 ms (a 0.5 s bound failed the flight STALE_STATE).
LOCKSTEP_STATE_MAX_AGE_S = 2.0


@pytest.mark.sim_vehicle(lockstep=True, sim={"mass_scale": 1.1, "estimator_settle": 0.3},
                         flight={"state_max_age_s": LOCKSTEP_STATE_MAX_AGE_S})
def test_hover_holds_altitude(sim_vehicle, tmp_path):
    result = offboard.fly(sim_vehicle.vehicle_file, sim_vehicle.connection, mode="rates",
                          trajectory="hover", sync=sim_vehicle.sync, log_dir=tmp_path / "log")
    assert result.exit_code == 0, result.detail
    truth = sim_vehicle.truth()
    assert truth.altitude_m().max() > 1.5
    # The log the flight wrote says the same as the simulator's truth about the climb.
    log = offboard.read_log(result.log_dir)
    assert -log.columns["z_m"].min() == pytest.approx(truth.altitude_m().max(), abs=0.1)


def test_waypoints_from_the_api_are_flown(sim_vehicle_factory, tmp_path):
    sim = sim_vehicle_factory(lockstep=True, sim={"estimator_settle": 0.3},
                              flight={"state_max_age_s": LOCKSTEP_STATE_MAX_AGE_S})
    square = [(1.0, 0.0, 2.0), (1.0, 1.0, 2.0, 0.5), (0.0, 0.0, 2.0)]
    result = offboard.fly(sim.vehicle_file, sim.connection, mode="rates", waypoints=square,
                          sync=sim.sync, log_dir=tmp_path / "log", echo=lambda line: None)
    assert result.exit_code == 0, result.detail
    assert [p for p, _ in result.phases][:5] == ["prestream", "arm", "offboard", "takeoff", "track"]
    track = offboard.summarize_log(result.log_dir, ["track"])
    assert track.rms_position_error_m < 0.2
    truth = sim.truth()
    assert truth.position_ned_m[:, 0].max() == pytest.approx(1.0, abs=0.15)     # north corner
    assert truth.position_ned_m[:, 1].max() == pytest.approx(1.0, abs=0.15)     # east corner
    assert not truth.armed[-1]                                                  # landed and disarmed


def test_design_gains_as_documented():
    vehicle = offboard.load_vehicle(offboard_config("x500.toml"))
    design = offboard.design_gains(vehicle, "lqi")
    assert design.K.shape == (len(design.input_order), len(design.state_order))
    assert design.state_order[:12] == ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "p", "q", "r")
    assert all(p.real < 0 for p in design.poles)          # continuous design: left half-plane
    for loop in design.loops.values():
        assert 0 < loop.zeta <= 1 and loop.wn_rad_s > 0 and loop.settling_s > 0


def test_a_bad_connection_string_raises_before_anything_is_sent(tmp_path):
    with pytest.raises(offboard.ConfigError, match="not a MAVLink connection string"):
        offboard.fly(offboard_config("x500.toml"), "foo:bar", log_dir=tmp_path / "log")
    assert not (tmp_path / "log").exists()


def offboard_config(name):
    """The project's example vehicle files (configs/ beside the tests)."""
    from pathlib import Path
    return Path(__file__).resolve().parents[1] / "configs" / name
