"""The simulated flight stack behaving like ArduCopter in GUIDED_NOGPS (``sim-bridge
--flight-stack ardupilot``), on the same plant, estimator and inner loops as the PX4-like one.

What differs from :class:`~sim_bridge.flight_stack.FlightStack`, as the real ArduCopter SITL was
seen to do (the README beside its run-copter; offboard.link.ardupilot is the controller's side):

- HEARTBEAT autopilot 3; custom_mode is the Copter mode number (STABILIZE 0, LOITER 5, RTL 6,
  LAND 9, GUIDED_NOGPS 20); DO_SET_MODE param2 is that number. Internally the PX4-like modes run:
  GUIDED_NOGPS is the offboard mode, LAND the land mode.
- GUIDED_NOGPS is taken on the ground, without setpoints, and arms there; arming before the
  estimator is ready is FAILED with a "PreArm:" STATUSTEXT, as ArduCopter answers.
- SET_ATTITUDE_TARGET only: type_mask 7 (attitude) or 128 (three rates), or 0 (attitude with rate
  feed-forward); rates all given or all ignored, the throttle-ignore bit (64) rejected.
  No SET_ACTUATOR_CONTROL_TARGET, no SET_POSITION_TARGET_LOCAL_NED (GUIDED_NOGPS ignores it).
- ``thrust``: with GUID_OPTIONS bit 3 clear, a climb rate (0.5 hold, 1 WPNAV_SPEED_UP, 0
  WPNAV_SPEED_DN); with it set, normalised collective thrust, divided by cos(tilt) (angle boost,
  ATC_ANGLE_BOOST).
- No setpoint for GUID_TIMEOUT s: level (its heading kept), climb rate 0; no mode change.
- Parameters are served cast to float (not bytewise), MOT_THST_HOVER the vehicle file's hover
  fraction.
"""
from __future__ import annotations

import math

