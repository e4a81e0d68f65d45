"""Where the busy loop's time goes: the state->setpoint path step by step, offboard's link against
the lean echo (bench/echo_lean.py), in one process.

``bench.loop_latency`` measures the whole path, wake-ups and all; this takes the processing
apart. One thread sends a state's two datagrams (ATTITUDE_QUATERNION, LOCAL_POSITION_NED) over
loopback, waits until each is in the receiving socket, and times each step of the receiver that
takes it (µs, ``time.perf_counter_ns``), alternating, step for step:

1. an empty poll: one turn of the busy wait with nothing to read;
2. / 3. one datagram from the socket to the state (offboard: ``Transport.poll``, i.e. the
   receive path, the counters, the tlog deferral and the state assembler; lean: ``recvfrom`` and
   the lean decoder);
4. the snapshot the controller gets (offboard: what ``PymavlinkLink.wait_fresh`` does once the
   state is there, ``StateAssembler.is_fresh`` and ``latest``: the wait's own set-up runs before
   the state comes; lean: one ``VehicleState``);
5. the reference and the rates controller (the same ``Controller.command`` in both);
6. the setpoint to the wire (offboard: ``PymavlinkLink.send_setpoint``, whose count and tlog
   hand-off come after the datagram left; lean: the lean encoder and ``sendto``).

No wake-up is in any step (the datagram is there before the clock starts), so the sums are the
pure processing; what ``loop_latency`` measures beyond them is waking and waiting.

    python -m bench.hot_path_steps            # 20,000 states
    python -m bench.hot_path_steps --states 5000
"""
from __future__ import annotations

import gc
import os
import select
import socket
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from offboard.cli.demo import free_udp_port  # noqa: E402
from offboard.config import load_config  # noqa: E402
from offboard.controller import Controller  # noqa: E402
from offboard.design import design_from_config  # noqa: E402
from offboard.link import fastpath, open_link  # noqa: E402
from offboard.link.arrival import spin_yield  # noqa: E402
from offboard.link.encode import setpoint_frame  # noqa: E402
from offboard.state import VehicleState  # noqa: E402
from offboard.trajectory import Hover  # noqa: E402

from .common import parser, progress, summarize, table, write_result  # noqa: E402

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "x500.toml"
STEPS = ("empty poll", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "snapshot", "controller", "send")
CONNECT_S = 2.5          # the vehicle's stream before measuring: admitted, the socket connected


