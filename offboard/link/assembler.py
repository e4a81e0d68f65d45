"""One state estimate from several MAVLink messages, each part with its arrival time.

Both link backends feed it (from their receive thread); the loop reads it. A state is *fresh*
for the loop when both its attitude and its position parts were updated since the loop last
used one: with one ATTITUDE_QUATERNION and one LOCAL_POSITION_NED per simulator step (lockstep)
that is exactly one control step per vehicle step, and no setpoint is ever computed twice from
the same measurement.

Clocks: ``t_local_s`` is this process's ``time.monotonic()``; ``vehicle_time_s`` is the
vehicle's ``time_boot_ms`` / 1000, which trajectories follow (so lockstep and ``--speed N`` work).
"""
from __future__ import annotations

import math
import threading
import time
from typing import NamedTuple

import numpy as np

from ..frames import euler_to_quat, quat_to_rot
from ..state import VehicleState
from .counters import LinkCounters

# ATTITUDE is used only while ATTITUDE_QUATERNION has not been seen for this long (s): both
# carry the same estimate and taking both would count one measurement twice.
PREFERRED_SOURCE_HOLD_S = 0.5
# A part older than the newest taken by less than this (s, vehicle clock) arrived out of order
# (a jittery or duplicating link) and is dropped; a bigger step back is a vehicle that rebooted.
REORDER_WINDOW_S = 1.0
MAV_FRAME_BODY_FRD = 12
_isfinite, _sqrt = math.isfinite, math.sqrt


class StateSample(NamedTuple):
    """A snapshot for the loop: the state (with ages filled), the vehicle clock, a freshness mark."""

    state: VehicleState
    vehicle_time_s: float
    mark: tuple[int, int]               # (attitude updates, position updates) so far

    def is_newer_than(self, mark: tuple[int, int] | None) -> bool:
        return mark is None or (self.mark[0] > mark[0] and self.mark[1] > mark[1])


