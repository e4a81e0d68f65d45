"""Flight logs: the MAVLink telemetry log, the controller CSV, events, and reading them back.

One flight writes one directory:

- ``flight.tlog``: every MAVLink frame sent and received, each as an 8-byte big-endian
  timestamp (microseconds since the Unix epoch) followed by the raw frame, the format of
  MAVProxy/QGroundControl telemetry logs that pymavlink's ``mavlogdump.py`` and
  ``mavutil.mavlink_connection(path)`` read.
- ``controller.csv``: one row per control step: time, state, reference, feedforward, error,
  command, wire setpoint, saturation flags, state age and compute time. The header names every
  column with its unit (``x_m``, ``phi_rad``, ``cmd_T_n``, ``compute_us``...). x, y, z are
  north, east, down (world NED); err_x/err_y are in the heading frame (see offboard.controller).
- ``events.csv``: ``t_s,kind,message`` rows, CSV-quoted (mode changes, failsafes, the result).
- ``flight.json``: what flew (mode, design, limits, vehicle), written atomically at open.

A background thread flushes and fsyncs every file each :data:`FLUSH_INTERVAL_S` (events at
once), so a ``kill -9`` loses at most that much, even when the loop has stalled, and the control
loop itself never waits on the disk; :func:`read_log` skips a torn last line.
"""
from __future__ import annotations

import csv
import json
import math
import os
import struct
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .controller import UNITS, StepInfo
from .state import SETPOINT_TYPES, VehicleState
from .trajectory import Reference

TLOG_NAME = "flight.tlog"
CSV_NAME = "controller.csv"
EVENTS_NAME = "events.csv"
META_NAME = "flight.json"
FLUSH_INTERVAL_S = 0.5

STATE_COLUMNS = ("x_m", "y_m", "z_m", "phi_rad", "theta_rad", "psi_rad", "vx_m_s", "vy_m_s", "vz_m_s",
                 "p_rad_s", "q_rad_s", "r_rad_s")
REF_COLUMNS = ("ref_x_m", "ref_y_m", "ref_z_m", "ref_vx_m_s", "ref_vy_m_s", "ref_vz_m_s",
               "ref_ax_m_s2", "ref_ay_m_s2", "ref_az_m_s2", "ref_psi_rad", "ref_r_rad_s")
FF_COLUMNS = ("ff_thrust_n", "ff_phi_rad", "ff_theta_rad", "ff_p_rad_s", "ff_q_rad_s", "ff_r_rad_s")
FLAG_COLUMNS = ("sat_thrust", "sat_attitude", "err_clamped", "integrating")
TIMING_COLUMNS = ("state_age_s", "compute_us", "send_us", "deadline_miss")


def csv_columns(error_names: Sequence[str], command_names: Sequence[str], mode: str) -> tuple[str, ...]:
    """The controller CSV header for a design's states and inputs and an output mode."""
    return (("t_s", "phase") + STATE_COLUMNS + REF_COLUMNS + FF_COLUMNS
            + tuple(f"err_{n}_{UNITS[n]}" for n in error_names)
            + tuple(f"cmd_{n}_{UNITS[n]}" for n in command_names)
            + tuple(f"sp_{f}" for f in SETPOINT_TYPES[mode].FIELDS)
            + FLAG_COLUMNS + TIMING_COLUMNS)


