"""``sim-bridge``: run the simulated quadrotor behind MAVLink endpoints, like PX4 SITL.

Startup is ordered for a fast first HEARTBEAT: arguments, the vehicle file and the sockets come
first (light imports), a HEARTBEAT goes out, and a helper thread keeps sending them while the
physics and the model (numpy, scipy, control) load.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from offboard.argtypes import positive_float

DESCRIPTION = """\
A simulated quadrotor that speaks MAVLink 2 over UDP the way PX4 SITL does, so the offboard
controller, MAVSDK, MAVProxy or QGroundControl can fly it on this machine.

By default it sends to udpout:127.0.0.1:14540 (offboard / API peer; listen there with
pymavlink 'udpin:0.0.0.0:14540' or MAVSDK 'udpin://0.0.0.0:14540') and to
udpout:127.0.0.1:14550 (ground station), and answers whoever talks back.
"""

EPILOG = """\
examples:
  sim-bridge --config configs/x500.toml
  sim-bridge --config configs/x500.toml --speed 5 --json-status
  sim-bridge --config configs/seed.toml --mavlink udpout:127.0.0.1:24540 --lockstep --step-ms 4
  sim-bridge --config configs/x500.toml --wind 3,0,0,0.5 --seed 7 --log /tmp/simlog

clock modes:
  (default)   real time; --speed N runs N times faster (the real-time factor achieved is reported)
  --lockstep  simulation time advances --step-ms (default 4 ms) per setpoint message
              (SET_ACTUATOR_CONTROL_TARGET, SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED);
              after each step one ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ATTITUDE and ODOMETRY
              go back to the sender. HEARTBEAT and slow streams keep the wall clock.

who may command it (see sim_bridge/trust.py):
  acting messages: setpoints, COMMAND_LONG/INT (except REQUEST_MESSAGE, GET_MESSAGE_INTERVAL,
  REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION), PARAM_SET, mission writes.
  --signing-key FILE  MAVLink 2 signing with the 32-byte key in FILE (64 hex digits, mode 0600;
                      make one with: offboard keygen FILE, and give the same file to offboard).
  --signing           the same with the key from $MAVLINK_SIGNING_KEY. Without one of these two
                      flags there is no signing, whatever the environment holds.
  With signing everything sent is signed; acting messages need a good signature; replays (old
  timestamps) are dropped. A ground station that does not sign still SEES the vehicle (its
  HEARTBEAT, requests and parameter reads are answered) but cannot command it: its commands get
  COMMAND_ACK DENIED, its setpoints and PARAM_SETs are dropped. Only the key's fingerprint is
  printed, never the key.
  --peer-sysid N [--peer-compid M]  only that sender may act (default: any sender but the
                      vehicle itself).
  The offboard stream belongs to the sender of the first accepted setpoint: while the vehicle is
  in OFFBOARD, or that sender's last setpoint is less than COM_OF_LOSS_T old, setpoints from any
  other system/component are ignored. A failsafe or a mode change frees it.
  Refused frames are counted by kind in --json-status "refused" (unsigned, bad_signature,
  replayed, wrong_peer) and reported in a STATUSTEXT at most once a second.

