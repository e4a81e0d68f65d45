"""ArrivalClock (when the next state is due) and GarbageOffPath (GC where the loop says)."""
from __future__ import annotations

import gc
import math

from offboard.loop import MAX_STREAM_PERIOD_S, ArrivalClock, GarbageOffPath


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
