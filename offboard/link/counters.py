"""What a link counts: one live tally its threads add to, and the frozen snapshot a link shows.

The receive thread, the send paths and the state assembler add to one :class:`LinkCounters`
(plain attribute increments: it is on the hot path). Whoever wants the numbers (``--json``, the
flight result, a test) takes :meth:`LinkCounters.snapshot`: a copy that cannot be changed and whose
reading changes nothing.
"""
from __future__ import annotations

import copy
from dataclasses import FrozenInstanceError, dataclass, field
from typing import Any


@dataclass
class LinkCounters:
    """Counters a link keeps (``--json`` prints them)."""

    rx_messages: int = 0
    rx_bad: int = 0                  # garbage or undecodable frames, dropped
    rx_rejected: int = 0             # decodable but NaN/inf fields, dropped (by the state assembler)
    unknown: int = 0                 # good frames of a message id our dialect does not know (not a refusal)
    tx_messages: int = 0
    setpoints_sent: int = 0
    heartbeats_sent: int = 0
    commands_sent: int = 0
    acks_received: int = 0
    acks_superseded: int = 0         # an ACK replaced by a later one for the same command (PX4's DO_SET_MODE)
    backend_resends_suppressed: int = 0   # MAVSDK's own 20 Hz re-sends we kept off the wire
    wrong_peer: int = 0              # good frames from another system/component than the vehicle, ignored
    wrong_address: int = 0           # UDP datagrams from another address while the vehicle talks, unparsed
    vehicle_unparsed: int = 0        # the vehicle's datagrams dropped by the rate limit before it was known
    udp_filter_connects: int = 0     # times the socket was connected to the vehicle (kernel drops the rest)
    udp_filter_releases: int = 0     # times it was opened to everyone again (the vehicle went quiet)
    out_of_order: int = 0            # state older than the newest already taken (reordered, duplicated)
    internal_errors: int = 0         # exceptions in our own receive code (a bug; said on the console)
    unadmitted: int = 0              # good frames from addresses not (yet) taken for the vehicle
    signing: Any = None              # offboard.signing.SigningCounters when signing is on
    by_type: dict[str, int] = field(default_factory=dict)

    def refused(self) -> dict[str, int]:
        """Frames refused by kind (signing kinds only when signing is on)."""
        out = {"wrong_peer": self.wrong_peer, "wrong_address": self.wrong_address,
               "not_finite": self.rx_rejected, "garbage": self.rx_bad}
        if self.signing is not None:
            s = self.signing
            out.update(unsigned=s.unsigned, bad_signature=s.bad_signature, replayed=s.replayed)
            # a refused signed frame also makes the parser report BAD_DATA: not garbage too
            out["garbage"] = max(0, self.rx_bad - s.refused)
        return out

    def as_dict(self) -> dict:
        """The counters as the JSON result carries them (``refused`` added, ``by_type`` sorted)."""
        s = self.snapshot()
        d = dict(s.__dict__)
        d["signing"] = s.signing.as_dict() if s.signing is not None else None
        d["refused"] = s.refused()
        d["by_type"] = dict(sorted(s.by_type.items()))
        return d

    def snapshot(self) -> "LinkCounters":
        """A frozen copy as of now (signing and per-type counts copied too); changes nothing."""
        if isinstance(self, CountersSnapshot):
            return self
        values = dict(self.__dict__)
        for _ in range(5):
            try:   # the receive thread may add a message type meanwhile
                values["by_type"] = dict(self.by_type)
                break
            except RuntimeError:
                continue
        values["signing"] = copy.copy(self.signing)
        snap = object.__new__(CountersSnapshot)
        snap.__dict__.update(values)
        return snap


class CountersSnapshot(LinkCounters):
    """:class:`LinkCounters` as of one moment: setting a field raises (FrozenInstanceError)."""

    def __setattr__(self, name, value):
        raise FrozenInstanceError(f"a counters snapshot is read-only (cannot set {name!r})")

    def __delattr__(self, name):
        raise FrozenInstanceError(f"a counters snapshot is read-only (cannot delete {name!r})")
