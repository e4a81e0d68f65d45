"""The same echo as a user would write it with MAVSDK-Python (the `mavsdk` 4.x binding).

Connects, arms, starts offboard on attitude rates, and on each position-velocity update sends
a body-rate setpoint (zero rates) with a proportional altitude thrust, thrust = 0.5 + 10 * down.
MAVSDK stamps SET_ATTITUDE_TARGET with its own clock; the bench vehicle encodes a tag in the
altitude it sends, and reads it back from the thrust, to know which state a setpoint answers.

    python -m bench.mavsdk_echo PORT       # listens on udpin://127.0.0.1:PORT
"""
from __future__ import annotations

import sys
import threading

from mavsdk import ComponentType, Configuration, LogLevel, Mavsdk, log_subscribe
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import AttitudeRate, Offboard
from mavsdk.plugins.telemetry import Telemetry

HOVER_THRUST, ALTITUDE_GAIN = 0.5, 10.0     # bench/vehicle.py TAG_HOVER, TAG_GAIN


def main(argv: list[str] | None = None) -> int:
    port = int((argv or sys.argv[1:])[0])
    log_subscribe(lambda level, *_: level < LogLevel.WARN)   # keep MAVSDK's chatter off stderr
    mav = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    mav.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = mav.first_autopilot(20.0)
    if system is None:
        print("mavsdk_echo: no autopilot", file=sys.stderr)
        return 3
    tel, off, act = Telemetry(system), Offboard(system), Action(system)
    latest = {}
    setpoint = AttitudeRate(0.0, 0.0, 0.0, 0.5)

    def on_quaternion(q, *_):
        latest["q"] = q

    def on_position_velocity(pv, *_):
        latest["pv"] = pv
        off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, HOVER_THRUST + ALTITUDE_GAIN * pv.position.down_m))

    tel.subscribe_attitude_quaternion(on_quaternion)
    act.arm()
    off.set_attitude_rate(setpoint)
    off.start()
    tel.subscribe_position_velocity_ned(on_position_velocity)
    threading.Event().wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
