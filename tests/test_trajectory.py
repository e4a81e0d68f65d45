"""Trajectories: analytic derivatives, smoothness, shapes, waypoint files and their errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.config import ConfigError
from offboard.trajectory import (Brake, Circle, Figure8, Hover, PhaseProfile, Then, Waypoint, Waypoints, hold_reference,
                                 land, load_trajectory, smoothstep, smoothstep_d1, smoothstep_d2, smoothstep_d3, smoothstep_integral,
                                 takeoff)

START = np.array([1.0, -2.0, 0.0])


def jerk(r):
    return np.zeros(3) if r.jerk_ned_m_s3 is None else r.jerk_ned_m_s3


def numeric_derivatives(traj, t, h=1e-5):
    a, b = traj.sample(t - h), traj.sample(t + h)
    return ((b.position_ned_m - a.position_ned_m) / (2 * h), (b.velocity_ned_m_s - a.velocity_ned_m_s) / (2 * h),
            math.remainder(b.yaw_rad - a.yaw_rad, 2 * math.pi) / (2 * h),
            (b.accel_ned_m_s2 - a.accel_ned_m_s2) / (2 * h))


def check_derivatives_and_smoothness(traj, n=600):
    ts = np.linspace(-0.5, traj.duration_s + 0.5, n)
    for t in ts:
        r = traj.sample(float(t))
        dv, da, dyaw, dj = numeric_derivatives(traj, float(t))
        np.testing.assert_allclose(r.velocity_ned_m_s, dv, atol=1e-5)
        np.testing.assert_allclose(r.accel_ned_m_s2, da, atol=1e-4)
        # Jerk may jump (where a quintic segment starts): compare away from those points only.
        if np.allclose(jerk(traj.sample(float(t) - 1e-5)), jerk(traj.sample(float(t) + 1e-5)), atol=1e-3):
            np.testing.assert_allclose(jerk(r), dj, atol=1e-3)
        assert r.yaw_rate_rad_s == pytest.approx(dyaw, abs=1e-5)
    # Continuity: no jump in velocity or acceleration between close samples (jerk is bounded).
    fine = np.linspace(0.0, traj.duration_s, 20001)
    v = np.array([traj.sample(float(t)).velocity_ned_m_s for t in fine])
    a = np.array([traj.sample(float(t)).accel_ned_m_s2 for t in fine])
    dt = fine[1] - fine[0]
    assert np.abs(np.diff(v, axis=0)).max() < 50 * dt
    assert np.abs(np.diff(a, axis=0)).max() < 50 * dt
    end = traj.sample(traj.duration_s + 1.0)
    assert np.allclose(end.velocity_ned_m_s, 0.0) and np.allclose(end.accel_ned_m_s2, 0.0)
    start = traj.sample(0.0)
    assert np.allclose(start.velocity_ned_m_s, 0.0) and np.allclose(start.accel_ned_m_s2, 0.0)


def test_smoothstep_pieces():
    for u in np.linspace(0.01, 0.99, 50):
        h = 1e-6
        assert smoothstep_d1(u) == pytest.approx((smoothstep(u + h) - smoothstep(u - h)) / (2 * h), abs=1e-6)
        assert smoothstep_d2(u) == pytest.approx((smoothstep_d1(u + h) - smoothstep_d1(u - h)) / (2 * h), abs=1e-5)
        assert smoothstep_d3(u) == pytest.approx((smoothstep_d2(u + h) - smoothstep_d2(u - h)) / (2 * h), abs=1e-4)
        assert smoothstep(u) == pytest.approx((smoothstep_integral(u + h) - smoothstep_integral(u - h)) / (2 * h),
                                              abs=1e-6)
    assert smoothstep(0.0) == 0.0 and smoothstep(1.0) == 1.0 and smoothstep_integral(1.0) == 0.5
    assert max(smoothstep_d1(u) for u in np.linspace(0, 1, 1001)) == pytest.approx(1.875)


def test_phase_profile_reaches_its_total_and_rate():
    p = PhaseProfile.make(0.5, 4 * math.pi, 3.0)
    assert p.at(p.duration_s)[0] == pytest.approx(4 * math.pi)
    assert p.at(p.duration_s / 2)[1] == pytest.approx(0.5)
    short = PhaseProfile.make(1.0, 0.5, 3.0)          # too short to ramp fully: ramps shrink
    assert short.ramp_s == pytest.approx(0.5) and short.at(short.duration_s)[0] == pytest.approx(0.5)


@pytest.mark.parametrize("spec,opts", [("circle", {}), ("circle", {"period_s": 8.0, "laps": 2}),
                                       ("figure8", {}), ("figure8", {"speed_m_s": 2.0, "ramp_s": 1.0})])
def test_curves_are_smooth_with_analytic_derivatives(spec, opts):
    check_derivatives_and_smoothness(load_trajectory(spec, START, 2.5, **opts))


def test_circle_starts_at_the_start_point_and_keeps_its_radius_and_speed():
    c = load_trajectory("circle", START, 2.5, radius_m=1.5, speed_m_s=0.8)
    assert isinstance(c, Circle)
    np.testing.assert_allclose(c.sample(0.0).position_ned_m, START + [0, 0, -2.5], atol=1e-12)
    center = START + [1.5, 0.0, -2.5]
    for t in np.linspace(0, c.duration_s, 50):
        r = c.sample(float(t))
        assert np.linalg.norm(r.position_ned_m - center) == pytest.approx(1.5)
        assert r.position_ned_m[2] == pytest.approx(-2.5)
    mid = c.sample(c.duration_s / 2)
    assert np.linalg.norm(mid.velocity_ned_m_s) == pytest.approx(0.8)
    assert np.linalg.norm(mid.accel_ned_m_s2) == pytest.approx(0.8 ** 2 / 1.5)       # centripetal v^2 / r
    np.testing.assert_allclose(c.sample(c.duration_s).position_ned_m, START + [0, 0, -2.5], atol=1e-9)


def test_figure8_shape_and_crossing_speed():
    f = load_trajectory("figure8", START, 2.0, length_m=6.0, width_m=2.0, period_s=10.0)
    assert isinstance(f, Figure8)
    pts = np.array([f.sample(float(t)).position_ned_m for t in np.linspace(0, f.duration_s, 2001)])
    top = START + [0, 0, -2.0]
    assert pts[:, 0].max() == pytest.approx(top[0] + 3.0, abs=1e-3)
    assert pts[:, 0].min() == pytest.approx(top[0] - 3.0, abs=1e-3)
    assert pts[:, 1].max() == pytest.approx(top[1] + 1.0, abs=1e-3)
    np.testing.assert_allclose(pts[0], top, atol=1e-12)
    np.testing.assert_allclose(pts[-1], top, atol=1e-9)
    # Half-way through the lap (in cruise) it crosses the center at its fastest.
    w = 2 * math.pi / 10.0
    crossing = f.sample(f.profile.ramp_s + (math.pi - 0.5 * w * f.profile.ramp_s) / w)
    np.testing.assert_allclose(crossing.position_ned_m, top, atol=1e-9)
    assert np.linalg.norm(crossing.velocity_ned_m_s) == pytest.approx(w * math.hypot(3.0, 2.0))


def test_hover_holds():
    h = load_trajectory("hover", START, 3.0, duration_s=4.0, yaw_rad=1.0)
    assert isinstance(h, Hover) and h.duration_s == 4.0
    r = h.sample(2.0)
    np.testing.assert_allclose(r.position_ned_m, START + [0, 0, -3.0])
    assert r.yaw_rad == 1.0 and not r.velocity_ned_m_s.any()


def test_waypoints_pass_through_each_point_at_rest_within_speed():
    wps = [Waypoint((2.0, 0.0, -2.0), 1.0, hold_s=1.0), Waypoint((2.0, 3.0, -3.0), 0.5, math.radians(90)),
           Waypoint((0.0, 0.0, -2.0), 2.0)]
    traj = Waypoints((0.0, 0.0, -2.0), wps)
    check_derivatives_and_smoothness(traj)
    t = 0.0
    for seg in traj.segments:
        end = traj.sample(seg.t0_s + seg.duration_s)
        np.testing.assert_allclose(end.position_ned_m, seg.p0 + seg.dp, atol=1e-9)
        assert np.allclose(end.velocity_ned_m_s, 0.0, atol=1e-9)
        assert seg.t0_s == pytest.approx(t)
        t += seg.duration_s
    speeds = [np.linalg.norm(traj.sample(float(t)).velocity_ned_m_s) for t in np.linspace(0, traj.duration_s, 4000)]
    assert max(speeds) == pytest.approx(2.0, rel=1e-3)
    # Second segment: peak 0.5 m/s, and the heading has turned to 90 deg on arrival.
    seg = traj.segments[2]
    assert np.linalg.norm(traj.sample(seg.t0_s + seg.duration_s / 2).velocity_ned_m_s) == pytest.approx(0.5)
    assert traj.sample(seg.t0_s + seg.duration_s).yaw_rad == pytest.approx(math.radians(90))


def test_waypoint_yaw_turns_the_short_way():
    traj = Waypoints((0, 0, -2), [Waypoint((0, 0, -2), 1.0, math.radians(-170))], start_yaw_rad=math.radians(170))
    yaws = [traj.sample(float(t)).yaw_rad for t in np.linspace(0, traj.duration_s, 200)]
    assert all(abs(y) > math.radians(165) for y in yaws)          # through 180, not through 0
    assert max(abs(traj.sample(float(t)).yaw_rate_rad_s) for t in np.linspace(0, traj.duration_s, 200)) \
        <= math.radians(45) + 1e-9


def test_takeoff_and_land_are_vertical_moves():
    up = takeoff((1.0, 2.0, 0.0), 2.0, 0.5, yaw_rad=0.3)
    np.testing.assert_allclose(up.sample(up.duration_s).position_ned_m, [1.0, 2.0, -2.0])
    assert up.duration_s == pytest.approx(1.875 * 2.0 / 0.5)
    down = land((1.0, 2.0, -2.0), 0.0, 0.4)
    np.testing.assert_allclose(down.sample(down.duration_s).position_ned_m, [1.0, 2.0, 0.0])


def test_brake_stops_horizontally_in_the_stopping_distance():
    # v^2 = 2 a d: from 3 m/s north-east at 1.5 m/s^2 the stop is 3 m along the way, in 2 s.
    v = np.array([3.0 / math.sqrt(2), 3.0 / math.sqrt(2), -0.7])      # the climb rate is not braked
    b = Brake((1.0, 2.0, -3.0), v, yaw_rad=0.4, decel_m_s2=1.5)
    assert b.duration_s == pytest.approx(2.0)
    stop = b.sample(b.duration_s)
    np.testing.assert_allclose(stop.position_ned_m, [1.0 + 3.0 / math.sqrt(2), 2.0 + 3.0 / math.sqrt(2), -3.0])
    np.testing.assert_allclose(stop.velocity_ned_m_s, 0.0, atol=1e-12)
    for t in np.linspace(0.01, 1.99, 9):
        r = b.sample(float(t))
        dv, da, _, _ = numeric_derivatives(b, float(t))
        np.testing.assert_allclose(r.velocity_ned_m_s, dv, atol=1e-6)
        assert float(np.linalg.norm(r.accel_ned_m_s2)) == pytest.approx(1.5)
        assert r.yaw_rad == 0.4 and r.position_ned_m[2] == -3.0
    # Before it starts it holds the start, after the stop it rests there.
    np.testing.assert_allclose(b.sample(-1.0).position_ned_m, [1.0, 2.0, -3.0])
    after = b.sample(5.0)
    np.testing.assert_allclose(after.position_ned_m, stop.position_ned_m)
    np.testing.assert_allclose(after.accel_ned_m_s2, 0.0)


def test_brake_at_rest_is_a_hold_and_a_bad_deceleration_is_refused():
    b = Brake((1.0, 2.0, -3.0), (0.0, 0.0, 0.5), yaw_rad=0.0, decel_m_s2=1.5)
    assert b.duration_s == 0.0
    np.testing.assert_allclose(b.sample(0.0).position_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_allclose(b.sample(1.0).velocity_ned_m_s, 0.0)
    with pytest.raises(ValueError, match="decel_m_s2"):
        Brake((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.0, decel_m_s2=0.0)


def test_then_flies_the_second_from_where_the_first_ends():
    b = Brake((0.0, 0.0, -2.0), (2.0, 0.0, 0.0), 0.0, decel_m_s2=1.0)
    down = land(b.sample(b.duration_s).position_ned_m, 0.0, 0.5)
    both = Then(b, down)
    assert both.duration_s == pytest.approx(b.duration_s + down.duration_s)
    t_join = b.duration_s
    before, after = both.sample(t_join - 1e-9), both.sample(t_join)
    np.testing.assert_allclose(before.position_ned_m, [2.0, 0.0, -2.0], atol=1e-8)
    np.testing.assert_allclose(after.position_ned_m, [2.0, 0.0, -2.0])
    np.testing.assert_allclose(both.sample(1.0).position_ned_m, b.sample(1.0).position_ned_m)
    np.testing.assert_allclose(both.sample(t_join + 1.0).position_ned_m, down.sample(1.0).position_ned_m)
    np.testing.assert_allclose(both.sample(both.duration_s + 1.0).position_ned_m, [2.0, 0.0, 0.0])


def test_hold_reference_is_at_rest_where_it_is_told():
    p = np.array([1.0, 2.0, -3.0])
    r = hold_reference(p, 0.5)
    p[0] = 9.0                       # the reference keeps its own copy
    np.testing.assert_allclose(r.position_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_allclose(r.velocity_ned_m_s, 0.0)
    np.testing.assert_allclose(r.accel_ned_m_s2, 0.0)
    assert r.yaw_rad == 0.5 and r.yaw_rate_rad_s == 0.0


@settings(max_examples=25, deadline=None)
@given(points=st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-10, 0)), min_size=1, max_size=4),
       speed=st.floats(0.2, 5.0))
def test_random_waypoints_are_continuous_and_end_at_the_last_point(points, speed):
    traj = Waypoints((0.0, 0.0, -2.0), [Waypoint(p, speed) for p in points])
    np.testing.assert_allclose(traj.sample(traj.duration_s + 1).position_ned_m, points[-1], atol=1e-9)
    ts = np.linspace(0, traj.duration_s, 400)
    pos = np.array([traj.sample(float(t)).position_ned_m for t in ts])
    if traj.duration_s > 0:
        step = np.abs(np.diff(pos, axis=0)).max()
        assert step <= speed * (ts[1] - ts[0]) * 1.0001 + 1e-9


# --- waypoint files -------------------------------------------------------------------------------


def test_toml_waypoints_relative_to_start(tmp_path):
    f = tmp_path / "square.toml"
    f.write_text('speed_m_s = 0.5\n'
                 '[[waypoints]]\nnorth_m = 2.0\neast_m = 0.0\nhold_s = 1.0\n'
                 '[[waypoints]]\nnorth_m = 2.0\neast_m = 2.0\naltitude_m = 3.0\nspeed_m_s = 1.0\nyaw_deg = 90\n')
    traj = load_trajectory(str(f), START, 2.0)
    np.testing.assert_allclose(traj.sample(0.0).position_ned_m, START + [0, 0, -2.0])
    np.testing.assert_allclose(traj.sample(traj.duration_s).position_ned_m, START + [2.0, 2.0, -3.0])
    assert traj.sample(traj.duration_s).yaw_rad == pytest.approx(math.pi / 2)
    assert traj.segments[0].duration_s == pytest.approx(1.875 * 2.0 / 0.5)
    assert traj.segments[1].duration_s == 1.0 and not traj.segments[1].dp.any()


def test_toml_waypoints_in_the_local_frame(tmp_path):
    f = tmp_path / "local.toml"
    f.write_text('frame = "local"\n[[waypoints]]\nnorth_m = 5.0\neast_m = 6.0\n')
    traj = load_trajectory(str(f), START, 2.0)
    np.testing.assert_allclose(traj.sample(traj.duration_s).position_ned_m, [5.0, 6.0, -2.0])


def test_csv_waypoints(tmp_path):
    f = tmp_path / "path.csv"
    f.write_text("# a comment\nnorth_m,east_m,speed_m_s,hold_s\n1.0,0.0,0.5,\n1.0,1.0,,2.0\n")
    traj = load_trajectory(str(f), START, 2.0)
    np.testing.assert_allclose(traj.sample(traj.duration_s).position_ned_m, START + [1.0, 1.0, -2.0])
    assert traj.segments[0].duration_s == pytest.approx(1.875 * 1.0 / 0.5)
    assert traj.segments[-1].duration_s == 2.0


@pytest.mark.parametrize("name,text,key,problem", [
    ("a.toml", '[[waypoints]]\nnorth_m = 1.0\n', "waypoints[0].east_m", "missing"),
    ("b.toml", '[[waypoints]]\nnorth_m = 1.0\neast_m = 0.0\nspeed_m_s = -1.0\n', "waypoints[0].speed_m_s", "> 0"),
    ("c.toml", '[[waypoints]]\nnorth_m = 1.0\neast_m = 0.0\nspeed = 1.0\n', "waypoints[0].speed", "unknown key"),
    ("d.toml", 'frame = "body"\n[[waypoints]]\nnorth_m = 1.0\neast_m = 0.0\n', "trajectory.frame", "one of"),
    ("e.toml", 'speed_m_s = 1.0\n', "trajectory.waypoints", "missing"),
    ("f.toml", 'waypoints = 3\n', "waypoints", "array of tables"),
    ("g.toml", 'waypoints = [\n', "", "not valid TOML"),
    ("h.csv", "north_m,east_m\n1.0,abc\n", "line 2.east_m", "must be a number"),
    ("i.csv", "north_m,up_m\n1.0,2.0\n", "header.up_m", "unknown column"),
    ("j.csv", "north_m,east_m\n1.0\n", "line 2", "cells"),
    ("k.csv", "north_m,east_m\n", "", "no waypoint rows"),
    ("l.csv", "north_m\n1.0\n", "line 2.east_m", "missing"),
])
def test_bad_waypoint_files_name_file_key_and_problem(tmp_path, name, text, key, problem):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_trajectory(str(f), START, 2.0)
    assert e.value.path == str(f)
    assert e.value.key == key
    assert problem in e.value.problem


def test_missing_file_and_bad_names(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_trajectory(str(tmp_path / "nope.toml"), START, 2.0)
    with pytest.raises(ConfigError, match="no such file"):
        load_trajectory(str(tmp_path / "nope.csv"), START, 2.0)
    with pytest.raises(ValueError, match="'spiral' is not a trajectory") as e:
        load_trajectory("spiral", START, 2.0)
    assert not isinstance(e.value, ConfigError)        # a name is not a file to report
    with pytest.raises(ValueError, match="takes no option radius_m"):
        load_trajectory("figure8", START, 2.0, radius_m=3.0)
    with pytest.raises(ValueError, match="exactly one of"):
        load_trajectory("circle", START, 2.0, speed_m_s=1.0, period_s=5.0)
    with pytest.raises(ValueError, match="altitude_m"):
        load_trajectory("hover", START, -1.0)
    # None means "default".
    assert load_trajectory("circle", START, 2.0, radius_m=None).radius_m == 2.0
