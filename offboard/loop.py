"""Loop timing: a drift-free fixed-rate pacer and per-step timing statistics.

The pacer's tick k is at ``t0 + k / rate_hz`` on the monotonic clock, so rounding and late wakes
never accumulate; a step that overruns its period counts as a deadline miss and the pacer skips
to the next future tick instead of bursting to catch up.
"""
from __future__ import annotations

import gc
import math
import random
from array import array
import time
from dataclasses import dataclass, field

import numpy as np

from .config import MAX_RATE_HZ, MIN_RATE_HZ
from .link.arrival import spin_yield

# Timing samples kept per list: beyond this a uniform reservoir sample of all steps, so a long
# flight's memory stays flat while its percentiles still describe the whole flight.
MAX_TIMING_SAMPLES = 50_000
# The latest latencies kept apart (a ring), for a figure of the loop as it runs now.
RECENT_SAMPLES = 2000


class Pacer:
    """Wake at ``rate_hz`` on ``time.monotonic()``, without drift.

    With ``spin_s`` > 0 it sleeps only until that long before each tick and polls the clock from
    there (yielding to other ready threads, :func:`spin_yield`): a sleeping thread wakes 50-150 µs
    late (timer slack, and a VM's wake-up), a polling one within a few microseconds, for that
    share of a core.
    """

    def __init__(self, rate_hz: float, clock=time.monotonic, sleep=time.sleep, spin_s: float = 0.0):
        if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"loop rate must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, got {rate_hz:g}")
        self.period_s = 1.0 / rate_hz
        self._clock, self._sleep = clock, sleep
        self.spin_s = max(0.0, float(spin_s))
        self._t0 = clock()
        self._k = 0
        self.missed_ticks = 0

    def next_tick_s(self) -> float:
        return self._t0 + (self._k + 1) * self.period_s

    def wait(self) -> int:
        """Sleep to the next tick; returns how many ticks were missed (0 when on time)."""
        target = self.next_tick_s()
        now = self._clock()
        missed = 0
        if now > target:
            # Late: land on the next tick still in the future.
            k_now = math.floor((now - self._t0) / self.period_s)
            missed = k_now - self._k
            self._k = k_now
            target = self.next_tick_s()
        self._k += 1
        self.missed_ticks += missed
        delay = target - self._clock()
        if delay > self.spin_s:
            self._sleep(delay - self.spin_s)
        if self.spin_s:
            while self._clock() < target:
                spin_yield()
        return missed


class GarbageOffPath:
    """The cyclic garbage collector, run where the loop says instead of at any allocation.

    CPython collects its youngest generation every 700 container allocations, wherever they
    happen: in a 1 kHz loop that is every few steps, often between a state's arrival and its
    setpoint (10-50 µs, more for an older generation). Inside ``with GarbageOffPath() as gc_``
    automatic collection is off and what existed before is frozen out of later collections
    (``gc.freeze``); the loop calls ``gc_.collect()`` after each setpoint has left, which
    collects with the same thresholds CPython would have used.
    """

    def __init__(self) -> None:
        self._was_enabled = False
        self.thresholds = gc.get_threshold()

    def __enter__(self) -> "GarbageOffPath":
        self._was_enabled = gc.isenabled()
        gc.disable()
        gc.freeze()
        return self

    def collect(self) -> None:
        t0, t1, t2 = self.thresholds
        c0, c1, c2 = gc.get_count()
        if t0 and c0 >= t0:
            gc.collect(2 if c2 >= t2 else 1 if c1 >= t1 else 0)

    def __exit__(self, *exc) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


@dataclass
class LoopStats:
    """Per-step timing samples (s) and counts, summarised for the report."""

    period_s: float
    # array('d'): 8 bytes a sample, where a list of floats takes about 32.
    state_age_s: array = field(default_factory=lambda: array("d"))
    compute_s: array = field(default_factory=lambda: array("d"))
    send_s: array = field(default_factory=lambda: array("d"))
    latency_s: array = field(default_factory=lambda: array("d"))   # state arrival -> setpoint sent
    deadline_misses: int = 0          # steps whose compute + send took longer than one period
    late_ticks: int = 0               # timer ticks the loop woke up too late for (skipped)
    skipped_no_fresh_state: int = 0
    steps: int = 0
    max_samples: int = MAX_TIMING_SAMPLES
    _rng: random.Random = field(default_factory=lambda: random.Random(0), repr=False)
    _recent: array = field(default_factory=lambda: array("d"), repr=False)

    def recent_latency_s(self) -> array:
        """A copy of the latest RECENT_SAMPLES latencies (s), oldest first not guaranteed; safe
        from another thread (one array copy, atomic under the GIL)."""
        return self._recent[:]

    def add(self, state_age_s: float, compute_s: float, send_s: float) -> bool:
        """Record one step; True when it missed its deadline (took longer than one period)."""
        self.steps += 1
        sample = (state_age_s, compute_s, send_s, state_age_s + compute_s + send_s)
        lists = (self.state_age_s, self.compute_s, self.send_s, self.latency_s)
        if len(self.compute_s) < self.max_samples:
            for xs, x in zip(lists, sample):
                xs.append(x)
        else:
            i = self._rng.randrange(self.steps)
            if i < self.max_samples:
                for xs, x in zip(lists, sample):
                    xs[i] = x
        recent = self._recent
        if len(recent) < RECENT_SAMPLES:
            recent.append(sample[3])
        else:
            recent[self.steps % RECENT_SAMPLES] = sample[3]
        missed = compute_s + send_s > self.period_s
        self.deadline_misses += int(missed)
        return missed

    def summary(self) -> dict:
        def pct(xs, p: float) -> float | None:
            return float(np.percentile(np.frombuffer(xs, dtype=float), p)) * 1e3 if len(xs) else None
        return {
            "steps": self.steps,
            "latency_ms_p50": pct(self.latency_s, 50), "latency_ms_p99": pct(self.latency_s, 99),
            "state_age_ms_p50": pct(self.state_age_s, 50), "state_age_ms_p99": pct(self.state_age_s, 99),
            "compute_ms_p50": pct(self.compute_s, 50), "compute_ms_p99": pct(self.compute_s, 99),
            "send_ms_p99": pct(self.send_s, 99),
            "deadline_misses": self.deadline_misses, "late_ticks": self.late_ticks,
            "skipped_no_fresh_state": self.skipped_no_fresh_state,
        }
