"""Every frame sent and received, handed in order to the flight log's tlog writer.

``on_frame(raw_bytes, t_wall_s)`` gets each frame with its wall-clock time (s). The loop's hot
frames (the state it is about to use) are deferred: writing them happens after the setpoint
computed from them has left, at the next frame sent, not between their arrival and that send.
"""
from __future__ import annotations

import time
from collections import deque

from .interface import FrameSink


class FrameLog:
    """Hands frames to ``on_frame`` (none: nothing is kept), deferred hot frames first."""

    def __init__(self, on_frame: FrameSink | None):
        self.on_frame = on_frame
        # Hot frames not yet handed on (see defer), oldest first. A deque: its append and
        # popleft are atomic, so the receive path adds to it without taking a lock.
        self._pending: deque[tuple[bytes, float]] = deque()
        # Bound once: defer runs for every state datagram, on the loop's path.
        self._append = self._pending.append

    def frame(self, buf) -> None:
        """Hand one frame sent or received (not a deferred hot one) to ``on_frame``, after the
        deferred hot frames that came before it."""
        if self.on_frame is not None:
            t_wall = time.time()
            self.flush()
            self.on_frame(bytes(buf), t_wall)

    def defer(self, data: bytes, t_wall: float) -> None:
        """A hot frame received at ``t_wall`` (s), handed on at the next :meth:`frame` or :meth:`flush`."""
        self._append((data, t_wall))

    def flush(self) -> None:
        """Hand the deferred hot frames to ``on_frame``, in arrival order, each with its arrival time."""
        pending = self._pending
        while pending:
            try:
                data, t_wall = pending.popleft()
            except IndexError:      # another thread flushing took the last one
                return
            self.on_frame(data, t_wall)
