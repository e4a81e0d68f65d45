"""The UDP admission rules of offboard/link/datagram.py that are not about hostile senders."""
import subprocess
import time

from pymavlink.dialects.v20 import common as mavlink2

from bench.loop_latency import ROOT, bench_config, contender_argv, free_udp_port
from bench.vehicle import BenchVehicle
from offboard.link.datagram import MSG_ID_HEARTBEAT
from offboard.link.fastpath import frame_msg_id


def test_heartbeat_is_recognised_from_the_header():
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3).pack(mav))
    att = bytes(mavlink2.MAVLink_attitude_quaternion_message(1, 1, 0, 0, 0, 0, 0, 0).pack(mav))
    assert frame_msg_id(hb) == MSG_ID_HEARTBEAT and frame_msg_id(att) != MSG_ID_HEARTBEAT
    assert frame_msg_id(b"\xfd\x00") == -1


# A bound for a busy machine (over as soon as offboard arms in OFFBOARD): its start-up, its 3 s
# wait for AUTOPILOT_VERSION (this vehicle only acknowledges the request) and the pre-stream took
# over 20 s with a compile and the rest of the suite beside it.
ENGAGE_WITHIN_NS = 60e9


def test_a_vehicle_streaming_at_1khz_before_we_connect_is_found(tmp_path):
    """Its state stream must not use up the admission budget its 1 Hz HEARTBEAT needs."""
    port = free_udp_port()
    proc = subprocess.Popen(contender_argv("offboard", port, 1000.0, bench_config(tmp_path), tmp_path / "log"),
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        vehicle = BenchVehicle(port, 1000.0, stream_after_peer=False)
        t0 = time.perf_counter_ns()
        vehicle.run(lambda rec, now: rec.engaged_t_ns is not None or now - t0 > ENGAGE_WITHIN_NS or proc.poll() is not None)
        assert vehicle.rec.engaged_t_ns is not None, f"offboard never engaged (exit {proc.poll()})"
    finally:
        proc.kill()
        proc.wait()
