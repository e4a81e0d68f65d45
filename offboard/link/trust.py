"""Who the controller listens to: refusal reporting for the signing check and the peer filter.

The receive thread counts every frame it refuses (unsigned, bad signature, replayed, wrong peer,
garbage) in :class:`~offboard.link.LinkCounters`; :class:`RefusalReporter` turns growth in those
counters into one line at most every ``interval_s`` (s, monotonic clock), so a flood cannot flood
the log too. The key itself never appears in any message here.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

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
