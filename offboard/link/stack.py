"""The flight stack a vehicle runs, as the flight sequence needs to know it: one small interface
(:class:`FlightStack`), one module per stack behind it (:mod:`offboard.link.px4`,
:mod:`offboard.link.ardupilot`), chosen from what the vehicle's HEARTBEAT says it is
(:func:`offboard.link.stacks.flight_stack`: ``autopilot`` 12 PX4, 3 ArduPilot).

What a stack answers: its mode numbers and names (decoding HEARTBEAT.custom_mode, encoding
DO_SET_MODE), the mode it takes offboard setpoints in and its handshake (arm first or mode
first), its land mode and whether it disarms by itself after landing, which output modes it takes,
how it reports reasons, what it does when setpoints stop, and the parameters a flight depends on
(read before arming, :meth:`FlightStack.preflight`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

# A hover thrust a stack reports outside this (normalised) is not believed: the vehicle file's
# rotor curve is used instead.
HOVER_THRUST_BOUNDS = (0.05, 0.95)


def hover_thrust_from(name: str, value: float | None) -> tuple[float | None, tuple[str, ...]]:
    """A stack's hover-thrust parameter ``name`` (None: not served) as the hover thrust to map
    newtons through (None: the vehicle file's rotor curve), with a note when it is not used."""
    if value is None:
        return None, (f"{name} not served: newtons map to thrust by the vehicle file's rotor curve",)
    if not HOVER_THRUST_BOUNDS[0] < value < HOVER_THRUST_BOUNDS[1]:
        return None, (f"{name} {value:g} is outside {HOVER_THRUST_BOUNDS}: using the vehicle file's rotor curve",)
    return value, ()


class FlightMode(Protocol):
    """A flight mode of one stack: what HEARTBEAT.custom_mode decodes to."""

    @property
    def name(self) -> str: ...

    @property
    def custom_mode(self) -> int: ...

    @property
    def do_set_mode_params(self) -> tuple[float, float]:
        """MAV_CMD_DO_SET_MODE's param2 and param3 (param1 is MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)."""


@dataclass(frozen=True)
class Preflight:
    """What a stack makes of the parameters a flight depends on (:meth:`FlightStack.preflight`).

    ``refusal``: why the flight must not start (None: it may); ``hover_thrust``: the normalised
    thrust (0..1) that hovers, by the vehicle's own figure (None: the vehicle file's rotor curve);
    ``learn_hover_thrust``: that figure is only a setting, to be learnt in flight from
    (offboard.hover_thrust) whatever the vehicle file's ``hover_thrust_estimate``;
    ``cancel_angle_boost``: the stack divides the collective by cos(tilt) on its own (ArduPilot's
    angle boost), so the wire's thrust is sent multiplied by it; ``notes``: worth logging;
    ``warnings``: worth saying on the console."""

    refusal: str | None = None
    hover_thrust: float | None = None
    learn_hover_thrust: bool = False
    cancel_angle_boost: bool = False
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


class FlightStack:
    """One flight stack as the flight sequence sees it. Subclasses set the class attributes and
    implement the methods; nothing here talks to a vehicle."""

    name: ClassVar[str]
    autopilot: ClassVar[int]                 # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    #: The mode offboard setpoints are flown in (PX4 OFFBOARD, ArduCopter GUIDED_NOGPS).
    offboard_mode: ClassVar[FlightMode]
    land_mode: ClassVar[FlightMode]
    hold_mode: ClassVar[FlightMode]
    #: True: switch to offboard_mode on the ground, then arm in it (ArduCopter); False: arm, then
    #: switch (PX4, which refuses OFFBOARD until setpoints stream and the vehicle is armed).
    mode_before_arming: ClassVar[bool] = False
    #: Its land mode disarms by itself once its land detector says landed (offboard waits for it).
    disarms_after_landing: ClassVar[bool] = False
    #: It speaks the MAVLink EVENT protocol (PX4): its event metadata is fetched over FTP.
    has_events: ClassVar[bool] = False
    #: PARAM_VALUE carries integer parameters bytewise in the float (PX4) rather than cast (ArduPilot).
    params_bytewise: ClassVar[bool] = False
    #: COMMAND_ACK results of an arm command that mean "not yet" (retried until arm_timeout_s).
    arm_not_yet_results: ClassVar[frozenset[int]] = frozenset({1})     # TEMPORARILY_REJECTED
    #: The parameters that matter to an offboard flight, with why (offboard check reads them).
    params: ClassVar[dict[str, str]] = {}
    #: The ones a flight reads before arming (:meth:`preflight`).
    preflight_params: ClassVar[tuple[str, ...]] = ()
    #: What the stack does when setpoints stop (words, for offboard check and the docs).
    setpoint_loss: ClassVar[str] = ""

    def decode_mode(self, custom_mode: int) -> FlightMode:
        raise NotImplementedError

    def mode_refusal(self, mode: str, capabilities: int | None, version: str = "",
                     autopilot: int | None = None) -> str | None:
        """Why this stack cannot fly output ``mode`` (None: it can); ``capabilities`` from its
        AUTOPILOT_VERSION (None: it sent none), ``autopilot`` the HEARTBEAT's (for the words)."""
        raise NotImplementedError

    def output_modes(self, capabilities: int | None) -> dict[str, bool]:
        """Which of offboard's output modes this stack takes."""
        return {m: self.mode_refusal(m, capabilities) is None for m in ("thrust-torque", "rates", "attitude")}

    def preflight(self, values: dict[str, float | None], mode: str) -> Preflight:
        """What the values of :attr:`params` (None: not served) mean for a flight in output ``mode``."""
        return Preflight()

    def preflight_fixes(self, values: dict[str, float | None]) -> dict[str, float]:
        """The parameter values that would make :meth:`preflight` accept ``values`` (what
        ``--set-guid-options`` writes)."""
        return {}

    def readiness(self, values: dict[str, float | None]) -> tuple[list[str], list[str]]:
        """offboard check's (problems, notes) from the :attr:`params` values (None: not served)."""
        return [], []
