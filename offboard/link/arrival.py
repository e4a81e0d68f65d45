"""When the vehicle's next state should arrive, and how the loop waits for it.

A process that sleeps in ``select`` until a datagram comes is woken 50-150 µs after it came on
a VM (the kernel's wake-up, the hypervisor's), more than the rest of a control step. A process
that is already awake and polling sees the datagram within a few microseconds. The state stream
is periodic, so the loop can sleep until shortly before the next state is due and poll from
there (:class:`ArrivalClock`): awake when it matters, asleep the rest of the period.

Times are ``time.monotonic()`` seconds.
"""
from __future__ import annotations

import ctypes
import math
import os
import sys
import time

# Intervals between states longer than this (s) are gaps (a pause, a reconnect), not the
# stream's period, and do not move the estimate.
MAX_STREAM_PERIOD_S = 0.1
PERIOD_SMOOTHING = 0.05
# How far a state taken later than predicted moves the prediction (ArrivalClock.observe).
LATE_SMOOTHING = 0.05
# How late a timed sleep returns is learnt (running average, s) and the sleep ends that much
# earlier, within these bounds.
WAKE_LATE_SMOOTHING = 0.1
MAX_WAKE_LATE_S = 300e-6
# The default wait's polling (PollBudget): the loop's thread may use this share of a core, its
# own work included; the window opens POLL_BEFORE_S before the state is due and is at most
# MAX_POLL_WINDOW_S long. BUDGET_GAIN: how much of a period's spare (or overdrawn) CPU time
# moves the window.
DEFAULT_CPU_SHARE = 0.25
POLL_BEFORE_S = 20e-6
MAX_POLL_WINDOW_S = 400e-6
BUDGET_GAIN = 0.05


def spin_yield() -> None:
    """One turn of a busy-polling loop: let any other thread that is ready to run on this core
    have it (sched_yield returns at once when none is), so polling takes only idle CPU time and a
    simulator or another program on the same machine is not starved by it."""
    _sched_yield()


_sched_yield = getattr(os, "sched_yield", lambda: None)

# prctl(2) options (Linux): the calling thread's timer slack, in ns.
PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30
# The slack the loop's thread asks for (ns): Linux lets a timed sleep (select, poll, nanosleep)
# end up to the thread's slack late, 50 µs by default, to batch wake-ups; a wait that wakes
# shortly before a state is due needs its alarm on time.
LOOP_TIMER_SLACK_NS = 1000


def _prctl():
    try:
        return ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()


class TimerSlack:
    """``with TimerSlack():`` the calling thread's timed sleeps end within ``slack_ns`` of when
    they were asked to (Linux; elsewhere nothing changes); the thread's own slack is back after.
    Per thread: the loop's thread uses it, the receive and heartbeat threads keep the default."""

    def __init__(self, slack_ns: int = LOOP_TIMER_SLACK_NS):
        self.slack_ns = int(slack_ns)
        self._before: int | None = None

    def __enter__(self) -> "TimerSlack":
        if _PRCTL is not None:
            before = _PRCTL(PR_GET_TIMERSLACK, 0, 0, 0, 0)
            if before > 0 and _PRCTL(PR_SET_TIMERSLACK, self.slack_ns, 0, 0, 0) == 0:
                self._before = before
        return self

    def __exit__(self, *exc) -> None:
        if self._before is not None:
            _PRCTL(PR_SET_TIMERSLACK, self._before, 0, 0, 0)
            self._before = None


