"""offboard on the real flight stack (PX4 SITL, SIH) with the LQI designs of configs/sih_quadx.toml,
and sim_bridge's prediction of it: the same flight on both, the track RMS against the estimate
within +-30 % (the [sim] table of the file is what makes sim_bridge behave like SIH)."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

from scenarios import InBackground

from bench.px4_tracking import CONFIG, fly_sim_bridge, offboard_run, track_figures

FLIGHTS = 2          # per side: one flight's RMS varies by about +-25 % run to run


@pytest.mark.timeout(400)
@pytest.mark.parametrize("mode", ["rates"])
def test_sim_bridge_predicts_px4_tracking(px4_sitl_factory, mode):
    px4, sim = [], []
    for i in range(FLIGHTS):
        sitl = px4_sitl_factory()
        # The simulator's flight beside PX4's: both real time, both mostly waiting.
        sim_flight = InBackground(fly_sim_bridge, mode, {}, CONFIG, seed=i)
        with tempfile.TemporaryDirectory() as tmp:
            res, track = offboard_run(mode, CONFIG, sitl.connection, Path(tmp) / "log")
        sitl.stop()
        fig = track_figures(res, track)
        assert fig["ok"], fig
        px4.append(fig["estimate"]["rms_m"])
        s = sim_flight.join(300.0)
        assert s is not None and s["ok"], s
        sim.append(s["estimate"]["rms_m"])
    ratio = float(np.mean(sim) / np.mean(px4))
    assert 0.7 <= ratio <= 1.3, f"sim_bridge {sim} vs PX4 {px4}: ratio {ratio:.2f}"
