"""What both link backends share (offboard/link/core.py): counters as a snapshot, MAVSDK's
commands honouring ``retries`` and PX4's modes from link/px4.py. No socket is opened here."""
from __future__ import annotations

import math
from dataclasses import FrozenInstanceError

import pytest

from offboard.cli.demo import free_udp_port
from offboard.link import open_link
from offboard.link.px4 import CMD_DO_SET_MODE, HOLD, LAND, OFFBOARD, Px4Mode


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_counters_are_a_frozen_snapshot_and_reading_them_changes_nothing(backend):
    link = open_link(backend, f"udpin:127.0.0.1:{free_udp_port()}")
    live = link.transport.counters
    link.assembler.attitude((math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    # The refusal reporter reads the live counters: a NaN state is there at once, whether or not
    # anybody took a snapshot (the old getter copied it in only when asked).
    assert live.refused()["not_finite"] == 1
    live.by_type["rx.HEARTBEAT"] = 2
    snap = link.counters
    assert snap.rx_rejected == 1 and snap.by_type == {"rx.HEARTBEAT": 2}
    with pytest.raises(FrozenInstanceError):
        snap.rx_bad = 5
    link.assembler.position((math.inf, 0.0, 0.0), (0.0, 0.0, 0.0), 2.0)
    live.by_type["rx.HEARTBEAT"] = 3
    assert snap.rx_rejected == 1 and snap.by_type == {"rx.HEARTBEAT": 2}     # as of when it was taken
    assert link.counters.rx_rejected == 2 and live.rx_rejected == 2          # the snapshot changed nothing
    assert link.counters.as_dict()["refused"]["not_finite"] == 2
    assert set(link.counters.as_dict()) == set(live.as_dict())               # the same JSON keys


class _Result:
    def __init__(self, name):
        self.name = name

    def __str__(self):
        return self.name


class _Plugin:
    """Stands in for MAVSDK's action / offboard plugin: answers each call from ``answers``."""

    def __init__(self, answers):
        from mavsdk.plugins.action import ActionError
        self.calls: list[str] = []
        self._answers = list(answers)
        self._error = ActionError

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)

        def call(*_args):
            self.calls.append(name)
            answer = self._answers.pop(0) if self._answers else "SUCCESS"
            if answer != "SUCCESS":
                raise self._error(_Result(answer), name)
            return None
        return call


def test_mavsdk_commands_are_retried_on_a_temporary_rejection_up_to_retries(monkeypatch):
    import offboard.link.mavsdk_link as mavsdk_link
    monkeypatch.setattr(mavsdk_link, "BACKOFF_S", 0.0)
    link = open_link("mavsdk", f"udpin:127.0.0.1:{free_udp_port()}")
    link.offboard = _Plugin(["BUSY", "COMMAND_DENIED", "SUCCESS"])
    r = link.set_mode(OFFBOARD, retries=3)
    assert r.ok and r.attempts == 3 and link.offboard.calls == ["start"] * 3
    link.action = _Plugin(["BUSY"] * 5)
    r = link.arm(True, retries=2)
    assert r.result == 1 and r.attempts == 2 and link.action.calls == ["arm", "arm"]
    link.action = _Plugin(["DENIED"])      # a plain refusal is not tried again
    r = link.land(retries=3)
    assert r.result == 2 and r.attempts == 1 and "MAVSDK: DENIED" in r.what
    assert link.counters.commands_sent == 3 + 2 + 1


def test_mavsdk_modes_are_px4_s_named_modes(monkeypatch):
    link = open_link("mavsdk", f"udpin:127.0.0.1:{free_udp_port()}")
    link.offboard = _Plugin(["SUCCESS"] * 4)
    link.action = _Plugin(["SUCCESS"] * 4)
    link.offboard.is_active = lambda: False
    assert link.set_mode(HOLD).ok and link.action.calls == ["hold"]
    assert link.set_mode(LAND).ok and link.action.calls == ["hold", "land"]
    sent = []
    monkeypatch.setattr(link, "command_long", lambda command, params, **kw: sent.append((command, params, kw)))
    link.set_mode(Px4Mode(3))                     # POSCTL: no plugin call for it, DO_SET_MODE as the core sends it
    (command, params, kw), = sent
    assert command == CMD_DO_SET_MODE and params == (1, 3, 0) and kw["final_ack_s"] > 0
