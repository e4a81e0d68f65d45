"""The Python API: what ``offboard run``, ``offboard tune`` and ``offboard plot`` do, as functions.

``import offboard`` gives these names (loaded on first use, so ``import offboard`` stays light):

- :func:`load_vehicle` — read and check a vehicle file (TOML) -> :class:`~offboard.config.Config`;
- :func:`design_gains` — the state-feedback design of a vehicle -> :class:`~offboard.design.Design`;
- :func:`fly` — one flight from take-off to landing over MAVLink -> :class:`~offboard.flight.FlightResult`,
  whose ``exit_code`` is the status ``offboard run`` exits with;
- :func:`read_log` and :func:`summarize_log` — a flight log read back, and its figures.

Units and frames are those of the whole project (docs/conventions.md): SI units, world frame NED
(x north, y east, z down, metres from the vehicle's local origin), body frame FRD, angles in
radians, the state order ``x y z phi theta psi vx vy vz p q r``. These names are stable: new
options come as new keyword arguments with defaults.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable, Sequence

from .config import Config, ConfigError, load_config

__all__ = ["load_vehicle", "design_gains", "fly", "read_log", "summarize_log"]


def load_vehicle(path: str | Path) -> Config:
    """Read and check the vehicle file at ``path``.

    Returns a :class:`~offboard.config.Config`: ``.vehicle`` (mass kg, inertia kg m², rotor
    geometry, rotor thrust N), ``.controller`` (design kind, loop rate Hz, pole and LQR
    settings), ``.gains`` (the stored ``[gains]`` table or None) and ``.raw`` (the TOML as read).
    Raises :class:`~offboard.config.ConfigError` naming the file, the key and what is wrong.
    """
    return load_config(path)


def design_gains(vehicle: Config | str | Path, kind: str | None = None,
                 rate_hz: float | None = None, use_stored: bool = True):
    """The state-feedback design for ``vehicle`` (a :class:`Config` or a vehicle file's path).

    ``kind``: ``poles``, ``lqr``, ``dlqr``, ``lqi``, ``rates`` or ``attitude`` (default: the
    file's ``controller.design``); ``rate_hz``: the loop rate (default ``controller.rate_hz``),
    which only a discrete design (``dlqr``) depends on. With ``use_stored`` the file's ``[gains]``
    table is used when it was written for this vehicle, kind and rate (what a flight flies);
    otherwise the gains are designed now.

    Returns a :class:`~offboard.design.Design`: ``K`` (one row per input of ``input_order``, one
    column per state of ``state_order``; u = u_trim − K (state − reference), N and N m, or rad/s
    and rad for the reduced designs), ``u_trim``, ``poles`` (closed loop; z-plane when
    ``discrete``), ``loops`` (per loop: ``zeta``, ``wn_rad_s``, ``overshoot_pct``,
    ``settling_s``), ``from_gains`` (True when the stored table was used).
    """
    import dataclasses

    from .design import design_from_config
    from .gains_file import load_or_design
    cfg = vehicle if isinstance(vehicle, Config) else load_config(vehicle)
    if rate_hz is not None:
        if not 1.0 <= float(rate_hz) <= 1000.0:
            raise ConfigError(cfg.path, "rate_hz", f"must be in [1, 1000] Hz, got {rate_hz:g}")
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, rate_hz=float(rate_hz)))
    return load_or_design(cfg, kind) if use_stored else design_from_config(cfg, kind)


def fly(vehicle_file: str | Path, connection: str = "udpin:0.0.0.0:14540", *,
        mode: str | None = None, trajectory: str | None = None,
        waypoints: Sequence[Sequence[float]] | None = None, rate_hz: float | None = None,
        link: str = "pymavlink", sync: str = "timer", log_dir: str | Path | None = None,
        signing_key: bytes | None = None, target_system: int | None = None,
        vehicle_address: str | None = None, baud: int = 57600,
        busy_poll_us: float | None = None, feedforward: bool = True, reconnect: int = 0,
        reconnect_wait_s: float = 60.0, echo: Callable[[str], None] | None = None,
        handle_signals: bool = False):
    """Fly one flight, as ``offboard run --config VEHICLE_FILE --connect CONNECTION`` does.

    Connects (any pymavlink connection string: ``udpin:0.0.0.0:14540``, ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT``, ``/dev/ttyUSB0,921600``, ``serial:///dev/ttyUSB0:921600``), waits for the
    vehicle's HEARTBEAT, streams setpoints from take-off through the trajectory to landing and
    disarms. Returns the :class:`~offboard.flight.FlightResult`: ``exit_code`` (0 complete,
    3 no heartbeat, 4 a command refused, 5 stale state, 6 vehicle lost, 7 envelope breach, 8 NaN,
    9 the vehicle left OFFBOARD, 130 interrupted), ``reason``, ``detail``, ``phases`` (phase name,
    vehicle time s), ``track_rms_m`` / ``track_max_m`` (position error on the trajectory, m),
    ``max_tilt_deg``, ``timing`` and ``counters``, ``log_dir`` (where the logs went).

    Options (each as the ``offboard run`` flag of the same name; None takes the vehicle file's
    ``[flight]`` value): ``mode`` (``thrust-torque``, ``rates``, ``attitude``), ``trajectory``
    (``hover``, ``circle``, ``figure8`` or a waypoint file), ``waypoints`` (points
    ``(north_m, east_m, up_m)`` or ``(north_m, east_m, up_m, hold_s)`` relative to the take-off
    point, up positive; instead of ``trajectory``), ``rate_hz`` (1..1000), ``link`` (``pymavlink``
    or ``mavsdk``), ``sync`` (``timer``, or ``state`` against a lockstep or faster-than-real-time
    simulator), ``log_dir`` (default ``logs/flight-YYYYmmdd-HHMMSS``), ``signing_key`` (32 bytes),
    ``target_system``, ``vehicle_address`` (``"HOST:PORT"``: only that UDP sender is taken for the
    vehicle), ``baud`` (a serial link's rate without one in the string), ``busy_poll_us``,
    ``feedforward``, ``reconnect`` and ``reconnect_wait_s``, ``echo`` (called with each progress
    line; default: printed to stderr). With ``handle_signals`` (only from the main thread)
    Ctrl-C and SIGTERM land and disarm, as in ``offboard run``.

    Raises :class:`~offboard.config.ConfigError` for a bad vehicle file, option or connection
    string (``offboard run`` exits 2 for these) before anything is sent.
    """
    from .cli.run import default_log_dir, fly as run_fly, setup_flight
    if sync not in ("timer", "state"):
        raise ConfigError(str(vehicle_file), "sync", f"must be 'timer' or 'state', got {sync!r}")
    if waypoints is not None:
        if trajectory is not None:
            raise ConfigError(str(vehicle_file), "waypoints", "give waypoints or trajectory, not both")
        from .trajectory import inline_waypoints
        trajectory = inline_waypoints(waypoints)
    args = argparse.Namespace(config=str(vehicle_file), mode=mode, trajectory=trajectory, rate_hz=rate_hz,
                              no_feedforward=not feedforward, busy_poll_us=busy_poll_us, link=link)
    setup = setup_flight(args)
    log_dir = Path(log_dir) if log_dir is not None else default_log_dir()
    link_kwargs: dict = {"baud": baud}
    if target_system is not None:
        link_kwargs["target_system"] = int(target_system)
    if vehicle_address is not None:
        from .argtypes import vehicle_address as host_port
        try:
            link_kwargs["vehicle_address"] = host_port(vehicle_address)
        except argparse.ArgumentTypeError as e:
            raise ConfigError("vehicle_address", "", str(e)) from None
    if signing_key is not None:
        link_kwargs["signing_key"] = bytes(signing_key)
    result = run_fly(setup, connection, link, log_dir, sync == "state", link_kwargs, echo=echo,
                     install_signals=handle_signals, reconnect=reconnect, reconnect_wait_s=reconnect_wait_s)
    result.log_dir = str(log_dir)
    return result


def read_log(log_dir: str | Path):
    """The flight log in ``log_dir`` (what ``fly`` or ``offboard run`` wrote, or a demo's output
    folder) -> :class:`~offboard.logs.LogData`: ``columns`` by name (``t_s`` vehicle time s;
    ``x_m y_m z_m`` and ``ref_x_m ref_y_m ref_z_m`` NED m; ``phi_rad theta_rad psi_rad``;
    ``vx_m_s vy_m_s vz_m_s``; ``cmd_*`` the commands; ``compute_us``, ``state_age_s``), ``phase``
    per row, ``events`` (t_s, kind, message) and ``meta``."""
    from .logs import read_log as _read
    return _read(log_dir)


def summarize_log(log_dir_or_data, phases: Sequence[str] | None = None):
    """The figures of a flight log (a folder or :class:`~offboard.logs.LogData`), over ``phases``
    (e.g. ``["track"]``) or the whole flight -> :class:`~offboard.logs.FlightSummary`:
    ``rms_position_error_m``, ``max_position_error_m`` (world-frame distance to the reference,
    m), ``max_tilt_deg``, ``compute_p50_us`` / ``compute_p99_us``, ``age_p50_ms`` /
    ``age_p99_ms``, ``deadline_misses``, ``saturated_pct``, ``steps``, ``duration_s``."""
    from .logs import LogData, summarize
    data = log_dir_or_data if isinstance(log_dir_or_data, LogData) else read_log(log_dir_or_data)
    return summarize(data, phases)
