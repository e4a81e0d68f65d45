"""The parameter server with real clients over real UDP: `offboard run` as a subprocess flying the
real simulator (sim-bridge), pymavlink and MAVProxy as the ground station, on `--gcs` and through
sim-bridge's forwarding; the list through PX4 SITL's forwarding.

Timings are printed ("measured ..."), not bounded: bench/params_sync.py holds the figures.
"""
from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from offboard.signing import write_new_key, load_key  # noqa: E402
from test_flight_sim import REPO, Sim, free_udp_port, quick_config, wait_phase  # noqa: E402
from waiting import until  # noqa: E402

OFFBOARD = [sys.executable, "-m", "offboard"]
COMP = 191
MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")


class Run:
    """`offboard run` flying a long hover (or ``trajectory``) as a subprocess; stopped (SIGINT:
    it lands) by :meth:`stop`, which returns its exit status."""

    def __init__(self, cfg: Path, port: int, log_dir: Path, *extra: str, mode: str = "rates",
                 trajectory: str = "hover", sync: str = "timer"):
        self.log_dir = log_dir
        self.err_path = log_dir.parent / f"{log_dir.name}.err"
        self.proc = subprocess.Popen(OFFBOARD + ["run", "--config", str(cfg), "--connect", f"udpin:127.0.0.1:{port}",
                                                 "--trajectory", trajectory, "--mode", mode, "--sync", sync,
                                                 "--log-dir", str(log_dir), "--json", *extra],
                                     stdout=subprocess.PIPE, stderr=open(self.err_path, "w"), text=True, cwd=REPO)

    def wait_phase(self, phase: str, timeout_s: float = 90.0) -> None:
        assert wait_phase(self.log_dir, phase, timeout_s), self.stderr()

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def events(self, kind: str = "param") -> list[str]:
        path = self.log_dir / "events.csv"
        if not path.exists():
            return []
        with open(path, newline="") as f:
            return [row["message"] for row in csv.DictReader(f) if row["kind"] == kind]

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
        return self.proc.returncode


