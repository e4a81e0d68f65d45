"""Who the controller listens to: refusal reporting for the signing check and the peer filter,
and which UDP address is taken for the vehicle (:class:`PeerAdmission`).

The receive thread counts every frame it refuses (unsigned, bad signature, replayed, wrong peer,
garbage) in :class:`~offboard.link.LinkCounters`; :class:`RefusalReporter` turns growth in those
counters into one line at most every ``interval_s`` (s, monotonic clock), so a flood cannot flood
the log too. The key itself never appears in any message here.
"""
from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

REPORT_INTERVAL_S = 1.0


class RefusalReporter:
    """Calls ``notify(line)`` when refusals grew, at most once per ``interval_s``."""

    def __init__(self, counters, notify: Callable[[str], None] | None, interval_s: float = REPORT_INTERVAL_S,
                 clock=time.monotonic):
        self.counters = counters
        self.notify = notify
        self.interval_s = interval_s
        self._clock = clock
        self._last_t = -float("inf")
        self._last: dict[str, int] = {}
        self._lock = threading.Lock()
        self.lines_sent = 0

    def poke(self) -> None:
        """A frame was just refused: report if the last line is old enough (cheap otherwise)."""
        if self.notify is None:
            return
        now = self._clock()
        if now - self._last_t < self.interval_s:
            return
        self.flush(now)

    def flush(self, now: float | None = None) -> None:
        """Report what grew since the last line, whatever the interval (for the end of a run)."""
        if self.notify is None:
            return
        with self._lock:
            now = self._clock() if now is None else now
            totals = self.counters.refused()
            grew = {k: v - self._last.get(k, 0) for k, v in totals.items() if v > self._last.get(k, 0)}
            if not grew:
                return
            self._last, self._last_t = totals, now
            self.lines_sent += 1
        what = ", ".join(f"{k} +{n}" for k, n in grew.items())
        tot = ", ".join(f"{k} {v}" for k, v in totals.items() if v)
        try:
            self.notify(f"refused frames: {what} (totals: {tot})")
        except Exception:  # a broken log sink must not take the receive thread down
            pass

    def connect_hint(self) -> str:
        """Why no HEARTBEAT may have been taken, for the connect error (empty when no refusals)."""
        c = self.counters
        s = c.signing
        parts = []
        if s is not None and s.bad_signature:
            parts.append(f"; {s.bad_signature} frames had a bad signature: the vehicle signs with another "
                         "key (compare the key fingerprints both programs print)")
        if s is not None and s.unsigned:
            parts.append(f"; {s.unsigned} unsigned frames refused: the vehicle does not sign (start it with "
                         "the same --signing-key)")
        if s is not None and s.replayed:
            parts.append(f"; {s.replayed} replayed frames refused")
        if c.wrong_peer:
            parts.append(f"; {c.wrong_peer} frames from systems other than the configured vehicle ignored")
        return "".join(parts)


# --- which address is the vehicle (UDP) ----------------------------------------------------------

ADMIT_HEARTBEATS = 2       # vehicle HEARTBEATs from one address before it is taken for the vehicle
MAX_CANDIDATES = 64        # addresses remembered (the newest; a flood from many ports cannot grow it)
UNIT_QUATERNION_TOL = 0.1  # |q| within 1 +- this for an ATTITUDE_QUATERNION to be coherent
CLAIM_HOLD_S = 2.5         # s an address still claims its system after its last frame (HEARTBEAT 1 Hz)
# s an address is listened to, from its first HEARTBEAT, before it may be taken: longer than the
# 1 Hz HEARTBEAT period, so another vehicle claiming the same system has been heard by then
# (a sender with a fast HEARTBEAT is not taken before a real vehicle had its say).
ADMIT_WINDOW_S = 1.2


@dataclass
class Candidate:
    """What one source address sent while the vehicle was not yet known."""

    addr: tuple
    system_id: int
    component_id: int
    heartbeats: int = 0
    good_states: int = 0
    bad_states: int = 0            # NaN, infinity, a quaternion far from unit length
    last_heartbeat: Any = None
    last_t: float = 0.0            # s (monotonic) of its last HEARTBEAT or state
    first_t: float = 0.0           # s (monotonic) of its first HEARTBEAT

    @property
    def consistent(self) -> bool:
        """Enough HEARTBEATs, and whatever state it sent finite and coherent. State is not
        required: a flight stack may stream it only once asked (after connect)."""
        return self.heartbeats >= ADMIT_HEARTBEATS and self.bad_states == 0

    @property
    def claims(self) -> bool:
        """It looks like a vehicle so far: a HEARTBEAT, and no bad state."""
        return self.heartbeats >= 1 and self.bad_states == 0

    def describe(self) -> str:
        host, port = self.addr[:2]
        return (f"{host}:{port} (system {self.system_id}, {self.heartbeats} HEARTBEATs, "
                f"{self.good_states} good and {self.bad_states} bad state messages)")