The vehicle file's [sim] table makes the plant differ from the design model (mass_scale,
inertia_scale, motor_scale, drag, wind, noise, home, [sim.params] COM_OF_LOSS_T ...).
Exit status: 0 on Ctrl-C / SIGTERM / --duration (logs closed), 2 on a bad vehicle file, key or argument.
"""


def _wind(s: str) -> tuple[float, float, float, float]:
    parts = s.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,E,D[,GUST] in m/s, got {s!r}") from None
    if len(vals) not in (3, 4) or not all(abs(v) < 1e3 for v in vals):
        raise argparse.ArgumentTypeError(f"expected N,E,D[,GUST] in m/s, got {s!r}")
    if len(vals) == 3:
        vals.append(0.0)
    if vals[3] < 0:
        raise argparse.ArgumentTypeError(f"gust must be >= 0, got {vals[3]}")
    return tuple(vals)  # type: ignore[return-value]


def _sysid(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {s!r}") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"must be in 1..255, got {v}")
    return v


def _instances(s: str) -> int:
    try:
        return int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {s!r}") from None


def _port(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {s!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535, got {v}")
    return v


def _mavlink_url(text: str) -> str:
    """A connection string the endpoints can open (one line saying what is wrong if not)."""
    from offboard.connection import ConnectionStringError, parse_connection
    try:
        parse_connection(text)
    except ConnectionStringError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-bridge", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, metavar="FILE", help="vehicle file (TOML), e.g. configs/x500.toml")
    p.add_argument("--mavlink", action="append", metavar="URL", type=_mavlink_url,
                   help="pymavlink connection string, repeatable; the first one REPLACES the defaults "
                        "(udpout:127.0.0.1:14540 and udpout:127.0.0.1:14550)")
    clk = p.add_mutually_exclusive_group()
    clk.add_argument("--speed", type=positive_float, default=None, metavar="N",
                     help="run N times faster than real time (default 1)")
    clk.add_argument("--lockstep", action="store_true", help="advance one step per setpoint message")
    p.add_argument("--step-ms", type=positive_float, default=None, metavar="MS",
                   help="lockstep step in milliseconds (default 4)")
    p.add_argument("--seed", type=int, default=0, help="random seed for noise and gusts (default 0)")
    p.add_argument("--wind", type=_wind, default=None, metavar="N,E,D[,GUST]",
                   help="steady wind in m/s NED (air moving towards N, E, D) and gust 1-sigma m/s")
    p.add_argument("--sysid", type=_sysid, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--compid", type=_sysid, default=1, help="MAVLink component id (default 1, autopilot)")
    sig = p.add_mutually_exclusive_group()
    sig.add_argument("--signing-key", metavar="FILE", default=None,
                     help="sign and require signatures with the key in FILE (mode 0600; offboard keygen FILE)")
    sig.add_argument("--signing", action="store_true",
                     help="sign and require signatures with the key in $MAVLINK_SIGNING_KEY")
    p.add_argument("--peer-sysid", type=_sysid, default=None, metavar="N",
                   help="only this system id may command the vehicle (default: any but the vehicle)")
    p.add_argument("--peer-compid", type=_sysid, default=None, metavar="N",
                   help="with --peer-sysid: only this component id of it")
    p.add_argument("--forward", action="store_true",
                   help="forward between the endpoints what is not for this vehicle alone (a ground station's "
                        "requests to a companion, the companion's answers), as PX4 does with MAV_x_FORWARD")
    p.add_argument("--log", metavar="DIR", default=None,
                   help="write DIR/state.csv (true state each control tick) and DIR/events.jsonl")
    p.add_argument("--json-status", action="store_true",
                   help="print one JSON object per second (t_sim_s, mode, armed, position_ned_m, ...)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="exit after S wall-clock seconds")
    # Several vehicles, laid out like PX4 multi-instance SITL (sim_bridge/instances.py).
    multi = p.add_argument_group("several vehicles (PX4 multi-instance layout, see sim_bridge/instances.py)")
    multi.add_argument("--instances", type=_instances, default=None, metavar="N",
                       help="N vehicles, one process each: vehicle i has sysid --sysid + i, sends to "
                            "127.0.0.1:14540+i (like PX4, every instance above 9 to 14549) and 14550")
    multi.add_argument("--spacing", type=float, default=2.0, metavar="M",
                       help="with --instances: metres east between neighbouring vehicles at start (default 2)")
    multi.add_argument("--base-port", type=_port, default=None, metavar="PORT",
                       help="with --instances: the offboard port of instance 0 (default 14540, PX4's)")
    multi.add_argument("--gcs-port", type=_port, default=None, metavar="PORT",
                       help="with --instances: the ground-station port (default 14550; 0: none)")
    p.add_argument("--flight-stack", choices=("px4", "ardupilot"), default="px4",
                   help="behave like PX4 (default) or like ArduCopter in GUIDED_NOGPS (HEARTBEAT autopilot 3, "
                        "Copter mode numbers, its SET_ATTITUDE_TARGET rules, GUID_OPTIONS, GUID_TIMEOUT)")
    return p


class _BootHeartbeat(threading.Thread):
    """Sends the boot HEARTBEAT once a second until the simulator proper takes over."""

    def __init__(self, endpoints, ardupilot: bool = False):
        super().__init__(daemon=True, name="boot-heartbeat")
        self.endpoints = endpoints
        self.ardupilot = ardupilot          # as ArduCopter boots: autopilot 3, STABILIZE
        self.done = threading.Event()

    def run(self) -> None:
        from .mavlink_endpoints import BOOT_BASE_MODE, BOOT_CUSTOM_MODE, heartbeat_msg

        while not self.done.is_set():
            msg = heartbeat_msg(1, 0, 0, 3) if self.ardupilot else heartbeat_msg(BOOT_BASE_MODE, BOOT_CUSTOM_MODE, 0)
            for ep in self.endpoints:
                ep.send(msg)
            self.done.wait(1.0)


def main(argv: list[str] | None = None) -> int:
    stop = {"flag": False, "bridge": None}

    def on_signal(signum, frame):
        stop["flag"] = True
        if stop["bridge"] is not None:
            stop["bridge"].stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    args = build_parser().parse_args(argv)
    if args.step_ms is not None and not args.lockstep:
        print("sim-bridge: --step-ms needs --lockstep", file=sys.stderr)
        return 2
    if args.instances is not None:
        from .instances import run as run_instances
        return run_instances(args)
    from offboard.config import ConfigError, load_config

    from .sim_config import parse_sim_table

    try:
        cfg = load_config(args.config)
        sim = parse_sim_table(cfg.path, cfg.raw.get("sim"))
    except ConfigError as e:
        print(f"sim-bridge: {e}", file=sys.stderr)
        return 2
    if args.peer_compid is not None and args.peer_sysid is None:
        print("sim-bridge: --peer-compid needs --peer-sysid", file=sys.stderr)
        return 2
    key = None
    if args.signing_key is not None or args.signing:
        from offboard.signing import KEY_ENV, SigningKeyError, load_key

        try:
            key = load_key(args.signing_key)
        except (SigningKeyError, OSError) as e:
            print(f"sim-bridge: signing key: {e}", file=sys.stderr)
            return 2
        if key is None:
            print(f"sim-bridge: --signing needs ${KEY_ENV} (64 hex digits)", file=sys.stderr)
            return 2
    if args.wind is not None:
        import dataclasses

        n, e_, d, gust = args.wind
        sim = dataclasses.replace(sim, wind_ned_m_s=(n, e_, d), gust_std_m_s=gust)

    from .mavlink_endpoints import DEFAULT_URLS, open_endpoints

    urls = args.mavlink or list(DEFAULT_URLS)
    try:
        endpoints = open_endpoints(urls, args.sysid, args.compid)
    except (OSError, ValueError) as e:
        print(f"sim-bridge: cannot open MAVLink endpoint: {e}", file=sys.stderr)
        return 2
    signing_note = "no signing"
    if key is not None:
        from offboard.signing import key_fingerprint

        from .trust import sign_endpoints

        sign_endpoints(endpoints, key)
        signing_note = f"signing key {key_fingerprint(key)}"
        del key
    boot = _BootHeartbeat(endpoints, ardupilot=args.flight_stack == "ardupilot")
    boot.start()

    from .bridge import SimBridge
    from .clock import Clock

    clock = Clock(speed=args.speed or 1.0, lockstep=args.lockstep,
                  step_s=(args.step_ms or 4.0) / 1000.0)
    from .ardupilot_stack import ArduCopterStack
    from .flight_stack import FlightStack
    bridge = SimBridge(cfg, sim, endpoints, clock, seed=args.seed, sysid=args.sysid, compid=args.compid,
                       log_dir=args.log, peer_sysid=args.peer_sysid, peer_compid=args.peer_compid,
                       flight_stack=ArduCopterStack if args.flight_stack == "ardupilot" else FlightStack)
    bridge.forwarding = args.forward
    boot.done.set()
    boot.join()
    stop["bridge"] = bridge
    bridge.stopping = stop["flag"]
    mode = "lockstep %g ms" % (clock.step_s * 1000) if clock.lockstep else "speed x%g" % clock.speed
    print(f"sim-bridge: {cfg.raw['vehicle'].get('name') or cfg.path.name} sysid {args.sysid}, {mode}, "
          f"endpoints {', '.join(urls)}, {signing_note}", file=sys.stderr, flush=True)

    def on_status(st) -> None:
        if args.json_status:
            print(json.dumps(st.as_dict()), flush=True)
        else:
            print(st.line(), flush=True)

    try:
        bridge.run(on_status=on_status, duration_s=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        bridge.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
