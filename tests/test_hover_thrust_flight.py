"""The hover thrust on a vehicle whose file is wrong: read from the flight stack before arming
(PX4's MPC_THR_HOVER, which sim_bridge serves as the file's figure), learnt in flight
(offboard.hover_thrust), and newtons mapped to the wire's thrust through it. Lockstep flights on
sim_bridge with configs/sih_quadx.toml, whose hover_thrust_estimate is off: PX4's stack
(offboard.link.px4) has it learnt from MPC_THR_HOVER all the same."""
from __future__ import annotations

import json

import numpy as np
import pytest

from offboard.config import load_config
from offboard.flight import ExitReason
from offboard.logs import read_log
from test_flight_sim import REPO, fly, measured, quick_config, sim_factory  # noqa: F401  (the fixture)

SIH = load_config(REPO / "configs" / "sih_quadx.toml")


def hover_thrust_flown(data, phase: str = "track") -> np.ndarray:
    """The hover thrust the wire's thrust was mapped through at each step of ``phase``: the
    normalised thrust sent per newton commanded, times the file's weight m g."""
    sel = (data.phase == phase) & (data.col("cmd_T_n") > 1.0)
    return data.col("sp_thrust")[sel] / data.col("cmd_T_n")[sel] * SIH.vehicle.hover_thrust_n


@pytest.mark.parametrize("mode", ["rates", "attitude"])
def test_heavier_vehicle_than_its_file_learns_its_hover_thrust_and_tracks(sim_factory, tmp_path, mode):  # noqa: F811
    """25 % heavier than the file says: MPC_THR_HOVER (the file's 0.49) is wrong by as much; the
    estimate converges to the vehicle's own hover thrust and the figure-8 is flown as on the
    file's vehicle."""
    cfg = quick_config(tmp_path, base="sih_quadx", sim={"mass_scale": 1.25})
    sim, port = sim_factory(cfg)
    r = fly(cfg, port, tmp_path / "log", mode=mode, trajectory="figure8")
    assert r.reason is ExitReason.COMPLETE, r.detail
    measured(f"{mode} figure-8, 25 % heavy, hover-thrust estimate", r)
    result = json.loads((tmp_path / "log" / "result.json").read_text())
    served = result["vehicle"]["params"]["MPC_THR_HOVER"]
    assert served == pytest.approx(SIH.vehicle.hover_thrust_n / 20.0, abs=1e-3)       # the file's 0.49
    data = read_log(tmp_path / "log")
    h = hover_thrust_flown(data)
    truth = 1.25 * served
    print(f"hover thrust: served {served:.3f}, true {truth:.3f}, track {h.min():.3f}-{h.max():.3f}")
    assert np.all(np.abs(h - truth) < 0.05 * truth), (h.min(), h.max(), truth)
    assert r.track_rms_m < 0.06 and r.max_tilt_deg < 30.0
