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


def test_python_m_offboard_sitl_stops_px4_on_sigterm(tmp_path):
    """The wrapper's SIGTERM stops its PX4 too (PX4 runs in its own session: it would be left
    running, its ports bound)."""
    import os
    import signal
    import subprocess
    import sys

    import pytest

    from offboard.sitl import PX4, _port_free, sitl_command, SitlUnavailable
    from waiting import until
    try:
        sitl_command(PX4)
    except SitlUnavailable as e:
        if os.environ.get("CI"):
            pytest.fail(str(e))
        pytest.skip(str(e))
    out = tmp_path / "out.txt"
    with open(out, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "offboard.sitl"], stdout=f, stderr=subprocess.STDOUT)
    try:
        assert until(lambda: "ready" in out.read_text(), 90.0, every_s=0.2, give_up=lambda: proc.poll() is not None), \
            out.read_text()
        instance = int(out.read_text().split("instance ")[1].split()[0])
        assert not _port_free(PX4.bound_port_bases[0] + instance)     # PX4 holds its offboard port
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert until(lambda: _port_free(PX4.bound_port_bases[0] + instance), 15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        said = out.read_text()
        if "folder " in said:      # the command keeps its folder for its user; the test does not
            import shutil
            shutil.rmtree(said.split("folder ")[1].split()[0], ignore_errors=True)


def test_a_sitl_leaves_no_temporary_folder_behind_unless_asked(tmp_path):
    """A PX4 folder is 10-20 MB: each one a test or a benchmark left in /tmp added up to gigabytes.
    The folder it made goes with the ``with`` block; ``keep_workdir`` or a folder given stays."""
    from offboard.sitl import PX4, SitlInstance
    stand_in = ["sh", "-c", "sleep 30", "stand-in"]        # takes -i/-w as $1..: no PX4 needed
    made = SitlInstance(PX4, command=stand_in).start()
    folder = made.workdir
    assert folder.is_dir() and (folder / "sitl.log").exists()
    made.stop()
    assert folder.is_dir()                                   # stopped: its ULogs can still be read
    made.discard()
    assert not folder.exists()
    kept = SitlInstance(PX4, command=stand_in, keep_workdir=True).start()
    kept.discard()
    assert kept.workdir.is_dir()
    given = SitlInstance(PX4, command=stand_in, workdir=tmp_path / "px4").start()
    given.discard()
    assert (tmp_path / "px4" / "sitl.log").exists()
    import shutil
    shutil.rmtree(kept.workdir)
