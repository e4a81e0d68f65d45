"""PX4's flight log (ULog, read with pyulog): where the vehicle really was (SIH's ground truth)
beside where EKF2 thought it was (the estimate PX4 sends over MAVLink), and what offboard's
reference asked for.

Times are PX4's boot clock in seconds: the ULog's ``timestamp`` (µs) is the clock MAVLink's
``time_boot_ms`` carries, so a row of offboard's controller.csv (``t_s``) lines up with the log.
Ground truth and the estimate have their own local origins: truth is moved into the estimate's
frame (NED, m) before they are compared, horizontally by the two origins (``ref_lat``/``ref_lon``).
Vertically both origins are the ground where the vehicle booted (z = 0 there), so no shift: their
``ref_alt`` differ by the altitude datum, not by where the ground is, and the estimate's own z at
a later arming may already have drifted (that drift is what the truth is there to show).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TRUTH_TOPIC = "vehicle_local_position_groundtruth"
ESTIMATE_TOPIC = "vehicle_local_position"
TRUTH_ATTITUDE_TOPIC = "vehicle_attitude_groundtruth"
EARTH_RADIUS_M = 6371000.0          # PX4's CONSTANTS_RADIUS_OF_EARTH (its local projection)


@dataclass(frozen=True)
class Track:
    """Positions (N, 3) in local NED (m) at times ``t_s`` (s, PX4 boot clock)."""

    t_s: np.ndarray
    position_ned_m: np.ndarray

    def at(self, t_s) -> np.ndarray:
        """Positions at ``t_s`` (linear interpolation; clamped at the ends)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return np.column_stack([np.interp(t, self.t_s, self.position_ned_m[:, i]) for i in range(3)])


@dataclass(frozen=True)
class Px4Log:
    truth: Track                     # SIH's true position, in the estimate's frame
    estimate: Track                  # EKF2's
    attitude_t_s: np.ndarray
    truth_tilt_deg: np.ndarray       # true tilt (angle of body z from vertical), deg
    landed_t_s: np.ndarray           # vehicle_land_detected: times and 'landed' flags
    landed: np.ndarray
    messages: list[tuple[float, str]]   # PX4's logged console messages (s, text)

    def tilt_after(self, t_s: float) -> float:
        """Largest true tilt from ``t_s`` to the end of the log (deg)."""
        sel = self.attitude_t_s >= t_s
        return float(self.truth_tilt_deg[sel].max()) if sel.any() else math.nan

    def first_landed_after(self, t_s: float) -> float | None:
        """When the land detector first said landed after ``t_s`` (s), None if never."""
        sel = (self.landed_t_s >= t_s) & (self.landed > 0)
        return float(self.landed_t_s[sel][0]) if sel.any() else None


def _track(d: dict, offset_ned_m=(0.0, 0.0, 0.0)) -> Track:
    return Track(d["timestamp"] / 1e6, np.column_stack([d["x"], d["y"], d["z"]]) + np.asarray(offset_ned_m))


def origin_offset_ned_m(from_ref: tuple[float, float, float], to_ref: tuple[float, float, float]) -> np.ndarray:
    """Where the origin ``from_ref`` (lat deg, lon deg, alt m) lies in the local frame of
    ``to_ref`` (NED, m): the small-distance equirectangular projection (origins metres apart);
    down from the altitudes (read_px4_log keeps only the horizontal part)."""
    lat0 = math.radians(to_ref[0])
    dn = math.radians(from_ref[0] - to_ref[0]) * EARTH_RADIUS_M
    de = math.radians(from_ref[1] - to_ref[1]) * EARTH_RADIUS_M * math.cos(lat0)
    return np.array([dn, de, -(from_ref[2] - to_ref[2])])


def tilt_deg_from_quat(q: np.ndarray) -> np.ndarray:
    """Tilt (deg) of quaternions (N, 4) w x y z: the angle between body z and world z."""
    w, x, y, z = q.T
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    return np.degrees(np.arccos(np.clip(cos_tilt, -1.0, 1.0)))


