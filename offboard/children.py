"""Child processes we start (a simulator, a SITL flight stack, a router) die with us."""
from __future__ import annotations

import signal


def die_with_parent() -> None:
    """``preexec_fn`` for ``subprocess.Popen``: the child gets SIGTERM when the thread that
    started it dies (Linux PR_SET_PDEATHSIG, kept across exec), so a killed test, script or
    ``offboard demo`` never leaves a simulator or flight stack running. Elsewhere a no-op."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)     # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
