"""The loop's lean setpoint frames are the bytes pymavlink packs from the same setpoint."""
from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from offboard.frames import euler_to_quat  # noqa: E402
from offboard.link.encode import NotFiniteSetpoint, encode_setpoint, setpoint_frame  # noqa: E402
from offboard.state import AttitudeSetpoint, RatesSetpoint, ThrustTorqueSetpoint  # noqa: E402

wide = st.floats(-3.0, 3.0, allow_nan=False)          # beyond the clip limits on purpose
angle = st.floats(-math.pi, math.pi, allow_nan=False)
u8 = st.integers(0, 255)
ms = st.integers(0, 2**33)                             # wraps like time_boot_ms on the wire


def pymavlink_bytes(sp, ts, tc, t_ms, seq, sysid, compid) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return bytes(encode_setpoint(sp, ts, tc, t_ms).pack(mav))


def setpoints():
    tt = st.builds(ThrustTorqueSetpoint, wide, wide, wide, wide)
    rates = st.builds(RatesSetpoint, wide, wide, wide, wide)
    att = st.builds(lambda th, a, b, c, k: AttitudeSetpoint(th, k * euler_to_quat(a, b, c)),
                    wide, angle, angle, angle, st.floats(0.5, 2.0))    # not unit: normalized on the way
    return st.one_of(tt, rates, att)


@settings(max_examples=400)
@given(setpoints(), u8, u8, ms, u8, u8, u8)
def test_lean_frame_is_pymavlinks_frame(sp, ts, tc, t_ms, seq, sysid, compid):
    name, frame = setpoint_frame(sp, ts, tc, t_ms, seq, sysid, compid)
    assert frame == pymavlink_bytes(sp, ts, tc, t_ms, seq, sysid, compid)
    msg = mavlink.MAVLink(None).parse_buffer(frame)[0]
    assert msg.get_type() == name


@pytest.mark.parametrize("sp", [ThrustTorqueSetpoint(math.nan, 0, 0, 0), RatesSetpoint(0.5, math.inf, 0, 0),
                                AttitudeSetpoint(0.5, np.array([math.nan, 0, 0, 0])),
                                AttitudeSetpoint(0.5, np.zeros(4))])
def test_lean_frame_refuses_what_the_encoder_refuses(sp):
    with pytest.raises(NotFiniteSetpoint):
        setpoint_frame(sp, 1, 1, 0, 0, 1, 191)
    with pytest.raises(NotFiniteSetpoint):
        encode_setpoint(sp, 1, 1, 0)
