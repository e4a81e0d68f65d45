"""The simulator process: plant + estimate + flight stack behind MAVLink endpoints, on a clock.

One thread, one loop: read every pending datagram (decode, count the bad, handle the good),
advance the physics to where the clock says (real time x speed) or by one step per setpoint
(lockstep), send whatever streams are due, report status once a wall second.
"""
from __future__ import annotations

import json
import math
import select
from dataclasses import dataclass
from pathlib import Path

from . import telemetry as tm
from .clock import Clock
from .flight_stack import (ACCEPTED, DENIED, FORCE_MAGIC, SEV_WARNING, TEMPORARILY_REJECTED,
                           UNSUPPORTED, FlightStack, SetpointError, parse_actuator_target,
                           parse_attitude_target, parse_position_target)
from .mavlink_endpoints import (LOCKSTEP_STATE, WALL_STREAMS, BadInputCounters, Endpoint, mavlink as M)
from .plant import Estimator, Plant
from .sim_config import SimConfig, estimate_params, plant_params
from .trust import REQUEST_ONLY_COMMANDS, TrustGate, refused_counts

INT32_MAX = 2**31 - 1

SETPOINT_TYPES = frozenset({"SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"})
# In lockstep, state is also sent at this wall-clock rate while no setpoints come.
LOCKSTEP_IDLE_HZ = 10.0
LOCKSTEP_IDLE_AFTER_S = 0.1


@dataclass
class Status:
    """One status report (what --json-status prints)."""

    t_sim_s: float
    t_wall_s: float
    mode: str
    armed: bool
    position_ned_m: list
    velocity_ned_m_s: list
    setpoint_rate_hz: float
    realtime_factor: float
    landed: bool
    crashed: bool
    failsafe: bool
    bad_input: dict
    physics_steps: int
    refused: dict

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def line(self) -> str:
        n, e, d = self.position_ned_m
        flags = "".join([" CRASHED" if self.crashed else "", " FAILSAFE" if self.failsafe else "",
                         " landed" if self.landed else " in-air"])
        return (f"t={self.t_sim_s:8.2f}s {self.mode:<12} {'ARMED   ' if self.armed else 'disarmed'} "
                f"ned=({n:+7.2f},{e:+7.2f},{d:+7.2f}) m  sp={self.setpoint_rate_hz:5.1f} Hz  "
                f"rtf={self.realtime_factor:5.2f}  bad={self.bad_input['total']} "
                f"refused={self.refused['total']}{flags}")