class ArrivalClock:
    """When the next state should arrive, from when the last ones did.

    What is observed is when the loop *took* each state: the arrival plus however late the loop
    woke for it. So the clock keeps the lower envelope of those times on the stream's grid (a
    state taken earlier than predicted moves the prediction to it at once; one taken later moves
    it by ``LATE_SMOOTHING`` of the difference, enough to follow a drifting sender), and a wait
    that woke late once does not put the next window late too. The period is a running average
    of the intervals, a lost state's double interval counted as two. Before two states have
    come, the next is due at once (``-inf``). ``wake_late_s`` is how late a timed sleep of this
    process returns (learnt by :meth:`woke`), so a wait can set its alarm that much earlier.
    """

    def __init__(self) -> None:
        self.period_s: float | None = None
        self.last_s: float | None = None      # when the last state was taken
        self.due_s: float | None = None       # when the last state arrived (the lower envelope)
        self.wake_late_s = 0.0

    def observe(self, t_s: float) -> None:
        """A fresh state was taken at ``t_s``."""
        if self.last_s is not None:
            dt = t_s - self.last_s
            if 0.0 < dt < MAX_STREAM_PERIOD_S:
                n = max(1, round(dt / self.period_s)) if self.period_s else 1
                step = dt / n
                self.period_s = step if self.period_s is None else self.period_s + PERIOD_SMOOTHING * (step - self.period_s)
        self.last_s = t_s
        if self.due_s is None or self.period_s is None or not 0.0 < t_s - self.due_s < MAX_STREAM_PERIOD_S:
            self.due_s = t_s                  # the first, or after a gap: start again from here
            return
        k = max(1, round((t_s - self.due_s) / self.period_s))
        predicted = self.due_s + k * self.period_s
        late = t_s - predicted
        self.due_s = t_s if late < 0.0 else predicted + LATE_SMOOTHING * late

    def next_s(self) -> float:
        if self.due_s is None or self.period_s is None:
            return -math.inf
        return self.due_s + self.period_s

    def window(self, before_s: float, after_s: float | None = None) -> tuple[float, float]:
        """When a busy-polling wait should poll: from ``before_s`` before the next state is due
        until ``after_s`` after it (None: one period). Outside that (the period not known yet,
        or the state late by a whole period: lost, or the vehicle gone) it should sleep until a
        datagram comes, so a dead link does not spin a core. (-inf, -inf) while the period is
        unknown."""
        nxt = self.next_s()
        return nxt - before_s, nxt + (self.period_s or 0.0 if after_s is None else after_s)

    def polling(self, now_s: float, before_s: float) -> bool:
        """Whether a busy-polling wait should poll at ``now_s`` (see :meth:`window`)."""
        lo, hi = self.window(before_s)
        return lo <= now_s <= hi

    def alarm_s(self, before_s: float) -> float:
        """When a wait that polls from ``before_s`` before the next state should wake from its
        sleep: that, less how late sleeps return (``-inf`` while the period is unknown)."""
        return self.next_s() - before_s - self.wake_late_s

    def woke(self, asked_s: float, now_s: float) -> None:
        """A timed sleep meant to end at ``asked_s`` returned (without a datagram) at ``now_s``."""
        late = min(max(now_s - asked_s, 0.0), MAX_WAKE_LATE_S)
        self.wake_late_s += WAKE_LATE_SMOOTHING * (late - self.wake_late_s)


class PollBudget:
    """How long a wait that does not busy-poll may still poll around each state's arrival: what
    ``cpu_share`` of a core leaves after the loop's own work. Learnt from the calling thread's CPU
    time (``time.thread_time``, user and system) between successive waits, one a period: a period
    that used less than its share widens the window, one that used more narrows it, by
    ``BUDGET_GAIN`` of the difference. At 1 kHz, where the step itself takes most of a quarter
    core, the window stays short; at 250 Hz it opens to :data:`MAX_POLL_WINDOW_S`."""

    def __init__(self, cpu_share: float = DEFAULT_CPU_SHARE, clock=time.thread_time):
        self.cpu_share = cpu_share
        self.window_s = 0.0
        self._clock = clock
        self._last_s: float | None = None

    def update(self, period_s: float | None) -> float:
        """Called at each wait (once a period); the window (s) this wait may poll."""
        now = self._clock()
        if self._last_s is not None and period_s:
            used = now - self._last_s
            if used < 10.0 * period_s:      # not a pause between flights
                w = self.window_s + BUDGET_GAIN * (self.cpu_share * period_s - used)
                self.window_s = min(MAX_POLL_WINDOW_S, max(0.0, w))
        self._last_s = now
        return self.window_s
