"""`offboard run`: fly a vehicle from this computer over MAVLink, take-off to landing."""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import time
from pathlib import Path

from ..config import DESIGN_FOR_MODE, MAX_RATE_HZ, MIN_RATE_HZ, Config, ConfigError, load_config
from ..envelope import FlightConfig
from ..rig import RESULT_NAME  # noqa: F401  (where offboard run writes its result)
from ..state import MODES
from ..trajectory import TRAJECTORY_NAMES

DESCRIPTION = """\
Connect to a vehicle (PX4 SITL, sim-bridge, a real flight controller), stream the state-feedback
controller's setpoints from take-off to landing, and log everything.

The sequence: wait for the vehicle's HEARTBEAT, request the state streams, stream idle setpoints
for [flight] pre_stream_s, arm, switch to OFFBOARD, climb to the first reference, fly the
trajectory on the vehicle's clock, land, disarm. On an envelope breach, a stale state, NaN or a
lost vehicle it stops commanding, asks the vehicle to hold or land ([flight] failsafe) and exits
non-zero. Ctrl-C lands and disarms; a second Ctrl-C stops at once.
"""

EPILOG = """\
examples:
  offboard run --config configs/x500.toml --connect udpin:0.0.0.0:14540
  offboard run --config configs/sih_quadx.toml --connect udpin:0.0.0.0:14540 --mode rates
  offboard run --config configs/x500.toml --connect udpin:0.0.0.0:14540 --link mavsdk --mode attitude
  offboard run --config configs/x500.toml --connect udpin:0.0.0.0:14540 --trajectory path.toml
  offboard run --config configs/x500.toml --connect udpin:0.0.0.0:14540 --waypoints '2,0,2;2,2,2,1;0,0,2'
  offboard run --config configs/sih_quadx.toml --connect /dev/ttyAMA0,921600 --mode rates

trust (see docs/flight.md "Trust"):
  --signing-key FILE   MAVLink 2 signing with the 32-byte key in FILE (64 hex digits, mode 0600;
                       make one with: offboard keygen FILE, give the same file to the vehicle /
                       sim-bridge --signing-key FILE). --signing takes the key from
                       $MAVLINK_SIGNING_KEY instead. Everything sent is signed; no state, HEARTBEAT
                       or ACK is taken from an unsigned, wrongly signed or replayed frame. Only the
                       key's fingerprint is ever printed or logged.
  Signed or not, only the vehicle (the first vehicle HEARTBEAT's system and component, or
  --target-system) is listened to; frames from anyone else are ignored and counted (wrong_peer).
  Over UDP an address is taken for the vehicle once it sent HEARTBEATs and only finite, coherent
  state; when two addresses claim one system id both are named and neither is taken:
  --vehicle-address HOST:PORT names the vehicle's (or sign the link).
  Refused frames are counted by kind ("refused" in --json and result.json) and logged (events.csv,
  kind "trust") at most once a second.

broken links:
  --reconnect N        after a link failsafe (stale state, lost HEARTBEAT: exit 5 or 6) wait,
                       commanding nothing, for the vehicle to come back landed and disarmed (its
                       own failsafe lands it), then fly the whole sequence again from the ground;
                       at most N times, each wait at most --reconnect-wait-s (default 60 s).
  Example: offboard run --config configs/x500.toml --connect udpin:0.0.0.0:14540 --reconnect 3

exit status: 0 complete, 2 bad configuration, 3 no vehicle heartbeat, 4 a command refused,
5 stale state, 6 vehicle lost, 7 envelope breach, 8 NaN, 9 the vehicle left OFFBOARD,
130 interrupted.

The MAVSDK backend (--link mavsdk) re-sends the last setpoint on its own thread at 20 Hz; this
program lets none of those re-sends reach the wire (counted as backend_resends_suppressed) and
stops MAVSDK's offboard stream when the state goes stale, so a stalled controller is never
hidden from the flight stack.
"""