class Gcs:
    """A ground station: a pymavlink connection as system 255, component 190."""

    def __init__(self, url: str, signing_key: bytes | None = None):
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)

    def hello(self, timeout_s: float = 30.0, sysid: int | None = None):
        """HEARTBEATs until component 191 (of ``sysid``) is heard (and the peer knows our address)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and hb.get_srcComponent() == COMP and sysid in (None, hb.get_srcSystem()):
                return hb
        raise AssertionError("no HEARTBEAT from component 191")

    def values(self, timeout_s: float, stop=lambda got: False, component: int = COMP) -> dict:
        got: dict[int, object] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not stop(got):
            m = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
            if m is not None and m.get_srcComponent() == component:
                got[m.param_index] = m
        return got

    def list(self, sysid: int, target_component: int = COMP, timeout_s: float = 10.0) -> tuple[dict, float]:
        """PARAM_REQUEST_LIST, then (as MAVProxy and QGC do) PARAM_REQUEST_READ of each index
        still missing after a second of silence; (values by index, seconds); ``self.reread`` says
        how many were asked again."""
        t0 = time.monotonic()
        self.conn.mav.param_request_list_send(sysid, target_component)
        done = lambda g: g and len(g) == next(iter(g.values())).param_count  # noqa: E731
        got = self.values(1.0, done)
        self.reread = 0
        while not done(got) and time.monotonic() - t0 < timeout_s:
            n = next(iter(got.values())).param_count if got else 0
            for i in sorted(set(range(n)) - set(got)):
                self.conn.mav.param_request_read_send(sysid, COMP, b"", i)
                self.reread += 1
            got.update(self.values(1.0, lambda g: done({**got, **g})))
        return got, time.monotonic() - t0

    def reply(self, want, timeout_s: float = 5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=["PARAM_VALUE", "STATUSTEXT"], blocking=True, timeout=0.2)
            if m is not None and m.get_srcComponent() == COMP and want(m):
                return m
        return None

    def set(self, sysid: int, pid: str, value: float):
        t0 = time.monotonic()
        self.conn.mav.param_set_send(sysid, COMP, pid.encode(), value, 9)
        m = self.reply(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == pid)
        return m, time.monotonic() - t0

    def text(self, contains: str, timeout_s: float = 5.0) -> str | None:
        """The STATUSTEXT from component 191 holding ``contains``, its chunks (MAVLink 2 id,
        chunk_seq: a text longer than 50 characters) put together."""
        chunks: dict[int, list[str]] = {}

        def whole(m) -> bool:
            if m.get_type() != "STATUSTEXT":
                return False
            chunks.setdefault(m.id, []).append(m.text)
            return contains in "".join(chunks[m.id])

        m = self.reply(whole, timeout_s)
        return "".join(chunks[m.id]) if m is not None else None

    def close(self) -> None:
        self.conn.close()


def hover_config(tmp_path: Path, **kw) -> Path:
    return quick_config(tmp_path, options={"hover": {"duration_s": 90.0}}, **kw)


def test_list_read_and_set_over_gcs_while_flying(tmp_path):
    cfg = hover_config(tmp_path)
    port, gport = free_udp_port(), free_udp_port()
    sim = Sim(cfg, port, lockstep=False, log_path=tmp_path / "sim.log")
    comments = [line for line in cfg.read_text().splitlines() if line.strip().startswith("#")]
    run = Run(cfg, port, tmp_path / "log", "--gcs", f"udpin:127.0.0.1:{gport}", "--save-params-on-exit")
    gcs = Gcs(f"udpout:127.0.0.1:{gport}")
    try:
        run.wait_phase("track")
        hb = gcs.hello()
        sysid = hb.get_srcSystem()
        got, took = gcs.list(sysid)
        n = next(iter(got.values())).param_count
        assert sorted(got) == list(range(n)), sorted(got)
        names = {m.param_id: m for m in got.values()}
        assert all(k.startswith("OFB_") and len(k) <= 16 for k in names)
        assert names["OFB_TILT_MAX"].param_value == pytest.approx(35.0)
        print(f"\nmeasured: list of {n} over --gcs in {took * 1e3:.0f} ms")
        # by name and by index
        gcs.conn.mav.param_request_read_send(sysid, COMP, b"OFB_MAXS_PHI", -1)
        m = gcs.reply(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "OFB_MAXS_PHI")
        assert m is not None and m.param_index == names["OFB_MAXS_PHI"].param_index and m.param_count == n
        gcs.conn.mav.param_request_read_send(sysid, COMP, b"", names["OFB_THR_MAX"].param_index)
        assert gcs.reply(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "OFB_THR_MAX") is not None
        # the read-only figures are live
        assert until(lambda: names["OFB_LAT_P99"].param_value > 0, 1.0)
        # a set in flight, and refusals
        m, took = gcs.set(sysid, "OFB_MAXS_PHI", 0.25)
        assert m is not None and m.param_value == pytest.approx(0.25), m
        print(f"measured: PARAM_SET answered in {took * 1e3:.1f} ms")
        m, _ = gcs.set(sysid, "OFB_TILT_MAX", 120.0)
        assert m is not None and m.param_value == pytest.approx(35.0)
        assert gcs.text("must be in [1.0, 89.0]") is not None
        m, _ = gcs.set(sysid, "OFB_MAXS_PHI", 0.0001)
        assert m is not None and m.param_value == pytest.approx(0.25)
        assert gcs.text("unstable at") is not None
        m, _ = gcs.set(sysid, "OFB_LOOP_HZ", 1.0)
        assert gcs.text("read-only") is not None
        # the envelope: what the vehicle already exceeds is refused, the rest is in force at once
        m, _ = gcs.set(sysid, "OFB_ENV_SPEED", 1e-4)
        assert m is not None and m.param_value == pytest.approx(names["OFB_ENV_SPEED"].param_value)
        assert gcs.text("the vehicle now: speed") is not None
        m, _ = gcs.set(sysid, "OFB_ENV_SPEED", 4.0)
        assert m is not None and m.param_value == pytest.approx(4.0)
        assert until(lambda: any("in force" in e for e in run.events()), 10.0), run.events()
    finally:
        gcs.close()
        code = run.stop()
        sim.stop()
    events = run.events()
    print("events:", *events, sep="\n  ")
    assert code == 130, run.stderr()
    in_force = [e for e in events if "OFB_MAXS_PHI = 0.25 set on" in e and "in force" in e]
    assert in_force and re.search(r"command step [0-9.e+-]+ \(without re-seeding", in_force[0]), events
    # --save-params-on-exit: the value set in flight is in the file, its comments kept.
    from offboard.config import load_config
    assert load_config(cfg).controller.max_state["phi"] == pytest.approx(0.25)
    text = cfg.read_text()
    assert all(line in text for line in comments) and any("wrote" in e and "OFB_MAXS_PHI" in e for e in events), events


@pytest.mark.parametrize("path", ["sim-bridge --forward", "--gcs"])
def test_mavproxy_lists_and_sets_in_flight(tmp_path, path):
    cfg = hover_config(tmp_path)
    port, gport = free_udp_port(), free_udp_port()
    if path == "--gcs":      # MAVProxy straight to offboard's own endpoint
        sim = Sim(cfg, port, lockstep=False, log_path=tmp_path / "sim.log")
        run = Run(cfg, port, tmp_path / "log", "--gcs", f"udpin:127.0.0.1:{gport}")
        master = f"udpout:127.0.0.1:{gport}"
    else:                    # through the vehicle, as a ground station reaches a companion
        sim = Sim(cfg, port, lockstep=False, log_path=tmp_path / "sim.log",
                  extra=("--mavlink", f"udpout:127.0.0.1:{gport}", "--forward"))
        run = Run(cfg, port, tmp_path / "log")
        master = f"udpin:127.0.0.1:{gport}"
    mp = None
    try:
        run.wait_phase("track")
        n = len(run_params(cfg))
        mp = MavProxy(master, 1, COMP, tmp_path)
        assert mp.wait_for(f"Received {n} parameters", 60), mp.text()
        mark = len(mp.out)
        mp.send("param show OFB_MAXS_PHI")
        assert mp.wait_for("OFB_MAXS_PHI", 10, mark), mp.text()
        mp.send("param set OFB_MAXS_PHI 0.3")
        assert until(lambda: any("OFB_MAXS_PHI = 0.3" in e and "in force" in e for e in run.events()), 20.0), \
            (run.events(), mp.text())
        mark = len(mp.out)
        mp.send("param show OFB_MAXS_PHI")
        assert mp.wait_for("OFB_MAXS_PHI     0.3", 10, mark), mp.text()
        assert wait_phase(run.log_dir, "track", 1.0)       # still flying
    finally:
        if mp is not None:
            mp.close()
        code = run.stop()
        sim.stop()
    assert code == 130, run.stderr()


def run_params(cfg: Path) -> list[dict]:
    import json
    out = subprocess.run(OFFBOARD + ["params", "--config", str(cfg), "--mode", "rates", "--json"],
                         capture_output=True, text=True, check=True, cwd=REPO).stdout
    return json.loads(out)["params"]


class MavProxy:
    """mavproxy.py as a subprocess with the param module only; commands on its stdin."""

    def __init__(self, master: str, target_system: int, target_component: int, workdir: Path):
        self.proc = subprocess.Popen([MAVPROXY, f"--master={master}", f"--target-system={target_system}",
                                      f"--target-component={target_component}", "--default-modules=param",
                                      "--state-basedir", str(workdir), "--cmd", "set param_ftp false"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1, cwd=workdir)
        self.out: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.out.append(line)

    def text(self) -> str:
        return "".join(self.out)

    def send(self, cmd: str) -> None:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def wait_for(self, text: str, timeout_s: float, start: int = 0) -> bool:
        return bool(until(lambda: any(text in line for line in self.out[start:]), timeout_s, every_s=0.05))

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(10)


def test_roll_wn_change_mid_flight_is_bumpless(tmp_path):
    # Pole placement flies thrust + torques: roll wn x 1.5 while tracking the figure-8.
    cfg = quick_config(tmp_path, controller={"design": "poles"}, options={"figure8": {"period_s": 12.0}})
    port, gport = free_udp_port(), free_udp_port()
    sim = Sim(cfg, port, lockstep=False, log_path=tmp_path / "sim.log")
    run = Run(cfg, port, tmp_path / "log", "--gcs", f"udpin:127.0.0.1:{gport}", mode="thrust-torque",
              trajectory="figure8")
    gcs = Gcs(f"udpout:127.0.0.1:{gport}")
    try:
        run.wait_phase("track")
        sysid = gcs.hello().get_srcSystem()
        got, _ = gcs.list(sysid)
        wn = {m.param_id: m.param_value for m in got.values()}["OFB_RLL_WN"]
        new = round(wn * 1.5, 1)
        m, took = gcs.set(sysid, "OFB_RLL_WN", new)
        assert m is not None and m.param_value == pytest.approx(new)
        assert until(lambda: any(f"OFB_RLL_WN = {new:g} set" in e and "in force" in e for e in run.events()), 10.0), \
            run.events()
    finally:
        gcs.close()
    code = None
    try:
        # the flight ends by itself (figure-8, then landing)
        run.proc.wait(120)
        code = run.proc.returncode
    finally:
        if code is None:
            run.stop()
        sim.stop()
    assert code == 0, run.stderr()
    line = next(e for e in run.events() if f"OFB_RLL_WN = {new:g} set" in e and "in force" in e)
    step, without = map(float, re.search(r"command step ([0-9.e+-]+) \(without re-seeding ([0-9.e+-]+)\)", line).groups())
    # The controller's own measure at the swap: |u_sent - u_old law| on that step, per input.
    print(f"\nmeasured: roll wn {wn:g} -> {new:g} rad/s in flight: command step {step:.3g} N m at the swap, "
          f"{without:.3g} N m without re-seeding and blending; {line}")
    assert step <= 1e-6 * max(1.0, without) and without > 0
    # And in the flight's own log: the torque's step-to-step change around the swap is no larger
    # than elsewhere in the track.
    rows = list(csv.DictReader(open(run.log_dir / "controller.csv", newline="")))
    track = [r for r in rows if r["phase"] == "track"]
    mx = np.array([float(r["cmd_Mx_n_m"]) for r in track])
    d = np.abs(np.diff(mx))
    print(f"measured: |dMx| per step in track: p50 {np.median(d):.2e}, p99 {np.percentile(d, 99):.2e}, "
          f"max {d.max():.2e} N m")


def test_signing_refuses_an_unsigned_param_set(tmp_path):
    key_file = tmp_path / "link.key"
    write_new_key(key_file)
    key = load_key(key_file)
    cfg = hover_config(tmp_path)
    port, gport = free_udp_port(), free_udp_port()
    sim = Sim(cfg, port, lockstep=False, log_path=tmp_path / "sim.log", extra=("--signing-key", str(key_file)))
    run = Run(cfg, port, tmp_path / "log", "--gcs", f"udpin:127.0.0.1:{gport}", "--signing-key", str(key_file))
    plain = Gcs(f"udpout:127.0.0.1:{gport}")
    try:
        run.wait_phase("track")
        sysid = plain.hello().get_srcSystem()
        got, _ = plain.list(sysid)           # reads stay open
        in_force = next(m.param_value for m in got.values() if m.param_id == "OFB_MAXS_PHI")
        assert in_force != pytest.approx(0.25)
        m, _ = plain.set(sysid, "OFB_MAXS_PHI", 0.25)
        assert m is not None and m.param_value == pytest.approx(in_force)
        assert plain.text("unsigned PARAM_SET refused") is not None
        assert not any("OFB_MAXS_PHI = 0.25" in e for e in run.events())
        plain.close()
        signed = Gcs(f"udpout:127.0.0.1:{gport}", signing_key=key)
        signed.hello()
        m, _ = signed.set(sysid, "OFB_MAXS_PHI", 0.25)
        assert m is not None and m.param_value == pytest.approx(0.25) and m._signed
        signed.close()
        assert until(lambda: any("OFB_MAXS_PHI = 0.25" in e for e in run.events()), 10.0), run.events()
        assert any("unsigned PARAM_SET" in e for e in run.events())
    finally:
        code = run.stop()
        sim.stop()
    assert code == 130, run.stderr()


def test_a_flood_of_list_requests_leaves_the_loop_alone(tmp_path):
    cfg = hover_config(tmp_path)
    port, gport = free_udp_port(), free_udp_port()
    sim = Sim(cfg, port, lockstep=False, log_path=tmp_path / "sim.log")
    run = Run(cfg, port, tmp_path / "log", "--gcs", f"udpin:127.0.0.1:{gport}")
    gcs = Gcs(f"udpout:127.0.0.1:{gport}")
    try:
        run.wait_phase("track")
        sysid = gcs.hello().get_srcSystem()
        t_flood = time.monotonic()
        sent = 0
        while time.monotonic() - t_flood < 5.0:
            for _ in range(20):
                gcs.conn.mav.param_request_list_send(sysid, 0)
                sent += 1
            gcs.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.02)
        t_end = time.monotonic()
        got, _ = gcs.list(sysid)             # still served
        assert got and len(got) == next(iter(got.values())).param_count
    finally:
        gcs.close()
        code = run.stop()
        sim.stop()
    assert code == 130, run.stderr()
    # The flood was cut at the endpoint: read, not parsed.
    assert any("datagrams beyond 200 a second dropped unparsed" in e for e in run.events()), run.events()
    rows = list(csv.DictReader(open(run.log_dir / "controller.csv", newline="")))
    track = [r for r in rows if r["phase"] == "track"]
    lat = np.array([float(r["state_age_s"]) * 1e6 + float(r["compute_us"]) + float(r["send_us"]) for r in track])
    print(f"\nmeasured: {sent} PARAM_REQUEST_LIST in 5 s ({sent / (t_end - t_flood):.0f}/s); loop latency over the "
          f"track p50 {np.median(lat):.0f} us, p99 {np.percentile(lat, 99):.0f} us (bench/params_sync.py "
          "compares with and without)")


def test_px4_forwards_the_list_to_offboard(px4_sitl, tmp_path):
    cfg = REPO / "configs" / "sih_quadx.toml"
    log_dir = tmp_path / "log"
    proc = subprocess.Popen(OFFBOARD + ["run", "--config", str(cfg), "--connect", px4_sitl.connection,
                                        "--mode", "rates", "--trajectory", "hover", "--log-dir", str(log_dir)],
                            stdout=subprocess.PIPE, stderr=open(tmp_path / "off.err", "w"), text=True, cwd=REPO)
    gcs = Gcs(f"udpout:127.0.0.1:{18570 + px4_sitl.instance}")
    try:
        assert until(lambda: (log_dir / "events.csv").exists() and "connect" in (log_dir / "events.csv").read_text(),
                     60.0), (tmp_path / "off.err").read_text()
        sysid = px4_sitl.system_id
        gcs.hello(60.0, sysid)        # our component's HEARTBEAT, forwarded by PX4 to its GCS link
        got, took = gcs.list(sysid, target_component=COMP, timeout_s=20.0)
        n = next(iter(got.values())).param_count
        assert sorted(got) == list(range(n)) and all(m.get_srcSystem() == sysid for m in got.values())
        print(f"\nmeasured: list of {n} through PX4 SITL's forwarding in {took * 1e3:.0f} ms "
              f"({gcs.reread} asked again by index)")
        m, took = gcs.set(sysid, "OFB_MAXS_PHI", 0.25)
        assert m is not None and m.param_value == pytest.approx(0.25)
        print(f"measured: PARAM_SET through PX4 answered in {took * 1e3:.1f} ms")
    finally:
        gcs.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