def tlog_record(raw: bytes, t_wall_s: float) -> bytes:
    """One telemetry-log record: 8-byte big-endian microseconds since the epoch + the frame."""
    return struct.pack(">Q", int(t_wall_s * 1e6)) + bytes(raw)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (never half a file)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class FlightLog:
    """The log directory of one flight; a context manager, safe to call from several threads.

    ``controller`` (an :class:`offboard.controller.Controller`), when given, fixes the CSV
    columns and the metadata at once; otherwise the header is written at the first
    :meth:`record_step` from its StepInfo (mode from ``meta["mode"]``, default by the setpoint
    length). ``meta`` adds entries to ``flight.json``.
    Records after :meth:`close` are dropped (counted in ``dropped_after_close``).
    """

    def __init__(self, directory: str | Path, controller: Any = None, meta: Mapping[str, Any] | None = None,
                 flush_interval_s: float = FLUSH_INTERVAL_S):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = flush_interval_s
        self._lock = threading.Lock()
        self._tlog = open(self.directory / TLOG_NAME, "wb")
        self._csv = open(self.directory / CSV_NAME, "w", encoding="utf-8", newline="")
        self._events = open(self.directory / EVENTS_NAME, "w", encoding="utf-8", newline="")
        # csv quoting keeps commas and newlines of messages (JSON results) intact.
        self._events_csv = csv.writer(self._events, lineterminator="\n")
        self._events_csv.writerow(("t_s", "kind", "message"))
        self._events.flush()
        self._columns: tuple[str, ...] | None = None
        self._fmt = ""
        self._closed = False
        self._stop = threading.Event()
        self.frames_logged = 0
        self.steps_logged = 0
        self.dropped_after_close = 0
        self.meta: dict[str, Any] = {"created_unix_s": time.time()}
        if controller is not None:
            self.meta.update(controller_meta(controller))
        self.meta.update(meta or {})
        write_atomic(self.directory / META_NAME, json.dumps(self.meta, indent=2, default=str) + "\n")
        if controller is not None:
            self._start_csv(controller.error_names, controller.command_names, controller.mode)
        # A flusher thread, so the control loop never waits on fsync and a stalled loop still
        # leaves what it logged on disk.
        self._flusher = threading.Thread(target=self._flush_periodically, name="flightlog-flush", daemon=True)
        self._flusher.start()

    # --- writing -------------------------------------------------------------------------------

    def _start_csv(self, error_names, command_names, mode: str) -> None:
        self._columns = csv_columns(error_names, command_names, mode)
        self._n_err, self._n_cmd, self._n_sp = len(error_names), len(command_names), len(SETPOINT_TYPES[mode].FIELDS)
        n_numbers = len(self._columns) - 2
        self._fmt = "%.6f,%s," + ",".join(["%.7g"] * n_numbers) + "\n"
        self._csv.write(",".join(self._columns) + "\n")

    @property
    def columns(self) -> tuple[str, ...] | None:
        return self._columns

    def record_mavlink(self, raw: bytes, t_wall_s: float) -> None:
        """Log one MAVLink frame (sent or received) with its wall-clock time (s since the epoch)."""
        rec = tlog_record(raw, t_wall_s)
        with self._lock:
            if self._closed:
                self.dropped_after_close += 1
                return
            self._tlog.write(rec)
            self.frames_logged += 1

    def record_step(self, t_s: float, state: VehicleState, ref: Reference, info: StepInfo, state_age_s: float,
                    compute_s: float, send_s: float = math.nan, deadline_missed: bool = False,
                    phase: str = "") -> None:
        """Log one control step: ``t_s`` (s, the loop's clock), the state and reference it used,
        what the controller computed, the state age (s), compute and send time (s), whether the
        step missed its deadline, and the flight phase (a short word: takeoff, track, land...)."""
        phi, theta, psi = state.euler_rad
        p, v, w = state.position_ned_m, state.velocity_ned_m_s, state.rates_frd_rad_s
        rp, rv, ra = ref.position_ned_m, ref.velocity_ned_m_s, ref.accel_ned_m_s2
        values = [p[0], p[1], p[2], phi, theta, psi, v[0], v[1], v[2], w[0], w[1], w[2],
                  rp[0], rp[1], rp[2], rv[0], rv[1], rv[2], ra[0], ra[1], ra[2], ref.yaw_rad, ref.yaw_rate_rad_s,
                  info.thrust_ff_n, info.phi_ref_rad, info.theta_ref_rad, *info.rates_ff_rad_s]
        values.extend(info.error.tolist())
        values.extend(info.command.tolist())
        values.extend(info.setpoint)
        values.extend((info.thrust_saturated, info.attitude_saturated, info.error_clamped, info.integrating,
                       state_age_s, compute_s * 1e6, send_s * 1e6, bool(deadline_missed)))
        phase = phase.replace(",", ";").replace("\n", " ")
        with self._lock:
            if self._closed:
                self.dropped_after_close += 1
                return
            if self._columns is None:
                mode = self.meta.get("mode") or ("attitude" if len(info.setpoint) == 5 else
                                                 "rates" if "p" in info.command_names else "thrust-torque")
                self._start_csv(info.error_names, info.command_names, mode)
            if len(info.error) != self._n_err or len(info.command) != self._n_cmd or len(info.setpoint) != self._n_sp:
                raise ValueError("record_step: StepInfo does not match the log's columns "
                                 f"({len(info.error)}/{len(info.command)}/{len(info.setpoint)} vs "
                                 f"{self._n_err}/{self._n_cmd}/{self._n_sp})")
            self._csv.write(self._fmt % (t_s, phase, *[float(x) for x in values]))
            self.steps_logged += 1

    def record_event(self, t_s: float, kind: str, message: str = "") -> None:
        """Log an event (``kind`` one word: mode, armed, failsafe, exit...); flushed at once."""
        with self._lock:
            if self._closed:
                self.dropped_after_close += 1
                return
            self._events_csv.writerow((f"{t_s:.6f}", _clean(kind), str(message).replace("\r", " ")))
        self.flush()

    def _flush_periodically(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self.flush()
            except (OSError, ValueError):      # a full disk must not kill the flight
                pass

    def flush(self) -> None:
        """Hand every file's buffer to the OS, then fsync them (outside the lock, so writers in
        other threads wait only for the copy, not for the disk)."""
        with self._lock:
            if self._closed:
                return
            files = (self._tlog, self._csv, self._events)
            for f in files:
                f.flush()
            fds = [os.dup(f.fileno()) for f in files]
        try:
            for fd in fds:
                os.fsync(fd)
        finally:
            for fd in fds:
                os.close(fd)

    def close(self) -> None:
        """Stop the flusher, flush, fsync and close every file (idempotent)."""
        self._stop.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                for f in (self._tlog, self._csv, self._events):
                    f.flush()
                    os.fsync(f.fileno())
            finally:
                for f in (self._tlog, self._csv, self._events):
                    f.close()

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def controller_meta(controller: Any) -> dict[str, Any]:
    """What ``flight.json`` records about a controller: mode, design, limits, vehicle."""
    v, c = controller.vehicle, controller.ccfg
    return {
        "mode": controller.mode,
        "design": controller.design.kind,
        "feedforward": controller.feedforward,
        "rate_hz": float(controller.design.rate_hz),
        "error_names": list(controller.error_names),
        "command_names": list(controller.command_names),
        "limits": {
            "max_tilt_deg": c.max_tilt_deg, "max_rate_dps": c.max_rate_dps,
            "min_thrust_n": controller.t_min_n, "max_thrust_n": controller.t_max_n,
            "max_torques_n_m": [float(x) for x in controller.max_torques_n_m],
        },
        "vehicle": {"mass_kg": v.mass_kg, "geometry": v.geometry, "max_rotor_thrust_n": v.max_rotor_thrust_n,
                    "hover_thrust_n": v.hover_thrust_n},
    }


def _clean(s: str) -> str:
    return str(s).replace(",", ";").replace("\n", " ").replace("\r", " ")


# --- reading back ------------------------------------------------------------------------------------


@dataclass
class LogData:
    """A flight log read back: numeric columns by name (NaN where a cell was unreadable),
    the phase of each row, the events, and the metadata."""

    directory: Path
    columns: dict[str, np.ndarray]
    phase: np.ndarray
    events: list[tuple[float, str, str]]
    meta: dict[str, Any]
    torn_rows: int = 0

    def __len__(self) -> int:
        return len(self.phase)

    def col(self, name: str) -> np.ndarray:
        return self.columns[name]

    def names_with(self, prefix: str) -> list[str]:
        return [n for n in self.columns if n.startswith(prefix)]


# Where `offboard demo` puts the flight's log inside its output folder.
DEMO_FLIGHT_DIR = "flight"


def find_log_dir(directory: str | Path) -> Path:
    """The flight log directory ``directory`` names: itself, or the flight log inside a demo's
    output folder (``demo-out/STAMP`` holds ``flight/controller.csv``)."""
    directory = Path(directory)
    if not (directory / CSV_NAME).exists() and (directory / DEMO_FLIGHT_DIR / CSV_NAME).exists():
        return directory / DEMO_FLIGHT_DIR
    return directory


def read_log(directory: str | Path) -> LogData:
    """Read ``controller.csv``, ``events.csv`` and ``flight.json`` of a log directory (or of the
    flight inside a demo's output folder, :func:`find_log_dir`). Rows with the wrong number of
    cells (a line torn by a kill) are skipped and counted."""
    directory = find_log_dir(directory)
    path = directory / CSV_NAME
    if not path.exists():
        raise FileNotFoundError(f"{path}: no controller log here (is {directory} a flight log directory?)")
    with open(path, encoding="utf-8", newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty (the flight made no control step)")
    header, body = rows[0], rows[1:]
    missing = [n for n in ("t_s", "phase") + STATE_COLUMNS + REF_COLUMNS + FF_COLUMNS + FLAG_COLUMNS
               + TIMING_COLUMNS if n not in header]
    if missing:
        raise ValueError(f"{path}: not a controller log of this version (missing columns {', '.join(missing)})")
    good, torn = [], 0
    for r in body:
        if len(r) == len(header):
            good.append(r)
        else:
            torn += 1
    cols: dict[str, np.ndarray] = {}
    phase = np.array([r[1] for r in good], dtype=object)
    for j, name in enumerate(header):
        if name == "phase":
            continue
        cols[name] = np.array([_num(r[j]) for r in good], dtype=float)
    events = []
    ev_path = directory / EVENTS_NAME
    if ev_path.exists():
        with open(ev_path, encoding="utf-8", newline="") as f:
            for r in list(csv.reader(f))[1:]:
                if len(r) == 3:
                    events.append((_num(r[0]), r[1], r[2]))
    meta = {}
    meta_path = directory / META_NAME
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except ValueError:
            meta = {}
    return LogData(directory, cols, phase, events, meta, torn)


def _num(s: str) -> float:
    if s in ("True", "False"):
        return 1.0 if s == "True" else 0.0
    try:
        return float(s)
    except ValueError:
        return math.nan


@dataclass(frozen=True)
class FlightSummary:
    """Tracking and timing figures of a flight (or of some of its phases)."""

    steps: int
    duration_s: float
    rms_position_error_m: float
    max_position_error_m: float
    max_tilt_deg: float
    compute_p50_us: float
    compute_p99_us: float
    age_p50_ms: float
    age_p99_ms: float
    deadline_misses: int
    saturated_pct: float
    phases: tuple[str, ...]              # the phases of the steps counted (tilt, timing)
    latency_p50_ms: float = math.nan     # state arrival -> setpoint sent (age + compute + send)
    latency_p99_ms: float = math.nan
    track_phases: tuple[str, ...] = ()   # the phases the position error covers

    def line(self) -> str:
        from .summary import tracking_line
        return (tracking_line(self.rms_position_error_m, self.max_position_error_m, self.max_tilt_deg,
                              self.latency_p50_ms, self.latency_p99_ms, self.deadline_misses, self.steps,
                              self.track_phases, self.phases)
                + f"; compute p50 {self.compute_p50_us:.0f} µs p99 {self.compute_p99_us:.0f} µs, state age p50 "
                  f"{self.age_p50_ms:.1f} ms p99 {self.age_p99_ms:.1f} ms, saturated {self.saturated_pct:.1f} %, "
                  f"{self.duration_s:.1f} s")

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["phases"] = list(self.phases)
        d["track_phases"] = list(self.track_phases)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def summarize(data: LogData, phases: Sequence[str] | None = None) -> FlightSummary:
    """Summary over the rows of ``phases``. None: a flight's own phases decide (offboard.summary):
    the position error over the track phase, tilt and timing over the airborne phases, the ground
    left out; a log with none of a flight's phase names is summarized whole. Position error is the
    world-frame distance between the state and the reference."""
    from .summary import AIRBORNE_PHASES, TRACK_PHASES
    track = phases
    if not phases:
        flight_rows = np.isin(data.phase, list(AIRBORNE_PHASES))
        phases, track = (AIRBORNE_PHASES, TRACK_PHASES) if flight_rows.any() or _is_flight(data) else (None, None)
    mask = np.ones(len(data), dtype=bool) if not phases else np.isin(data.phase, list(phases))
    tmask = mask if not track else np.isin(data.phase, list(track))
    c = {k: v[mask] for k, v in data.columns.items()}
    n = int(mask.sum())
    if n == 0:
        nan = math.nan
        return FlightSummary(0, 0.0, nan, nan, nan, nan, nan, nan, nan, 0, nan, tuple(phases or ()),
                             track_phases=tuple(track or ()))
    ct = {k: data.columns[k][tmask] for k in ("x_m", "y_m", "z_m", "ref_x_m", "ref_y_m", "ref_z_m")}
    err = np.sqrt((ct["x_m"] - ct["ref_x_m"]) ** 2 + (ct["y_m"] - ct["ref_y_m"]) ** 2
                  + (ct["z_m"] - ct["ref_z_m"]) ** 2)
    if not len(err):
        err = np.array([math.nan])
    latency_ms = (c["state_age_s"] * 1e3 + (c["compute_us"] + c["send_us"]) * 1e-3) if "send_us" in c \
        else np.array([math.nan])
    tilt = np.degrees(np.arccos(np.clip(np.cos(c["phi_rad"]) * np.cos(c["theta_rad"]), -1.0, 1.0)))
    sat = (c["sat_thrust"] > 0) | (c["sat_attitude"] > 0)
    return FlightSummary(
        steps=n, duration_s=float(c["t_s"][-1] - c["t_s"][0]),
        rms_position_error_m=float(np.sqrt(np.nanmean(err ** 2))) if np.isfinite(err).any() else math.nan,
        max_position_error_m=float(np.nanmax(err)) if np.isfinite(err).any() else math.nan,
        max_tilt_deg=float(np.nanmax(tilt)),
        compute_p50_us=_pct(c["compute_us"], 50), compute_p99_us=_pct(c["compute_us"], 99),
        age_p50_ms=_pct(c["state_age_s"], 50) * 1e3, age_p99_ms=_pct(c["state_age_s"], 99) * 1e3,
        deadline_misses=int(np.nansum(c["deadline_miss"] > 0)), saturated_pct=float(100.0 * sat.mean()),
        phases=tuple(p for p in (phases or sorted(set(data.phase[mask].tolist()))) if p in set(data.phase[mask])),
        latency_p50_ms=_pct(latency_ms, 50), latency_p99_ms=_pct(latency_ms, 99),
        track_phases=tuple(track) if track else tuple(sorted(set(data.phase[mask].tolist()))))


def _is_flight(data: LogData) -> bool:
    """The log is a flight's (it has offboard.flight's ground phases), even if never airborne."""
    from .flight import GROUND_PHASES
    return bool(np.isin(data.phase, [p.value for p in GROUND_PHASES]).any())


def _pct(x: np.ndarray, q: float) -> float:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else math.nan
