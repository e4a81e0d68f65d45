"""What a vehicle is, and whether it is ready for offboard control, asked before anyone arms.

:func:`inspect_vehicle` listens to a vehicle over MAVLink and asks it three things, commanding
nothing: AUTOPILOT_VERSION (MAV_CMD_REQUEST_MESSAGE: autopilot, version, capabilities, hence
which output modes it takes, by its flight stack's rules: offboard.link.stack), the parameters
that decide what an offboard flight may do (PARAM_REQUEST_READ), and nothing else: the streams
are measured as they arrive, at the rates the vehicle sends them by itself. :func:`readiness`
turns what was seen into the problems that would stop an offboard flight (pure, tested alone).
"""
from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any

from .link.px4 import MODE_FLAG_SAFETY_ARMED, PX4_STACK, autopilot_name, capability_names, version_string
from .link.stacks import stack_named
from .link.param_wire import decode_param_value, param_id

# Parameters that matter to an offboard flight, and why: the PX4 stack's names (its own list,
# offboard.link.px4; an ArduCopter's come from offboard.link.ardupilot).
PARAMS = PX4_STACK.params
REQUEST_MESSAGE = 512
MSG_ID_AUTOPILOT_VERSION = 148
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
# The state streams an offboard flight reads, and the slowest rate worth flying on (Hz).
ATTITUDE_STREAMS = ("ATTITUDE_QUATERNION", "ATTITUDE")
POSITION_STREAMS = ("LOCAL_POSITION_NED",)
MIN_STATE_RATE_HZ = 20.0
# Answers to what check asks, not streams.
ANSWERS = frozenset({"AUTOPILOT_VERSION", "COMMAND_ACK", "PARAM_VALUE"})


@dataclass
class VehicleReport:
    """What ``offboard check`` found (``--json`` prints :meth:`as_dict`)."""

    connection: str
    system_id: int
    component_id: int
    vehicle_type: int
    autopilot: str
    mode: str
    armed: bool
    system_status: int
    signed: bool
    flight_stack: str = "PX4"                     # whose modes and parameters (offboard.link.stack)
    version: str | None = None                    # flight software, from AUTOPILOT_VERSION
    capabilities: list[str] = field(default_factory=list)
    output_modes: dict[str, bool] = field(default_factory=dict)   # offboard output mode -> taken
    streams_hz: dict[str, float] = field(default_factory=dict)    # measured over listen_s
    listen_s: float = 0.0
    params: dict[str, float | None] = field(default_factory=dict)  # None: the vehicle did not answer
    prearm_ok: bool | None = None                 # SYS_STATUS's pre-arm bit (None: not reported)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ready(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ready"] = self.ready
        return d

    def text(self) -> str:
        lines = [f"vehicle: system {self.system_id} component {self.component_id} on {self.connection}, "
                 f"{self.autopilot} {self.version or '(version not reported)'}, mode {self.mode}, "
                 f"{'ARMED' if self.armed else 'disarmed'}{', signed' if self.signed else ''}",
                 "output modes: " + ", ".join(f"{m} {'yes' if ok else 'no'}" for m, ok in self.output_modes.items()),
                 f"streams (measured over {self.listen_s:g} s):"]
        lines += [f"  {name:<28}{hz:8.1f} Hz" for name, hz in sorted(self.streams_hz.items())]
        lines.append("parameters:")
        why = stack_named(self.flight_stack).params
        for name, value in self.params.items():
            shown = "not served" if value is None else f"{value:g}"
            lines.append(f"  {name:<18}{shown:>10}   {why.get(name, '')}")
        if self.prearm_ok is not None:
            lines.append(f"pre-arm checks: {'pass' if self.prearm_ok else 'FAIL'}")
        lines += [f"note: {n}" for n in self.notes]
        lines += [f"problem: {p}" for p in self.problems]
        lines.append("ready for offboard: " + ("yes" if self.ready else "NO"))
        return "\n".join(lines)


def readiness(report: VehicleReport) -> tuple[list[str], list[str]]:
    """(problems, notes) of a report: a problem stops an offboard flight, a note is worth knowing."""
    problems, notes = [], []
    if report.armed:
        problems.append("the vehicle is armed: offboard starts from the ground, disarmed")
    att = max((report.streams_hz.get(s, 0.0) for s in ATTITUDE_STREAMS), default=0.0)
    pos = max((report.streams_hz.get(s, 0.0) for s in POSITION_STREAMS), default=0.0)
    if att == 0.0:
        problems.append("no attitude stream (ATTITUDE_QUATERNION or ATTITUDE)")
    if pos == 0.0:
        problems.append("no LOCAL_POSITION_NED: the vehicle has no local position estimate (GPS, vision, "
                        "flow) or does not stream it on this link")
    for what, hz in (("attitude", att), ("local position", pos)):
        if 0.0 < hz < MIN_STATE_RATE_HZ:
            notes.append(f"{what} arrives at {hz:.1f} Hz by default; offboard asks for its loop rate "
                         "(SET_MESSAGE_INTERVAL) when it connects")
    if report.output_modes and not any(report.output_modes.values()):
        problems.append("the vehicle takes none of the offboard output modes (neither SET_ATTITUDE_TARGET "
                        "nor SET_ACTUATOR_CONTROL_TARGET)")
    elif report.output_modes and not report.output_modes.get("thrust-torque", True):
        notes.append("thrust + torque setpoints are not taken by this flight stack: fly --mode rates or "
                     "--mode attitude")
    if report.prearm_ok is False:
        problems.append("the vehicle reports failing pre-arm checks (SYS_STATUS): see its ground station")
    stack_problems, stack_notes = stack_named(report.flight_stack).readiness(report.params)
    return problems + stack_problems, notes + stack_notes


