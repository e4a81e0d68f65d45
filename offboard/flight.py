"""The flight sequence: from the first HEARTBEAT to disarmed on the ground, with its failsafes.

Sequence (each step checks the COMMAND_ACK *and* what the next HEARTBEAT says):

1. connect, wait for the vehicle's HEARTBEAT, request the state streams (ACK checked);
2. ``prestream``: stream idle setpoints (zero thrust, level) for ``pre_stream_s`` — PX4 refuses
   OFFBOARD, and arming in it, unless setpoints already flow;
3. ``arm`` (retried while the vehicle says "temporarily rejected", up to ``arm_timeout_s``);
4. ``offboard``: DO_SET_MODE OFFBOARD, confirmed by the HEARTBEAT's custom_mode;
5. ``takeoff``: a smooth climb to the first reference, then ``settle_s`` there;
6. ``track``: the trajectory, its time on the vehicle's clock (time_boot_ms), so lockstep and
   ``--speed N`` simulation fly the same path;
7. ``land``: a smooth descent, the last metre handed to the vehicle's AUTO.LAND when it has a
   land detector (else into the ground under our control); ``touchdown`` when its land detector
   says so (idle thrust, no attitude commands); ``disarm``, asked, never forced unless
   ``force_disarm`` (``--force-disarm``).

The vehicle's flight stack (:mod:`offboard.link.stack`, from its HEARTBEAT) names the modes
and the order. ArduCopter (:mod:`offboard.link.ardupilot`): its parameters read first (GUID_OPTIONS
checked, the hover thrust taken from MOT_THST_HOVER); then 4 before 3, GUIDED_NOGPS on the ground,
then arming in it; its LAND mode lands and disarms it. PX4 (:mod:`offboard.link.px4`): its
MPC_THR_HOVER read first (the hover thrust newtons map through).

Before the prestream the vehicle's AUTOPILOT_VERSION decides whether it takes the output mode
(refused before arming if not), and its event metadata is fetched so its EVENTs reach the console
in words; during the prestream the state rate that arrives is measured.

Commands run on a worker thread so that the setpoint stream never pauses for an ACK.
Setpoints are computed and sent only from a fresh state (see offboard.link.assembler): when the
state stops, the stream stops, and the vehicle's own offboard-loss failsafe takes over. A step
does only the reference and the controller between the state and its setpoint; the HEARTBEAT
and envelope tests, the log and the phase logic (which decides the next setpoint) follow it.

Failsafes: envelope breach (tilt, speed, altitude band, geofence box), stale state, NaN in the
computation, lost vehicle heartbeat, the vehicle leaving OFFBOARD: stop commanding, ask the
vehicle to hold or land (``[flight] failsafe``), record why, return a non-zero
:class:`ExitReason`. A first Ctrl-C / SIGTERM lands under our control and disarms; a second one
ends at once (:class:`Interrupt`).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from . import trajectory as traj_mod
from .controller import Controller, ControllerError, StepInfo
from .envelope import FlightConfig, Home, check_envelope, tilt_from_quat, trajectory_outside
from .link import CommandResult, Link, LinkError, NoHeartbeatError, VehicleStatus
from .link.arrival import TimerSlack
from .link.assembler import StateSample
from .link.encode import NotFiniteSetpoint, idle_setpoint
from .link.px4 import CAP_FTP, PX4_STACK, ack_name, version_string
from .link.stack import FlightStack, Preflight
from .loop import GarbageOffPath, LoopStats, Pacer
from .state import AttitudeSetpoint, Setpoint
from .trajectory import Brake, Reference, Then, Trajectory, hold_reference

# Ground contact during the landing, for this long on the vehicle's clock (s): the vehicle's land
# detector says landed (EXTENDED_SYS_STATE), or (a vehicle that reports no landed state) the
# estimate is below this height above the start point (m) and slower than TOUCHDOWN_SPEED_M_S,
# or the descent stalled: the reference is more
# than STALL_BELOW_M below the estimate and the vehicle moves slower than STALL_SPEED_M_S
# vertically (the ground holds it up; an estimate may read tenths of a metre high on the ground).
TOUCHDOWN_HEIGHT_M = 0.08
TOUCHDOWN_SPEED_M_S = 0.3
TOUCHDOWN_HOLD_S = 0.3
STALL_BELOW_M = 0.15
STALL_SPEED_M_S = 0.1
# On the ground: idle (zero thrust, no rates, the attitude as it is) until the vehicle's land
# detector agrees (EXTENDED_SYS_STATE landed_state ON_GROUND; a vehicle that does not report it:
# IDLE_AFTER_TOUCHDOWN_S), then disarm, asked again every DISARM_RETRY_S while it says no, for
# up to DISARM_TIMEOUT_S of wall time. Only --force-disarm overrides its refusal.
# A vehicle with a land detector (it reports EXTENDED_SYS_STATE landed_state) lands by its own
# rules: offboard descends to this height above the start point (m, by the estimate), then hands
# the last metres to the vehicle's AUTO.LAND; the vehicle's land detector decides the touchdown.
# Meanwhile the hold setpoints at the handover point still stream: a flight stack in AUTO.LAND
# ignores them, a lockstep simulator needs them as its clock, and should the vehicle leave
# AUTO.LAND the flight stops (MODE_LOST) rather than fly them. PX4's estimate can read tenths of a metre off near the ground (SIH truth),
# and a controller that flies into the ground on it tips the vehicle. The handover is given
# LAND_BY_VEHICLE_TIMEOUT_S (wall) to end on the ground; a refused handover lands under our control.
LAND_HANDOVER_M = 1.0
LAND_BY_VEHICLE_TIMEOUT_S = 40.0
DISARM_RETRY_S = 1.0
DISARM_TIMEOUT_S = 12.0
LAND_DETECT_TIMEOUT_S = 6.0
CAPABILITY_TIMEOUT_S = 3.0     # s to wait for AUTOPILOT_VERSION
PARAM_TIMEOUT_S = 5.0          # s to wait for the parameters the flight depends on (ArduCopter's)
# The loop runs on each state as it arrives when the vehicle streams slower than this share of
# the asked rate (measured during prestream).
STATE_RATE_SHORT = 0.9
# The landing reference ends this far below the start point (m) so the descent does not stall
# just above the ground.
LAND_BELOW_GROUND_M = 0.05
IDLE_AFTER_TOUCHDOWN_S = 0.5
BRAKE_DECEL_M_S2 = 1.5        # horizontal deceleration of the stop before an interrupt landing
CONFIRM_TIMEOUT_S = 3.0        # wall time for a HEARTBEAT to confirm an accepted command
LANDED_STATE_ON_GROUND = 1
# DO_SET_MODE OFFBOARD attempts: on a link losing 20 % each way one attempt gets through with its
# ACK 64 % of the time; five leave a 0.03 % chance the command never arrived.
OFFBOARD_RETRIES = 5
# Flight.figures: the loop rate over at least this window (s).
FIGURE_WINDOW_S = 1.0
OFFBOARD_RESENDS = 2           # times OFFBOARD is asked again when no HEARTBEAT confirms it


class ExitReason(enum.Enum):
    """Why a flight ended, with the process exit status (0 only for a complete flight)."""

    COMPLETE = (0, "flight complete: landed and disarmed")
    NO_HEARTBEAT = (3, "no vehicle heartbeat at connect")
    REFUSED = (4, "the vehicle refused a command")
    STALE_STATE = (5, "state stopped arriving or got too old")
    VEHICLE_LOST = (6, "vehicle heartbeat lost")
    ENVELOPE = (7, "flight envelope breached")
    NOT_FINITE = (8, "NaN or infinity in the computation")
    MODE_LOST = (9, "the vehicle left OFFBOARD or disarmed on its own")
    INTERRUPTED = (130, "interrupted (Ctrl-C / SIGTERM)")

    def __init__(self, code: int, text: str):
        self.code = code
        self.text = text


class Phase(enum.Enum):
    PRESTREAM = "prestream"
    ARM = "arm"
    OFFBOARD = "offboard"
    TAKEOFF = "takeoff"
    TRACK = "track"
    LAND = "land"
    TOUCHDOWN = "touchdown"
    DISARM = "disarm"
    DONE = "done"


AIRBORNE = (Phase.TAKEOFF, Phase.TRACK, Phase.LAND)
GROUND_PHASES = (Phase.PRESTREAM, Phase.ARM, Phase.OFFBOARD, Phase.TOUCHDOWN, Phase.DISARM)
COMMANDING = (Phase.TAKEOFF, Phase.TRACK, Phase.LAND, Phase.TOUCHDOWN, Phase.DISARM)


def mode_is_ours(stack: FlightStack, ph: Phase, handover: str | None, st: VehicleStatus) -> bool:
    """Whether the vehicle's mode and arming in ``st`` are what phase ``ph`` expects (else the
    vehicle or its pilot took over). ``handover`` is the landing handover's state (None,
    "pending", "done", "refused")."""
    if ph in (Phase.TOUCHDOWN, Phase.DISARM):
        return True      # the vehicle may disarm by itself once it detects the landing
    offboard, land = stack.offboard_mode, stack.land_mode
    if ph is Phase.LAND and handover in ("pending", "done"):
        if st.mode == land or not st.armed:
            # Its land mode has it, or landed it and it disarmed itself. PX4 then goes back at once
            # to the last mode a user asked for that allows arming (UserModeIntention::onDisarm):
            # the HEARTBEAT after "Disarmed by landing" shows OFFBOARD, disarmed.
            return True
        if handover == "pending" and st.mode == offboard:
            return True  # our handover to its land mode, asked and not yet shown
    return st.mode == offboard and st.armed


class Interrupt(Exception):
    """A second Ctrl-C: end at once."""


@dataclass
class FlightResult:
    """What happened: why it ended, the figures the demo prints, what the link counted."""

    reason: ExitReason
    detail: str = ""
    failsafe_action: str = ""
    phases: list[tuple[str, float]] = field(default_factory=list)   # (phase, vehicle time s)
    track_rms_m: float = math.nan
    track_max_m: float = math.nan
    max_tilt_deg: float = 0.0
    timing: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    streams: list[str] = field(default_factory=list)
    in_envelope: bool = True
    attempts: list[dict] = field(default_factory=list)   # earlier flights of a --reconnect run
    vehicle: dict = field(default_factory=dict)          # what it says about itself (AUTOPILOT_VERSION)
    state_rate: dict = field(default_factory=dict)       # asked_hz, received_hz, loop ("timer" | "state")
    touchdown: dict = field(default_factory=dict)        # how ground contact and disarm went
    log_dir: str = ""                                    # where the flight's logs went

    @property
    def exit_code(self) -> int:
        return self.reason.code

    def as_dict(self) -> dict[str, Any]:
        def num(x):
            return None if isinstance(x, float) and not math.isfinite(x) else x
        return {"reason": self.reason.name, "exit_code": self.exit_code, "why": self.reason.text,
                "detail": self.detail, "failsafe_action": self.failsafe_action,
                "phases": [{"phase": p, "vehicle_time_s": t} for p, t in self.phases],
                "track_rms_position_error_m": num(self.track_rms_m),
                "track_max_position_error_m": num(self.track_max_m),
                "max_tilt_deg": self.max_tilt_deg, "in_envelope": self.in_envelope,
                "timing": self.timing, "counters": self.counters, "streams": self.streams,
                "attempts": self.attempts, "vehicle": self.vehicle, "state_rate": self.state_rate,
                "touchdown": self.touchdown}


class _Stop(Exception):
    """Internal: leave the loop with a reason."""

    def __init__(self, reason: ExitReason, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


def idle_info(controller: Controller, sp: Setpoint) -> StepInfo:
    """A StepInfo for a step where the law did not run (idle setpoint), for the CSV."""
    wire = sp.wire_values()
    cmd = np.zeros(len(controller.command_names))
    cmd[0] = controller.thrust_n(sp.thrust)
    return StepInfo(error=np.zeros(len(controller.error_names)), command=cmd, command_unlimited=cmd.copy(),
                    setpoint=wire, thrust_ff_n=0.0, phi_ref_rad=0.0, theta_ref_rad=0.0,
                    thrust_saturated=False, attitude_saturated=False, error_clamped=False,
                    integrating=False, integral=tuple(controller.integral.tolist()),
                    error_names=controller.error_names, command_names=controller.command_names)


def cancel_angle_boost(sp: Setpoint, attitude_quat) -> Setpoint:
    """``sp`` with its collective multiplied by cos(tilt) of ``attitude_quat`` (w, x, y, z; the
    vertical component of the body z axis, 1 - 2 (x^2 + y^2)): ArduPilot's angle boost divides
    the thrust by the cosine of the current tilt before the motors, so the collective the
    vehicle makes is the one the law asked for."""
    _, x, y, _ = attitude_quat
    cos_tilt = min(1.0, max(0.1, 1.0 - 2.0 * (float(x) * float(x) + float(y) * float(y))))
    return dataclasses.replace(sp, thrust=sp.thrust * cos_tilt)


class Flight:
    """One flight over ``link`` with ``controller``; :meth:`run` returns a :class:`FlightResult`.

    ``log`` is an :class:`offboard.logs.FlightLog` (or None); ``echo`` prints progress lines.
    ``connected``: the link is already connected (a flight again after a reconnect,
    :mod:`offboard.reconnect`): skip the connect, wait for a state newer than the last one.
    ``t0_s``: the ``time.monotonic()`` the events' times count from (default: now), so the
    flights of one session share one time base in events.csv. ``fix_params``: set the vehicle's
    parameters the flight needs where they do not fit (``--set-guid-options``: ArduCopter's
    GUID_OPTIONS bit 3) instead of refusing.

    The vehicle's flight stack (:mod:`offboard.link.stack`, from its HEARTBEAT) decides the mode
    flown in, the handshake's order, the landing and the parameters read before arming.

    The flight is one loop over fresh states (:meth:`_loop`): each step computes and sends its
    setpoint, then checks and logs, then runs the step of its phase (``_prestream`` ... ``_disarm``,
    in flight order below), which returns the phase to go to or None to stay.
    """

    def __init__(self, link: Link, controller: Controller, fc: FlightConfig, trajectory: str,
                 rate_hz: float, sync_state: bool = False, log=None,
                 trajectory_options: dict | None = None, echo: Callable[[str], None] | None = None,
                 connected: bool = False, force_disarm: bool = False, t0_s: float | None = None,
                 fix_params: bool = False):
        self.link, self.controller, self.fc = link, controller, fc
        self.mode: str = controller.mode
        self.trajectory_spec = trajectory
        self.trajectory_options = dict(trajectory_options or {})
        self.rate_hz = float(rate_hz)
        self.sync_state = sync_state
        self.log = log
        self.echo = echo or (lambda s: print(s, file=sys.stderr, flush=True))
        self.connected = connected
        self.force_disarm = force_disarm
        self.fix_params = bool(fix_params)
        self.result = FlightResult(ExitReason.COMPLETE)
        # The vehicle's flight stack (from its HEARTBEAT at connect): its modes, handshake, landing.
        self.stack: FlightStack = PX4_STACK
        self._cancel_angle_boost = False          # multiply the wire thrust by cos(tilt) (ArduPilot)
        self.stats = LoopStats(period_s=1.0 / self.rate_hz)
        self._t_wall0: float = time.monotonic() if t0_s is None else float(t0_s)
        # Signals, and the worker thread commands run on.
        self._stop_requests = 0
        self._interrupted = False                 # a first stop request is being acted on
        self._finished = threading.Event()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="commands")
        self._future: concurrent.futures.Future | None = None
        # Where it flies from and what (set from the first state).
        self._home: Home | None = None
        self._yaw0_rad = 0.0
        self._takeoff_path: Trajectory | None = None
        self._track_path: Trajectory | None = None
        self._land_path: Trajectory | None = None
        # The phase: since when (vehicle clock s, wall s), and the path it flies (airborne phases).
        self._phase: Phase | None = None
        self._phase_t0 = 0.0
        self._phase_wall0 = 0.0
        self._path: Trajectory | None = None
        self._steps: dict[Phase, Callable[[StateSample, VehicleStatus], Phase | None]] = {
            Phase.PRESTREAM: self._prestream, Phase.ARM: self._arm, Phase.OFFBOARD: self._offboard,
            Phase.TAKEOFF: self._takeoff, Phase.TRACK: self._track, Phase.LAND: self._land,
            Phase.TOUCHDOWN: self._touchdown, Phase.DISARM: self._disarm}
        # Pacing: the loop's timer (None: on each state as it arrives) and the ground phases' one.
        self._pacer: Pacer | None = None
        self._ground_pacer: Pacer | None = None
        # prestream: position updates received (first, last count) and their vehicle times (s)
        self._rate_probe = [0, 0, 0.0, 0.0]
        # What the phases keep between steps.
        self._confirm_deadline = math.inf         # wall s by which the HEARTBEAT must confirm a command
        self._mode_resends = 0
        self._ref: Reference | None = None        # the last reference flown
        self._touch_t: float | None = None        # vehicle s the ground contact began
        self._hand_over_landing = False           # the vehicle has a land detector: AUTO.LAND lands it
        self._handover: str | None = None         # None, "pending", "done", "refused"
        self._handover_wall = 0.0
        self._disarm_refusals = 0
        self._disarm_next = 0.0                   # wall s of the next disarm request
        # Tracking error in TRACK (m).
        self._track_sq_err_m2 = 0.0
        self._track_n = 0
        self._track_max_m = 0.0
        self._last_tv = 0.0                       # vehicle s of the last state stepped
        self._failsafe_thread: threading.Thread | None = None   # a stepped flight's failsafe (begin/step)
        self._figure_mark = (time.monotonic(), 0, math.nan)     # (when, steps then, loop_hz) for figures()

    def envelope_refusal(self, fc: FlightConfig) -> str | None:
        """Why the planned trajectory, or the vehicle as it is now, would be outside envelope
        ``fc`` (None: inside, or nothing planned yet): a [flight] envelope set in flight must
        hold the path flown and must not stop the flight the moment it is set."""
        if self._home is None or self._track_path is None:
            return None
        why = trajectory_outside(fc, self._home, self._track_path)
        s = self.link.latest()
        if why is None and s is not None and self._phase in AIRBORNE:
            st = s.state
            why = check_envelope(fc, self._home, st.position_ned_m, st.velocity_ned_m_s, st.attitude_quat,
                                 check_min_altitude=self._phase is Phase.TRACK)
            why = f"the vehicle now: {why}" if why else None
        return why

    def figures(self) -> dict[str, float]:
        """The running flight's figures, safe to call from another thread (the parameter
        server's): ``loop_hz`` (airborne steps a second since the last call, at least
        FIGURE_WINDOW_S ago), ``latency_ms_p99`` (state to setpoint, the last
        offboard.loop.RECENT_SAMPLES airborne steps),
        ``track_rms_m`` (position error in TRACK so far). NaN where there is none yet."""
        now, steps = time.monotonic(), self.stats.steps
        t0, n0, hz = self._figure_mark
        if now - t0 >= FIGURE_WINDOW_S:
            hz = (steps - n0) / (now - t0)
            self._figure_mark = (now, steps, hz)
        recent = self.stats.recent_latency_s()              # a copy: the loop writes the original
        p99 = float(np.percentile(np.frombuffer(recent, dtype=float), 99)) * 1e3 if len(recent) else math.nan
        n = self._track_n
        rms = math.sqrt(self._track_sq_err_m2 / n) if n else math.nan
        return {"loop_hz": hz, "latency_ms_p99": p99, "track_rms_m": rms}

    @property
    def finished(self) -> bool:
        """:meth:`run` has returned (or is returning): a stop request has nothing to stop."""
        return self._finished.is_set()

    # --- signals -----------------------------------------------------------------------------

    def request_stop(self) -> None:
        """First call: land and disarm. Second: raise :class:`Interrupt` (end at once)."""
        self._stop_requests += 1
        if self._stop_requests >= 2 or self._phase is None:
            # Second time, or before the loop runs (nothing commanded yet): end at once.
            raise Interrupt("second interrupt" if self._stop_requests >= 2 else "interrupted")

    # --- logging helpers -----------------------------------------------------------------------

    def _t(self) -> float:
        return time.monotonic() - self._t_wall0

    def _event(self, kind: str, message: str) -> None:
        if self.log is not None:
            self.log.record_event(self._t(), kind, message)

    def _say(self, kind: str, message: str) -> None:
        self.echo(f"offboard: {message}")
        self._event(kind, message)

    # --- the whole flight --------------------------------------------------------------------------

    def run(self) -> FlightResult:
        r = self.result
        try:
            first = self._connect()
            self._plan(first)
            self._loop(first)
        except _Stop as s:
            r.reason, r.detail = s.reason, s.detail
        except Interrupt as e:
            self.link.stop_setpoints()
            r.reason = ExitReason.INTERRUPTED
            r.detail = (f"{e}: stopped commanding at once; the vehicle's offboard-loss failsafe takes over"
                        if self._phase is not None else "interrupted before the flight started")
        finally:
            self._conclude()
        self._say_exit()
        return r

    def _conclude(self) -> None:
        """The end of a flight, however it ended: the worker stopped, the figures taken."""
        r = self.result
        if self._finished.is_set():
            return
        self._finished.set()
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self._track_n:
            r.track_rms_m = math.sqrt(self._track_sq_err_m2 / self._track_n)
            r.track_max_m = self._track_max_m
        r.timing = self.stats.summary()
        r.counters = self.link.counters.as_dict()

    def _say_exit(self) -> None:
        r = self.result
        self._say("exit", f"{r.reason.name} (exit {r.exit_code}): {r.reason.text}"
                  + (f"; {r.detail}" if r.detail else ""))

    # --- stepped from outside: one thread steps many flights (offboard.swarm) -------------------
    #
    # begin() connects and plans (blocking: run it on a thread of its own), then step(s) takes
    # each fresh state, check_stale() the time between them; a failsafe's commands run on a
    # thread of their own (stepped_over() says when they are done), so one vehicle's failsafe
    # never stalls the others' steps. end() concludes and returns the result.

    def begin(self) -> StateSample | None:
        """Connect, plan and enter the prestream; the first state, or None when the flight
        already ended (no HEARTBEAT, refused before arming...; see :attr:`result`)."""
        try:
            first = self._connect()
            self._plan(first)
            self._start_loop(first)
            return first
        except _Stop as s:
            self.result.reason, self.result.detail = s.reason, s.detail
            return None

    def step(self, s: StateSample) -> bool:
        """One fresh state's step (see :meth:`_step`); True once the flight is over (landed and
        disarmed, or its failsafe started)."""
        if self._failsafe_thread is not None:
            return True
        try:
            return self._step(s)
        except (_Stop, Interrupt) as stop:
            self._stop_stepping(stop)
            return True

    def check_stale(self) -> bool:
        """Between states: the failsafe when the newest state is older than state_max_age_s;
        True once the flight is over."""
        if self._failsafe_thread is not None:
            return True
        s = self.link.latest()
        if s is not None and s.state.age_s <= self.fc.state_max_age_s:
            return False
        try:
            self._stale()
        except _Stop as stop:
            self._stop_stepping(stop)
        return True

    def fail_safe(self, reason: ExitReason, detail: str) -> None:
        """A failsafe decided outside this stepped flight (offboard.swarm's separation rule
        between vehicles), acted on as the flight's own would be."""
        if self._failsafe_thread is None and self._phase is not Phase.DONE:
            if reason is ExitReason.ENVELOPE:
                self.result.in_envelope = False
            self._stop_stepping(_Stop(reason, detail))

    def stop_now(self) -> None:
        """A stepped flight's second stop request: stop commanding at once."""
        if self._failsafe_thread is None:
            self._stop_stepping(Interrupt("second interrupt"))

    def _stop_stepping(self, stop: Exception) -> None:
        if isinstance(stop, Interrupt):
            stop = _Stop(ExitReason.INTERRUPTED, f"{stop}: stopped commanding at once; the vehicle's "
                         "offboard-loss failsafe takes over")
            work = None          # a second stop request: nothing more is commanded
        else:
            work = stop
        self.result.reason, self.result.detail = stop.reason, stop.detail
        self.link.stop_setpoints()
        self._failsafe_thread = threading.Thread(target=self._failsafe if work else None, args=(work,) if work else (),
                                                 daemon=True, name="failsafe")
        self._failsafe_thread.start()

    @property
    def waiting_on_ground(self) -> bool:
        """In a phase that waits on wall-clock things (ACKs, HEARTBEATs): a stepped flight is
        stepped at most at the loop rate there, so a lockstep vehicle's clock does not race
        ahead while they come (what the ground pacer of :meth:`_next_state` does for :meth:`run`)."""
        return self._phase in GROUND_PHASES

    def stepped_over(self) -> bool:
        """The stepped flight reached DONE, or its failsafe's commands are done."""
        t = self._failsafe_thread
        return self._phase is Phase.DONE or (t is not None and not t.is_alive())

    def end(self) -> FlightResult:
        """Conclude a stepped flight (waiting for its failsafe's commands); its result."""
        if self._failsafe_thread is not None:
            self._failsafe_thread.join()
        if not self._finished.is_set():
            self._conclude()
            self._say_exit()
        return self.result

    def _connect(self) -> StateSample:
        """The vehicle's HEARTBEAT (connect, or still fresh after a reconnect), its streams asked
        for, its output mode checked; returns its first fresh state."""
        fc, link = self.fc, self.link
        seen = link.latest() if self.connected else None
        if self.connected:
            st = link.status()
            if st is None or st.heartbeat_age_s > fc.heartbeat_timeout_s:
                raise _Stop(ExitReason.VEHICLE_LOST, "no vehicle HEARTBEAT to fly again with")
        else:
            try:
                st = link.connect(fc.connect_timeout_s)
            except (NoHeartbeatError, LinkError) as e:
                raise _Stop(ExitReason.NO_HEARTBEAT, str(e)) from None
        self.stack = st.stack
        self._say("connect", f"vehicle system {st.system_id} component {st.component_id}, mode "
                  f"{st.mode.name}, {'armed' if st.armed else 'disarmed'} (link {link.name})"
                  + (f", {self.stack.name}" if self.stack is not PX4_STACK else ""))
        for s in link.request_streams(self.rate_hz):
            line = f"{s.message} at {s.rate_hz:g} Hz: {s.result.describe()}"
            self.result.streams.append(line)
            if not s.result.ok:
                self._say("warning", line + " (continuing with what the vehicle sends)")
        self._check_mode_capability(st)
        self._preflight()
        first = link.wait_fresh(seen.mark if seen is not None else None, fc.connect_timeout_s)
        if first is None:
            raise _Stop(ExitReason.STALE_STATE,
                        f"no attitude and local position state within {fc.connect_timeout_s:g} s of connecting "
                        f"(received {link.counters.rx_messages} messages); check that the vehicle has a local "
                        "position estimate and sends ATTITUDE_QUATERNION (or ATTITUDE) and LOCAL_POSITION_NED")
        return first

    def _plan(self, first: StateSample) -> None:
        """The take-off and the trajectory from where the vehicle stands; refused (nothing armed)
        when the path leaves the envelope."""
        fc = self.fc
        self._home = Home(np.array(first.state.position_ned_m, dtype=float))
        self._yaw0_rad = float(first.state.euler_rad[2])
        try:
            self._track_path = traj_mod.load_trajectory(
                self.trajectory_spec, self._home.position_ned_m, fc.takeoff_altitude_m,
                yaw_rad=self._yaw0_rad, **self.trajectory_options)
        except ValueError as e:
            raise _Stop(ExitReason.REFUSED, f"bad trajectory {self.trajectory_spec!r}: {e}") from None
        outside = trajectory_outside(fc, self._home, self._track_path)
        if outside and fc.check_path_before_arming:      # from where the vehicle stands: before anything is armed
            self.result.in_envelope = False
            raise _Stop(ExitReason.ENVELOPE, f"not flying {self.trajectory_spec}: {outside}; nothing was armed")
        self._takeoff_path = traj_mod.takeoff(self._home.position_ned_m, fc.takeoff_altitude_m,
                                              fc.takeoff_speed_m_s, self._yaw0_rad)

    def _on_vehicle_text(self, ev) -> None:
        """An EVENT from the vehicle in words: console and event log (its protocol-level ones,
        such as the arming-check summaries, only to the log)."""
        line = f"vehicle {ev.level}: {ev.text}"
        if ev.level in ("protocol", "debug", "disabled") or ev.group in ("arming_check", "health"):
            self._event("vehicle", line)
        else:
            self._say("vehicle", line)

    def _check_mode_capability(self, st: VehicleStatus) -> None:
        """Refuse, before arming, an output mode the vehicle says it does not take (its
        AUTOPILOT_VERSION capabilities); a vehicle that does not answer is flown, with a warning."""
        events = self.link.events
        events.on_text = self._on_vehicle_text
        stack = self.stack
        if stack is not PX4_STACK and self.link.name == "mavsdk":
            raise _Stop(ExitReason.REFUSED, f"refused before arming: --link mavsdk flies PX4 only (its offboard "
                        f"plugin); fly {stack.name} with --link pymavlink")
        av = self.link.autopilot_version(CAPABILITY_TIMEOUT_S)
        if av is None:
            self._event("events", events.without_metadata("no AUTOPILOT_VERSION"))
            why = stack.mode_refusal(self.mode, None, autopilot=st.autopilot)
            if why:
                raise _Stop(ExitReason.REFUSED, f"refused before arming: {why}")
            self._say("warning", f"the vehicle sent no AUTOPILOT_VERSION within {CAPABILITY_TIMEOUT_S:g} s: cannot "
                      f"tell whether it takes --mode {self.mode}; flying it")
            return
        if stack.has_events and int(av.capabilities) & CAP_FTP:
            self._say("events", events.load(CAPABILITY_TIMEOUT_S))
        else:
            self._event("events", events.without_metadata(
                "the vehicle does not claim MAVLink FTP" if stack.has_events
                else f"{stack.name} speaks no EVENT protocol (its reasons come as STATUSTEXT)"))
        version = version_string(int(av.flight_sw_version))
        self.result.vehicle = {"autopilot": st.autopilot, "capabilities": int(av.capabilities),
                               "flight_sw_version": version}
        why = stack.mode_refusal(self.mode, int(av.capabilities), version, autopilot=st.autopilot)
        if why:
            raise _Stop(ExitReason.REFUSED, f"refused before arming: {why}")

    def _preflight(self) -> None:
        """The parameters the flight depends on (the stack's :attr:`~FlightStack.preflight_params`:
        ArduCopter's GUIDED options and hover thrust, PX4's MPC_THR_HOVER), fixed when asked
        (``fix_params``); refused before arming when they do not fit; the hover thrust and the
        angle boost taken from them."""
        stack = self.stack
        if not stack.preflight_params:
            return
        values = self.link.read_params(stack.preflight_params, PARAM_TIMEOUT_S)
        for name, value in (stack.preflight_fixes(values).items() if self.fix_params else ()):
            got = self.link.write_param(name, value, PARAM_TIMEOUT_S)
            if got != float(value):
                raise _Stop(ExitReason.REFUSED, f"refused before arming: could not set {name} = {value:g} on the "
                            f"vehicle (it {'says ' + format(got, 'g') if got is not None else 'did not answer'})")
            self._say("params", f"set {name} = {value:g} on the vehicle (was {values[name]:g})")
            values[name] = got
        self.result.vehicle["params"] = values
        pre: Preflight = stack.preflight(values, self.mode)
        if pre.refusal:
            raise _Stop(ExitReason.REFUSED, f"refused before arming: {pre.refusal}")
        if pre.hover_thrust is not None:
            self.controller.adopt_hover_thrust(pre.hover_thrust, learn=pre.learn_hover_thrust)
        self._cancel_angle_boost = pre.cancel_angle_boost
        self._say("params", ", ".join(f"{k} {'not served' if v is None else format(v, 'g')}" for k, v in values.items())
                  + (f"; newtons to thrust through hover thrust {pre.hover_thrust:.3f}" if pre.hover_thrust else "")
                  + ("; learnt in flight from there" if pre.hover_thrust and self.controller.hover_estimator else "")
                  + ("; angle boost cancelled" if pre.cancel_angle_boost else ""))
        for note in pre.notes:
            self._event("note", note)
        for warning in pre.warnings:
            self._say("warning", warning)

    # --- the loop ----------------------------------------------------------------------------------

    def _start_loop(self, first: StateSample) -> None:
        """The pacers, the state-rate probe and the prestream, from ``first``."""
        self._pacer = None if self.sync_state else Pacer(self.rate_hz, spin_s=self.fc.busy_poll_us * 1e-6)
        self._ground_pacer = Pacer(self.rate_hz)
        self._rate_probe = [first.mark[1], first.mark[1], first.vehicle_time_s, first.vehicle_time_s]
        self._last_tv = first.vehicle_time_s
        self._enter(Phase.PRESTREAM, first.vehicle_time_s)

    def _loop(self, first: StateSample) -> None:
        """From ``first`` to DONE, or a failsafe (_Stop, after :meth:`_failsafe`): every fresh
        state, one :meth:`_step`."""
        self._start_loop(first)
        try:
            # The loop's thread: no collection between a state and its setpoint, and timed
            # wakes (a poll window's alarm, the pacer's tick) on time.
            with GarbageOffPath() as garbage, TimerSlack():
                mark = None
                while True:
                    garbage.collect()
                    s = self._next_state(self._pacer, mark)
                    if s is None:
                        continue
                    mark = s.mark
                    if self._step(s):
                        return
        except _Stop as stop:
            self._failsafe(stop)
            raise

    def _step(self, s: StateSample) -> bool:
        """One fresh state: its setpoint computed and sent (nothing else between the state and
        the wire), then the vehicle's HEARTBEAT, the envelope and the log, then the phase's step.
        True when the flight is DONE; _Stop on a failsafe."""
        ctl, link = self.controller, self.link
        t0 = time.perf_counter()
        t_v = s.vehicle_time_s
        dt = min(max(t_v - self._last_tv, 0.0), 0.1)
        self._last_tv = t_v
        state = s.state
        airborne = self._phase in AIRBORNE
        if airborne:
            ref = self._path.sample(t_v - self._phase_t0)
            try:
                sp = ctl.command(state, ref, dt)
            except ControllerError as e:
                raise _Stop(ExitReason.NOT_FINITE, str(e)) from None
            if self._cancel_angle_boost:
                sp = cancel_angle_boost(sp, state.attitude_quat)
        elif self._phase in (Phase.TOUCHDOWN, Phase.DISARM) and self.mode == "attitude":
            # On the ground: zero thrust and the attitude it has, so nothing is corrected
            # against the ground (a level command on a slope tips it).
            ref = None
            sp = AttitudeSetpoint(thrust=0.0, attitude_quat=np.array(state.attitude_quat, dtype=float))
        else:
            ref = None
            sp = idle_setpoint(self.mode, state.euler_rad[2])
        t1 = time.perf_counter()
        try:
            link.send_setpoint(sp, int(round(t_v * 1000)))
        except NotFiniteSetpoint as e:
            raise _Stop(ExitReason.NOT_FINITE, str(e)) from None
        except (LinkError, OSError) as e:
            raise _Stop(ExitReason.VEHICLE_LOST, f"cannot send setpoints: {e}") from None
        t2 = time.perf_counter()
        # From here on the step is off the state->setpoint path. A failsafe found here
        # stops commanding before the next state is read, one setpoint later than a
        # test before the send would have.
        st = self._vehicle_status()
        self._check_and_log(s, ref, sp, airborne, t1 - t0, t2 - t1)
        if self._stop_requests and not self._interrupted:
            self._on_interrupt(s)
        self._advance(s, st)
        return self._phase is Phase.DONE

    def _next_state(self, pacer: Pacer | None, mark) -> StateSample | None:
        """A state fresher than ``mark``; None when there is none yet but the last is not stale.
        Raises _Stop on a stale state."""
        max_age = self.fc.state_max_age_s
        if pacer is None:
            if self._phase in GROUND_PHASES:
                # Waiting on wall-clock things (ACKs, heartbeats): do not race the vehicle's
                # clock ahead (lockstep) while they come.
                self._ground_pacer.wait()
            s = self.link.wait_fresh(mark, max_age)
            if s is None:
                self._stale()
            return s
        missed = pacer.wait()
        if self._phase in AIRBORNE:
            self.stats.late_ticks += missed
        # A state due at about the tick (a stream at the loop rate beats against the timer)
        # is worth half a period; a tick without one sends nothing.
        s = self.link.wait_fresh(mark, 0.5 * pacer.period_s)
        if s is not None:
            return s
        s = self.link.latest()
        self.stats.skipped_no_fresh_state += 1
        if s is None or s.state.age_s > max_age:
            self._stale()
        return None

    def _stale(self) -> None:
        s = self.link.latest()
        age = s.state.age_s if s is not None else math.inf
        raise _Stop(ExitReason.STALE_STATE,
                    f"no fresh state for {age * 1e3:.0f} ms (bound state_max_age_s = "
                    f"{self.fc.state_max_age_s * 1e3:.0f} ms); the vehicle or the link stopped sending")

    def _vehicle_status(self) -> VehicleStatus:
        """What the vehicle's HEARTBEAT says; _Stop when it stopped coming."""
        st = self.link.status()
        if st is None or st.heartbeat_age_s > self.fc.heartbeat_timeout_s:
            age = st.heartbeat_age_s if st else math.inf
            raise _Stop(ExitReason.VEHICLE_LOST,
                        f"no vehicle HEARTBEAT for {age:.1f} s (heartbeat_timeout_s = "
                        f"{self.fc.heartbeat_timeout_s:g})")
        return st

    def _check_and_log(self, s: StateSample, ref: Reference | None, sp: Setpoint, airborne: bool,
                       compute_s: float, send_s: float) -> None:
        """The envelope test on the state whose setpoint just left (airborne), the report's
        figures, and the step's CSV row; ``ref`` None: a ground step (the law did not run)."""
        state = s.state
        if airborne:
            self._ref = ref
            info = self.controller.last_info()
            why = check_envelope(self.fc, self._home, state.position_ned_m, state.velocity_ned_m_s,
                                 state.attitude_quat, check_min_altitude=self._phase is Phase.TRACK)
            if why:
                self.result.in_envelope = False
                raise _Stop(ExitReason.ENVELOPE, why)
            tilt = math.degrees(tilt_from_quat(state.attitude_quat))
            self.result.max_tilt_deg = max(self.result.max_tilt_deg, tilt)
            if self._phase is Phase.TRACK:
                e = float(np.linalg.norm(state.position_ned_m - ref.position_ned_m))
                self._track_sq_err_m2 += e * e
                self._track_n += 1
                self._track_max_m = max(self._track_max_m, e)
        else:
            ref = hold_reference(state.position_ned_m, state.euler_rad[2])
            info = idle_info(self.controller, sp)
            if self._phase in (Phase.TOUCHDOWN, Phase.DISARM):
                td = self.result.touchdown
                td["max_tilt_deg"] = max(td.get("max_tilt_deg", 0.0),
                                         math.degrees(tilt_from_quat(state.attitude_quat)))
        age = state.age_s
        # Timing statistics are those of the flying loop; on the ground the loop is paced on
        # purpose and the figures would say nothing about the controller.
        missed = self.stats.add(age, compute_s, send_s) if airborne else False
        if self.log is not None:
            self.log.record_step(s.vehicle_time_s, state, ref, info, age, compute_s, send_s, missed,
                                 self._phase.value)

    def _advance(self, s: StateSample, st: VehicleStatus) -> None:
        """The phase's step; runs after the step's setpoint has left, and so decides what the next
        state's setpoint will be (idle or the controller's, or none: a failsafe)."""
        if self._phase in COMMANDING:
            self._check_mode(st, self._phase)
        nxt = self._steps[self._phase](s, st)
        if nxt is not None:
            self._enter(nxt, s.vehicle_time_s)

    def _enter(self, phase: Phase, t_v: float) -> None:
        """Into ``phase`` at vehicle time ``t_v`` (s); what a phase says as it begins comes after
        its phase event."""
        came_from = self._phase
        self._phase, self._phase_t0 = phase, t_v
        self._phase_wall0 = time.monotonic()
        self._path = {Phase.TAKEOFF: self._takeoff_path, Phase.TRACK: self._track_path,
                      Phase.LAND: self._land_path}.get(phase)
        self.result.phases.append((phase.value, t_v))
        self._event("phase", phase.value)
        if phase is Phase.TRACK:
            self._say("track", f"tracking {self.trajectory_spec} ({self._track_path.duration_s:.1f} s)")
        elif phase is Phase.LAND and came_from is not Phase.LAND:
            self._say("land", "landing")      # (a landing taken over from the vehicle says why instead)
        elif phase is Phase.DONE and self._interrupted:
            raise _Stop(ExitReason.INTERRUPTED, "landed and disarmed after the interrupt")

    def _wall_in_phase(self) -> float:
        return time.monotonic() - self._phase_wall0

    # --- the phases, in flight order: each returns the phase to go to, or None to stay ----------

    def _prestream(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """Idle setpoints for pre_stream_s (wall), the arriving state rate measured; then arm."""
        # What arrived (the assembler's count of position updates), not what the loop took: a
        # loop starved of CPU must not read as a vehicle that streams slowly.
        probe = self._rate_probe
        probe[1], probe[3] = s.mark[1], s.vehicle_time_s
        if self._wall_in_phase() < self.fc.pre_stream_s:
            return None
        self._measure_state_rate()
        if self.stack.mode_before_arming:        # ArduCopter: into GUIDED_NOGPS on the ground, then arm in it
            self._mode_resends = 0
            self._ask(self.link.set_mode, self.stack.offboard_mode, OFFBOARD_RETRIES)
            return Phase.OFFBOARD
        self._ask(self._arm_until_accepted)
        return Phase.ARM

    def _arm(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """The arm command answered (not refused), the HEARTBEAT must show armed; then OFFBOARD
        (a stack that switches first: take off, in its offboard mode)."""
        if not self._answered("arming"):
            return None
        if st.armed:
            self._say("armed", "armed")
            if self.stack.mode_before_arming:
                return self._take_off(st)
            self._mode_resends = 0
            self._ask(self.link.set_mode, self.stack.offboard_mode, OFFBOARD_RETRIES)
            return Phase.OFFBOARD
        if time.monotonic() > self._confirm_deadline:
            raise _Stop(ExitReason.REFUSED, "arming was sent (accepted, or its ACK lost) but the HEARTBEAT never "
                        "showed the vehicle armed; check the vehicle's pre-arm state")
        return None

    def _offboard(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """DO_SET_MODE OFFBOARD (the stack's offboard mode) answered (not refused), the HEARTBEAT
        must show it; then take off (a stack that switches first: arm)."""
        offboard = self.stack.offboard_mode
        if not self._answered(f"switching to {offboard.name}"):
            return None
        if st.mode == offboard and self.stack.mode_before_arming and not st.armed:
            self._say("mode", f"in {offboard.name}, arming")
            self._ask(self._arm_until_accepted)
            return Phase.ARM
        if st.mode == offboard and st.armed:
            return self._take_off(st)
        if time.monotonic() <= self._confirm_deadline:
            return None
        if self._mode_resends < OFFBOARD_RESENDS:
            # On a lossy link the command (or the switch) may not have arrived although no ACK
            # said no: ask again before calling it a refusal.
            self._mode_resends += 1
            self._ask(self.link.set_mode, offboard, OFFBOARD_RETRIES)
            return None
        raise _Stop(ExitReason.REFUSED, f"{offboard.name} was sent (accepted, or its ACK lost) but the HEARTBEAT shows "
                    f"{st.mode.name} ({'armed' if st.armed else 'disarmed'}); check that "
                    "setpoints reach the vehicle")

    def _take_off(self, st: VehicleStatus) -> Phase:
        self._say("mode", f"in {st.mode.name}, taking off")
        self.controller.reset(on_ground=True)
        return Phase.TAKEOFF

    def _takeoff(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """The climb, then settle_s at the top; then track."""
        if s.vehicle_time_s - self._phase_t0 < self._takeoff_path.duration_s + self.fc.settle_s:
            return None
        return Phase.TRACK

    def _track(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """The trajectory, then settle_s at its end; then land from there."""
        path = self._track_path
        if s.vehicle_time_s - self._phase_t0 < path.duration_s + self.fc.settle_s:
            return None
        return self._plan_landing(path.sample(path.duration_s).position_ned_m)

    def _land(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """Our descent, then (a vehicle with a land detector) the handover to its AUTO.LAND and
        its touchdown; or our own touchdown when there is no handover."""
        if self._handover is None and self._hand_over_landing and (
                s.vehicle_time_s - self._phase_t0 >= self._land_path.duration_s):
            self._handover = "pending"
            self.controller.hover_learning = False      # its AUTO.LAND flies, not our thrust
            self._ask(self.link.land, 2)
            return None
        if self._handover == "pending":
            return self._handing_over(s, st)
        if self._handover == "done":
            return self._landed_by_vehicle(s, st)
        return self._own_touchdown(s, st)

    def _touchdown(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """Idle on the ground until the vehicle's land detector says landed; then disarm."""
        wall = self._wall_in_phase()
        if st.landed_state is None:
            agreed = wall >= IDLE_AFTER_TOUCHDOWN_S      # a vehicle without a land detector report
        else:
            agreed = st.landed_state == LANDED_STATE_ON_GROUND
        if not st.armed:
            self._say("disarmed", "landed; the vehicle disarmed by itself")
            self.result.touchdown["disarm"] = "by the vehicle"
            return Phase.DONE
        if not (agreed or wall >= LAND_DETECT_TIMEOUT_S):
            return None
        if self.stack.disarms_after_landing and self._handover == "done" and wall < DISARM_TIMEOUT_S:
            return None      # its land mode disarms it (ArduCopter's LAND): asked only if it does not
        self.result.touchdown["land_detector_s"] = wall if agreed else None
        if not agreed:
            self._say("warning", f"the vehicle's land detector has not said landed {LAND_DETECT_TIMEOUT_S:g} s "
                      "after touchdown; asking to disarm anyway (it decides)")
        self._disarm_refusals = 0
        self._disarm_next = 0.0
        return Phase.DISARM

    def _disarm(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """Disarm, asked again while the vehicle refuses; never forced unless --force-disarm."""
        now = time.monotonic()
        res = self._done()
        if res is not None and not res.ok and res.result is not None:
            self._disarm_refusals += 1
            said = f" ({st.last_text})" if st.last_text else ""
            self._event("warning", f"disarm refused: {res.describe()}{said}")
        if not st.armed:
            self._say("disarmed", "landed and disarmed")
            self.result.touchdown.setdefault("disarm", "accepted")
            self.result.touchdown["disarm_refusals"] = self._disarm_refusals
            return Phase.DONE
        if now - self._phase_wall0 > DISARM_TIMEOUT_S:
            if self.force_disarm and self.result.touchdown.get("disarm") != "FORCED":
                self._say("warning", "FORCED DISARM (--force-disarm): overriding the vehicle's refusal "
                          f"({self._disarm_refusals} times: {st.last_text or 'not landed'})")
                self.result.touchdown["disarm"] = "FORCED"
                self._submit(self.link.arm, False, True)
                self._phase_wall0 = now - DISARM_TIMEOUT_S + 2 * CONFIRM_TIMEOUT_S
                return None
            raise _Stop(ExitReason.REFUSED, f"the vehicle refused to disarm for {DISARM_TIMEOUT_S:g} s "
                        f"({st.last_text or 'no reason given'}); it is idle on the ground. Disarm it from "
                        "the ground station, or run with --force-disarm to override its safety check")
        if self._future is None and now >= self._disarm_next:
            self._disarm_next = now + DISARM_RETRY_S
            self._submit(self.link.arm, False, False, 1)
        return None

    # --- what the phases share ---------------------------------------------------------------------

    def _submit(self, fn, *args) -> None:
        self._future = self._pool.submit(fn, *args)

    def _ask(self, fn, *args) -> None:
        """A command for the phase to wait on: its answer first, then the HEARTBEAT's confirmation."""
        self._submit(fn, *args)
        self._confirm_deadline = math.inf

    def _done(self) -> CommandResult | None:
        f = self._future
        if f is None or not f.done():
            return None
        self._future = None
        return f.result()

    def _answered(self, doing: str) -> bool:
        """The command :meth:`_ask` sent has come back, not refused (no ACK at all is not a
        refusal: a lossy link may eat it); from then the HEARTBEAT has CONFIRM_TIMEOUT_S to show
        it done. A refusal raises _Stop, saying why."""
        res = self._done()
        if res is not None:
            if not res.ok and res.result is not None:
                self._refused(res, doing)
            self._confirm_deadline = time.monotonic() + CONFIRM_TIMEOUT_S
        return self._confirm_deadline < math.inf

    def _arm_until_accepted(self) -> CommandResult:
        """Arm, retrying while the vehicle says "not yet" (PX4: temporarily rejected, estimator
        settling; ArduCopter: failed, pre-arm checks not passing yet) and while no ACK comes at
        all (a lossy link eats commands as well as ACKs; arming an armed vehicle again is
        harmless), until arm_timeout_s."""
        deadline = time.monotonic() + self.fc.arm_timeout_s
        not_yet = self.stack.arm_not_yet_results
        while True:
            res = self.link.arm(True, retries=1)
            if res.ok or time.monotonic() >= deadline or self._finished.is_set() or (
                    res.result is not None and res.result not in not_yet):
                return res
            if res.result is None:
                st = self.link.status()
                if st is not None and st.armed:      # only the ACK was lost
                    return res
                continue                             # the ACK wait already took its time
            self._finished.wait(0.5)

    def _refused(self, res: CommandResult, doing: str) -> None:
        st = self.link.status()
        if st is not None and st.signed and self.link.counters.signing is None:
            # A signing vehicle denies every unsigned command: its pre-arm state is not the reason.
            raise _Stop(ExitReason.REFUSED, f"{doing}: {ack_name(res.result)}: the vehicle signs its MAVLink "
                        "and refuses unsigned commands; this controller does not sign: give it the "
                        "vehicle's key with --signing-key FILE (or --signing with $MAVLINK_SIGNING_KEY)")
        said = f"; the vehicle said: {st.last_text!r}" if st and st.last_text else ""
        checks = self.link.events.checks()
        if checks:
            said += f"; its checks: {'; '.join(checks)}"
        raise _Stop(ExitReason.REFUSED, f"{doing}: {res.describe()}{said}")

    def _measure_state_rate(self) -> None:
        """The state rate that arrived during prestream (vehicle clock); when it is short of the
        asked rate, say so and run the loop on each state as it comes instead of on ticks that
        would find none."""
        n0, n1, t0, t1 = self._rate_probe
        got = (n1 - n0) / (t1 - t0) if n1 > n0 and t1 > t0 else math.nan
        loop = "state" if self._pacer is None else "timer"
        if math.isfinite(got) and got < STATE_RATE_SHORT * self.rate_hz and self._pacer is not None:
            self._pacer = None
            loop = "state"
            self._say("warning", f"the vehicle streams the state at {got:.0f} Hz, {self.rate_hz:g} Hz asked (it "
                      "acknowledged the request): the loop runs on each state as it arrives")
        self.result.state_rate = {"asked_hz": self.rate_hz, "received_hz": None if not math.isfinite(got) else got,
                                  "loop": loop}

    def _check_mode(self, st: VehicleStatus, ph: Phase) -> None:
        if not mode_is_ours(self.stack, ph, self._handover, st):
            raise _Stop(ExitReason.MODE_LOST,
                        f"the vehicle is now in {st.mode.name}, {'armed' if st.armed else 'disarmed'} "
                        f"during {ph.value}; not fighting it: stopped commanding")

    # --- the landing ---------------------------------------------------------------------------------

    def _plan_landing(self, from_ned_m: np.ndarray, brake: Brake | None = None) -> Phase:
        """The descent from ``from_ned_m`` (after ``brake``, when given): to the handover height
        when the vehicle has a land detector, else into the ground. Returns LAND."""
        st = self.link.status()
        # A vehicle with a land detector lands the last metres itself (see LAND_HANDOVER_M).
        self._hand_over_landing = st is not None and st.landed_state is not None
        ground = float(self._home.position_ned_m[2]) + (
            -LAND_HANDOVER_M if self._hand_over_landing else LAND_BELOW_GROUND_M)
        start = brake.sample(brake.duration_s).position_ned_m if brake is not None else from_ned_m
        if self._hand_over_landing:      # never climb to hand over (NED: down is +z)
            ground = max(ground, float(start[2]))
        yaw = float(self._track_path.sample(0.0).yaw_rad)
        descent = traj_mod.land(start, ground, self.fc.land_speed_m_s, yaw)
        self._land_path = Then(brake, descent) if brake is not None else descent
        self._touch_t = None
        return Phase.LAND

    def _handing_over(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """AUTO.LAND asked: its answer, then the HEARTBEAT showing it; else we land ourselves."""
        res = self._done()
        if res is not None:
            if not res.ok and res.result is not None:
                return self._own_landing(f"the vehicle refused {self.stack.land_mode.name} ({res.describe()})")
            self._confirm_deadline = time.monotonic() + CONFIRM_TIMEOUT_S
        land = self.stack.land_mode
        if st.mode == land or not st.armed:     # a quick vehicle may already have landed and disarmed,
            # and PX4 then shows the mode before its AUTO.LAND again (mode_is_ours)
            self._handover = "done"
            self._handover_wall = time.monotonic()
            self.result.touchdown["handover_height_m"] = float(self._home.position_ned_m[2] - s.state.position_ned_m[2])
            self._say("land", f"handed the last {self.result.touchdown['handover_height_m']:.2f} m to the "
                      f"vehicle's {land.name}")
        elif time.monotonic() > self._confirm_deadline:
            return self._own_landing(f"the HEARTBEAT never showed {land.name} (it shows {st.mode.name})")
        return None

    def _landed_by_vehicle(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """The vehicle's AUTO.LAND lands it: touchdown when its land detector says so."""
        if st.landed_state == LANDED_STATE_ON_GROUND or not st.armed:
            self.result.touchdown.update({"by": f"the vehicle's land detector ({self.stack.land_mode.name})",
                                          "height_m": float(self._home.position_ned_m[2] - s.state.position_ned_m[2]),
                                          "landed_state": st.landed_state})
            self._say("touchdown", "touchdown (the vehicle's land detector)")
            return Phase.TOUCHDOWN
        if time.monotonic() - self._handover_wall > LAND_BY_VEHICLE_TIMEOUT_S:
            raise _Stop(ExitReason.REFUSED, f"the vehicle's {self.stack.land_mode.name} has not landed in {LAND_BY_VEHICLE_TIMEOUT_S:g} s "
                        f"(landed_state {st.landed_state}); take over from the ground station")
        return None

    def _own_landing(self, why: str) -> Phase:
        """The handover failed (``why``): land under our control from here into the ground."""
        self._handover = "refused"
        self.controller.hover_learning = True
        self._say("warning", f"{why}: landing under offboard's control")
        ground = float(self._home.position_ned_m[2]) + LAND_BELOW_GROUND_M
        self._land_path = traj_mod.land(self._ref.position_ned_m, ground, self.fc.land_speed_m_s, self._ref.yaw_rad)
        self._touch_t = None
        return Phase.LAND

    def _own_touchdown(self, s: StateSample, st: VehicleStatus) -> Phase | None:
        """Ground contact under our control, held TOUCHDOWN_HOLD_S (vehicle clock) in the second
        half of the descent: the land detector, the estimate at the ground, or a stalled descent."""
        z, vz = float(s.state.position_ned_m[2]), float(s.state.velocity_ned_m_s[2])
        height = float(self._home.position_ned_m[2]) - z
        why = None
        if st.landed_state == LANDED_STATE_ON_GROUND:
            why = "the land detector"
        elif st.landed_state is None and height < TOUCHDOWN_HEIGHT_M and abs(vz) < TOUCHDOWN_SPEED_M_S:
            # Only a vehicle without a land detector report: PX4's estimate may read ground
            # tenths of a metre up (SIH truth), and idling there drops it.
            why = "the estimate at the ground"
        elif float(self._ref.position_ned_m[2]) - z > STALL_BELOW_M and abs(vz) < STALL_SPEED_M_S:
            why = f"the descent stalled {height:.2f} m above the start by the estimate"
        t_v = s.vehicle_time_s
        if not (why and t_v - self._phase_t0 > 0.5 * self._land_path.duration_s):
            self._touch_t = None
            return None
        if self._touch_t is None:
            self._touch_t = t_v
        if t_v - self._touch_t < TOUCHDOWN_HOLD_S:
            return None
        self.result.touchdown = {"by": why, "height_m": height, "landed_state": st.landed_state}
        self._say("touchdown", f"touchdown ({why}): idle thrust, waiting for the vehicle's land detector")
        return Phase.TOUCHDOWN

    def _on_interrupt(self, s: StateSample) -> None:
        self._interrupted = True
        ph = self._phase
        if ph in (Phase.TAKEOFF, Phase.TRACK):
            self._say("interrupt", "interrupted: landing here (Ctrl-C again to stop at once)")
            # Stop from where the reference is going (not dead on the spot), then descend.
            ref = self._path.sample(s.vehicle_time_s - self._phase_t0)
            brake = Brake(ref.position_ned_m, ref.velocity_ned_m_s, ref.yaw_rad, BRAKE_DECEL_M_S2)
            self._enter(self._plan_landing(ref.position_ned_m, brake), s.vehicle_time_s)
        elif ph in (Phase.PRESTREAM, Phase.ARM, Phase.OFFBOARD):
            raise _Stop(ExitReason.INTERRUPTED, "interrupted before take-off")
        # land, touchdown, disarm: already on the way down

    # --- failsafe --------------------------------------------------------------------------------

    def _failsafe(self, stop: _Stop) -> None:
        """Stop commanding; when the vehicle may be airborne, ask it to hold or land by itself."""
        link = self.link
        link.stop_setpoints()
        ph = self._phase
        self._say("failsafe" if stop.reason is not ExitReason.INTERRUPTED else "stop",
                  f"{stop.reason.name} during {ph.value}: {stop.detail}")
        if stop.reason is ExitReason.MODE_LOST:
            return
        st = link.status()
        armed = st is not None and st.armed
        if ph in AIRBORNE or (ph in (Phase.TOUCHDOWN, Phase.DISARM) and armed):
            action = self.fc.failsafe if ph in AIRBORNE else "land"
            # A silent vehicle gets one try: it may be gone, and its own failsafe acts anyway.
            tries = 1 if stop.reason in (ExitReason.STALE_STATE, ExitReason.VEHICLE_LOST) else 2
            try:
                res = link.land(tries) if action == "land" else link.hold(tries)
            except LinkError as e:
                res = None
                self.result.failsafe_action = f"{action}: {e}"
            if res is not None:
                self.result.failsafe_action = f"{action}: {res.describe()}"
            self._say("failsafe", f"asked the vehicle to {action}: {self.result.failsafe_action}")
        elif armed and ph in (Phase.ARM, Phase.OFFBOARD, Phase.PRESTREAM):
            res = link.arm(False, retries=2)
            self.result.failsafe_action = f"disarm: {res.describe()}"
            self._say("failsafe", f"on the ground: {self.result.failsafe_action}")
