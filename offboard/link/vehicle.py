"""Who the vehicle is and what it says about itself: its system and component id, the address
taken for it (UDP), and the status its HEARTBEAT, EXTENDED_SYS_STATE and STATUSTEXT give.

The receive path hands each good frame to :meth:`VehicleTracker.admit` (UDP: is it from the
address taken for the vehicle?) and :meth:`VehicleTracker.track`; the flight code reads
:meth:`VehicleTracker.status` every step (decoded once per HEARTBEAT).
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from .interface import VehicleStatus
from .px4 import MAV_AUTOPILOT_INVALID, MODE_FLAG_SAFETY_ARMED
from .stacks import flight_stack
from .trust import PeerAdmission, coherent_state

# HEARTBEAT types that are not a vehicle: GCS, onboard controller, gimbal, ADSB, camera...
NOT_A_VEHICLE_TYPES = frozenset({6, 18, 26, 27, 30, 31})
# What the vehicle says about itself when asked (MAV_CMD_REQUEST_MESSAGE), kept as it comes.
ABOUT_MESSAGES = frozenset({"AUTOPILOT_VERSION", "COMPONENT_METADATA", "COMPONENT_INFORMATION"})


class VehicleTracker:
    """The vehicle's ids (``target_system``/``target_component``: None until known) and status."""

    def __init__(self, counters, target_system: int | None = None, target_component: int | None = None):
        self.counters = counters
        self.target_system = target_system
        self.target_component = target_component
        # Which UDP address is the vehicle (offboard.link.trust.PeerAdmission); None where the
        # link has one peer by construction (serial, TCP) or signing decides.
        self.admission: PeerAdmission | None = None
        self.event_handlers: list[Callable] = []   # called with each EVENT / CURRENT_EVENT_SEQUENCE from the vehicle
        self.heard = threading.Event()             # set at the vehicle's first HEARTBEAT
        self._status_lock = threading.Lock()
        self._last_hb = None
        self._last_hb_t = 0.0
        self._status_cache: tuple | None = None
        self._landed_state: int | None = None
        self._last_text = ""
        self._vehicle_signs = False
        # The newest of each message the vehicle sends about itself once, on request.
        self._about: dict[str, object] = {}
        self._about_cond = threading.Condition()

    def from_vehicle(self, msg) -> bool:
        """Whether ``msg`` comes from the vehicle's system and component."""
        return (self.target_system is not None and msg.get_srcSystem() == self.target_system
                and msg.get_srcComponent() == self.target_component)

    def admit(self, msg, framer) -> bool:
        """Whether a frame comes from the address taken for the vehicle; before one is (or once
        it went quiet), the frame is evidence for :class:`PeerAdmission`, and the frame that makes
        an address the vehicle's goes on. ``framer`` (offboard.link.datagram.DatagramFramer) says
        where the frame came from."""
        adm, addr = self.admission, framer.addr
        if addr == adm.vehicle and not framer.vehicle_quiet():
            return True
        if addr == adm.vehicle:
            adm.vehicle = None          # quiet: it may come back from another address
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.type in NOT_A_VEHICLE_TYPES or msg.autopilot == MAV_AUTOPILOT_INVALID or msg.get_srcSystem() == 0:
                return False
            adm.heartbeat(addr, msg)
        else:
            ok = coherent_state(msg)
            if ok is not None:
                adm.state(addr, msg, ok)
        taken = adm.decide(addr)
        if taken is None:
            self.counters.unadmitted += 1
            return False
        self.target_system, self.target_component = taken.system_id, taken.component_id
        if t != "HEARTBEAT" and taken.last_heartbeat is not None:
            self.track(taken.last_heartbeat)      # the status from its newest HEARTBEAT
        return True

    def track(self, msg) -> None:
        """Take what a frame from the vehicle says (a HEARTBEAT names the vehicle where nothing
        else did: serial, TCP, a configured system id)."""
        t = msg.get_type()
        if t == "HEARTBEAT":
            if self.target_system is None:
                if msg.type in NOT_A_VEHICLE_TYPES or msg.autopilot == MAV_AUTOPILOT_INVALID:
                    return
                if msg.get_srcSystem() == 0:
                    return
                self.target_system = msg.get_srcSystem()
                self.target_component = msg.get_srcComponent()
            elif self.target_component is None and msg.get_srcSystem() == self.target_system:
                if msg.type in NOT_A_VEHICLE_TYPES:
                    return
                self.target_component = msg.get_srcComponent()
            if not self.from_vehicle(msg):
                return
            buf = msg.get_msgbuf()
            # MAVLink 2 frame (magic 0xFD) with MAVLINK_IFLAG_SIGNED in its incompat flags
            self._vehicle_signs = len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)
            with self._status_lock:
                self._last_hb, self._last_hb_t = msg, time.monotonic()
            self.heard.set()
        elif t == "EXTENDED_SYS_STATE" and msg.get_srcSystem() == self.target_system:
            self._landed_state = int(msg.landed_state)
        elif t == "STATUSTEXT" and msg.get_srcSystem() == self.target_system:
            self._last_text = str(msg.text).rstrip("\x00")
        elif t in ABOUT_MESSAGES and self.from_vehicle(msg):
            with self._about_cond:
                self._about[t] = msg
                self._about_cond.notify_all()
        elif t in ("EVENT", "CURRENT_EVENT_SEQUENCE") and self.from_vehicle(msg):
            for h in self.event_handlers:
                h(msg)

    def set_last_text(self, text: str) -> None:
        """What the vehicle said last in words (STATUSTEXT, or an EVENT put into words)."""
        self._last_text = text

    def about(self, msg_type: str):
        """The vehicle's last message ``msg_type`` of :data:`ABOUT_MESSAGES` (None: none yet)."""
        return self._about.get(msg_type)

    def wait_about(self, msg_type: str, timeout_s: float):
        """The vehicle's ``msg_type`` (one of :data:`ABOUT_MESSAGES`) once it has come, None after
        ``timeout_s``."""
        with self._about_cond:
            self._about_cond.wait_for(lambda: msg_type in self._about, timeout_s)
            return self._about.get(msg_type)

    def status(self) -> VehicleStatus | None:
        """The vehicle's last HEARTBEAT (and EXTENDED_SYS_STATE, STATUSTEXT), None before the first."""
        with self._status_lock:
            hb, t = self._last_hb, self._last_hb_t
        if hb is None:
            return None
        # The loop asks every step; decode each HEARTBEAT once (one tuple: atomic across threads).
        cache = self._status_cache
        if cache is None or cache[0] is not hb:
            cache = (hb, hb.get_srcSystem(), hb.get_srcComponent(),
                     flight_stack(int(hb.autopilot)).decode_mode(int(hb.custom_mode)),
                     bool(hb.base_mode & MODE_FLAG_SAFETY_ARMED), int(hb.system_status), int(hb.autopilot))
            self._status_cache = cache
        _, sysid, compid, mode, armed, system_status, autopilot = cache
        return VehicleStatus(sysid, compid, mode, armed, system_status, time.monotonic() - t,
                             self._landed_state, self._last_text, autopilot, self._vehicle_signs)