def add_flight_arguments(p: argparse.ArgumentParser) -> None:
    """Options `run` and `demo` share."""
    p.add_argument("--mode", choices=MODES, help="output mode (default: [flight] mode of the config): "
                   "thrust-torque = SET_ACTUATOR_CONTROL_TARGET, rates = SET_ATTITUDE_TARGET body rates "
                   "+ thrust (what current PX4 takes), attitude = SET_ATTITUDE_TARGET quaternion + thrust")
    p.add_argument("--link", choices=("pymavlink", "mavsdk"), default="pymavlink",
                   help="MAVLink backend (default pymavlink)")
    p.add_argument("--trajectory", help=f"{' | '.join(TRAJECTORY_NAMES)} | waypoint FILE (.toml or .csv) "
                   "(default: [flight] trajectory)")
    p.add_argument("--waypoints", metavar="N,E,ALT[,HOLD];...",
                   help="fly these waypoints instead of --trajectory: metres north, east and above the "
                   "start point (and seconds to hold), ';' between points, e.g. '2,0,2;2,2,2,1;0,0,2'")
    p.add_argument("--rate-hz", type=float, help=f"control loop rate, {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz "
                   "(default: [controller] rate_hz)")
    p.add_argument("--sync", choices=("timer", "state"), default="timer",
                   help="timer: fixed-rate loop on the monotonic clock (default); state: one step per fresh "
                   "state (use it against a simulator in lockstep or faster than real time)")
    p.add_argument("--busy-poll-us", type=float, metavar="US",
                   help="poll the link without sleeping from US microseconds before each state is due "
                   "(pymavlink link; default: [flight] busy_poll_us, 0 = sleep until a datagram comes, polling "
                   "around each state only for what a quarter core leaves). "
                   "Waking from sleep costs about 100 us on a VM; a value >= the period spins a whole core")
    p.add_argument("--no-feedforward", action="store_true",
                   help="drop the trajectory feedforward (to compare tracking with and without)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.add_argument("--force-disarm", action="store_true",
                   help="after landing, if the vehicle still refuses to disarm (its land detector says "
                        "not landed) for 12 s, FORCE the disarm (param2 = 21196), overriding the flight "
                        "stack's safety check. Off by default: offboard only asks, and exits 4 if refused")
    p.add_argument("--set-guid-options", action="store_true",
                   help="ArduCopter: set GUID_OPTIONS bit 3 (8: SET_ATTITUDE_TARGET thrust is thrust, not a climb "
                        "rate) on the vehicle before flying, keeping its other bits. Off by default: a vehicle "
                        "without it is refused before arming")


