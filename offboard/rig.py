"""One vehicle's rig: its flight log, its link and the :class:`~offboard.flight.Flight` over
them, opened and closed the one way ``offboard run`` (one vehicle) and ``offboard swarm`` (several,
one rig each) both use."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Callable

RESULT_NAME = "result.json"


class Rig:
    """The log (opened now) and the link (:meth:`open`) of one flight; :meth:`make_flight` builds
    the Flight over them, :meth:`close` records the result and closes both.

    ``setup`` is a :class:`offboard.cli.run.FlightSetup`; ``link_kwargs`` may hold ``baud``,
    ``target_system``, ``signing_key`` (bytes, never logged) and ``vehicle_address``;
    ``echo`` prints progress lines (default stderr); ``meta`` adds to the log's metadata.
    """

    def __init__(self, setup, connect: str, backend: str, log_dir: Path, sync_state: bool,
                 link_kwargs: dict | None = None, echo: Callable[[str], None] | None = None,
                 meta: dict | None = None):
        from .logs import FlightLog
        from .signing import key_fingerprint

        self.setup, self.connect, self.backend = setup, connect, backend
        self.log_dir, self.sync_state, self.echo = Path(log_dir), sync_state, echo
        self.link_kwargs = dict(link_kwargs or {})
        self._say_echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
        self._say_echo(f"offboard: {setup.gains}")
        key = self.link_kwargs.get("signing_key")
        self.log = FlightLog(log_dir, controller=setup.controller,
                             meta={"config": str(setup.cfg.path), "connect": connect, "link": backend,
                                   "trajectory": setup.trajectory, "sync": "state" if sync_state else "timer",
                                   "busy_poll_us": setup.fc.busy_poll_us, "gains": setup.gains,
                                   "signing": key_fingerprint(key) if key else "off", **(meta or {})})
        del key
        self.t0_s = time.monotonic()       # one time base in events.csv across reconnects
        self.link = None

    def say(self, kind: str, message: str) -> None:
        """A progress line, also in the log's events."""
        self._say_echo(f"offboard: {message}")
        self.log.record_event(time.monotonic() - self.t0_s, kind, message)

    def open(self):
        """The link (not yet connected); the signing key leaves this rig with it."""
        from .link import open_link

        kw = self.link_kwargs
        if self.setup.fc.busy_poll_us:
            kw["busy_poll_s"] = self.setup.fc.busy_poll_us * 1e-6
        self.link = open_link(self.backend, self.connect, on_frame=self.log.record_mavlink,
                              on_notice=lambda line: self.say("trust", line), **kw)
        kw.pop("signing_key", None)
        return self.link

    def make_flight(self, connected: bool = False):
        """A Flight over this rig's link and log (``connected``: again after a reconnect)."""
        from .flight import Flight

        s = self.setup
        return Flight(self.link, s.controller, s.fc, s.trajectory, s.rate_hz, sync_state=self.sync_state,
                      log=self.log, trajectory_options=s.fc.options_for(s.trajectory), echo=self.echo,
                      connected=connected, force_disarm=s.force_disarm, fix_params=s.fix_params, t0_s=self.t0_s)

    def close(self, result=None) -> None:
        """``result`` (a FlightResult, or None when the flight did not end with one) gets the link's
        counters and goes to the log and to result.json; then the link and the log close."""
        from .logs import write_atomic

        try:
            if result is not None and self.link is not None:
                self.link.transport.refusals.flush()
                result.counters = self.link.counters.as_dict()
                self.log.record_event(time.monotonic() - self.t0_s, "result", json.dumps(result.as_dict()))
        finally:
            if self.link is not None:
                self.link.close()
            self.log.close()
            if result is not None:
                write_atomic(self.log_dir / RESULT_NAME, json.dumps(result.as_dict(), indent=2) + "\n")
