"""The flight's phase sequence, step by step, on sim-bridge: each phase says what it says, in the
order it says it (events.csv: the kinds and texts the console, the logs and the result carry).

Numbers in the texts (heights, durations) vary from flight to flight and are written ``#``; the
vehicle's own EVENT texts are its business and left out, and so is a stream request a loaded
machine left unanswered. Two endings are the vehicle's choice:
it lands the last metre itself (AUTO.LAND) and may disarm before we ask.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import re
import threading
from pathlib import Path

from offboard.flight import ExitReason, Flight
from offboard.link import open_link
from offboard.logs import FlightLog
from test_flight_sim import Sim, fly, free_udp_port, quick_config, wait_phase

UP_TO_TOUCHDOWN = [
    ("connect", "vehicle system # component #, mode AUTO.LOITER, disarmed (link pymavlink)"),
    ("events", "no event texts: the vehicle does not claim MAVLink FTP; its EVENTs are shown by id"),
    ("params", "MPC_THR_HOVER #; newtons to thrust through hover thrust #; learnt in flight from there"),
    ("phase", "prestream"),
    ("phase", "arm"),
    ("armed", "armed"),
    ("phase", "offboard"),
    ("mode", "in OFFBOARD, taking off"),
    ("phase", "takeoff"),
    ("phase", "track"),
    ("track", "tracking hover (# s)"),
    ("phase", "land"),
    ("land", "landing"),
    ("land", "handed the last # m to the vehicle's AUTO.LAND"),
    ("touchdown", "touchdown (the vehicle's land detector)"),
    ("phase", "touchdown"),
]
DISARMED_BY_ITSELF = [("disarmed", "landed; the vehicle disarmed by itself"), ("phase", "done")]
DISARMED_WHEN_ASKED = [("phase", "disarm"), ("disarmed", "landed and disarmed"), ("phase", "done")]
COMPLETE = [("exit", "COMPLETE (exit #): flight complete: landed and disarmed")]
INTERRUPTED = [("stop", "INTERRUPTED during done: landed and disarmed after the interrupt"),
               ("exit", "INTERRUPTED (exit #): interrupted (Ctrl-C / SIGTERM); landed and disarmed after the interrupt")]


# A stream request whose ACK a loaded machine lost (before the flight; what the vehicle sends decides).
STREAM_UNANSWERED = "(continuing with what the vehicle sends)"


def events(log_dir: Path) -> list[tuple[str, str]]:
    """(kind, text) of the flight's events, each number as ``#``, without the vehicle's own texts."""
    with open(log_dir / "events.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    return [(r["kind"], re.sub(r"-?\d+(\.\d+)?", "#", r["message"])) for r in rows
            if r["kind"] not in ("vehicle", "result") and not r["message"].endswith(STREAM_UNANSWERED)]


def endings(middle: list[tuple[str, str]], last: list[tuple[str, str]]) -> list[list[tuple[str, str]]]:
    return [middle + DISARMED_BY_ITSELF + last, middle + DISARMED_WHEN_ASKED + last]


def test_each_phase_says_the_same_on_a_whole_flight(tmp_path):
    cfg = quick_config(tmp_path)
    port = free_udp_port()
    sim = Sim(cfg, port, log_path=tmp_path / "sim.log")
    try:
        r = fly(cfg, port, tmp_path / "log", mode="rates", trajectory="hover")
    finally:
        sim.stop()
    assert r.reason is ExitReason.COMPLETE, r.detail
    assert events(tmp_path / "log") in endings(UP_TO_TOUCHDOWN, COMPLETE)


class WithoutLandDetector:
    """The link, but the vehicle's status never carries a landed state (a vehicle that sends no
    EXTENDED_SYS_STATE): offboard lands it into the ground under its own control."""

    def __init__(self, link):
        self._link = link

    def __getattr__(self, name):
        return getattr(self._link, name)

    def status(self):
        st = self._link.status()
        return None if st is None else dataclasses.replace(st, landed_state=None)


def fly_in_thread(tmp_path: Path, hover_s: float, wrap=lambda link: link, in_track=None):
    """A rates-mode hover on sim-bridge flown by a Flight in a thread; ``in_track(flight)`` runs
    once it tracks. Returns the FlightResult and the log folder."""
    from offboard.cli.run import setup_flight
    cfg = quick_config(tmp_path, options={"hover": {"duration_s": hover_s}})
    setup = setup_flight(argparse.Namespace(config=str(cfg), mode="rates", trajectory="hover", rate_hz=None))
    port = free_udp_port()
    sim = Sim(cfg, port, log_path=tmp_path / "sim.log")
    log_dir = tmp_path / "log"
    log = FlightLog(log_dir, controller=setup.controller)
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", on_frame=log.record_mavlink)
    flight = Flight(wrap(link), setup.controller, setup.fc, "hover", setup.rate_hz, sync_state=True, log=log,
                    trajectory_options=setup.fc.options_for("hover"), echo=lambda s: None)
    box = {}
    th = threading.Thread(target=lambda: box.update(r=flight.run()))
    th.start()
    try:
        if in_track is not None:
            assert wait_phase(log_dir, "track", 90.0)
            in_track(flight)
        th.join(120.0)
        assert not th.is_alive()
    finally:
        link.close()
        log.close()
        sim.stop()
    return box["r"], log_dir


def test_an_interrupt_in_track_brakes_lands_and_says_so(tmp_path):
    """A first stop request while tracking: the brake-then-descend landing (trajectory.Brake,
    trajectory.Then), the rest of the landing as on a whole flight, exit INTERRUPTED."""
    r, log_dir = fly_in_thread(tmp_path, 60.0, in_track=lambda flight: flight.request_stop())
    assert r.reason is ExitReason.INTERRUPTED, r.detail
    before = UP_TO_TOUCHDOWN[:UP_TO_TOUCHDOWN.index(("phase", "land"))]
    middle = (before + [("interrupt", "interrupted: landing here (Ctrl-C again to stop at once)")]
              + UP_TO_TOUCHDOWN[len(before):])
    assert events(log_dir) in endings(middle, INTERRUPTED)


def test_without_a_land_detector_offboard_lands_it_and_asks_to_disarm(tmp_path):
    """No landed state from the vehicle: no handover, our descent into the ground, our touchdown
    (the estimate at the ground, or the stalled descent), idle, then disarm asked."""
    r, log_dir = fly_in_thread(tmp_path, 2.0, wrap=WithoutLandDetector)
    assert r.reason is ExitReason.COMPLETE, r.detail
    before = UP_TO_TOUCHDOWN[:UP_TO_TOUCHDOWN.index(("land", "landing")) + 1]
    ours = [before + [("touchdown", f"touchdown ({why}): idle thrust, waiting for the vehicle's land detector"),
                      ("phase", "touchdown")]
            for why in ("the estimate at the ground", "the descent stalled # m above the start by the estimate")]
    assert any(events(log_dir) in endings(middle, COMPLETE) for middle in ours)
    assert r.touchdown["disarm"] in ("accepted", "by the vehicle") and "handover_height_m" not in r.touchdown