def add_vehicle_address_argument(p: argparse.ArgumentParser) -> None:
    """--vehicle-address (`run` and `check`)."""
    from ..argtypes import vehicle_address
    p.add_argument("--vehicle-address", type=vehicle_address, metavar="HOST:PORT",
                   help="take only the UDP sender at HOST:PORT for the vehicle (when several addresses "
                   "claim its system id; default: the one address that sends consistent HEARTBEATs and state)")


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="fly a vehicle over MAVLink (take-off, trajectory, landing)",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="vehicle file (TOML), e.g. configs/x500.toml")
    p.add_argument("--connect", default="udpin:0.0.0.0:14540",
                   help="pymavlink connection string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                   "or a serial device (default udpin:0.0.0.0:14540, where PX4 SITL sends)")
    p.add_argument("--baud", type=int, default=57600, help="serial baud rate (default 57600)")
    p.add_argument("--target-system", type=int, help="vehicle system id (default: the first vehicle heard)")
    add_vehicle_address_argument(p)
    logs = p.add_mutually_exclusive_group()
    logs.add_argument("--log-dir", help="log directory (default logs/flight-YYYYmmdd-HHMMSS)")
    logs.add_argument("--log-root", metavar="DIR",
                      help="a new DIR/flight-YYYYmmdd-HHMMSS for each run (a service's logs)")
    sig = p.add_mutually_exclusive_group()
    sig.add_argument("--signing-key", metavar="FILE",
                     help="sign and verify MAVLink 2 with the key in FILE (mode 0600; see below)")
    sig.add_argument("--signing", action="store_true",
                     help="the same with the key from $MAVLINK_SIGNING_KEY (64 hex digits)")
    p.add_argument("--gcs", metavar="URL",
                   help="also serve the controller's parameters (MAVLink parameter protocol, component 191) to "
                   "a ground station on this pymavlink connection string, e.g. udpin:0.0.0.0:14551 "
                   "(they are served on the vehicle link anyway, for a station the flight stack forwards)")
    p.add_argument("--save-params-on-exit", action="store_true",
                   help="write the parameters set in flight to the vehicle file when the run ends "
                   "(atomically, comments kept; OFB_SAVE = 1 does it at once)")
    p.add_argument("--reconnect", type=int, default=0, metavar="N",
                   help="fly again after a broken link, up to N times (default 0: exit instead)")
    p.add_argument("--reconnect-wait-s", type=float, default=60.0, metavar="S",
                   help="how long each reconnect waits for the vehicle (default 60 s)")
    add_flight_arguments(p)
    p.set_defaults(func=main)


def pick_design_kind(cfg: Config, mode: str) -> str:
    """The design a mode flies: rates -> rates, attitude -> attitude, thrust-torque -> the
    config's wrench design (lqi when the config names a reduced one)."""
    if mode != "thrust-torque":
        return DESIGN_FOR_MODE[mode][0]
    kind = cfg.controller.design
    return kind if kind in DESIGN_FOR_MODE[mode] else "lqi"


@dataclasses.dataclass
class FlightSetup:
    cfg: Config
    fc: FlightConfig
    mode: str
    trajectory: str
    rate_hz: float
    controller: object
    force_disarm: bool = False      # --force-disarm: override a refused disarm after landing
    fix_params: bool = False        # --set-guid-options: set the parameters the flight needs (ArduCopter)
    gains: str = ""          # which gains fly: the stored [gains] table or a fresh design, and why


def gains_in_use(cfg: Config, design) -> str:
    """One line naming the gains that fly: the file's stored [gains] table, or a design made now
    (and why a stored table is not used, from `offboard.gains_file`)."""
    if design.from_gains:
        return (f"gains: the stored [gains] table of {cfg.path} ({design.kind}, written by offboard tune "
                "--write); delete the table to design anew")
    if not design.stale_gains:
        return f"gains: designed now ({design.kind}, from [controller]); offboard tune --write stores them"
    why = design.stale_gains.removeprefix("stored [gains] not used: ")
    return (f"gains: designed now ({design.kind}); the stored [gains] table of {cfg.path} is NOT used: "
            f"{why}; rerun offboard tune --write to store new ones")


def setup_flight(args) -> FlightSetup:
    """Config, [flight] table, design and controller from the command line (ConfigError on bad input)."""
    from ..controller import Controller
    from ..gains_file import load_or_design

    cfg = load_config(args.config)
    fc = FlightConfig.from_config(cfg)
    mode = args.mode or fc.mode
    rate_hz = float(args.rate_hz) if args.rate_hz else cfg.controller.rate_hz
    if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
        raise ConfigError(cfg.path, "--rate-hz", f"must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, got {rate_hz:g}")
    if rate_hz != cfg.controller.rate_hz:
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, rate_hz=rate_hz))
    design = load_or_design(cfg, pick_design_kind(cfg, mode))
    if design.stale_gains:
        print(f"offboard: {cfg.path}: {design.stale_gains}; designing anew", file=sys.stderr)
    try:
        controller = Controller(design, cfg.vehicle, cfg.controller, mode,
                                feedforward=not getattr(args, "no_feedforward", False))
    except ValueError as e:
        raise ConfigError(cfg.path, "controller.design", str(e)) from None
    busy = getattr(args, "busy_poll_us", None)
    if busy is not None:
        if not 0.0 <= busy <= 1e6:
            raise ConfigError(cfg.path, "--busy-poll-us", f"must be in [0, 1e6] µs, got {busy:g}")
        fc = dataclasses.replace(fc, busy_poll_us=float(busy))
    if fc.busy_poll_us and getattr(args, "link", "pymavlink") != "pymavlink":
        raise ConfigError(cfg.path, "flight.busy_poll_us", "busy polling needs --link pymavlink "
                          "(MAVSDK reads the socket on its own thread); set it to 0 or drop --busy-poll-us")
    waypoints = getattr(args, "waypoints", None)
    if waypoints:
        if args.trajectory:
            raise ConfigError(cfg.path, "--waypoints", "give --waypoints or --trajectory, not both")
        from ..trajectory import INLINE_WAYPOINTS
        args.trajectory = INLINE_WAYPOINTS + waypoints
    trajectory = args.trajectory or fc.trajectory
    check_trajectory(cfg, fc, trajectory, "--waypoints" if waypoints else "--trajectory" if args.trajectory
                     else "flight.trajectory")
    return FlightSetup(cfg, fc, mode, trajectory, rate_hz, controller,
                       force_disarm=bool(getattr(args, "force_disarm", False)), gains=gains_in_use(cfg, design),
                       fix_params=bool(getattr(args, "set_guid_options", False)))