class Sender:
    """The vehicle's side: MAVLink 2 frames from system 1 component 1, over loopback."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def _frame(self, msg) -> bytes:
        b = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return b

    def heartbeat(self) -> bytes:
        return self._frame(mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))

    def attitude(self, t_ms: int) -> bytes:
        return self._frame(mavlink.MAVLink_attitude_quaternion_message(t_ms, 1, 0, 0, 0, 0.01, 0.0, 0.0, [1, 0, 0, 0]))

    def position(self, t_ms: int) -> bytes:
        return self._frame(mavlink.MAVLink_local_position_ned_message(t_ms, 0.01, 0.0, -1.0, 0.0, 0.0, 0.0))


def waiter(sock: socket.socket):
    """A function that returns once a datagram is waiting in ``sock`` (bounded: 0.1 s)."""
    p = select.poll()
    p.register(sock.fileno(), select.POLLIN)
    return lambda: p.poll(100)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--states", type=int, default=20000, help="states per receiver (default 20,000)")
    args = p.parse_args(argv)
    n_states = 300 if args.smoke else args.states
    cfg = load_config(CONFIG)
    controller = Controller(design_from_config(cfg, "rates"), cfg.vehicle, cfg.controller, "rates")
    path = Hover([0.0, 0.0, -1.0])
    tx = Sender()

    # offboard: the pymavlink link, with a tlog sink as a flight has, connected to the sender.
    port = free_udp_port()
    dest = ("127.0.0.1", port)
    link = open_link("pymavlink", f"udpin:127.0.0.1:{port}", on_frame=lambda b, t: None)
    stop = threading.Event()

    def stream():
        t_ms = 1
        while not stop.is_set():
            if t_ms % 50 == 1:
                tx.sock.sendto(tx.heartbeat(), dest)
            tx.sock.sendto(tx.attitude(t_ms), dest)
            tx.sock.sendto(tx.position(t_ms), dest)
            t_ms += 5
            time.sleep(0.005)

    feeder = threading.Thread(target=stream, daemon=True)
    feeder.start()
    link.connect(10.0)
    mark, t_end = None, time.monotonic() + CONNECT_S
    while time.monotonic() < t_end:
        s = link.wait_fresh(mark, 0.5)
        mark = s.mark if s is not None else mark
    stop.set()
    feeder.join()
    link.busy_poll_s = 1e-3
    tr, a = link.transport, link.assembler
    s = link.wait_fresh(mark, 0.1)
    mark = s.mark if s is not None else mark
    wait_link = waiter(tr.receiver._conn.port)

    # lean: bench/echo_lean.py's socket and steps.
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    lean_dest = rx.getsockname()
    wait_lean = waiter(rx)
    back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    back.bind(("127.0.0.1", 0))
    back.setblocking(False)
    back_addr = back.getsockname()
    ref0 = path.sample(0.0)

    pc = time.perf_counter_ns
    samples = {(who, step): [] for who in ("offboard", "lean") for step in STEPS}
    t_ms = 1_000_000

    def offboard_state():
        nonlocal mark
        rec = [samples["offboard", k].append for k in STEPS]
        t0 = pc()
        if not a.is_fresh(mark) and not tr.poll():
            spin_yield()
        rec[0]((pc() - t0) / 1e3)
        tx.sock.sendto(tx.attitude(t_ms), dest)
        wait_link()
        t0 = pc()
        tr.poll()
        rec[1]((pc() - t0) / 1e3)
        tx.sock.sendto(tx.position(t_ms), dest)
        wait_link()
        t0 = pc()
        tr.poll()
        rec[2]((pc() - t0) / 1e3)
        t0 = pc()
        s = a.latest() if a.is_fresh(mark) else None
        rec[3]((pc() - t0) / 1e3)
        mark = s.mark
        t0 = pc()
        sp = controller.command(s.state, path.sample(s.vehicle_time_s), 0.001)
        rec[4]((pc() - t0) / 1e3)
        t0 = pc()
        link.send_setpoint(sp, int(round(s.vehicle_time_s * 1000)))
        rec[5]((pc() - t0) / 1e3)

    def lean_state():
        rec = [samples["lean", k].append for k in STEPS]
        t0 = pc()
        try:
            rx.recvfrom(4096)
        except BlockingIOError:
            spin_yield()
        rec[0]((pc() - t0) / 1e3)
        tx.sock.sendto(tx.attitude(t_ms), lean_dest)
        wait_lean()
        t0 = pc()
        data, addr = rx.recvfrom(4096)
        attitude = fastpath.decode_attitude_quaternion(data) if fastpath.frame_msg_id(data) == 31 else None
        rec[1]((pc() - t0) / 1e3)
        tx.sock.sendto(tx.position(t_ms), lean_dest)
        wait_lean()
        t0 = pc()
        data, addr = rx.recvfrom(4096)
        position = fastpath.decode_local_position_ned(data) if fastpath.frame_msg_id(data) == 32 else None
        rec[2]((pc() - t0) / 1e3)
        t0 = pc()
        t, pos, vel = position
        state = VehicleState(time.monotonic(), pos, vel, attitude[1], attitude[2])
        rec[3]((pc() - t0) / 1e3)
        t0 = pc()
        sp = controller.command(state, ref0, 0.001)
        rec[4]((pc() - t0) / 1e3)
        t0 = pc()
        rx.sendto(setpoint_frame(sp, data[5], data[6], t, 0, 1, 191)[1], back_addr)
        rec[5]((pc() - t0) / 1e3)

    progress(f"hot_path_steps: {n_states} states each, alternating")
    gc_was = gc.isenabled()
    gc.disable()         # as the loop does (offboard.loop.GarbageOffPath): collections between steps
    try:
        for k in range(n_states):
            t_ms += 1
            offboard_state()
            lean_state()
            if k % 64 == 0:
                while True:
                    try:
                        back.recvfrom(4096)
                    except BlockingIOError:
                        break
                gc.collect(0)
    finally:
        if gc_was:
            gc.enable()
        link.close()
    rows, sums = [], {"offboard": 0.0, "lean": 0.0}
    for step in STEPS:
        o, le = summarize(samples["offboard", step]), summarize(samples["lean", step])
        if step != "empty poll":
            sums["offboard"] += o["p50"]
            sums["lean"] += le["p50"]
        rows.append({"step": step, "offboard_us": o, "lean_us": le,
                     "p50": o["p50"], "lp50": le["p50"], "d50": o["p50"] - le["p50"],
                     "p99": o["p99"], "lp99": le["p99"]})
    print(table(rows, [("step", "step", "s"), ("p50", "offboard p50 µs", ".1f"), ("lp50", "lean p50 µs", ".1f"),
                       ("d50", "difference µs", "+.1f"), ("p99", "offboard p99 µs", ".1f"),
                       ("lp99", "lean p99 µs", ".1f")]))
    print(f"sum of the p50s, datagram to wire (steps 2-6): offboard {sums['offboard']:.1f} µs, "
          f"lean {sums['lean']:.1f} µs ({sums['offboard'] / sums['lean']:.2f}x)")
    result = {"states": n_states, "smoke": args.smoke, "load_1min": os.getloadavg()[0],
              "steps": [{k: r[k] for k in ("step", "offboard_us", "lean_us")} for r in rows],
              "sum_p50_us": sums}
    print(f"wrote {write_result('hot_path_steps', result, args.out, args.smoke)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
