"""The floor of the latency benchmark: a bare pymavlink echo, one thread, nothing else.

It decodes ATTITUDE_QUATERNION and LOCAL_POSITION_NED with pymavlink and, on each
LOCAL_POSITION_NED, encodes a fixed SET_ATTITUDE_TARGET (body rates zero, thrust 0.5) whose
time_boot_ms echoes the state's, and sends it back to whoever sent the state.

    python -m bench.echo_floor PORT        # listens on udp 127.0.0.1:PORT
"""
from __future__ import annotations

import os
import socket
import sys

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    port = int((argv or sys.argv[1:])[0])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    mav.robust_parsing = True
    quat = (1.0, 0.0, 0.0, 0.0)
    while True:
        data, addr = sock.recvfrom(4096)
        for m in mav.parse_buffer(data) or ():
            t = m.get_type()
            if t == "ATTITUDE_QUATERNION":
                quat = (m.q1, m.q2, m.q3, m.q4)
            elif t == "LOCAL_POSITION_NED":
                _ = (m.x, m.y, m.z, m.vx, m.vy, m.vz, quat)
                sp = mavlink.MAVLink_set_attitude_target_message(
                    m.time_boot_ms, m.get_srcSystem(), m.get_srcComponent(), 128,
                    (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.5)
                sock.sendto(sp.pack(mav), addr)


if __name__ == "__main__":
    sys.exit(main())