def check_trajectory(cfg: Config, fc: FlightConfig, trajectory: str, flag: str = "--trajectory") -> None:
    """Build the trajectory once from a start at the origin so a bad name, file or option, or a
    path that leaves the geofence, the altitude band or max_speed_m_s, is a ConfigError before
    anything connects (the flight checks again from where the vehicle really is). ``flag``: where
    the trajectory came from (the flag, or flight.trajectory), named in the error with the file."""
    import numpy as np

    from ..envelope import Home, trajectory_outside
    from ..trajectory import load_trajectory, trajectory_kind
    try:
        trajectory_kind(trajectory)
    except ValueError as e:
        raise ConfigError(cfg.path, flag, str(e)) from None
    try:
        traj = load_trajectory(trajectory, (0.0, 0.0, 0.0), fc.takeoff_altitude_m, **fc.options_for(trajectory))
    except ValueError as e:
        raise ConfigError(cfg.path, "flight.trajectory_options", f"trajectory {trajectory!r}: {e}") from None
    why = trajectory_outside(fc, Home(np.zeros(3)), traj)
    if why and not fc.check_path_before_arming:
        print(f"offboard: WARNING: {cfg.path}: flight.check_path_before_arming = false: flying {trajectory} "
              f"although {why}; the in-flight envelope will stop it", file=sys.stderr)
    elif why:
        raise ConfigError(cfg.path, flag, f"{trajectory}: {why}; nothing was armed")


def check_connect(connect: str, baud: int = 57600, vehicle_address: tuple[str, int] | None = None) -> None:
    """A connection string that names a link (a missing serial device too), and a vehicle address
    only with a UDP one: ConfigError, exit 2."""
    from ..connection import ConnectionStringError, parse_connection
    try:
        conn = parse_connection(connect, baud)
    except ConnectionStringError as e:
        raise ConfigError("--connect", "", str(e)) from None
    if vehicle_address is not None and conn.scheme not in ("udpin", "udpout", "udp"):
        raise ConfigError("--vehicle-address", "", f"names a UDP sender; --connect {connect!r} is not UDP")


def default_log_dir(root: str | Path = "logs") -> Path:
    """A new flight's log folder under ``root``: flight-YYYYmmdd-HHMMSS (-2, -3... if taken)."""
    base = Path(root) / time.strftime("flight-%Y%m%d-%H%M%S")
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def fly(setup: FlightSetup, connect: str, backend: str, log_dir: Path, sync_state: bool,
        link_kwargs: dict | None = None, echo=None, install_signals: bool = True,
        reconnect: int = 0, reconnect_wait_s: float = 60.0, gcs: str | None = None,
        save_params_on_exit: bool = False):
    """Open the log and the link (:class:`offboard.rig.Rig`), fly (again after a broken link, up
    to ``reconnect`` times), close both; returns the FlightResult. ``link_kwargs`` may hold
    ``signing_key`` (bytes) and ``vehicle_address`` ((host, port)). The controller's parameters
    are served over MAVLink meanwhile (offboard.link.param_server), on the vehicle link and on
    ``gcs`` (a pymavlink connection string) when given; ``save_params_on_exit`` writes what was
    set to the file."""
    from ..flight import ExitReason, Interrupt
    from ..reconnect import Session
    from ..rig import Rig

    link_kwargs = dict(link_kwargs or {})
    check_connect(connect, link_kwargs.get("baud", 57600), link_kwargs.get("vehicle_address"))
    rig = Rig(setup, connect, backend, log_dir, sync_state, link_kwargs, echo=echo)
    result = None
    params = None
    session = None
    try:
        link = rig.open()
        params = _serve_params(setup, link, gcs, link_kwargs.pop("signing_key", None), rig.say,
                               lambda: session.flight if session is not None else None)
        session = Session(link, rig.make_flight, reconnect, reconnect_wait_s, rig.say)
        old = {}
        if install_signals:
            def on_signal(signum, frame):
                session.request_stop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, on_signal)
        try:
            result = session.run()
        except Interrupt:
            # An interrupt outside the flight's own handling (before it started or while it
            # was wrapping up): nothing more is commanded.
            result = session.flight.result
            if result.reason.code == 0:
                result.reason, result.detail = ExitReason.INTERRUPTED, "interrupted"
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
        if save_params_on_exit:
            try:
                rig.say("param", f"--save-params-on-exit: {params.live.save()}")
            except (OSError, ConfigError) as e:
                rig.say("warning", f"--save-params-on-exit: not saved: {e}")
        return result
    finally:
        if params is not None:
            params.close()
        rig.close(result)


