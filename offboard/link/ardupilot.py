"""ArduPilot's ArduCopter as a flight stack (offboard.link.stack): its mode numbers, the
GUIDED_NOGPS handshake, what it takes, its landing and failsafes, and its parameters.

What this is built on (ArduCopter 4.7.0-dev SITL, observed, as the README beside its run-copter records):

- HEARTBEAT autopilot 3 (ARDUPILOTMEGA); custom_mode is the Copter mode number; DO_SET_MODE with
  param1 = 1 (custom mode enabled), param2 = the number. Reasons come as STATUSTEXT.
- GUIDED_NOGPS is the mode that takes SET_ATTITUDE_TARGET alone, and arms in it: offboard
  switches to it on the ground, then arms. Arming is refused (COMMAND_ACK FAILED, "PreArm: ...")
  until its checks pass, about 24 s after boot: offboard retries until arm_timeout_s.
- It takes type_mask 7 (quaternion + thrust) and 128 (three body rates + thrust): what
  offboard.link.encode sends for --mode attitude and --mode rates. No thrust + torque or actuator
  setpoints from a companion.
- ``thrust`` is a climb rate unless GUID_OPTIONS bit 3 (8) is set; with it, normalised collective
  thrust, linear in force through MOT_THST_EXPO, hovering at MOT_THST_HOVER, divided by cos(tilt)
  (angle boost, ATC_ANGLE_BOOST) before the motors.
- No SET_ATTITUDE_TARGET for GUID_TIMEOUT s: it levels and holds its climb rate at 0. Until then
  it flies the last setpoint: in rates mode it keeps turning at the last body rates (a killed
  controller at 20 deg/s of roll: 58 deg of tilt and 1.2 m lost in the default 3 s, measured).
- LAND descends, detects the ground and disarms by itself.
"""
from __future__ import annotations

from dataclasses import dataclass

from .stack import FlightStack, Preflight, hover_thrust_from

MAV_AUTOPILOT_ARDUPILOTMEGA = 3

# ArduCopter's mode numbers (HEARTBEAT.custom_mode; ArduCopter/mode.h, enum class Mode::Number).
MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
              7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
              17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
              22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
              28: "TURTLE"}

# GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust (normalised), not a climb rate.
GUID_OPTIONS_THRUST = 8
# ACK results of an arm command while its pre-arm checks do not pass yet (they pass ~24 s after boot).
ACK_TEMPORARILY_REJECTED, ACK_FAILED = 1, 4
# In --mode rates a dead controller's last body rates keep turning the vehicle for GUID_TIMEOUT:
# longer than this (s) is warned about before arming.
RATES_GUID_TIMEOUT_S = 0.5


@dataclass(frozen=True)
class CopterMode:
    """An ArduCopter flight mode: its number (HEARTBEAT.custom_mode)."""

    number: int

    @property
    def custom_mode(self) -> int:
        return self.number

    @property
    def do_set_mode_params(self) -> tuple[float, float]:
        return float(self.number), 0.0

    @property
    def name(self) -> str:
        return MODE_NAMES.get(self.number, f"mode{self.number}")


STABILIZE, GUIDED, LOITER, LAND, GUIDED_NOGPS = (CopterMode(n) for n in (0, 4, 5, 9, 20))


def guid_options_refusal(guid_options: float | None) -> str | None:
    """Why a GUID_OPTIONS value (None: not served) is not fit for a state-feedback flight."""
    if guid_options is None:
        return ("ArduCopter did not serve GUID_OPTIONS: cannot tell whether it reads SET_ATTITUDE_TARGET's "
                "thrust as thrust or as a climb rate; not flying")
    if int(guid_options) & GUID_OPTIONS_THRUST:
        return None
    value = int(guid_options) | GUID_OPTIONS_THRUST
    return (f"ArduCopter's GUID_OPTIONS is {int(guid_options)}: with bit 3 clear it reads thrust as a climb "
            f"rate, not a thrust; set GUID_OPTIONS = {value} (bit 3, 'SetAttitudeTarget interprets Thrust as "
            f"Thrust') from the ground station (MAVProxy: param set GUID_OPTIONS {value}) or run with "
            "--set-guid-options")