def custom_version(raw) -> str:
    """AUTOPILOT_VERSION.flight_custom_version (the first bytes of PX4's git hash) as
    `` (git HASH)``, text as it is, or "" when empty."""
    data = bytes(raw) if not isinstance(raw, (bytes, str)) else (raw.encode("latin-1") if isinstance(raw, str) else raw)
    if not data.strip(b"\x00"):
        return ""
    printable = data.rstrip(b"\x00")
    if printable.isascii() and printable.decode("ascii").isprintable():
        return f" ({printable.decode('ascii')})"
    return f" (git {data[::-1].hex()})"      # PX4 packs the hash's first bytes little-endian


class _Collector:
    """Counts the vehicle's messages by type and keeps AUTOPILOT_VERSION, PARAM_VALUEs, SYS_STATUS."""

    def __init__(self, transport):
        self.transport = transport
        self.bytewise = True          # PX4's encoding until the HEARTBEAT names a cast-encoding stack
        self.counts: dict[str, int] = {}
        self.counting = False
        self.version = None
        self.params: dict[str, float] = {}
        self.sys_status = None
        self.heartbeat = None
        self.lock = threading.Lock()
        self.got = threading.Event()

    def __call__(self, msg) -> None:
        if not self.transport.from_vehicle(msg):
            return
        t = msg.get_type()
        with self.lock:
            if self.counting and t not in ANSWERS:
                self.counts[t] = self.counts.get(t, 0) + 1
            if t == "AUTOPILOT_VERSION":
                self.version = msg
            elif t == "PARAM_VALUE":
                self.params[param_id(msg.param_id)] = decode_param_value(msg.param_value, msg.param_type, self.bytewise)
            elif t == "SYS_STATUS":
                self.sys_status = msg
            elif t == "HEARTBEAT":
                self.heartbeat = msg
        self.got.set()


def inspect_vehicle(connection: str, listen_s: float = 3.0, timeout_s: float = 15.0, baud: int = 57600,
                    target_system: int | None = None, signing_key: bytes | None = None,
                    vehicle_address: tuple[str, int] | None = None) -> VehicleReport:
    """Listen to the vehicle at ``connection`` for ``listen_s`` seconds (after its first HEARTBEAT,
    waited for up to ``timeout_s``), ask for AUTOPILOT_VERSION and the :data:`PARAMS`, and say
    what it is and whether it is ready. Sends our HEARTBEAT, one REQUEST_MESSAGE and parameter
    reads; no command that moves, arms or changes the vehicle. Raises
    :class:`offboard.link.NoHeartbeatError` when no vehicle answers."""
    from .link.commander import Commander
    from .link.transport import Transport
    tr = Transport(connection, baud=baud, target_system=target_system, signing_key=signing_key,
                   vehicle_address=vehicle_address)
    col = _Collector(tr)
    tr.handlers.append(col)
    commander = Commander(tr)
    tr.open()
    try:
        st = tr.wait_heartbeat(timeout_s)
        stack = st.stack
        with col.lock:
            col.counting = True
            col.bytewise = stack.params_bytewise
        t0 = time.monotonic()
        commander.command_long(REQUEST_MESSAGE, (float(MSG_ID_AUTOPILOT_VERSION),), "REQUEST_MESSAGE "
                               "AUTOPILOT_VERSION", retries=2)
        from pymavlink.dialects.v20 import common as mavlink

        def ask_params() -> None:
            for name in stack.params:
                if name not in col.params:
                    tr.send(mavlink.MAVLink_param_request_read_message(
                        tr.target_system, tr.target_component or 1, name.encode("ascii"), -1))

        ask_params()
        deadline = t0 + listen_s
        asked_again = False
        while time.monotonic() < deadline:
            time.sleep(0.05)
            if not asked_again and time.monotonic() > t0 + listen_s / 2:
                ask_params()          # a lost request (a lossy link) gets one more try
                asked_again = True
        elapsed = time.monotonic() - t0
        with col.lock:
            col.counting = False
            counts = dict(col.counts)
            version, params, sys_status, hb = col.version, dict(col.params), col.sys_status, col.heartbeat
    finally:
        tr.close()
    caps = int(version.capabilities) if version is not None else 0
    report = VehicleReport(
        connection=connection, system_id=st.system_id, component_id=st.component_id,
        vehicle_type=int(hb.type), autopilot=autopilot_name(int(hb.autopilot)),
        mode=stack.decode_mode(int(hb.custom_mode)).name,
        armed=bool(hb.base_mode & MODE_FLAG_SAFETY_ARMED), system_status=int(hb.system_status),
        signed=st.signed, flight_stack=stack.name,
        version=(version_string(int(version.flight_sw_version)) + custom_version(version.flight_custom_version)
                 if version is not None else None),
        capabilities=capability_names(caps),
        output_modes=stack.output_modes(caps) if version is not None else {},
        streams_hz={k: round(v / elapsed, 1) for k, v in sorted(counts.items())}, listen_s=round(elapsed, 2),
        params={name: params.get(name) for name in stack.params},
        prearm_ok=(bool(sys_status.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK)
                   if sys_status is not None and sys_status.onboard_control_sensors_present
                   & MAV_SYS_STATUS_PREARM_CHECK else None))
    if version is None:
        report.notes.append("no AUTOPILOT_VERSION answer: version and output modes unknown")
    report.problems, notes = readiness(report)
    report.notes += notes
    return report
