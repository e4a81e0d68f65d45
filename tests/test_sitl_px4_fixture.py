"""The PX4 SITL fixture itself: a fresh instance on its own instance number speaks MAVLink where
it says, as PX4 (autopilot 12) with sysid instance + 1, and stops by PID."""
from pymavlink import mavutil


def test_px4_sitl_fixture_gives_a_ready_px4_on_its_own_ports(px4_sitl):
    m = mavutil.mavlink_connection(px4_sitl.connection, source_system=255, source_component=191)
    try:
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        while hb is not None and hb.get_srcComponent() != 1:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
    finally:
        m.close()
    assert hb is not None, px4_sitl.output()[-1000:]
    assert hb.autopilot == 12 and hb.get_srcSystem() == px4_sitl.system_id
    assert px4_sitl.api_port == 14540 + px4_sitl.instance
    proc = px4_sitl.proc
    px4_sitl.stop()
    assert proc.poll() is not None