from .flight_stack import (ACCEPTED, DENIED, FAILED, SEV_CRITICAL, SEV_WARNING, UNSUPPORTED, FlightStack,
                           SetpointError, _yaw_of)

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
# Copter mode numbers and the PX4-like internal mode each runs as.
COPTER_MODES = {0: "POSCTL", 5: "AUTO.LOITER", 6: "AUTO.RTL", 9: "AUTO.LAND", 20: "OFFBOARD"}
COPTER_NUMBER = {v: k for k, v in COPTER_MODES.items()}
GUID_OPTIONS_THRUST = 8
# ArduCopter's defaults for what the simulation reads (its parameter names).
COPTER_PARAMS = {"GUID_OPTIONS": 0.0, "GUID_TIMEOUT": 3.0, "MOT_THST_EXPO": 0.65, "ATC_ANGLE_BOOST": 1.0,
                 "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0, "DISARM_DELAY": 10.0, "FS_GCS_ENABLE": 0.0}
CLIMB_GAIN_PER_S = 3.0          # 1/s: the vertical speed loop of the climb-rate meaning (ArduPilot's PSC_VELZ_P is 5)
MIN_COS_TILT = 0.1              # ArduPilot's angle boost stops at 1 / 0.1


class ArduCopterStack(FlightStack):
    """The PX4-like stack with ArduCopter's numbers and GUIDED_NOGPS rules (module docstring)."""

    autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    reverts_mode_on_disarm = False        # ArduCopter stays in LAND after it disarms there
    hover_thrust_param = None                 # MOT_THST_HOVER, set in __init__

    def __init__(self, vehicle, params: dict[str, float] | None = None, **kw):
        ours = dict(COPTER_PARAMS)
        ours["MOT_THST_HOVER"] = 0.0          # set below from the nominal vehicle
        ours.update(params or {})
        super().__init__(vehicle, ours, **kw)
        if not params or "MOT_THST_HOVER" not in params:
            self.params["MOT_THST_HOVER"] = round(self.ctl.mass_kg * self.ctl.g / self.ctl.max_collective_n, 4)
        self.params["COM_DISARM_PRFLT"] = self.params["DISARM_DELAY"]
        self.mode = "POSCTL"                  # STABILIZE at boot

    # --- what it says -----------------------------------------------------------------------
    def custom_mode(self) -> int:
        return COPTER_NUMBER.get(self.mode, 0)

    def bytewise(self, name: str) -> bool:
        return False                          # ArduPilot casts integer parameters to float

    # --- commands ---------------------------------------------------------------------------
    def command_set_mode(self, base_mode: float, main: float, sub: float) -> int:
        if not (int(base_mode) & 1):
            return UNSUPPORTED
        number = int(main) if math.isfinite(main) else -1
        mode = COPTER_MODES.get(number)
        if mode is None:
            self.note(SEV_WARNING, f"Mode change to {number} failed")
            return DENIED
        self.failsafe = False
        self.failsafe_hold_until = None
        self._user_mode(mode)
        return ACCEPTED

    def command_arm(self, arm: bool, force: bool) -> int:
        """Arming in GUIDED_NOGPS needs no setpoint stream (PX4's OFFBOARD does)."""
        if not arm or self.armed:
            return super().command_arm(arm, force)
        if not force and (self.crashed or not self.estimator_ready):
            self.note(SEV_CRITICAL, "PreArm: EKF attitude is bad" if not self.estimator_ready else "PreArm: crashed")
            return FAILED
        self._arm()
        return ACCEPTED

    def set_param(self, name: str, value: float) -> bool:
        if name in COPTER_PARAMS or name == "MOT_THST_HOVER":
            if not math.isfinite(value) or value < 0:
                return False
            self.params[name] = float(value)
            return True
        return super().set_param(name, value)

    # --- setpoints --------------------------------------------------------------------------
    def screen_setpoint(self, message: str, type_mask: int) -> None:
        if message != "SET_ATTITUDE_TARGET":
            raise SetpointError("bad_setpoint", f"GUIDED_NOGPS takes SET_ATTITUDE_TARGET only, not {message}")
        rates_ignored = type_mask & 7
        if rates_ignored not in (0, 7):
            raise SetpointError("bad_setpoint", f"type_mask {type_mask}: body rates all given or all ignored")
        if type_mask & 64:
            raise SetpointError("bad_setpoint", f"type_mask {type_mask}: thrust cannot be ignored")
        if type_mask & 128 and rates_ignored:
            raise SetpointError("bad_setpoint", f"type_mask {type_mask}: neither attitude nor rates")

    # --- the periodic part ------------------------------------------------------------------
    def _offboard_lost(self) -> None:
        """No mode change when setpoints stop: GUIDED_NOGPS's own timeout (see _control)."""

    def _control(self, est) -> list[float]:
        if self.mode != "OFFBOARD" or self.offboard_sp is None:
            return super()._control(est)
        ctl, p, sp = self.ctl, self.params, self.offboard_sp
        timed_out = self.t_s - self.last_sp_t > p["GUID_TIMEOUT"]
        use_thrust = bool(int(p["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST) and not timed_out
        # ArduCopter's ground handling: on the ground with no climb asked, motors at idle.
        if self.landed and (sp.thrust <= 0.0 if use_thrust else timed_out or sp.thrust <= 0.5):
            self.out.thrust_norm = 0.0
            return [0.0] * len(self.out.rotors_n)
        q = (est.qw, est.qx, est.qy, est.qz)
        cos_tilt = max(MIN_COS_TILT, 1.0 - 2.0 * (est.qx * est.qx + est.qy * est.qy))
        if timed_out:
            yaw = _yaw_of(q)
            q_sp, ff = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)), (0.0, 0.0, 0.0)
            rates = ctl.rates_from_attitude(est, q_sp, ff)
        elif sp.kind == "rates":
            q_sp, rates = self.out.quat_sp, sp.rates_rad_s
        else:
            q_sp = sp.quat
            rates = ctl.rates_from_attitude(est, sp.quat, sp.rates_rad_s)
        if use_thrust:
            boost = 1.0 / cos_tilt if p["ATC_ANGLE_BOOST"] else 1.0
            thrust_n = sp.thrust * ctl.max_collective_n * boost
        else:
            climb = 0.0 if timed_out else (sp.thrust - 0.5) * 2.0 * (
                p["WPNAV_SPEED_UP"] if sp.thrust > 0.5 else p["WPNAV_SPEED_DN"]) / 100.0
            accel_up = CLIMB_GAIN_PER_S * (climb + est.vd_m_s)
            thrust_n = ctl.mass_kg * (ctl.g + accel_up) / cos_tilt
        thrust_n = min(max(thrust_n, 0.0), ctl.max_collective_n)
        self.out.quat_sp, self.out.rates_sp = q_sp, rates
        self.out.thrust_norm = thrust_n / ctl.max_collective_n
        M = ctl.torque_from_rates(est, rates, freeze_i=self.landed)
        return ctl.mix(thrust_n, M)
