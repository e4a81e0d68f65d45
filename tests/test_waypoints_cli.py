"""Waypoints as users give them: files in configs/, --waypoints on the command line, the API's
list; and the pre-flight check that the path fits the geofence, the altitude band and the speed
limit before anything arms."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from offboard.cli import main
from offboard.config import ConfigError, load_config
from offboard.envelope import FlightConfig, Home, trajectory_outside
from offboard.trajectory import inline_waypoints, load_trajectory, parse_inline_waypoints

REPO = Path(__file__).resolve().parents[1]
X500 = REPO / "configs" / "x500.toml"


def fc() -> FlightConfig:
    return FlightConfig.from_config(load_config(X500))


@pytest.mark.parametrize("name", ["waypoints-square.toml", "waypoints-zigzag.csv"])
def test_the_example_files_load_and_fit(name):
    traj = load_trajectory(str(REPO / "configs" / name), (0.0, 0.0, 0.0), 2.0)
    assert traj.duration_s > 5.0
    assert trajectory_outside(fc(), Home(np.zeros(3)), traj) is None
    end = traj.sample(traj.duration_s).position_ned_m
    assert np.allclose(end[:2], 0.0, atol=1e-9)         # both come back over the start point


def test_inline_waypoints_are_the_start_frame():
    traj = load_trajectory("waypoints:2,0,2;2,3,2.5,1", (10.0, -4.0, -1.0), 2.0)
    corner = traj.sample(traj.duration_s).position_ned_m
    assert np.allclose(corner, [12.0, -1.0, -3.5])       # start + (2, 3), 2.5 m above the start
    assert parse_inline_waypoints("waypoints:1,2,3,4")[0][1] == {"north_m": 1.0, "east_m": 2.0,
                                                                "altitude_m": 3.0, "hold_s": 4.0}
    assert inline_waypoints([(1, 2, 3), (4, 5, 6, 0.5)]) == "waypoints:1,2,3;4,5,6,0.5"
    with pytest.raises(ConfigError, match="need north_m,east_m,altitude_m"):
        parse_inline_waypoints("waypoints:1,2")
    with pytest.raises(ConfigError, match="need 3 or 4 finite numbers"):
        inline_waypoints([(1, 2, float("nan"))])


def test_the_check_names_where_the_path_leaves_the_envelope():
    f = fc()
    far = load_trajectory("waypoints:0,0,2;9,0,2", (0.0, 0.0, 0.0), 2.0)
    assert trajectory_outside(f, Home(np.zeros(3)), far) is None
    # The same path from a home 5 m south of the path's start: the box is relative to home.
    why = trajectory_outside(f, Home(np.array([-5.0, 0.0, 0.0])), far)
    assert why.startswith("the trajectory at t = ") and "outside geofence_north_m [-10, 10]" in why
    high = load_trajectory("waypoints:0,0,12", (0.0, 0.0, 0.0), 2.0)
    assert "outside altitude_band_m" in trajectory_outside(f, Home(np.zeros(3)), high)
    fast = load_trajectory("figure8", (0.0, 0.0, 0.0), 2.0, period_s=1.0)
    assert "reference speed" in trajectory_outside(f, Home(np.zeros(3)), fast)


@pytest.mark.parametrize("points, says", [
    ("2,0,2;12,0,2", "outside geofence_north_m"),
    ("0,0,11", "outside altitude_band_m"),
])
def test_run_refuses_waypoints_outside_the_envelope_before_connecting(points, says, tmp_path, capsys):
    code = main(["run", "--config", str(X500), "--waypoints", points, "--connect", "udpin:127.0.0.1:9",
                 "--log-dir", str(tmp_path / "log")])
    assert code == 2
    err = capsys.readouterr().err
    assert "--waypoints" in err and says in err and "nothing was armed" in err
    assert not (tmp_path / "log").exists()


def test_waypoints_and_trajectory_are_one_or_the_other(capsys):
    assert main(["run", "--config", str(X500), "--trajectory", "circle", "--waypoints", "1,0,2"]) == 2
    assert "give --waypoints or --trajectory, not both" in capsys.readouterr().err