def read_px4_log(path: str | Path) -> Px4Log:
    from pyulog import ULog
    u = ULog(str(path), [TRUTH_TOPIC, ESTIMATE_TOPIC, TRUTH_ATTITUDE_TOPIC, "vehicle_land_detected"])
    g = u.get_dataset(TRUTH_TOPIC).data
    e = u.get_dataset(ESTIMATE_TOPIC).data
    ref = lambda d: (float(d["ref_lat"][-1]), float(d["ref_lon"][-1]), float(d["ref_alt"][-1]))  # noqa: E731
    att = u.get_dataset(TRUTH_ATTITUDE_TOPIC).data
    q = np.column_stack([att[f"q[{i}]"] for i in range(4)])
    land = u.get_dataset("vehicle_land_detected").data
    offset = origin_offset_ned_m(ref(g), ref(e))
    offset[2] = 0.0
    return Px4Log(truth=_track(g, offset), estimate=_track(e),
                  attitude_t_s=att["timestamp"] / 1e6, truth_tilt_deg=tilt_deg_from_quat(q),
                  landed_t_s=land["timestamp"] / 1e6, landed=np.asarray(land["landed"]),
                  messages=[(m.timestamp / 1e6, m.message) for m in u.logged_messages])


def position_error_m(track: Track, t_s: np.ndarray, reference_ned_m: np.ndarray) -> np.ndarray:
    """Distance (m) between ``track`` and the reference (N, 3) at the times ``t_s`` (N,)."""
    return np.linalg.norm(track.at(t_s) - np.asarray(reference_ned_m), axis=1)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def estimate_error_m(log: Px4Log, t_s: np.ndarray) -> np.ndarray:
    """How far the estimate was from the truth (m) at the times ``t_s``."""
    return np.linalg.norm(log.estimate.at(t_s) - log.truth.at(t_s), axis=1)


def tracking_against_truth(log: Px4Log, flight_dir: str | Path, phase: str = "track") -> dict:
    """Tracking of one offboard flight (its controller.csv) against the estimate and the truth,
    over the rows of ``phase``: RMS and max (m), and the estimate's own RMS error there."""
    from .logs import read_log
    data = read_log(flight_dir)
    sel = data.phase == phase
    t = data.col("t_s")[sel]
    ref = np.column_stack([data.col(f"ref_{a}_m")[sel] for a in "xyz"])
    est = position_error_m(log.estimate, t, ref)
    tru = position_error_m(log.truth, t, ref)
    return {"phase": phase, "steps": int(sel.sum()),
            "estimate_rms_m": rms(est), "estimate_max_m": float(est.max()) if len(est) else math.nan,
            "truth_rms_m": rms(tru), "truth_max_m": float(tru.max()) if len(tru) else math.nan,
            "estimate_vs_truth_rms_m": rms(estimate_error_m(log, t))}


def flight_figures(ulog_path: str | Path, flight_dir: str | Path) -> dict:
    """Tracking against the estimate and the truth, and the true tilt after touchdown, of the
    offboard flight in ``flight_dir`` (its result.json and controller.csv) flown into PX4's
    ``ulog_path``."""
    import json
    result = json.loads((Path(flight_dir) / "result.json").read_text())
    log = read_px4_log(ulog_path)
    out = tracking_against_truth(log, flight_dir)
    touchdown = [p["vehicle_time_s"] for p in result["phases"] if p["phase"] == "touchdown"]
    out["exit_code"] = result["exit_code"]
    out["truth_tilt_after_touchdown_deg"] = log.tilt_after(touchdown[0]) if touchdown else None
    out["px4_messages"] = [m for _, m in log.messages if "[commander]" in m or "[navigator]" in m]
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m offboard.ulog PX4_LOG.ulg FLIGHT_DIR``: one offboard flight against SIH's truth (JSON)."""
    import argparse
    import json
    ap = argparse.ArgumentParser(prog="python -m offboard.ulog", description=main.__doc__)
    ap.add_argument("ulog", help="PX4's ULog of the flight (WORKDIR/rootfs/log/DATE/TIME.ulg)")
    ap.add_argument("flight_dir", help="offboard's log directory of the same flight (--log-dir)")
    a = ap.parse_args(argv)
    try:
        print(json.dumps(flight_figures(a.ulog, a.flight_dir)))
    except (OSError, KeyError, ValueError) as e:
        print(f"python -m offboard.ulog: error: {e}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