class ArduCopterStack(FlightStack):
    """ArduCopter in GUIDED_NOGPS (see the module docstring)."""

    name = "ArduCopter"
    autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    offboard_mode = GUIDED_NOGPS
    land_mode = LAND
    hold_mode = LOITER
    mode_before_arming = True
    disarms_after_landing = True
    arm_not_yet_results = frozenset({ACK_TEMPORARILY_REJECTED, ACK_FAILED})
    params = {
        "GUID_OPTIONS": "bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, else a climb rate (needed)",
        "GUID_TIMEOUT": "s without setpoints before GUIDED_NOGPS levels and holds its climb rate at 0",
        "MOT_THST_HOVER": "normalised thrust that hovers (learned in flight with MOT_HOVER_LEARN)",
        "MOT_THST_EXPO": "thrust curve of the motors: the thrust demand is linear in force through it",
        "ATC_ANGLE_BOOST": "1: the collective is divided by cos(tilt) (offboard multiplies it back)",
        "DISARM_DELAY": "s armed on the ground at idle before it disarms by itself",
        "FS_GCS_ENABLE": "ground-station heartbeat loss failsafe (0 off)",
    }
    preflight_params = ("GUID_OPTIONS", "GUID_TIMEOUT", "MOT_THST_HOVER", "MOT_THST_EXPO", "ATC_ANGLE_BOOST")
    setpoint_loss = ("after GUID_TIMEOUT s without SET_ATTITUDE_TARGET, GUIDED_NOGPS levels and holds "
                     "its climb rate at 0")

    def decode_mode(self, custom_mode: int) -> CopterMode:
        return CopterMode(int(custom_mode))

    def mode_refusal(self, mode: str, capabilities: int | None, version: str = "",
                     autopilot: int | None = None) -> str | None:
        if mode == "thrust-torque":
            return (f"--mode thrust-torque sends SET_ACTUATOR_CONTROL_TARGET, and ArduCopter{' ' + version if version else ''} "
                    "takes no thrust + torque or actuator setpoints from a companion (GUIDED_NOGPS takes "
                    "SET_ATTITUDE_TARGET only); use --mode rates")
        return None

    def preflight(self, values: dict[str, float | None], mode: str) -> Preflight:
        refusal = guid_options_refusal(values.get("GUID_OPTIONS"))
        hover, hover_notes = hover_thrust_from("MOT_THST_HOVER", values.get("MOT_THST_HOVER"))
        notes = list(hover_notes)
        boost = values.get("ATC_ANGLE_BOOST")
        timeout = values.get("GUID_TIMEOUT")
        warnings = []
        if timeout is not None:
            notes.append(f"setpoint loss: after {timeout:g} s (GUID_TIMEOUT) ArduCopter levels and holds its climb rate at 0")
            if mode == "rates" and timeout > RATES_GUID_TIMEOUT_S:
                warnings.append(f"GUID_TIMEOUT is {timeout:g} s: should this controller die, ArduCopter keeps turning at "
                                f"its last body rates that long before it levels (3 s at 20 deg/s of roll: 58 deg, "
                                f"1.2 m lost from 2 m, measured on SITL); set GUID_TIMEOUT {RATES_GUID_TIMEOUT_S:g} "
                                "or fly --mode attitude")
        return Preflight(refusal=refusal, hover_thrust=hover, cancel_angle_boost=boost is None or boost != 0,
                         notes=tuple(notes), warnings=tuple(warnings))

    def preflight_fixes(self, values: dict[str, float | None]) -> dict[str, float]:
        g = values.get("GUID_OPTIONS")
        return {"GUID_OPTIONS": float(int(g) | GUID_OPTIONS_THRUST)} if g is not None and guid_options_refusal(g) else {}

    def readiness(self, values: dict[str, float | None]) -> tuple[list[str], list[str]]:
        problems, notes = [], []
        why = guid_options_refusal(values.get("GUID_OPTIONS"))
        if why:
            problems.append(why)
        if values.get("GUID_TIMEOUT") is not None:
            notes.append(f"setpoint loss: after {values['GUID_TIMEOUT']:g} s without setpoints (GUID_TIMEOUT) "
                         "GUIDED_NOGPS levels and holds its climb rate at 0")
        if values.get("MOT_THST_HOVER") is not None:
            notes.append(f"hover thrust {values['MOT_THST_HOVER']:.3f} (MOT_THST_HOVER): offboard maps newtons "
                         "to ArduPilot's normalised thrust through it")
        notes.append("offboard flies ArduCopter in GUIDED_NOGPS (SET_ATTITUDE_TARGET: --mode rates or attitude); "
                     "its LAND mode lands and disarms it")
        return problems, notes


ARDUCOPTER = ArduCopterStack()
