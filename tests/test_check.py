"""`offboard check`: what a vehicle is and whether it is ready, on sim_bridge and on PX4 SITL."""
from __future__ import annotations

import json

import pytest

from offboard.check import VehicleReport, custom_version, decode_param_value, readiness
from offboard.cli import main
from offboard.link.px4 import output_modes_taken, version_string

PX4, ARDUPILOT = 12, 3
ATTITUDE_TARGET_CAP = 64


def report(**kw) -> VehicleReport:
    base = dict(connection="udpin:0.0.0.0:14540", system_id=1, component_id=1, vehicle_type=2,
                autopilot="PX4", mode="AUTO.LOITER", armed=False, system_status=3, signed=False,
                output_modes={"thrust-torque": False, "rates": True, "attitude": True},
                streams_hz={"ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 30.0},
                params={"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "COM_RCL_EXCEPT": 4.0})
    base.update(kw)
    return VehicleReport(**base)


def test_output_modes_from_autopilot_version():
    torque_cap = 1024          # formerly MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET
    assert output_modes_taken(PX4, ATTITUDE_TARGET_CAP | torque_cap) == {"thrust-torque": True, "rates": True,
                                                                         "attitude": True}
    assert output_modes_taken(PX4, ATTITUDE_TARGET_CAP)["thrust-torque"] is False       # PX4 main claims no 1024
    assert output_modes_taken(ARDUPILOT, ATTITUDE_TARGET_CAP)["thrust-torque"] is False
    assert output_modes_taken(PX4, 0) == {"thrust-torque": False, "rates": False, "attitude": False}
    assert version_string(0x010F0040) == "v1.15.0-alpha" and version_string(0x010D00FF) == "v1.13.0"
    assert version_string(0xC0) == "v0.0.0-rc (untagged build)"


def test_custom_version_and_bytewise_integer_parameters():
    assert custom_version(bytes([0x00, 0x00, 0x00, 0x6F, 0x3B, 0x3E, 0xE7, 0x02])) == " (git 02e73e3b6f000000)"
    assert custom_version(list(b"simbrdg\0")) == " (simbrdg)" and custom_version([0] * 8) == ""
    import struct
    wire = struct.unpack("<f", struct.pack("<i", 5))[0]
    assert decode_param_value(wire, 6) == 5.0 and decode_param_value(0.5, 9) == 0.5


def test_readiness_rules():
    problems, notes = readiness(report())
    assert problems == [] and any("fly --mode rates" in n for n in notes)
    problems, _ = readiness(report(armed=True, streams_hz={"ATTITUDE": 100.0}, prearm_ok=False))
    assert [p.split(":")[0].split(" (")[0] for p in problems] == [
        "the vehicle is armed", "no LOCAL_POSITION_NED", "the vehicle reports failing pre-arm checks"]
    _, notes = readiness(report(params={"COM_RCL_EXCEPT": 0.0}))
    assert any("COM_RCL_EXCEPT has no bit 2" in n for n in notes)
    _, notes = readiness(report(streams_hz={"ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 5.0}))
    assert any("local position arrives at 5.0 Hz" in n for n in notes)


@pytest.mark.sim_vehicle(sim={"params": {"COM_OF_LOSS_T": 0.7, "COM_OBL_RC_ACT": 4}})
def test_check_describes_sim_bridge(sim_vehicle, capsys):
    assert main(["check", "--connect", sim_vehicle.connection, "--json", "--listen-s", "2"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["ready"] is True and r["problems"] == []
    assert (r["autopilot"], r["version"], r["system_id"], r["component_id"]) == ("PX4", "v1.13.0 (simbrdg)", 1, 1)
    assert r["output_modes"] == {"thrust-torque": True, "rates": True, "attitude": True}
    assert r["params"]["COM_OF_LOSS_T"] == pytest.approx(0.7) and r["params"]["COM_OBL_RC_ACT"] == 4
    assert r["params"]["COM_RCL_EXCEPT"] is None                  # sim_bridge has no RC, nor this parameter
    # sim_bridge streams PX4's default rates: 50 Hz attitude, 30 Hz local position (wide bounds:
    # a busy machine delays, it does not invent messages)
    assert 10.0 < r["streams_hz"]["ATTITUDE_QUATERNION"] < 60.0
    assert 5.0 < r["streams_hz"]["LOCAL_POSITION_NED"] < 40.0
    assert "PARAM_VALUE" not in r["streams_hz"] and r["prearm_ok"] is True
    assert sim_vehicle.status().get("armed") is False              # it commanded nothing


def test_check_describes_px4_sitl(px4_sitl_factory, capsys):
    px4 = px4_sitl_factory(params={"COM_OF_LOSS_T": 0.6})
    assert main(["check", "--connect", px4.connection, "--json", "--listen-s", "2"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["autopilot"] == "PX4" and r["system_id"] == px4.instance + 1
    assert r["output_modes"] == {"thrust-torque": False, "rates": True, "attitude": True}
    assert r["params"]["COM_OF_LOSS_T"] == pytest.approx(0.6)
    assert r["params"]["COM_RCL_EXCEPT"] is not None and r["params"]["COM_RC_IN_MODE"] is not None
    assert r["streams_hz"]["LOCAL_POSITION_NED"] > 5.0 and r["ready"] is True
    assert any("fly --mode rates" in n for n in r["notes"])


def test_check_without_a_vehicle_exits_3(capsys):
    from offboard.cli.demo import free_udp_port
    assert main(["check", "--connect", f"udpin:127.0.0.1:{free_udp_port()}", "--timeout-s", "1"]) == 3
    assert "no HEARTBEAT" in capsys.readouterr().err


def test_check_refuses_a_bad_connection_string(capsys):
    assert main(["check", "--connect", "foo:bar"]) == 2
    assert "not a MAVLink connection string" in capsys.readouterr().err