class StateAssembler:
    """Thread-safe store of the latest attitude, rates, position and velocity."""

    def __init__(self, clock=time.monotonic, counters: LinkCounters | None = None):
        self._clock = clock
        # Where the messages dropped here are counted (rx_rejected, out_of_order): the link's own
        # counters, so that its snapshot and refusal reports see them as they happen.
        self.counters = counters if counters is not None else LinkCounters()
        # Feeding takes the plain lock (no Python-level Condition frames on the hot path) and
        # notifies only when a thread waits in wait_fresh (the MAVSDK backend's loop).
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._waiters = 0
        # Plain float tuples, as the state carries them.
        self._quat: tuple[float, float, float, float] | None = None
        self._rates = (0.0, 0.0, 0.0)
        self._pos: tuple[float, float, float] | None = None
        self._vel = (0.0, 0.0, 0.0)
        self._att_t = self._pos_t = -math.inf
        self._att_vt = self._pos_vt = 0.0
        self._att_n = self._pos_n = 0
        self._quat_source_t = -math.inf
        self._lpn_t = -math.inf
        self._resets = 0                # ODOMETRY reset_counter as last received

    @property
    def rejected(self) -> int:
        """Messages with NaN/inf fields (or an unusable quaternion), dropped."""
        return self.counters.rx_rejected

    @property
    def out_of_order(self) -> int:
        """Parts older than the newest taken, dropped."""
        return self.counters.out_of_order

    # --- feeding (receive thread) --------------------------------------------------------

    def attitude(self, quat_wxyz, rates_frd_rad_s, vehicle_time_s: float, quaternion: bool = True):
        """An attitude (and body rates) measurement. ``quaternion=False`` marks ATTITUDE, used
        only while no ATTITUDE_QUATERNION arrives."""
        # Plain floats: this runs in the receive thread once per message, and numpy's per-call
        # overhead on 3- and 4-vectors was most of the link's latency.
        qw, qx, qy, qz = map(float, quat_wxyz)
        p, q, r = map(float, rates_frd_rad_s)
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        if not math.isfinite(n2 + p + q + r) or n2 < 1e-12:
            self.counters.rx_rejected += 1
            return
        n = math.sqrt(n2)
        self._store_attitude((qw / n, qx / n, qy / n, qz / n), (p, q, r), float(vehicle_time_s), quaternion)

    def _store_attitude(self, quat_t, rates_t, vt: float, quaternion: bool) -> None:
        """Take a checked attitude (unit quaternion and rates, float tuples; ``vt`` the vehicle's
        time, s) unless the preferred source or a newer part says otherwise."""
        now = self._clock()
        with self._lock:
            if quaternion:
                self._quat_source_t = now
            elif now - self._quat_source_t < PREFERRED_SOURCE_HOLD_S:
                return
            if self._att_n and 0.0 < self._att_vt - vt < REORDER_WINDOW_S:
                self.counters.out_of_order += 1
                return
            self._quat = quat_t
            self._rates = rates_t
            self._att_t, self._att_vt = now, vt
            self._att_n += 1
            if self._waiters:
                self._cond.notify_all()

    def attitude_quaternion(self, decoded) -> None:
        """A decoded ATTITUDE_QUATERNION, as :func:`offboard.link.fastpath.decode_attitude_quaternion`
        gives it: ``(time_boot_ms, quaternion, rates)``, plain floats. What :meth:`attitude` does,
        without its conversions: the receive path calls this for every state datagram, on the
        loop's path."""
        t_ms, (qw, qx, qy, qz), rates_t = decoded
        p, q, r = rates_t
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        if not (n2 >= 1e-12 and _isfinite(n2 + p + q + r)):
            self.counters.rx_rejected += 1
            return
        n = _sqrt(n2)
        self._store_attitude((qw / n, qx / n, qy / n, qz / n), rates_t, t_ms / 1000.0, True)

    def local_position_ned(self, decoded) -> None:
        """A decoded LOCAL_POSITION_NED, as :func:`offboard.link.fastpath.decode_local_position_ned`
        gives it: ``(time_boot_ms, position, velocity)``, plain floats; :meth:`position` without
        its conversions (see :meth:`attitude_quaternion`)."""
        t_ms, p, v = decoded
        if not _isfinite(p[0] + p[1] + p[2] + v[0] + v[1] + v[2]):
            self.counters.rx_rejected += 1
            return
        self._store_position(p, v, t_ms / 1000.0, False)

    def attitude_euler(self, roll_rad, pitch_rad, yaw_rad, rates_frd_rad_s, vehicle_time_s):
        """ATTITUDE: Euler angles (3-2-1) and body rates."""
        if not all(math.isfinite(v) for v in (roll_rad, pitch_rad, yaw_rad)):
            self.counters.rx_rejected += 1
            return
        self.attitude(euler_to_quat(roll_rad, pitch_rad, yaw_rad), rates_frd_rad_s,
                      vehicle_time_s, quaternion=False)

    def position(self, pos_ned_m, vel_ned_m_s, vehicle_time_s: float, from_odometry: bool = False):
        """A local position and world-frame velocity (LOCAL_POSITION_NED, or ODOMETRY while no
        LOCAL_POSITION_NED arrives)."""
        try:
            x, y, z = pos_ned_m
            vx, vy, vz = vel_ned_m_s
        except ValueError:
            raise ValueError(f"position and velocity need 3 components, got {pos_ned_m}, {vel_ned_m_s}") from None
        # float() of a float is itself: the decoders' values pass as they are, others become floats.
        p, v = (float(x), float(y), float(z)), (float(vx), float(vy), float(vz))
        if not math.isfinite(p[0] + p[1] + p[2] + v[0] + v[1] + v[2]):
            self.counters.rx_rejected += 1
            return
        self._store_position(p, v, float(vehicle_time_s), from_odometry)

    def _store_position(self, p, v, vt: float, from_odometry: bool) -> None:
        """Take a checked position and velocity (float tuples; ``vt`` the vehicle's time, s)
        unless the preferred source or a newer part says otherwise."""
        now = self._clock()
        with self._lock:
            if not from_odometry:
                self._lpn_t = now
            elif now - self._lpn_t < PREFERRED_SOURCE_HOLD_S:
                return
            if self._pos_n and 0.0 < self._pos_vt - vt < REORDER_WINDOW_S:
                self.counters.out_of_order += 1
                return
            self._pos, self._vel = p, v
            self._pos_t, self._pos_vt = now, vt
            self._pos_n += 1
            if self._waiters:
                self._cond.notify_all()

    def odometry(self, pos_ned_m, quat_wxyz, vel_m_s, rates_frd_rad_s, vehicle_time_s,
                 velocity_frame: int, reset_counter: int = 0):
        """ODOMETRY: a whole state; the velocity is rotated to NED when sent in body FRD.
        ``reset_counter`` (the estimator's resets) is kept even while LOCAL_POSITION_NED is
        the position taken: the state carries it (VehicleState.estimate_resets)."""
        self._resets = int(reset_counter)
        q = tuple(map(float, quat_wxyz))
        v = vel_m_s
        if velocity_frame == MAV_FRAME_BODY_FRD:
            # The norm in plain floats (as attitude() takes it): a NaN, infinite, zero or
            # overflowing quaternion drops the whole message, whose velocity means nothing in
            # NED without it (and numpy would warn on the way).
            n = math.sqrt(sum(c * c for c in q))
            if not (math.isfinite(n) and n > 1e-6):
                self.counters.rx_rejected += 1
                return
            v = quat_to_rot(np.array(q) / n) @ np.asarray(vel_m_s, dtype=float)
        self.attitude(q, rates_frd_rad_s, vehicle_time_s, quaternion=False)
        self.position(pos_ned_m, v, vehicle_time_s, from_odometry=True)

    # --- reading (loop thread) ---------------------------------------------------------

    def _snapshot_locked(self) -> StateSample | None:
        if self._quat is None or self._pos is None:
            return None
        now = self._clock()
        state = VehicleState(max(self._att_t, self._pos_t), self._pos, self._vel, self._quat, self._rates,
                             now - self._att_t, now - self._pos_t, self._resets)
        return StateSample(state, max(self._att_vt, self._pos_vt), (self._att_n, self._pos_n))

    def is_fresh(self, mark: tuple[int, int] | None) -> bool:
        """Whether a complete state newer than ``mark`` in both parts exists (cheap: no snapshot,
        no lock: it reads two counters that only grow, and the snapshot that follows takes the lock)."""
        if mark is None:
            return self._quat is not None and self._pos is not None
        return self._att_n > mark[0] and self._pos_n > mark[1]

    def latest(self) -> StateSample | None:
        """The newest complete state with its ages as of now, or None before both parts came."""
        with self._lock:
            return self._snapshot_locked()

    def wait_fresh(self, mark: tuple[int, int] | None, timeout_s: float) -> StateSample | None:
        """Block until a state newer than ``mark`` in both parts exists; None on timeout."""
        deadline = self._clock() + timeout_s
        with self._cond:
            while True:
                s = self._snapshot_locked()
                if s is not None and s.is_newer_than(mark):
                    return s
                left = deadline - self._clock()
                if left <= 0:
                    return None
                self._waiters += 1
                try:
                    self._cond.wait(left)
                finally:
                    self._waiters -= 1