@dataclasses.dataclass
class ServedParams:
    """The parameter server of one `offboard run` and what feeds it."""

    live: object                    # offboard.params_tuner.LiveParams
    server: object                  # offboard.link.param_server.ParamServer
    gcs: object | None = None       # offboard.link.param_gcs.GcsEndpoint

    def close(self) -> None:
        if self.gcs is not None:
            self.gcs.close()
        self.server.close()


def _serve_params(setup: FlightSetup, link, gcs: str | None, key: bytes | None, say, flight) -> ServedParams:
    """Serve the controller's parameters on ``link`` (and on ``gcs``); ``flight()`` is the flight
    flying now (None before the first), for the read-only figures."""
    from ..link.param_gcs import GcsEndpoint
    from ..link.param_server import ParamServer
    from ..params_tuner import LiveParams

    def figures() -> dict:
        f = flight()
        return f.figures() if f is not None else {}

    def flight_config(fc) -> str | None:
        """A [flight] envelope set in flight: for the flight flying now (its path must stay
        inside) and those after a reconnect. The loop reads ``Flight.fc`` each step; one
        attribute rebinding is the swap."""
        f = flight()
        why = f.envelope_refusal(fc) if f is not None else None
        if why:
            return why
        setup.fc = fc
        if f is not None:
            f.fc = fc
        return None

    live = LiveParams(setup.cfg, setup.controller, figures, setup.fc, flight_config)
    server = ParamServer(live, lambda: link.transport.target_system, on_event=say)
    server.attach(link.transport)
    served = ServedParams(live, server)
    if gcs:
        from ..link import LinkError
        try:
            served.gcs = GcsEndpoint(gcs, server, signing_key=key)
        except LinkError as e:
            raise ConfigError("--gcs", "", str(e).removeprefix("--gcs: ")) from None
    server.start()
    return served


def signing_key_from_args(args) -> bytes | None:
    """The key --signing-key / --signing name (SigningKeyError says what is wrong), else None."""
    from ..signing import KEY_ENV, SigningKeyError, load_key
    if getattr(args, "signing_key", None):
        return load_key(args.signing_key)
    if getattr(args, "signing", False):
        key = load_key(None)
        if key is None:
            raise SigningKeyError(f"--signing needs ${KEY_ENV} (64 hex digits); or use --signing-key FILE")
        return key
    return None


def main(args) -> int:
    from ..signing import SigningKeyError, key_fingerprint
    setup = setup_flight(args)
    if args.reconnect < 0 or not args.reconnect_wait_s > 0:
        raise ConfigError(setup.cfg.path, "--reconnect", "N must be >= 0 and --reconnect-wait-s > 0")
    try:
        key = signing_key_from_args(args)
    except (SigningKeyError, OSError) as e:
        print(f"offboard: signing key: {e}", file=sys.stderr)
        return 2
    log_dir = Path(args.log_dir) if args.log_dir else default_log_dir(args.log_root or "logs")
    link_kwargs = {"baud": args.baud}
    if args.target_system is not None:
        link_kwargs["target_system"] = args.target_system
    if args.vehicle_address is not None:
        link_kwargs["vehicle_address"] = args.vehicle_address
    if key is not None:
        link_kwargs["signing_key"] = key
        print(f"offboard: signing on, key fingerprint {key_fingerprint(key)}", file=sys.stderr)
        del key
    if args.gcs:
        from ..connection import ConnectionStringError, parse_connection
        try:
            parse_connection(args.gcs)
        except ConnectionStringError as e:
            raise ConfigError("--gcs", "", str(e)) from None
    result = fly(setup, args.connect, args.link, log_dir, args.sync == "state", link_kwargs,
                 reconnect=args.reconnect, reconnect_wait_s=args.reconnect_wait_s, gcs=args.gcs,
                 save_params_on_exit=args.save_params_on_exit)
    if args.json:
        out = result.as_dict()
        out["log_dir"] = str(log_dir)
        print(json.dumps(out))
    else:
        from ..summary import result_line
        print(f"offboard: {setup.trajectory} in {setup.mode} mode via {args.link}: {result_line(result)}")
        print(f"offboard: logs in {log_dir}", file=sys.stderr)
    return result.exit_code
