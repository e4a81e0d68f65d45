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
