"""pytest plugin (installed with the package, entry point ``pytest11``): fixtures that fly real
flight stacks.

- ``px4_sitl``: a fresh PX4 SITL instance, ready to arm, on a free instance number, stopped by
  PID after the test. ``px4_sitl.connection`` is the controller's connection string,
  ``px4_sitl.ulogs()`` PX4's flight logs (with SIH's ground truth).
- ``px4_sitl_factory``: ``px4_sitl_factory(params={"SIH_MASS": 1.25})`` for parameters at boot or
  several vehicles in one test; each is stopped after the test.

PX4 is found through ``OFFBOARD_PX4_SITL`` (see `offboard.sitl`); without it these tests skip with
one line saying so, except under ``CI`` (set by CI services and by ``.ci/run``), where a PX4 test
that cannot run fails: CI must fly them.
"""
from __future__ import annotations

import os

import pytest

from .sitl import PX4, SitlInstance, SitlUnavailable, sitl_command


def _require(layout) -> None:
    try:
        sitl_command(layout)
    except SitlUnavailable as e:
        if os.environ.get("CI"):
            pytest.fail(f"{e}: under CI the {layout.name} SITL tests must run", pytrace=False)
        pytest.skip(str(e))


@pytest.fixture
def px4_sitl_factory():
    _require(PX4)
    started: list[SitlInstance] = []

    def start(params: dict | None = None, instance: int | None = None) -> SitlInstance:
        inst = SitlInstance(PX4, instance=instance, params=params).start()
        started.append(inst)
        try:
            inst.wait_ready()
        except BaseException:
            inst.stop()
            raise
        return inst

    yield start
    for inst in started:
        inst.stop()


@pytest.fixture
def px4_sitl(px4_sitl_factory) -> SitlInstance:
    return px4_sitl_factory()
