"""Parameter sync and set times: offboard's parameter server beside PX4's own, on PX4 SITL, one run.

A ground station (pymavlink, system 255) on PX4 SITL's GCS link (UDP 18570 + instance) talks to
both through the same PX4: PX4's own parameters (component 1) directly, offboard's (component
191, `offboard run --mode rates` hovering) through PX4's forwarding (`mavlink start -f` on every
SITL link). Measured, each repeated:

- ``list_s``: PARAM_REQUEST_LIST to the last PARAM_VALUE of the whole list, gaps (indices missing
  after a second of silence) asked again by index as MAVProxy and QGC do (``reread`` counts them);
- ``set_ms``: PARAM_SET to its PARAM_VALUE (offboard: OFB_MAXS_PHI between two values, a new
  design each time; PX4: MIS_TAKEOFF_ALT between two values, harmless while hovering in OFFBOARD);
- ``in_force_ms`` (offboard): PARAM_SET received to the loop's step that took the new design
  (offboard's event log), ``design_ms`` the design and its checks;
- ``latency_p99_ms``: offboard's OFB_LAT_P99 (state to setpoint, last 2000 steps) after a quiet
  window and at the end of a window of PARAM_REQUEST_LIST flood (about 1 kHz).

    python -m bench.params_sync --instance 5      # bench/results/params_sync.json
    python -m bench.params_sync --smoke           # a short run; writes nothing committed

Targets (issue 14): the whole list in under 0.5 s, a set answered in under 50 ms, a new design in
force within 200 ms of the set. Needs ``OFFBOARD_PX4_SITL`` (the PX4 ``run-sih`` command).
"""
from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import tomlkit

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from bench.common import parser, progress, summarize, table, write_result  # noqa: E402
from offboard.sitl import PX4, SitlInstance  # noqa: E402

CONFIG = Path("configs/sih_quadx.toml")
OFFBOARD_COMP, PX4_COMP = 191, 1
GCS_BASE_PORT = 18570
TARGETS = {"list_s": 0.5, "set_ms": 50.0, "in_force_ms": 200.0}
OFFBOARD_SET = ("OFB_MAXS_PHI", 9)       # (id, MAV_PARAM_TYPE_REAL32)
PX4_SET = ("MIS_TAKEOFF_ALT", 9)


