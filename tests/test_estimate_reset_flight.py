"""An estimator reset in flight: sim_bridge's estimate jumps 0.25 m north (below estimate_jump_m,
so the jump alone is not taken as a reset) while the vehicle does not move, as EKF2's does when
it re-anchors; with ODOMETRY's reset_counter raised at the same time (as PX4's is) the controller
moves its reference with the estimate (offboard.estimate, the jump path) instead of flying the
vehicle 0.25 m south. A relay between sim_bridge and offboard makes the reset: it adds the jump
to LOCAL_POSITION_NED and ODOMETRY and raises the counter."""
from __future__ import annotations

import threading

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from fault_relay import FaultRelay
from offboard.cli.demo import free_udp_port
from offboard.flight import ExitReason
from offboard.logs import read_log
from scenarios import InBackground
from test_flight_sim import Sim, fly, quick_config, wait_phase

JUMP_N_M = 0.25


class ResettingRelay(FaultRelay):
    """A relay that, once :meth:`reset` is called, moves the vehicle's reported position by
    JUMP_N_M north (LOCAL_POSITION_NED, ODOMETRY) and, when ``with_counter``, raises ODOMETRY's
    reset_counter by one: what EKF2 sends when it resets."""

    def __init__(self, client_port: int, with_counter: bool):
        super().__init__(client_port)
        self.with_counter = with_counter
        self._jumped = threading.Event()
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._packers: dict[tuple[int, int], mavlink.MAVLink] = {}

    def reset(self) -> None:
        self._jumped.set()

    def _rewrite(self, data: bytes) -> bytes:
        if not self._jumped.is_set():
            return data
        msgs = self._parser.parse_buffer(data) or []
        if not any(m.get_type() in ("LOCAL_POSITION_NED", "ODOMETRY") for m in msgs):
            return data
        out = b""
        for m in msgs:
            if m.get_type() in ("LOCAL_POSITION_NED", "ODOMETRY"):
                m.x += JUMP_N_M
                if m.get_type() == "ODOMETRY" and self.with_counter:
                    m.reset_counter += 1
            key = (m.get_srcSystem(), m.get_srcComponent())
            packer = self._packers.setdefault(key, mavlink.MAVLink(None, srcSystem=key[0], srcComponent=key[1]))
            packer.seq = m.get_seq()
            out += m.pack(packer)
        return out

    def _schedule(self, now, data, sock, addr, faults, stats) -> None:
        if sock is self.client_sock:
            data = self._rewrite(data)
        super()._schedule(now, data, sock, addr, faults, stats)


def _fly_with_reset(tmp, with_counter: bool):
    cfg = quick_config(tmp, base="sih_quadx", options={"hover": {"duration_s": 5.0}})
    client_port = free_udp_port()
    relay = ResettingRelay(client_port, with_counter).start()
    sim = Sim(cfg, relay.vehicle_port, lockstep=False, log_path=tmp / "sim.log")
    try:
        flight = InBackground(fly, cfg, client_port, tmp / "log", mode="rates", trajectory="hover")
        assert wait_phase(tmp / "log", "track", 60.0), "the flight never reached its track phase"
        t_track = sim.last["t_sim_s"]
        # 1.5 s into the hover (the integrators settled), EKF2 "resets".
        assert sim.wait_status(lambda d: d["t_sim_s"] > t_track + 1.5, 30.0), sim.last
        relay.reset()
        r = flight.join(90.0)
        assert r is not None, "the flight did not end"
        return r, read_log(tmp / "log")
    finally:
        sim.stop()
        relay.close()


def test_a_reset_with_its_counter_moves_the_reference_not_the_vehicle(tmp_path):
    r, data = _fly_with_reset(tmp_path / "counter", with_counter=True)
    assert r.reason is ExitReason.COMPLETE, r.detail
    track = data.phase == "track"
    x = data.col("x_m")[track]
    assert x.max() - x.min() > 0.8 * JUMP_N_M                 # the estimate did jump
    t = data.col("t_s")[track]
    err = np.hypot(data.col("err_x_m"), data.col("err_y_m"))[track]
    big = t[err > 0.08]
    print(f"\nmeasured: reset with its counter, error above 8 cm for {len(big)} steps ({np.ptp(big) if len(big) else 0:.3f} s)")
    # The law saw the jump as an error only until the counter came (ODOMETRY streams at 30 Hz
    # beside LOCAL_POSITION_NED's 100): a few steps, not the vehicle flown 0.25 m back.
    assert len(big) <= 5 and (len(big) == 0 or np.ptp(big) < 0.06), big

    r0, data0 = _fly_with_reset(tmp_path / "plain", with_counter=False)
    assert r0.reason is ExitReason.COMPLETE, r0.detail
    track0 = data0.phase == "track"
    err0 = np.hypot(data0.col("err_x_m"), data0.col("err_y_m"))[track0]
    t0 = data0.col("t_s")[track0]
    big0 = t0[err0 > 0.08]
    print(f"measured: the same jump without the counter, error above 8 cm for {np.ptp(big0):.3f} s, largest {err0.max():.3f} m")
    # Without the counter the same 0.25 m is flown back as an error.
    assert err0.max() > 0.8 * JUMP_N_M and np.ptp(big0) > 0.2
