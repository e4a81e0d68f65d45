"""Every frame sent and received, handed in order to the flight log's tlog writer.

``on_frame(raw_bytes, t_wall_s)`` gets each frame with its wall-clock time (s). The loop's hot
frames (the state it is about to use) are deferred: writing them happens after the setpoint
computed from them has left, at the next frame sent, not between their arrival and that send.
"""
from __future__ import annotations

import threading
import time

from .interface import FrameSink


class FrameLog:
    """Hands frames to ``on_frame`` (none: nothing is kept), deferred hot frames first."""

    def __init__(self, on_frame: FrameSink | None):
        self.on_frame = on_frame
        self._pending: list[tuple[bytes, float]] = []   # hot frames not yet handed on (see defer)
        self._lock = threading.Lock()

    def frame(self, buf) -> None:
        """Hand one frame sent or received (not a deferred hot one) to ``on_frame``, after the
        deferred hot frames that came before it."""
        if self.on_frame is not None:
            t_wall = time.time()
            self.flush()
            self.on_frame(bytes(buf), t_wall)

    def defer(self, data: bytes, t_wall: float) -> None:
        """A hot frame received at ``t_wall`` (s), handed on at the next :meth:`frame` or :meth:`flush`."""
        with self._lock:
            self._pending.append((data, t_wall))

    def flush(self) -> None:
        """Hand the deferred hot frames to ``on_frame``, in arrival order, each with its arrival time."""
        if not self._pending:
            return
        with self._lock:
            pending, self._pending = self._pending, []
        for data, t_wall in pending:
            self.on_frame(data, t_wall)
