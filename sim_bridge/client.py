"""A small MAVLink peer for poking a vehicle by hand or from tests: listens on a UDP port (like a
companion's ``udpin:``), learns the vehicle's address from its first datagram, and offers
command / arm / mode / wait helpers.

    python -m sim_bridge.client --port 14540            # print heartbeats, mode and position
    python -m sim_bridge.client --port 14540 --takeoff  # arm, take off, hold, land

Frames and units are MAVLink's (NED, m, rad); ``wait`` deadlines are wall-clock seconds.
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

M = mavlink
NAN = float("nan")
PX4_MODES = {(3, 0): "POSCTL", (4, 2): "AUTO.TAKEOFF", (4, 3): "AUTO.LOITER", (4, 5): "AUTO.RTL",
             (4, 6): "AUTO.LAND", (6, 0): "OFFBOARD", (1, 0): "MANUAL", (2, 0): "ALTCTL"}


def px4_mode(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return PX4_MODES.get((main, sub if main == 4 else 0), f"{main}/{sub}")


class MavClient:
    """One UDP socket, one parser; messages from the vehicle are kept by type in ``last``."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, sysid: int = 245, compid: int = 190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.peer = None
        self.mav = M.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.last: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.statustexts: list[str] = []
        self.acks: list = []
        self.target_system = 1
        self.target_component = 1
        self.log: list | None = None  # set to a list to keep every message

    # MAVLink "file" interface
    def write(self, buf: bytes) -> None:
        if self.peer is not None:
            self.sock.sendto(buf, self.peer)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.peer)

    def close(self) -> None:
        self.sock.close()

    def read_once(self) -> list:
        """Messages of one datagram (empty after a 10 ms socket timeout)."""
        try:
            data, addr = self.sock.recvfrom(65535)
        except (socket.timeout, BlockingIOError):
            return []
        if self.peer is None:
            self.peer = addr
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - junk from the wire is not ours to fix
            msgs = []
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        out = []
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA" or t.startswith("UNKNOWN"):
                continue
            self.last[t] = m
            self.counts[t] = self.counts.get(t, 0) + 1
            if t == "STATUSTEXT":
                self.statustexts.append(m.text)
            elif t == "COMMAND_ACK":
                self.acks.append(m)
            if t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.target_system = m.get_srcSystem()
            if self.log is not None:
                self.log.append(m)
            out.append(m)
        return out

    def pump(self, duration_s: float = 0.0) -> list:
        """Everything that arrives within duration_s (at least one read)."""
        out = []
        end = time.monotonic() + duration_s
        while True:
            out.extend(self.read_once())
            if time.monotonic() >= end:
                return out

    def wait(self, mtype: str, cond=lambda m: True, timeout_s: float = 5.0):
        """The first message of mtype (arriving from now on) for which cond holds, or None."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for m in self.read_once():
                if m.get_type() == mtype and cond(m):
                    return m
        return None

    def wait_heartbeat(self, timeout_s: float = 10.0):
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s)

    def mode(self) -> str:
        hb = self.last.get("HEARTBEAT")
        return px4_mode(hb.custom_mode) if hb is not None else "?"

    def command(self, command: int, *params: float, timeout_s: float = 3.0, target_system: int | None = None):
        """COMMAND_LONG with params (missing ones NaN as MAVSDK sends them); the ACK's result or None."""
        p = list(params) + [NAN] * (7 - len(params))
        ts = self.target_system if target_system is None else target_system
        self.mav.command_long_send(ts, self.target_component, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, timeout_s)
        return None if ack is None else ack.result

    def set_mode(self, main: int, sub: int = 0, **kw):
        return self.command(M.MAV_CMD_DO_SET_MODE, 1, main, sub, **kw)

    def arm(self, force: bool = False, **kw):
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0, **kw)

    def disarm(self, force: bool = False, **kw):
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0, **kw)

    def rates_setpoint(self, thrust: float, p: float = 0.0, q: float = 0.0, r: float = 0.0,
                       t_ms: int = 0, target_system: int | None = None) -> None:
        ts = self.target_system if target_system is None else target_system
        self.mav.set_attitude_target_send(t_ms, ts, 1, 128, [1.0, 0.0, 0.0, 0.0], p, q, r, thrust)

    def attitude_setpoint(self, quat, thrust: float, t_ms: int = 0) -> None:
        self.mav.set_attitude_target_send(t_ms, self.target_system, 1, 7, list(quat), 0.0, 0.0, 0.0, thrust)

    def actuator_setpoint(self, roll: float, pitch: float, yaw: float, thrust: float, t_us: int = 0) -> None:
        self.mav.set_actuator_control_target_send(t_us, 0, self.target_system, 1,
                                                  [roll, pitch, yaw, thrust, 0.0, 0.0, 0.0, 0.0])

    def position_setpoint(self, north_m: float, east_m: float, down_m: float, yaw_rad: float = 0.0,
                          t_ms: int = 0) -> None:
        mask = 0b100111111000  # position + yaw
        self.mav.set_position_target_local_ned_send(t_ms, self.target_system, 1, M.MAV_FRAME_LOCAL_NED, mask,
                                                    north_m, east_m, down_m, 0, 0, 0, 0, 0, 0, yaw_rad, 0)


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.client",
                                 description="Listen for a PX4-like vehicle on a UDP port and show what it says.")
    ap.add_argument("--port", type=int, default=14540, help="UDP port to listen on (default 14540)")
    ap.add_argument("--seconds", type=float, default=5.0, help="how long to listen (default 5)")
    ap.add_argument("--takeoff", action="store_true", help="arm, take off, hold 3 s, land, wait for disarm")
    args = ap.parse_args(argv)
    c = MavClient("0.0.0.0", args.port)
    hb = c.wait_heartbeat(10.0)
    if hb is None:
        print("no HEARTBEAT within 10 s", file=sys.stderr)
        return 1
    print(f"HEARTBEAT sys {hb.get_srcSystem()} comp {hb.get_srcComponent()} type {hb.type} "
          f"autopilot {hb.autopilot} base_mode {hb.base_mode} mode {px4_mode(hb.custom_mode)}")
    if args.takeoff:
        result = None
        for _ in range(50):
            result = c.arm()
            if result == 0:
                break
            time.sleep(0.2)
        print("arm:", result)
        print("takeoff:", c.command(M.MAV_CMD_NAV_TAKEOFF))
        c.pump(6.0)
        print("land:", c.command(M.MAV_CMD_NAV_LAND))
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        c.pump(1.0)
        hb, lp = c.last.get("HEARTBEAT"), c.last.get("LOCAL_POSITION_NED")
        pos = f"ned=({lp.x:+.2f},{lp.y:+.2f},{lp.z:+.2f})" if lp else ""
        print(f"{px4_mode(hb.custom_mode):<12} base_mode {hb.base_mode:3d} {'ARMED' if hb.base_mode & 128 else 'disarmed'} "
              f"{pos} msgs {sum(c.counts.values())}")
    for t in c.statustexts:
        print("STATUSTEXT:", t)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