class Gcs:
    """The ground station: PARAM_* requests to one system's components, timed."""

    def __init__(self, url: str, sysid: int):
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.sysid = sysid

    def hello(self, component: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and (hb.get_srcSystem(), hb.get_srcComponent()) == (self.sysid, component):
                return
        raise RuntimeError(f"no HEARTBEAT from {self.sysid}:{component} on the GCS link")

    def _values(self, component: int, timeout_s: float, done) -> dict[int, Any]:
        got: dict[int, Any] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not done(got):
            m = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if m is not None and (m.get_srcSystem(), m.get_srcComponent()) == (self.sysid, component):
                got[m.param_index] = m
        return got

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def list(self, component: int, timeout_s: float = 60.0) -> tuple[float, int, int]:
        """(seconds to the whole list, its size, indices asked again)."""
        self.drain()
        t0 = time.monotonic()
        self.conn.mav.param_request_list_send(self.sysid, component)
        count = [0]

        def done(g: dict) -> bool:
            if g:
                count[0] = next(iter(g.values())).param_count
            return bool(g) and len(g) >= count[0]

        got = self._values(component, 1.0, done)
        t_last = time.monotonic()
        reread = 0
        while not done(got) and time.monotonic() - t0 < timeout_s:
            more = self._values(component, 1.0, lambda g: done({**got, **g}))
            if more:
                got.update(more)
                t_last = time.monotonic()
                continue
            for i in sorted(set(range(count[0])) - set(got)):
                self.conn.mav.param_request_read_send(self.sysid, component, b"", i)
                reread += 1
        if not done(got):
            raise RuntimeError(f"list of component {component}: {len(got)} of {count[0]} in {timeout_s:g} s")
        return t_last - t0, count[0], reread

    def read(self, component: int, pid: str, timeout_s: float = 2.0, tries: int = 3):
        """PARAM_REQUEST_READ by name (asked again when no answer comes: UDP)."""
        for _ in range(tries):
            self.conn.mav.param_request_read_send(self.sysid, component, pid.encode(), -1)
            got = self._values(component, timeout_s, lambda g: any(m.param_id == pid for m in g.values()))
            m = next((m for m in got.values() if m.param_id == pid), None)
            if m is not None:
                return m
        raise RuntimeError(f"no PARAM_VALUE of {pid} from component {component} after {tries} requests")

    def set(self, component: int, pid: str, value: float, ptype: int, timeout_s: float = 3.0) -> float:
        """ms from PARAM_SET to its PARAM_VALUE with the value set (NaN when none came)."""
        self.drain()
        t0 = time.monotonic()
        self.conn.mav.param_set_send(self.sysid, component, pid.encode(), value, ptype)
        got = self._values(component, timeout_s, lambda g: any(
            m.param_id == pid and abs(m.param_value - value) <= 1e-5 * max(1.0, abs(value)) for m in g.values()))
        return (time.monotonic() - t0) * 1e3 if got else float("nan")

    def flood(self, component: int, seconds: float) -> int:
        n, t_end = 0, time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.conn.mav.param_request_list_send(self.sysid, component)
            n += 1
            self.drain()
            time.sleep(0.001)     # pacing the flood itself (about 1 kHz), not waiting on a condition
        return n


def hover_config(directory: Path, seconds: float) -> Path:
    doc = tomlkit.parse(CONFIG.read_text(encoding="utf-8"))
    doc["flight"]["trajectory_options"]["hover"]["duration_s"] = seconds
    path = directory / CONFIG.name
    path.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return path


def events(log_dir: Path, kind: str) -> list[str]:
    path = log_dir / "events.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [r["message"] for r in csv.DictReader(f) if r["kind"] == kind]


def answered(ms: list[float]) -> list[float]:
    return [x for x in ms if x == x]


def wait_for(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise RuntimeError(f"never {what} within {timeout_s:g} s")
        time.sleep(0.1)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--instance", type=int, default=None, help="PX4 SITL instance (default: a free one)")
    p.add_argument("--lists", type=int, default=10, help="list syncs of each (default 10)")
    p.add_argument("--sets", type=int, default=30, help="sets of each (default 30)")
    p.add_argument("--window-s", type=float, default=20.0, help="quiet and flood windows for the latency (s)")
    args = p.parse_args(argv)
    if args.smoke:
        args.lists, args.sets, args.window_s = 2, 4, 3.0
    work = Path(tempfile.mkdtemp(prefix="params-sync-"))
    flight_s = 60.0 + 2 * args.window_s + args.lists * 5 + args.sets * 0.5
    cfg = hover_config(work, flight_s)
    px4 = SitlInstance(PX4, instance=args.instance).start()
    run = None
    try:
        px4.wait_ready()
        progress(f"PX4 SITL instance {px4.instance} ready (sysid {px4.system_id})")
        log_dir = work / "log"
        run = subprocess.Popen([sys.executable, "-m", "offboard", "run", "--config", str(cfg), "--connect",
                                px4.connection, "--mode", "rates", "--trajectory", "hover", "--log-dir", str(log_dir)],
                               stdout=subprocess.DEVNULL, stderr=open(work / "offboard.err", "w"))
        gcs = Gcs(f"udpout:127.0.0.1:{GCS_BASE_PORT + px4.instance}", px4.system_id)
        gcs.hello(PX4_COMP, 30.0)
        gcs.hello(OFFBOARD_COMP, 60.0)
        wait_for(lambda: "track" in (log_dir / "events.csv").read_text() if (log_dir / "events.csv").exists()
                 else False, 120.0, "tracking")
        progress("offboard hovering in OFFBOARD; measuring")
        rows: dict[str, dict[str, list]] = {"offboard": {"list_s": [], "set_ms": []},
                                            "px4": {"list_s": [], "set_ms": []}}
        counts, rereads = {}, {"offboard": 0, "px4": 0}
        for _ in range(args.lists):
            for who, comp in (("offboard", OFFBOARD_COMP), ("px4", PX4_COMP)):
                s, n, rr = gcs.list(comp)
                rows[who]["list_s"].append(s)
                counts[who] = n
                rereads[who] += rr
        px4_base = float(gcs.read(PX4_COMP, PX4_SET[0]).param_value)
        off_base = float(gcs.read(OFFBOARD_COMP, OFFBOARD_SET[0]).param_value)
        for k in range(args.sets):
            rows["offboard"]["set_ms"].append(gcs.set(OFFBOARD_COMP, OFFBOARD_SET[0],
                                                      off_base * (0.9 if k % 2 == 0 else 1.0), OFFBOARD_SET[1]))
            rows["px4"]["set_ms"].append(gcs.set(PX4_COMP, PX4_SET[0], px4_base + (0.1 if k % 2 == 0 else 0.0),
                                                 PX4_SET[1]))
        gcs.set(OFFBOARD_COMP, OFFBOARD_SET[0], off_base, OFFBOARD_SET[1])
        gcs.set(PX4_COMP, PX4_SET[0], px4_base, PX4_SET[1])
        # Loop latency: a quiet window, then a flood of list requests to offboard.
        time.sleep(args.window_s)          # the window being measured, not a condition wait
        quiet = float(gcs.read(OFFBOARD_COMP, "OFB_LAT_P99").param_value)
        flooded = gcs.flood(OFFBOARD_COMP, args.window_s)
        flood = float(gcs.read(OFFBOARD_COMP, "OFB_LAT_P99").param_value)
        loop_hz = float(gcs.read(OFFBOARD_COMP, "OFB_LOOP_HZ").param_value)
    finally:
        if run is not None:
            run.send_signal(signal.SIGINT)
            try:
                run.wait(120)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait()
        px4.discard()
    in_force = []
    for line in events(log_dir, "param"):
        m = re.search(r"in force ([0-9.]+) ms after the request", line)
        if m:
            in_force.append(float(m.group(1)))
    result: dict[str, Any] = {
        "px4_instance": px4.instance, "config": str(CONFIG), "mode": "rates",
        "offboard": {"params": counts.get("offboard"), "list_s": summarize(rows["offboard"]["list_s"]),
                     "reread": rereads["offboard"], "set_ms": summarize(answered(rows["offboard"]["set_ms"])),
                     "unanswered_sets": len(rows["offboard"]["set_ms"]) - len(answered(rows["offboard"]["set_ms"])),
                     "in_force_ms": summarize(in_force)},
        "px4": {"params": counts.get("px4"), "list_s": summarize(rows["px4"]["list_s"]), "reread": rereads["px4"],
                "set_ms": summarize(answered(rows["px4"]["set_ms"])),
                "unanswered_sets": len(rows["px4"]["set_ms"]) - len(answered(rows["px4"]["set_ms"]))},
        "latency_p99_ms": {"quiet": quiet, "flood": flood, "flood_requests": flooded,
                           "flood_rate_hz": flooded / args.window_s, "loop_hz": loop_hz},
        "targets": TARGETS, "smoke": args.smoke,
        "set_events": events(log_dir, "param")[-6:],
    }
    o = result["offboard"]
    result["targets_met"] = {"list_s": o["list_s"]["max"] < TARGETS["list_s"],
                             "set_ms": o["set_ms"]["p99"] < TARGETS["set_ms"],
                             "in_force_ms": bool(in_force) and o["in_force_ms"]["max"] < TARGETS["in_force_ms"]}
    out_rows = []
    for who in ("offboard", "px4"):
        r = result[who]
        out_rows.append({"who": who, "n": r["params"], "list_p50": r["list_s"]["p50"], "list_p90": r["list_s"]["p90"],
                         "list_max": r["list_s"]["max"], "set_p50": r["set_ms"]["p50"], "set_p90": r["set_ms"]["p90"],
                         "set_max": r["set_ms"]["max"],
                         "force_p50": r.get("in_force_ms", {}).get("p50"), "force_max": r.get("in_force_ms", {}).get("max")})
    print(table(out_rows, [("who", "service", "s"), ("n", "params", "d"), ("list_p50", "list p50 s", ".3f"),
                           ("list_p90", "p90", ".3f"), ("list_max", "max", ".3f"), ("set_p50", "set p50 ms", ".1f"),
                           ("set_p90", "p90", ".1f"), ("set_max", "max", ".1f"), ("force_p50", "in force p50 ms", ".1f"),
                           ("force_max", "max", ".1f")]))
    lat = result["latency_p99_ms"]
    print(f"offboard loop latency p99: {lat['quiet']:.2f} ms quiet, {lat['flood']:.2f} ms under "
          f"{lat['flood_rate_hz']:.0f} PARAM_REQUEST_LIST/s (loop {lat['loop_hz']:.0f} Hz)")
    print(f"targets met: {result['targets_met']}")
    print(f"wrote {write_result('params_sync', result, args.out, args.smoke)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