class SimBridge:
    def __init__(self, cfg, sim: SimConfig, endpoints: list[Endpoint], clock: Clock, seed: int = 0,
                 sysid: int = 1, compid: int = 1, log_dir: str | Path | None = None,
                 peer_sysid: int | None = None, peer_compid: int | None = None,
                 flight_stack: type[FlightStack] = FlightStack):
        """Endpoints signed beforehand (trust.sign_endpoints) make the bridge require signatures.
        ``flight_stack``: the stack it behaves as (PX4-like, or sim_bridge.ardupilot_stack's)."""
        self.cfg = cfg
        self.sim = sim
        self.endpoints = endpoints
        self.clock = clock
        self.sysid, self.compid = sysid, compid
        self.plant = Plant(plant_params(cfg.vehicle, sim), seed=seed)
        self.estimator = Estimator(estimate_params(sim), seed=seed)
        params = dict(sim.params)
        params.setdefault("SIM_EST_SETTLE_T", sim.estimator_settle_s)
        lim = cfg.controller
        self.fs = flight_stack(cfg.vehicle, params, control_rate_hz=sim.control_rate_hz,
                              max_tilt_rad=math.radians(lim.max_tilt_deg),
                              max_rate_rad_s=math.radians(lim.max_rate_dps))
        self.home = tm.Home(sim.home_lat_deg, sim.home_lon_deg, sim.home_alt_m)
        self.steps_per_tick = max(1, int(round(sim.physics_rate_hz / sim.control_rate_hz)))
        self.lockstep_steps = max(1, int(round(clock.step_s * sim.physics_rate_hz)))
        self.bad = BadInputCounters()
        self.trust = TrustGate(sysid, compid, signing=any(ep.signing is not None for ep in endpoints),
                               peer_sysid=peer_sysid, peer_compid=peer_compid)
        self._refused_warned_total = 0
        # --forward (PX4's MAV_x_FORWARD): frames not for this vehicle alone go to the other endpoints.
        self.forwarding = False
        self.forwarded = 0
        self.est = self.estimator.update(self.plant.snapshot())
        self._phase = 0
        self.setpoints_received = 0
        self._sp_count_at_status = 0
        self._last_status_wall = 0.0
        self._bad_warned_total = 0
        self._bad_warned_wall = -10.0
        self._last_sp_wall: dict[int, float] = {}
        self._idle_next_wall = 0.0
        self._next_due = {"wall": -math.inf, "sim": -math.inf}
        self.last_status: Status | None = None
        self.stopping = False
        self._log_state = self._log_events = None
        if log_dir is not None:
            d = Path(log_dir)
            d.mkdir(parents=True, exist_ok=True)
            self._log_state = open(d / "state.csv", "w", buffering=1 << 16)
            self._log_state.write("t_s,north_m,east_m,down_m,vn_m_s,ve_m_s,vd_m_s,qw,qx,qy,qz,"
                                  "p_rad_s,q_rad_s,r_rad_s,mode,armed\n")
            self._log_events = open(d / "events.jsonl", "w", buffering=1)
        self.builders = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: lambda: tm.sys_status(self.fs.estimator_ready, self.fs.crashed,
                                                               self.sim.battery_cells, self._battery_pct(), 100),
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda: tm.extended_sys_state(self.fs.landed_state()),
            M.MAVLINK_MSG_ID_ATTITUDE: lambda: tm.attitude(self.est),
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: lambda: tm.attitude_quaternion(self.est),
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda: tm.local_position_ned(self.est),
            M.MAVLINK_MSG_ID_ODOMETRY: lambda: tm.odometry(self.est),
            M.MAVLINK_MSG_ID_HIGHRES_IMU: lambda: tm.highres_imu(self.est, self.home),
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: lambda: tm.global_position_int(self.est, self.home),
            M.MAVLINK_MSG_ID_GPS_RAW_INT: lambda: tm.gps_raw_int(self.est, self.home),
            M.MAVLINK_MSG_ID_VFR_HUD: lambda: tm.vfr_hud(self.est, self.home, self.fs.out.thrust_norm),
            M.MAVLINK_MSG_ID_ATTITUDE_TARGET: lambda: tm.attitude_target(self.plant.t_s, self.fs.out),
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: lambda: tm.position_target_local_ned(self.plant.t_s,
                                                                                             self.fs.out),
            M.MAVLINK_MSG_ID_BATTERY_STATUS: lambda: tm.battery_status(self.sim.battery_cells, self._battery_pct()),
            M.MAVLINK_MSG_ID_HOME_POSITION: lambda: tm.home_position(self.home, self.plant.t_s),
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda: tm.autopilot_version(self.sysid),
        }
        self.fs.estimator_ready = self._estimator_ready()

    # --- small state ------------------------------------------------------------------------
    def _battery_pct(self) -> int:
        return max(5, 100 - int(self.plant.t_s / 60.0))

    def _heartbeat(self):
        return tm.M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, self.fs.autopilot, self.fs.base_mode(),
                                              self.fs.custom_mode(), self.fs.system_status(), 3)

    def _estimator_ready(self) -> bool:
        # Lockstep: sim time stands still until setpoints come, so the settling is on the wall clock.
        t = self.clock.wall_s() if self.clock.lockstep else max(self.plant.t_s, 0.0)
        return t >= self.fs.params["SIM_EST_SETTLE_T"]

    # --- physics ----------------------------------------------------------------------------
    def advance(self, n_steps: int, restart_period: bool = False) -> None:
        """n physics steps; the flight stack runs at the start of each control period and the
        estimate is sampled at its end. ``restart_period`` starts a new control period now
        (lockstep: a new setpoint acts at once); the estimate is then also sampled at the end
        of the n steps, so the state sent after a lockstep step is that step's."""
        plant, fs, spt = self.plant, self.fs, self.steps_per_tick
        if restart_period:
            self._phase = 0
        for _ in range(n_steps):
            if self._phase == 0:
                fs.estimator_ready = self._estimator_ready()
                plant.set_rotor_commands(fs.tick(self.est, plant.on_ground, plant.crashed))
                if self._log_state is not None:
                    self._log_row()
            plant.step()
            self._phase += 1
            if self._phase == spt:
                self._phase = 0
                self.est = self.estimator.update(plant.snapshot())
        if restart_period and self._phase != 0:
            self.est = self.estimator.update(plant.snapshot())

    def _log_row(self) -> None:
        p = self.plant
        self._log_state.write(
            f"{p.t_s!r},{p.pn!r},{p.pe!r},{p.pd!r},{p.vn!r},{p.ve!r},{p.vd!r},{p.qw!r},{p.qx!r},{p.qy!r},"
            f"{p.qz!r},{p.p!r},{p.q!r},{p.r!r},{self.fs.mode},{int(self.fs.armed)}\n")

    # --- sending ----------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for ep in self.endpoints:
            ep.send(msg)

    def send_streams(self, wall_s: float, sim_s: float, wall_only: bool) -> None:
        """Send every stream that is due: the wall-clock ones (``wall_only``) or those on sim time.

        In lockstep every stream runs on the wall clock, except the per-step state."""
        lockstep = self.clock.lockstep
        key = "wall" if wall_only else "sim"
        if (wall_s if wall_only else sim_s) < self._next_due[key]:
            return
        cache: dict[int, object] = {}
        soonest = math.inf
        for ep in self.endpoints:
            for mid in ep.intervals_s:
                on_wall = lockstep or mid in WALL_STREAMS
                if wall_only != on_wall or (lockstep and mid in LOCKSTEP_STATE):
                    continue
                if ep.due(mid, wall_s if on_wall else sim_s):
                    msg = cache.get(mid)
                    if msg is None:
                        msg = cache[mid] = self.builders[mid]()
                    ep.send(msg)
                nd = ep.next_due.get(mid)
                if nd is not None and nd < soonest:
                    soonest = nd
        self._next_due[key] = soonest

    def streams_changed(self) -> None:
        """An interval changed: look at every stream again on the next pass."""
        self._next_due = {"wall": -math.inf, "sim": -math.inf}

    def send_lockstep_idle_state(self, wall_s: float) -> None:
        """Lockstep with no setpoints coming: state at a slow wall rate, sim time unchanged."""
        if wall_s < self._idle_next_wall:
            return
        self._idle_next_wall = wall_s + 1.0 / LOCKSTEP_IDLE_HZ
        msgs = None
        for ep in self.endpoints:
            if wall_s - self._last_sp_wall.get(id(ep), -1e9) < LOCKSTEP_IDLE_AFTER_S:
                continue  # this peer gets state after every step
            if msgs is None:
                msgs = [self.builders[mid]() for mid in (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                                        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                                        M.MAVLINK_MSG_ID_ATTITUDE)]
            for msg in msgs:
                ep.send(msg)

    def send_step_state(self, ep: Endpoint) -> None:
        for mid in LOCKSTEP_STATE:
            ep.send(self.builders[mid]())

    def flush_events(self, wall_s: float) -> None:
        for severity, text in self.fs.events:
            self.broadcast(tm.statustext(severity, text))
            self._event({"t_sim_s": self.plant.t_s, "severity": severity, "text": text})
        self.fs.events.clear()
        if wall_s - self._bad_warned_wall < 1.0:
            return
        # One warning a second at most, for bad input and refused frames together.
        total = self.bad.total
        refused = self.refused()
        parts, log = [], []
        if total > self._bad_warned_total:
            parts.append(f"Bad input dropped: {total - self._bad_warned_total}")
            log.append("bad input: " + ", ".join(f"{k} {v}" for k, v in self.bad.counts.items() if v))
        if refused["total"] > self._refused_warned_total:
            new = refused["total"] - self._refused_warned_total
            kinds = ", ".join(f"{k} {refused[k]}" for k in ("unsigned", "bad_signature", "replayed", "wrong_peer")
                              if refused[k])
            parts.append(f"Refused {new} (total {kinds})")
            log.append("refused: " + kinds)
        if parts:
            self.broadcast(tm.statustext(SEV_WARNING, "; ".join(parts)[:50]))
            self._event({"t_sim_s": self.plant.t_s, "severity": SEV_WARNING, "text": "; ".join(log)})
            self._bad_warned_total, self._refused_warned_total = total, refused["total"]
            self._bad_warned_wall = wall_s

    def refused(self) -> dict:
        """Frames refused by kind (unsigned, bad_signature, replayed, wrong_peer), total, signed_ok."""
        return refused_counts(self.trust, [ep.signing for ep in self.endpoints])

    def _event(self, d: dict) -> None:
        if self._log_events is not None:
            self._log_events.write(json.dumps(d) + "\n")

    # --- receiving --------------------------------------------------------------------------
    def poll(self, timeout_s: float) -> int:
        """Wait up to timeout_s for datagrams; handle all that are pending. Returns how many."""
        socks = [ep.sock for ep in self.endpoints]
        try:
            readable, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return 0
        n = 0
        lockstep, wall_s = self.clock.lockstep, self.clock.wall_s
        for ep in self.endpoints:
            if ep.sock not in readable:
                continue
            for _ in range(500):
                data = ep.recv_datagram()
                if data is None:
                    break
                n += 1
                for msg in ep.decode(data, self.bad):
                    if self.forwarding and self.forward(ep, msg):
                        continue
                    try:
                        self.handle(ep, msg)
                    except Exception as exc:  # noqa: BLE001 - one bad message never stops the vehicle
                        self.bad.add("malformed")
                        self._event({"t_sim_s": self.plant.t_s, "error": f"{msg.get_type()}: {exc!r}"})
                # Lockstep steps on each setpoint, and a peer that answers each state at once keeps
                # this socket from ever running dry: on a busy machine 500 steps took seconds, and
                # the HEARTBEAT (a wall-clock stream, sent by the caller) went quiet that long while
                # the state flowed. Back to the caller as soon as a wall-clock stream is due.
                if lockstep and wall_s() >= self._next_due["wall"]:
                    break
        return n

    def forward(self, ep: Endpoint, msg) -> bool:
        """PX4's forwarding (Mavlink::forward_message): a frame with no target, a broadcast one,
        or one for another system or component goes out as it came (its signature too) on every
        other endpoint. True when it was for someone else only (not to be handled here)."""
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", 0)
        if ts == self.sysid and tc == self.compid:
            return False
        buf = bytes(msg.get_msgbuf())
        for other in self.endpoints:
            if other is not ep:
                other.link.write(buf)
                self.forwarded += 1
        return ts is not None and (ts not in (0, self.sysid) or tc not in (0, self.compid))

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self.bad.add("wrong_target")
            return False
        return True

    def handle(self, ep: Endpoint, msg) -> None:
        t = msg.get_type()
        if t in SETPOINT_TYPES:
            if self._for_us(msg) and self.trust.may_act(msg) and self._may_steer(msg):
                self.handle_setpoint(ep, msg, t)
            return
        if t == "COMMAND_LONG" or t == "COMMAND_INT":
            if not self._for_us(msg):
                return
            if msg.command not in REQUEST_ONLY_COMMANDS and not self.trust.may_act(msg):
                self._ack(ep, msg, msg.command, DENIED)
                return
            if t == "COMMAND_LONG":
                p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            else:
                p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            self.handle_command(ep, msg, msg.command, p)
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                ep.send(M.MAVLink_timesync_message(int(self.plant.t_s * 1e9), msg.ts1))
        elif t == "PING":
            if msg.target_system == 0:
                ep.send(M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if self._for_us(msg) and (t != "PARAM_SET" or self.trust.may_act(msg)):
                self.handle_param(ep, msg, t)
        elif t in ("MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_REQUEST_INT",
                   "MISSION_REQUEST"):
            if self._for_us(msg) and (t not in ("MISSION_COUNT", "MISSION_CLEAR_ALL") or self.trust.may_act(msg)):
                self.handle_mission(ep, msg, t)
        # HEARTBEAT and anything else from peers: nothing to do.

    def _may_steer(self, msg) -> bool:
        # COM_OF_LOSS_T runs on sim time, except in lockstep where sim time waits for setpoints.
        t = self.clock.wall_s() if self.clock.lockstep else self.plant.t_s
        return self.trust.may_steer(msg, self.fs.mode == "OFFBOARD", t, self.fs.params["COM_OF_LOSS_T"])

    def handle_setpoint(self, ep: Endpoint, msg, t: str) -> None:
        now = self.plant.t_s
        fs = self.fs
        try:
            fs.screen_setpoint(t, getattr(msg, "type_mask", 0))
            if t == "SET_ATTITUDE_TARGET":
                sp = parse_attitude_target(msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate,
                                                                  msg.body_yaw_rate), msg.thrust,
                                           fs.offboard_sp, now)
            elif t == "SET_ACTUATOR_CONTROL_TARGET":
                sp = parse_actuator_target(msg.group_mlx, msg.controls, now)
            else:
                e = self.est
                sp = parse_position_target(msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                                           (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw,
                                           msg.yaw_rate, now, (e.north_m, e.east_m, e.down_m),
                                           e.euler_rad()[2])
        except SetpointError as err:
            self.bad.add(err.kind)
            sp = None
        if sp is not None:
            fs.accept_setpoint(sp)
            self.setpoints_received += 1
            self.trust.setpoint_accepted(msg, self.clock.wall_s() if self.clock.lockstep else now)
        if self.clock.lockstep:
            # Any setpoint for us moves time, valid or not: the vehicle flies on its last valid one.
            self.advance(self.lockstep_steps, restart_period=True)
            self._last_sp_wall[id(ep)] = self.clock.wall_s()
            self.send_step_state(ep)

    def _ack(self, ep: Endpoint, msg, command: int, result: int) -> None:
        ep.send(tm.command_ack(command, result, msg.get_srcSystem(), msg.get_srcComponent()))

    def handle_command(self, ep: Endpoint, msg, command: int, p) -> None:
        fs = self.fs
        fs.estimator_ready = self._estimator_ready()
        fs.t_s = self.plant.t_s
        result = UNSUPPORTED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if math.isfinite(p[0]) and p[0] in (0.0, 1.0):
                result = fs.command_arm(p[0] == 1.0, force=abs(p[1] - FORCE_MAGIC) < 0.5)
            else:
                result = DENIED
        elif command == M.MAV_CMD_DO_SET_MODE:
            result = fs.command_set_mode(p[0] if math.isfinite(p[0]) else 0, p[1], p[2])
        elif command == M.MAV_CMD_NAV_TAKEOFF:
            result = fs.command_takeoff(p[6], self.home.alt_m)
        elif command == M.MAV_CMD_NAV_LAND:
            result = fs.command_land()
        elif command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = fs.command_rtl()
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            if mid in self.builders and math.isfinite(p[1]):
                # Like PX4, a rate above what the vehicle streams is accepted and not achieved.
                ep.set_interval(mid, max(p[1], 1e6 / self.sim.max_stream_rate_hz) if p[1] > 0 else p[1])
                self.streams_changed()
                result = ACCEPTED
            else:
                result = DENIED if mid >= 0 else UNSUPPORTED
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            # MESSAGE_INTERVAL carries a uint16 id and an int32 interval: anything else from the
            # wire is refused rather than packed (a struct error would end the receive path).
            mid = int(p[0]) if math.isfinite(p[0]) and 0 <= p[0] <= 0xFFFF else -1
            if mid < 0:
                result = DENIED
            else:
                iv = ep.intervals_s.get(mid)
                ep.send(M.MAVLink_message_interval_message(
                    mid, -1 if iv is None else min(int(iv * 1e6), INT32_MAX)))
                result = ACCEPTED
        elif command == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            builder = self.builders.get(mid)
            if builder is not None:
                self._ack(ep, msg, command, ACCEPTED)
                ep.send(builder())
                return
            result = DENIED
        elif command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(ep, msg, command, ACCEPTED)
            ep.send(tm.autopilot_version(self.sysid))
            return
        elif command == M.MAV_CMD_GET_HOME_POSITION:
            self._ack(ep, msg, command, ACCEPTED)
            ep.send(tm.home_position(self.home, self.plant.t_s))
            return
        self._ack(ep, msg, command, result)
        if result == TEMPORARILY_REJECTED or result == DENIED:
            self._event({"t_sim_s": self.plant.t_s, "command": command, "result": result})

    def handle_param(self, ep: Endpoint, msg, t: str) -> None:
        names = sorted(self.fs.params)
        n = len(names)

        def send(name: str) -> None:
            ep.send(tm.param_value(name, self.fs.params[name], self.fs.bytewise(name), n, names.index(name)))

        if t == "PARAM_REQUEST_LIST":
            for name in names:
                send(name)
        elif t == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
            if msg.param_index >= 0 and msg.param_index < n:
                send(names[msg.param_index])
            elif name in self.fs.params:
                send(name)
        else:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
            if name not in self.fs.params:
                return  # PX4 stays silent; the client times out
            value = tm.decode_param(msg.param_value, msg.param_type) if self.fs.bytewise(name) else \
                float(msg.param_value)
            if not self.fs.set_param(name, value):
                self.bad.add("bad_setpoint")
            send(name)

    def handle_mission(self, ep: Endpoint, msg, t: str) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", 0)
        if t == "MISSION_REQUEST_LIST":
            ep.send(M.MAVLink_mission_count_message(*src, 0, mtype))
        elif t == "MISSION_CLEAR_ALL":
            ep.send(M.MAVLink_mission_ack_message(*src, M.MAV_MISSION_ACCEPTED, mtype))
        elif t == "MISSION_COUNT":
            res = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED
            ep.send(M.MAVLink_mission_ack_message(*src, res, mtype))
        else:
            ep.send(M.MAVLink_mission_ack_message(*src, M.MAV_MISSION_INVALID_SEQUENCE, mtype))

    # --- status -----------------------------------------------------------------------------
    def status(self, wall_s: float) -> Status:
        dt = wall_s - self._last_status_wall
        rate = (self.setpoints_received - self._sp_count_at_status) / dt if dt > 0 else 0.0
        self._sp_count_at_status, self._last_status_wall = self.setpoints_received, wall_s
        p = self.plant
        st = Status(
            t_sim_s=round(p.t_s, 6), t_wall_s=round(wall_s, 3), mode=self.fs.mode, armed=self.fs.armed,
            position_ned_m=[round(p.pn, 4), round(p.pe, 4), round(p.pd, 4)],
            velocity_ned_m_s=[round(p.vn, 4), round(p.ve, 4), round(p.vd, 4)],
            setpoint_rate_hz=round(rate, 2), realtime_factor=round(self.clock.sample_rate(wall_s, p.t_s), 3),
            landed=self.fs.landed, crashed=p.crashed, failsafe=self.fs.failsafe,
            bad_input=self.bad.as_dict(), physics_steps=p.steps, refused=self.refused())
        self.last_status = st
        self._event({"status": st.as_dict()})
        return st

    # --- the loop ---------------------------------------------------------------------------
    def run(self, on_status=None, duration_s: float | None = None) -> None:
        clock, plant = self.clock, self.plant
        chunk = self.steps_per_tick
        chunk_s = chunk * plant.dt_s
        clock.rebase(clock.wall_s(), plant.t_s)
        self._last_status_wall = clock.wall_s()
        next_status = clock.wall_s() + 1.0
        self.send_streams(clock.wall_s(), plant.t_s, wall_only=True)
        while not self.stopping:
            wall = clock.wall_s()
            if duration_s is not None and wall >= duration_s:
                break
            if clock.lockstep:
                self.poll(0.01)
                self.send_lockstep_idle_state(clock.wall_s())
            else:
                target = clock.target_sim_s(wall, plant.t_s)
                if target - plant.t_s >= chunk_s:
                    # Catch up in control periods, but listen to the network every few ms.
                    budget_end = wall + 0.003
                    while target - plant.t_s >= chunk_s:
                        self.advance(chunk)
                        self.send_streams(wall, plant.t_s, wall_only=False)
                        if clock.wall_s() >= budget_end:
                            break
                    self.poll(0.0)
                else:
                    wait = clock.wall_until_sim(wall, plant.t_s + chunk_s)
                    self.poll(min(max(wait, 0.0), 0.01))
            wall = clock.wall_s()
            self.fs.estimator_ready = self._estimator_ready()
            self.send_streams(wall, plant.t_s, wall_only=True)
            self.flush_events(wall)
            if wall >= next_status:
                next_status += 1.0
                if next_status < wall:
                    next_status = wall + 1.0
                st = self.status(wall)
                if on_status is not None:
                    on_status(st)

    def close(self) -> None:
        for f in (self._log_state, self._log_events):
            if f is not None:
                f.close()
        for ep in self.endpoints:
            ep.close()
