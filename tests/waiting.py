"""The one way tests wait: for a condition, with a deadline (never a bare sleep for a guess)."""
from __future__ import annotations

import time
from typing import Any, Callable


def until(pred: Callable[[], Any], timeout_s: float, every_s: float = 0.02, poke: Callable[[], None] | None = None,
          retry_on: tuple[type[BaseException], ...] = (), give_up: Callable[[], bool] | None = None) -> Any:
    """``pred()`` until it is truthy or ``timeout_s`` passes; its last value.

    ``poke()`` runs before each look; exceptions in ``retry_on`` (a file being written, read
    half-way) count as "not yet"; ``give_up()`` true ends the wait early (what it waits on died)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if poke is not None:
            poke()
        try:
            value = pred()
        except retry_on:
            value = None
        if value or time.monotonic() >= deadline or (give_up is not None and give_up()):
            return value
        time.sleep(every_s)
