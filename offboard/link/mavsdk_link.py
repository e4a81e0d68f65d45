"""The MAVSDK link (``--link mavsdk``): MAVSDK's telemetry, action and offboard plugins.

It uses PyPI's ``mavsdk`` 4.x (a binding over MAVSDK's C++ core, no server process) on a
``raw://`` connection: this module owns the socket (the same :class:`Transport` as the pymavlink
link, so any pymavlink connection string works and every frame reaches the tlog), feeds the
received bytes to MAVSDK and sends the bytes MAVSDK wants to send.

MAVSDK's offboard plugin re-sends the last setpoint from its own thread at 20 Hz. That hides a
dead controller from the flight stack (the vehicle keeps flying the last command instead of
entering its offboard-loss failsafe), so this link lets a setpoint frame reach the wire only as
the answer to one of our own ``set_*`` calls, which the flight code makes only from a fresh state;
MAVSDK's re-sends are dropped and counted (``backend_resends_suppressed``). Its
``set_actuator_control`` sends nothing at once (only that timer), so for thrust-torque this link
sends the SET_ACTUATOR_CONTROL_TARGET frame itself and MAVSDK's copies are dropped the same way. When the state goes
stale the flight code stops setpoints and holds (``offboard.stop()``, MAVSDK's way out of
offboard, which also ends its stream) or lands.
"""
from __future__ import annotations

import math
import threading
import time

from ..frames import quat_to_euler
from ..state import AttitudeSetpoint, RatesSetpoint, Setpoint, ThrustTorqueSetpoint
from .commander import BACKOFF_S
from .core import LinkCore
from .encode import SETPOINT_MSG_IDS, NotFiniteSetpoint, encode_setpoint
from .fastpath import frame_ids
from .interface import CommandResult, LinkError, NoHeartbeatError, VehicleStatus
from .px4 import (ACK_TEMPORARILY_REJECTED, CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, CMD_NAV_LAND,
                  HOLD, LAND, MAV_COMP_ID_ONBOARD_COMPUTER, OFFBOARD, Px4Mode)

# MAVSDK result names -> the MAV_RESULT they stand for (None: no answer). MAVSDK folds a
# temporary rejection into "denied"/"busy", so both count as temporary and are retried.
_TEMPORARY = {"BUSY", "COMMAND_DENIED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN"}
_NO_ANSWER = {"TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"}


def _result_code(err: Exception | None) -> int | None:
    if err is None:
        return 0
    name = getattr(getattr(err, "result", None), "name", str(err))
    if name in _NO_ANSWER:
        return None
    if name in _TEMPORARY:
        return ACK_TEMPORARILY_REJECTED
    return 2


_LOGS_QUIETED = threading.Lock()
_logs_quieted = False


def _quiet_mavsdk_logs() -> None:
    """MAVSDK's debug and info lines drown our own progress lines: keep warnings and errors.

    Once per process: the binding keeps a single callback, and replacing it while the C core
    may be calling the old one crashes the process."""
    global _logs_quieted
    import sys

    from mavsdk import LogLevel, log_subscribe

    with _LOGS_QUIETED:
        if _logs_quieted:
            return
        _logs_quieted = True

    # "Sending message failed": on a raw:// connection MAVSDK logs it when a frame of its own
    # leaves before its raw-bytes subscription is live inside its threads (seen under load even
    # with the subscription made first). Nothing is lost: every frame it hands us is written and
    # counted by our transport, which reports its own send errors.
    def on_log(level, message, _file, _line) -> bool:
        if level >= LogLevel.WARN and "raw connection" not in message and "Sending message failed" not in message:
            print(f"mavsdk: {level.name.lower()}: {message}", file=sys.stderr)
        return True

    log_subscribe(on_log)


