"""The least a Python loop with our controller can do: a lower bound for ``offboard --busy-poll-us``.

One thread, one socket, nothing else: it busy-polls the socket (as ``offboard --busy-poll-us``
does, from ``BUSY_POLL_US`` before the next state is due), decodes ATTITUDE_QUATERNION and
LOCAL_POSITION_NED with the lean decoder (offboard.link.fastpath), runs the real rates controller
(x500, hover at 1 m) on each LOCAL_POSITION_NED, encodes the setpoint with the lean encoder, whose
time_boot_ms echoes the state's, and sends it back. No flight sequence, no checks of who sends,
no counters, no logs, no failsafes: what ``offboard`` adds over this is what its own figure
costs beyond this one.

    python -m bench.echo_lean PORT [BUSY_POLL_US]   # listens on udp 127.0.0.1:PORT
"""
from __future__ import annotations

import select
import socket
import sys
import time
from pathlib import Path


from offboard.config import load_config
from offboard.controller import Controller
from offboard.design import design_from_config
from offboard.link import fastpath
from offboard.link.encode import setpoint_frame
from offboard.link.arrival import ArrivalClock, spin_yield
from offboard.state import VehicleState
from offboard.trajectory import Hover

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "x500.toml"


def main(argv: list[str] | None = None) -> int:
    args = argv if argv is not None else sys.argv[1:]
    port = int(args[0])
    spin_s = float(args[1]) * 1e-6 if len(args) > 1 else 1.0
    cfg = load_config(CONFIG)
    controller = Controller(design_from_config(cfg, "rates"), cfg.vehicle, cfg.controller, "rates")
    ref = Hover([0.0, 0.0, -1.0]).sample(0.0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(False)
    arrivals = ArrivalClock()
    attitude = None
    seq = 0
    while True:
        now = time.monotonic()
        if not arrivals.polling(now, spin_s):
            until = arrivals.next_s() - spin_s - now
            select.select((sock,), (), (), until if 0.0 < until < 1.0 else 1.0)
        try:
            data, addr = sock.recvfrom(4096)
        except BlockingIOError:
            spin_yield()
            continue
        msg_id = fastpath.frame_msg_id(data)
        if msg_id == fastpath.MSG_ID_ATTITUDE_QUATERNION:
            attitude = fastpath.decode_attitude_quaternion(data) or attitude
        elif msg_id == fastpath.MSG_ID_LOCAL_POSITION_NED and attitude is not None:
            position = fastpath.decode_local_position_ned(data)
            if position is None:
                continue
            t_ms, pos, vel = position
            state = VehicleState(time.monotonic(), pos, vel, attitude[1], attitude[2])
            sp = controller.command(state, ref, 0.001)
            seq = (seq + 1) & 0xFF
            sock.sendto(setpoint_frame(sp, data[5], data[6], t_ms, seq, 1, 191)[1], addr)
            arrivals.observe(state.time_s)


if __name__ == "__main__":
    sys.exit(main())
