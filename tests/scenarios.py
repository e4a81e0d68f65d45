"""Running slow flight scenarios side by side: each scenario is a function of a fresh directory
returning a dict; the tests then read their scenario's result. A real-time flight mostly waits,
so several in parallel cost little more wall time than one."""
from __future__ import annotations

import threading
from typing import Callable


def run_concurrently(todo: dict[str, Callable], tmp_path_factory, join_s: float) -> dict[str, dict]:
    out: dict[str, dict] = {}
    dirs = {name: tmp_path_factory.mktemp(name) for name in todo}   # not from the threads: it races

    def run(name):
        try:
            out[name] = todo[name](dirs[name])
        except Exception as e:  # reported by the test that reads this scenario
            out[name] = {"error": repr(e)}

    threads = [threading.Thread(target=run, args=(n,)) for n in todo]
    for t in threads:
        t.start()
    for t in threads:
        t.join(join_s)
    return out


def result_of(results: dict[str, dict], name: str) -> dict:
    d = results.get(name)
    assert d is not None and "error" not in d, d
    return d


class InBackground:
    """``fn(*args, **kwargs)`` on a thread of its own (a flight the test disturbs meanwhile);
    ``result`` once it has returned, None before."""

    def __init__(self, fn: Callable, *args, **kwargs):
        self.result = None

        def run():
            self.result = fn(*args, **kwargs)

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def join(self, timeout_s: float):
        """Wait up to ``timeout_s`` for the call to return; its result (None if it has not)."""
        self.thread.join(timeout_s)
        return self.result

    @property
    def alive(self) -> bool:
        return self.thread.is_alive()


def signal_when(proc, ready: Callable[[], bool], sig: int, timeout_s: float, what: str = "ready") -> tuple[str, str]:
    """Send ``sig`` to the subprocess ``proc`` once ``ready()`` holds (within ``timeout_s``) and
    return its (stdout, stderr) once it has exited; a process that outlives this is killed."""
    from waiting import until
    try:
        assert until(ready, timeout_s), f"never {what} within {timeout_s:g} s"
        proc.send_signal(sig)
        return proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
