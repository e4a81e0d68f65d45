"""offboard on the real flight stack (PX4 SITL, SIH) with the LQI designs of configs/sih_quadx.toml,
and sim_bridge's prediction of it: the same flights on both, in rates and in attitude mode, the mean
track RMS against the estimate within issue 12's +-30 % of PX4's (the [sim] table of the file is
what makes sim_bridge behave like SIH)."""
from __future__ import annotations

import os
import re
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from bench.px4_tracking import CONFIG, offboard_run, track_figures
from offboard.config import load_config

MODES = ("rates", "attitude")
# One PX4 flight's track RMS is set by the estimate error EKF2 happens to have in that flight: it
# scatters by about 18 % (1 sigma, 23 fresh PX4 flights' errors replayed through sim_bridge), one
# sim_bridge seed's by about 9 %. Two PX4 flights a mode (the modes side by side, each on its own
# fresh PX4) and two seeds put the ratio of the means within 0.8-1.2 most of the time; when either
# ratio is outside it, a third PX4 round decides on the mean of three against the 0.7-1.3.
# The band is never wider than the issue's.
PX4_ROUNDS, PX4_MORE_ROUNDS = 2, 1
SIM_SEEDS = 2
# sim_bridge's lockstep loop never misses a step, so a PX4 flight is only compared when offboard's
# loop kept its rate too: it completed and missed at most MAX_MISSED_FRACTION of its deadlines.
# Starved of CPU (two cores, the suite's three workers beside it), a flight misses a fifth of them
# (latency p99 20-66 ms instead of 4-5 ms) and ends in a failsafe or flies 0.3 m RMS (seen: ENVELOPE,
# MODE_LOST); such a flight is flown again, its reason printed. The prediction is what this test is
# about; test_px4_flights tests the flights' own outcomes.
PX4_ATTEMPTS = 3
MAX_MISSED_FRACTION = 0.01       # healthy flights here: 2-9 of about 3,800 steps
FIRST_BAND, BAND = (0.8, 1.2), (0.7, 1.3)
# sim_bridge flies in lockstep (its results do not depend on the machine's load) and at a lower
# priority than the real-time PX4 flights it runs beside, so it does not load them.
SIM_NICE = 10
# Both real-time ends share two cores with the rest of the suite: a sender waiting 111 ms for a
# core ended one flight STALE_STATE under the file's 0.1 s bound (seen under a compile load). The
# test is about the tracking the two predict alike, not about that failsafe (test_px4_flights and
# test_flight_sim test it), so both fly with a bound a busy machine keeps; it changes no setpoint.
LOADED_STATE_MAX_AGE_S = 0.5


def loaded_machine_config(directory: Path) -> Path:
    """CONFIG with ``state_max_age_s`` = LOADED_STATE_MAX_AGE_S, everything else as it is."""
    text, n = re.subn(r"^state_max_age_s = [^#\n]*", f"state_max_age_s = {LOADED_STATE_MAX_AGE_S}  ",
                      CONFIG.read_text(encoding="utf-8"), flags=re.M)
    assert n == 1
    path = directory / CONFIG.name
    path.write_text(text, encoding="utf-8")
    return path


def loop_kept_its_rate(res: dict) -> bool:
    timing = res.get("timing") or {}
    steps = timing.get("steps") or 0
    return res.get("reason") == "COMPLETE" and steps > 0 and \
        timing.get("deadline_misses", steps) <= MAX_MISSED_FRACTION * steps


def fly_px4(px4_sitl_factory, mode: str, config: Path, log_dir: Path) -> float:
    """One ``offboard run`` on a fresh PX4 whose loop kept its rate (flown again, up to
    PX4_ATTEMPTS, when it did not): its track RMS against the estimate (m)."""
    for attempt in range(PX4_ATTEMPTS):
        sitl = px4_sitl_factory()
        try:
            res, track = offboard_run(mode, config, sitl.connection, log_dir / str(attempt))
        finally:
            sitl.stop()
        fig = track_figures(res, track)
        if fig["ok"] and loop_kept_its_rate(res):
            return fig["estimate"]["rms_m"]
        print(f"PX4 {mode} flight {attempt + 1} of {PX4_ATTEMPTS} not compared: {res.get('reason')}, "
              f"timing {res.get('timing')}, figures {fig}")
    pytest.fail(f"PX4 {mode}: no flight of {PX4_ATTEMPTS} completed with its loop at its rate: {fig}")


def fly_sim_bridge(sim_vehicle_factory, mode: str, config: Path, seed: int, log_dir: Path) -> float:
    """The same ``offboard run`` against sim_bridge in lockstep, one state a step at the rate PX4
    streams it (the file's [sim] max_stream_rate_hz): its track RMS against the estimate (m)."""
    cfg = load_config(config)
    step_ms = 1000.0 / float(cfg.raw["sim"]["max_stream_rate_hz"])
    sim = sim_vehicle_factory(vehicle=config, lockstep=True, seed=seed, step_ms=step_ms)
    try:
        res, track = offboard_run(mode, config, sim.connection, log_dir, sync=sim.sync)
    finally:
        sim.stop()
    fig = track_figures(res, track)
    assert fig["ok"], (mode, seed, fig)
    return fig["estimate"]["rms_m"]


def ratios(sim: dict[str, list[float]], px4: dict[str, list[float]]) -> dict[str, float]:
    return {m: float(np.mean(sim[m]) / np.mean(px4[m])) for m in MODES}


@pytest.mark.timeout(600)
def test_sim_bridge_predicts_px4_tracking(px4_sitl_factory, sim_vehicle_factory, tmp_path):
    config = loaded_machine_config(tmp_path)
    sim: dict[str, list[float]] = {m: [] for m in MODES}
    px4: dict[str, list[float]] = {m: [] for m in MODES}

    def sim_flights() -> None:
        # Linux: the nice value is the thread's, and the processes it starts inherit it.
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), SIM_NICE)
        for seed in range(SIM_SEEDS):
            for m in MODES:
                sim[m].append(fly_sim_bridge(sim_vehicle_factory, m, config, seed, tmp_path / f"sim-{m}-{seed}"))

    def px4_round(i: int) -> None:
        with ThreadPoolExecutor(len(MODES)) as pool:
            rms = pool.map(lambda m: fly_px4(px4_sitl_factory, m, config, tmp_path / f"px4-{m}-{i}"), MODES)
            for m, r in zip(MODES, rms):
                px4[m].append(r)

    with ThreadPoolExecutor(1) as sim_pool:
        sim_done = sim_pool.submit(sim_flights)
        for i in range(PX4_ROUNDS):
            px4_round(i)
        sim_done.result()
    r = ratios(sim, px4)
    if not all(FIRST_BAND[0] <= x <= FIRST_BAND[1] for x in r.values()):
        for i in range(PX4_ROUNDS, PX4_ROUNDS + PX4_MORE_ROUNDS):
            px4_round(i)
        r = ratios(sim, px4)
    detail = f"sim_bridge {sim} vs PX4 {px4}: ratios {r}"
    print(detail)
    assert all(BAND[0] <= x <= BAND[1] for x in r.values()), detail
