"""ArrivalClock (when the next state is due) and GarbageOffPath (GC where the loop says)."""
from __future__ import annotations

import gc
import math

import pytest

from offboard.link.arrival import MAX_STREAM_PERIOD_S, ArrivalClock
from offboard.loop import GarbageOffPath


def test_arrival_clock_learns_the_stream_period_and_ignores_gaps():
    c = ArrivalClock()
    assert c.next_s() == -math.inf                      # nothing known: due at once
    c.observe(10.0)
    assert c.next_s() == -math.inf
    for k in range(1, 200):
        c.observe(10.0 + k * 0.004)
    assert math.isclose(c.period_s, 0.004, rel_tol=1e-9)
    assert math.isclose(c.next_s(), 10.0 + 200 * 0.004, rel_tol=1e-12)
    c.observe(c.last_s + 2 * MAX_STREAM_PERIOD_S)       # a pause is not the period
    assert math.isclose(c.period_s, 0.004, rel_tol=1e-9)
    c.observe(c.last_s + 0.0045)                          # jitter moves it a little
    assert 0.004 < c.period_s < 0.0045


def test_garbage_off_path_collects_only_when_asked_and_restores():
    assert gc.isenabled()
    with GarbageOffPath() as g:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0                # what existed before is out of later passes
        before = gc.get_count()[0]
        junk = [[i] for i in range(g.thresholds[0] * 2)]  # allocations that would have triggered it
        assert gc.get_count()[0] >= before + g.thresholds[0]
        g.collect()
        assert gc.get_count()[0] < g.thresholds[0]
        del junk
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


class FakeClock:
    def __init__(self):
        self.t, self.slept, self.reads = 0.0, [], 0

    def __call__(self):
        self.reads += 1
        self.t += 1e-6                       # each read takes a microsecond
        return self.t

    def sleep(self, s):
        self.slept.append(s)
        self.t += s


def test_pacer_with_spin_sleeps_short_of_the_tick_then_polls_the_clock():
    from offboard.loop import Pacer
    clock = FakeClock()
    p = Pacer(100.0, clock=clock, sleep=clock.sleep, spin_s=0.002)
    clock.reads = 0
    assert p.wait() == 0
    assert len(clock.slept) == 1 and 0.0079 < clock.slept[0] < 0.0080     # 10 ms tick - 2 ms spin
    assert clock.t >= p._t0 + 0.010 and clock.reads > 1000                 # polled up to the tick
    plain = Pacer(100.0, clock=clock, sleep=clock.sleep)
    clock.slept.clear()
    plain.wait()
    assert len(clock.slept) == 1 and clock.slept[0] > 0.0099


def test_arrival_clock_polls_only_around_the_next_state():
    c = ArrivalClock()
    assert not c.polling(0.0, 1.0)                      # period unknown: sleep
    for k in range(10):
        c.observe(k * 0.001)                            # 1 kHz, last at 9 ms, next due at 10 ms
    assert not c.polling(0.0095, 0.0003)                # too early: sleep until 9.7 ms
    assert c.polling(0.0098, 0.0003) and c.polling(0.0105, 0.0003)
    assert not c.polling(0.0115, 0.0003)                # a period late: lost or gone, sleep
    assert c.polling(0.0095, 0.002)                     # wider than a period: all the time while it streams


def test_the_alarm_learns_how_late_sleeps_return_and_rings_that_much_earlier():
    c = ArrivalClock()
    assert c.alarm_s(100e-6) == -math.inf               # period unknown: no alarm, sleep until data
    for k in range(10):
        c.observe(k * 0.001)
    assert c.alarm_s(100e-6) == pytest.approx(0.0099)
    for _ in range(100):
        c.woke(1.0, 1.0 + 80e-6)                        # every sleep returned 80 µs late
    assert c.wake_late_s == pytest.approx(80e-6, rel=1e-3)
    assert c.alarm_s(100e-6) == pytest.approx(0.0099 - 80e-6)
    c.woke(1.0, 0.9)                                    # early (never): counts as on time
    c.woke(1.0, 2.0)                                    # a descheduled second: bounded
    assert 0.0 <= c.wake_late_s <= 300e-6


def test_a_late_wake_does_not_put_the_next_window_late():
    """The loop takes a state when it wakes, which may be late; the clock keeps the stream's own
    grid (the lower envelope), so the next window opens where the next state will really arrive."""
    c = ArrivalClock()
    for k in range(50):                                 # 1 kHz, every other state taken 150 µs late
        c.observe(k * 0.001 + (150e-6 if k % 2 else 0.0))
    assert c.period_s == pytest.approx(0.001, rel=0.02)
    # Within the default window of the true 50 ms (taking the last state's time as the grid would
    # say 50.15 ms: outside it).
    assert c.next_s() == pytest.approx(0.050, abs=60e-6)
    c.observe(0.050 + 150e-6)                           # late once more: the prediction moves only a little
    assert c.next_s() == pytest.approx(0.051, abs=60e-6)


def test_a_lost_state_counts_as_two_periods():
    c = ArrivalClock()
    for t in (0.000, 0.001, 0.002, 0.004, 0.005):       # the one at 3 ms never came
        c.observe(t)
    assert c.period_s == pytest.approx(0.001, rel=1e-6)
    assert c.next_s() == pytest.approx(0.006)


def test_poll_budget_opens_the_window_with_spare_cpu_and_closes_it_when_overdrawn():
    from offboard.link.arrival import BUDGET_GAIN, MAX_POLL_WINDOW_S, PollBudget
    cpu = [0.0]
    budget = PollBudget(cpu_share=0.25, clock=lambda: cpu[0])
    period = 0.004
    assert budget.update(period) == 0.0            # the first wait has nothing to go on
    for _ in range(2000):                           # 0.2 ms of work a 4 ms period: 0.8 ms to spare
        cpu[0] += 0.0002 + budget.window_s
        budget.update(period)
    assert budget.window_s == MAX_POLL_WINDOW_S     # capped
    for _ in range(2000):                           # work alone overdraws a quarter of 1 ms
        cpu[0] += 0.0003 + budget.window_s
        budget.update(0.001)
    assert budget.window_s == 0.0
    # In between it settles where work and polling use the share: 0.15 ms of work a 1 ms period.
    for _ in range(5000):
        cpu[0] += 0.00015 + budget.window_s
        budget.update(0.001)
    assert budget.window_s == pytest.approx(0.0001, abs=0.2 * BUDGET_GAIN * 0.001)
    # A pause between flights (many periods without a wait) moves nothing.
    w = budget.window_s
    cpu[0] += 1.0
    budget.update(0.001)
    assert budget.window_s == w
    assert budget.update(None) == w                 # period unknown: nothing learnt


def test_timer_slack_is_set_for_the_thread_and_given_back():
    import sys

    from offboard.link import arrival
    if not sys.platform.startswith("linux") or arrival._PRCTL is None:
        pytest.skip("timer slack is Linux's")
    before = arrival._PRCTL(arrival.PR_GET_TIMERSLACK, 0, 0, 0, 0)
    with arrival.TimerSlack(2000):
        assert arrival._PRCTL(arrival.PR_GET_TIMERSLACK, 0, 0, 0, 0) == 2000
    assert arrival._PRCTL(arrival.PR_GET_TIMERSLACK, 0, 0, 0, 0) == before