def coherent_state(msg) -> bool | None:
    """Whether a state message is finite and coherent; None for a message that is not state."""
    t = msg.get_type()
    if t == "ATTITUDE_QUATERNION":
        v = (msg.q1, msg.q2, msg.q3, msg.q4, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not all(math.isfinite(x) for x in v):
            return False
        return abs(math.sqrt(sum(x * x for x in v[:4])) - 1.0) <= UNIT_QUATERNION_TOL
    if t == "LOCAL_POSITION_NED":
        return all(math.isfinite(x) for x in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
    if t == "ODOMETRY":
        v = (msg.x, msg.y, msg.z, *msg.q, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not all(math.isfinite(x) for x in v):
            return False
        return abs(math.sqrt(sum(x * x for x in msg.q)) - 1.0) <= UNIT_QUATERNION_TOL
    if t == "ATTITUDE":
        return all(math.isfinite(x) for x in (msg.roll, msg.pitch, msg.yaw, msg.rollspeed,
                                                 msg.pitchspeed, msg.yawspeed))
    return None


class PeerAdmission:
    """Which UDP address is the vehicle: one that sent :data:`ADMIT_HEARTBEATS` vehicle
    HEARTBEATs over at least :data:`ADMIT_WINDOW_S` and no state that is not finite and coherent (NaN, infinity, a quaternion far from
    unit length disqualify it for good), while no other address claims its system id (a
    HEARTBEAT and no bad state). Two consistent addresses claiming one system are
    reported (``notify``, once) and neither is taken until the user names one
    (``vehicle_address``, ``--vehicle-address HOST:PORT``: no other address is ever a candidate)
    or signing decides (a signed link takes no unsigned frame)."""

    def __init__(self, notify: Callable[[str], None] | None = None, target_system: int | None = None,
                 clock=time.monotonic, vehicle_address: tuple[str, int] | None = None):
        self.notify = notify
        self._clock = clock
        self.target_system = target_system
        self.named = tuple(vehicle_address) if vehicle_address is not None else None
        self.ignored = 0                           # frames from other addresses than the named one
        self.candidates: OrderedDict[tuple, Candidate] = OrderedDict()
        self.vehicle: tuple | None = None          # the admitted address
        self.rivals: tuple[tuple, ...] = ()
        self._said_rivals: set = set()

    def _candidate(self, addr, msg) -> Candidate | None:
        if self.named is not None and tuple(addr[:2]) != self.named:
            self.ignored += 1
            return None
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self.target_system is not None and sysid != self.target_system:
            return None
        c = self.candidates.get(addr)
        if c is None or (c.system_id, c.component_id) != (sysid, compid):
            if len(self.candidates) >= MAX_CANDIDATES:
                self.candidates.popitem(last=False)
            c = self.candidates[addr] = Candidate(addr, sysid, compid)
        return c

    def heartbeat(self, addr, msg) -> None:
        c = self._candidate(addr, msg)
        if c is not None:
            c.last_t = self._clock()
            if not c.heartbeats:
                c.first_t = c.last_t
            c.heartbeats += 1
            c.last_heartbeat = msg

    def state(self, addr, msg, ok: bool) -> None:
        c = self.candidates.get(addr)       # state before any HEARTBEAT from there says nothing
        if c is None or (c.system_id, c.component_id) != (msg.get_srcSystem(), msg.get_srcComponent()):
            return
        c.last_t = self._clock()
        if ok:
            c.good_states += 1
        else:
            c.bad_states += 1

    def decide(self, addr) -> Candidate | None:
        """The candidate at ``addr`` if it is now to be taken for the vehicle (rivals reported)."""
        c = self.candidates.get(addr)
        if c is None or not c.consistent:
            return None
        now = self._clock()
        if self.named is not None:
            self.vehicle = addr             # the user named it: nobody else is a candidate
            return c
        if now - c.first_t < ADMIT_WINDOW_S:
            return None
        # A sender gone quiet (a vehicle that restarted on another port) claims nothing any more.
        rivals = tuple(o.addr for o in self.candidates.values()
                       if o.addr != addr and o.system_id == c.system_id and o.claims
                       and now - o.last_t < CLAIM_HOLD_S)
        if rivals:
            self.rivals = (addr, *rivals)
            key = frozenset(self.rivals)
            if key not in self._said_rivals and self.notify is not None:
                self._said_rivals.add(key)
                names = ", ".join(f"{a[0]}:{a[1]}" for a in self.rivals)
                self.notify(f"{len(self.rivals)} addresses claim to be system {c.system_id}: {names}; "
                            "none is taken for the vehicle (name it with --vehicle-address HOST:PORT, "
                            "or sign the link with --signing-key)")
            return None
        self.vehicle = addr
        self.rivals = ()
        return c

    def hint(self) -> str:
        """For the connect error: who was heard and why none was taken."""
        if self.rivals:
            names = ", ".join(f"{a[0]}:{a[1]}" for a in self.rivals)
            return (f"; several addresses claim the same system ({names}): none was taken (name the "
                    "vehicle with --vehicle-address HOST:PORT, or sign the link)")
        heard = sorted(self.candidates.values(), key=lambda c: -c.heartbeats)[:3]
        if self.named is not None and not heard:
            return (f"; only {self.named[0]}:{self.named[1]} (--vehicle-address) is taken for the vehicle, "
                    f"and no vehicle HEARTBEAT came from there ({self.ignored} frames from other addresses ignored)")
        if not heard:
            return ""
        return (f"; heard HEARTBEATs, but no address sent {ADMIT_HEARTBEATS} of them with only finite, "
                "coherent state: " + "; ".join(c.describe() for c in heard))