class MavsdkLink(LinkCore):
    name = "mavsdk"

    def __init__(self, url: str, on_frame=None, source_system: int = 1, **transport_kwargs):
        try:
            import mavsdk  # noqa: F401
        except ImportError as e:  # pragma: no cover - mavsdk is a dependency
            raise LinkError(f"--link mavsdk needs the 'mavsdk' package (pip install mavsdk): {e}") from None
        super().__init__(url, on_frame=on_frame, source_system=source_system, **transport_kwargs)
        # MAVSDK sends its own HEARTBEAT (as a companion computer, component 191).
        self.transport.heartbeat.enabled = False
        self.source_system = source_system
        self.transport.handlers.append(self._on_message)
        self._mavsdk = None
        self._system = None
        self._tokens = 0
        self._gate = threading.Lock()
        self._rates = (0.0, 0.0, 0.0)
        self._lpn_time_s = 0.0
        self._att_time_s = 0.0
        self._closed = False

    # --- lifecycle -------------------------------------------------------------------------

    def connect(self, timeout_s: float) -> VehicleStatus:
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        _quiet_mavsdk_logs()
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        cfg.system_id = self.source_system
        cfg.component_id = MAV_COMP_ID_ONBOARD_COMPUTER
        self.transport.open()
        self._mavsdk = Mavsdk(cfg)
        # Subscribe before the connection exists: MAVSDK sends its first HEARTBEAT as soon as
        # the raw connection is added, and with no subscriber yet it logs "Sending message failed".
        self._mavsdk.subscribe_raw_bytes_to_be_sent(self._outgoing)
        result = self._mavsdk.add_any_connection("raw://")
        if result != ConnectionResult.SUCCESS:
            raise LinkError(f"MAVSDK refused its raw:// connection: {result!r}")
        st = self.transport.wait_heartbeat(timeout_s)
        self._system = self._mavsdk.first_autopilot(timeout_s)
        if self._system is None:
            raise NoHeartbeatError(f"MAVSDK found no autopilot on {self.transport.url} within {timeout_s:g} s "
                                   "(it needs a HEARTBEAT from component 1 with a non-zero system id)")
        self.telemetry = Telemetry(self._system)
        self.action = Action(self._system)
        self.offboard = Offboard(self._system)
        self.telemetry.subscribe_attitude_angular_velocity_body(self._on_rates)
        self.telemetry.subscribe_attitude_quaternion(self._on_quat)
        self.telemetry.subscribe_position_velocity_ned(self._on_position)
        return st

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._gate:
            self._tokens = 0
        # The receive thread first: it must not hand bytes to a MAVSDK being destroyed.
        self.transport.close()
        if self._mavsdk is not None:
            # Drop plugin and system handles before the instance, as the binding requires.
            for name in ("offboard", "action", "telemetry"):
                plugin = getattr(self, name, None)
                if plugin is not None:
                    plugin.destroy()
            if self._system is not None:
                self._system.destroy()
            self._mavsdk.destroy()

    # --- bytes in and out ------------------------------------------------------------------

    def _on_message(self, msg) -> None:
        if self._mavsdk is None or self._closed:
            return
        if msg.get_type() == "LOCAL_POSITION_NED" and self.transport.from_vehicle(msg):
            # MAVSDK's position telemetry carries no timestamp: remember the vehicle's own.
            self._lpn_time_s = msg.time_boot_ms / 1000.0
        self._mavsdk.pass_received_raw_bytes(bytes(msg.get_msgbuf()))

    def _outgoing(self, data: bytes) -> None:
        """Bytes MAVSDK wants on the wire: setpoints only against a token from send_setpoint."""
        if self._closed:
            return
        ids = frame_ids(data)
        if any(i in SETPOINT_MSG_IDS for i in ids):
            with self._gate:
                if self._tokens <= 0:
                    self.transport.counters.backend_resends_suppressed += 1
                    return
                self._tokens -= 1
        name = "MAVSDK" if not ids else f"MAVSDK.{ids[0]}"
        self.transport.write_raw(data, name)

    # --- telemetry ---------------------------------------------------------------------------

    def _on_rates(self, w, _ud=None) -> None:
        self._rates = (w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)

    def _on_quat(self, q, _ud=None) -> None:
        self._att_time_s = q.timestamp_us / 1e6
        self.assembler.attitude((q.w, q.x, q.y, q.z), self._rates, self._att_time_s)

    def _on_position(self, pv, _ud=None) -> None:
        p, v = pv.position, pv.velocity
        self.assembler.position((p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s),
                                self._lpn_time_s or self._att_time_s)

    # --- setpoints ---------------------------------------------------------------------------

    def send_setpoint(self, sp: Setpoint, time_boot_ms: int) -> None:
        from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, Attitude, AttitudeRate

        tr = self.transport
        msg = encode_setpoint(sp, tr.target_system or 1, tr.target_component or 1, time_boot_ms)
        # The wire's values (checked, clipped and normalised by encode.wire_setpoint, their one
        # owner) are what MAVSDK gets too.
        if isinstance(sp, RatesSetpoint):
            call, arg = self.offboard.set_attitude_rate, AttitudeRate(
                math.degrees(msg.body_roll_rate), math.degrees(msg.body_pitch_rate),
                math.degrees(msg.body_yaw_rate), msg.thrust)
        elif isinstance(sp, AttitudeSetpoint):
            phi, theta, psi = quat_to_euler(msg.q)
            call, arg = self.offboard.set_attitude, Attitude(
                math.degrees(phi), math.degrees(theta), math.degrees(psi), msg.thrust)
        elif isinstance(sp, ThrustTorqueSetpoint):
            # MAVSDK's set_actuator_control only stores the value for its 20 Hz timer (which each
            # call re-arms) and sends nothing at once: tell MAVSDK (offboard.start() needs a
            # setpoint) and put our own SET_ACTUATOR_CONTROL_TARGET on the wire.
            group0 = ActuatorControlGroup(list(msg.controls))
            self.offboard.set_actuator_control(ActuatorControl([group0]))
            tr.send(msg)
            tr.counters.setpoints_sent += 1
            return
        else:
            raise NotFiniteSetpoint(f"not a setpoint: {sp!r}")
        with self._gate:
            self._tokens = 1        # one frame may leave for this call; never a backlog
        from mavsdk import MavsdkError
        try:
            call(arg)
        except MavsdkError as e:  # OffboardError: MAVSDK lost the system
            raise LinkError(f"MAVSDK refused the setpoint: {getattr(e, 'result', e)}") from None
        tr.counters.setpoints_sent += 1

    def stop_setpoints(self) -> None:
        with self._gate:
            self._tokens = 0

    # --- commands ----------------------------------------------------------------------------

    def _call(self, command: int, what: str, fn, retries: int = 1) -> CommandResult:
        """``fn()`` (a MAVSDK plugin call that waits for its own ACK), tried again on silence or a
        temporary rejection, up to ``retries`` attempts (as :meth:`Commander.command_long`)."""
        from mavsdk import MavsdkError

        res = CommandResult(command, None, 0, what)
        for attempt in range(1, max(1, retries) + 1):
            self.transport.counters.commands_sent += 1
            try:
                fn()
                err = None
            except MavsdkError as e:  # MAVSDK raises one error class per plugin
                err = e
            res = CommandResult(command, _result_code(err), attempt, what)
            if res.result is not None and res.result != ACK_TEMPORARILY_REJECTED:
                break
            if res.result == ACK_TEMPORARILY_REJECTED and attempt < retries:
                time.sleep(BACKOFF_S)
        if err is not None and res.result is not None and not res.ok:
            return CommandResult(command, res.result, res.attempts, f"{what} (MAVSDK: {getattr(err, 'result', err)})")
        return res

    def set_mode(self, mode: Px4Mode, retries: int = 3) -> CommandResult:
        if mode == OFFBOARD:
            return self._call(CMD_DO_SET_MODE, "offboard.start()", self.offboard.start, retries)
        if mode == HOLD:
            return self.hold(retries)
        if mode == LAND:
            return self.land(retries)
        return super().set_mode(mode, retries)

    def arm(self, arm: bool, force: bool = False, retries: int = 3) -> CommandResult:
        if force:
            return super().arm(arm, force, retries)
        if arm:
            return self._call(CMD_COMPONENT_ARM_DISARM, "action.arm()", self.action.arm, retries)
        return self._call(CMD_COMPONENT_ARM_DISARM, "action.disarm()", self.action.disarm, retries)

    def land(self, retries: int = 2) -> CommandResult:
        self.stop_setpoints()
        return self._call(CMD_NAV_LAND, "action.land()", self.action.land, retries)

    def hold(self, retries: int = 2) -> CommandResult:
        """offboard.stop(): MAVSDK switches to Hold and ends its own setpoint stream."""
        from mavsdk import MavsdkError

        self.stop_setpoints()
        try:
            active = self.offboard.is_active()
        except MavsdkError:
            active = False
        if active:
            return self._call(CMD_DO_SET_MODE, "offboard.stop() (hold)", self.offboard.stop, retries)
        return self._call(CMD_DO_SET_MODE, "action.hold()", self.action.hold, retries)
