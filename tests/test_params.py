"""The parameter table (offboard.params), the live values and what a set does (offboard.params_tuner),
the controller's bumpless swap, and `offboard params`; no network here (test_param_server.py flies)."""
from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from offboard.cli import main
from offboard.config import ControllerConfig, LoopSpec, keys_of, load_config
from offboard.controller import Controller
from offboard.envelope import FlightConfig
from offboard.design import DEFAULT_POLES, closed_loop_problems, design
from offboard.frames import euler_to_quat
from offboard.gains_file import load_or_design, write_gains
from offboard.link.param_server import INT32, REAL32, decode, encode
from offboard.params import (MAX_ID_LEN, PREFIX, SAVE_ID, all_params, markdown_table,
                             params_for)
from offboard.params_tuner import LiveParams
from offboard.state import VehicleState
from offboard.trajectory import hold_reference

REPO = Path(__file__).resolve().parents[1]


def live_for(path: Path, mode: str) -> LiveParams:
    from offboard.cli.run import pick_design_kind
    cfg = load_config(path)
    d = load_or_design(cfg, pick_design_kind(cfg, mode))
    return LiveParams(cfg, Controller(d, cfg.vehicle, cfg.controller, mode))


def copy_config(tmp_path: Path, name: str = "sih_quadx") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text((REPO / "configs" / f"{name}.toml").read_text(encoding="utf-8"), encoding="utf-8")
    return path


def test_ids_are_short_prefixed_and_unique():
    ids = [p.id for p in all_params()]
    assert len(ids) == len(set(ids))
    assert all(i.startswith(PREFIX) and len(i) <= MAX_ID_LEN and re.fullmatch(r"[A-Z0-9_]+", i) for i in ids)


def test_ranges_are_the_vehicle_files_own_checks():
    # One owner: a value the file refuses is refused over MAVLink with the same words.
    limits = {f.name: k for f, k in keys_of(ControllerConfig) if k.section == "limits"}
    tilt = next(p for p in all_params() if p.source == "controller.limits.max_tilt_deg")
    problem = limits["max_tilt_deg"].field.checks[0](120.0)
    assert tilt.check(120.0) == problem == "must be in [1.0, 89.0], got 120.0"
    assert (tilt.min, tilt.max) == (1.0, 89.0)
    wn = next(p for p in all_params() if p.id == "OFB_RLL_WN")
    assert wn.min == 0.0 and wn.min_exclusive and math.isinf(wn.max) and wn.check(0.0) == "must be > 0, got 0.0"
    assert wn.check(math.nan) is not None and wn.check(12.0) is None


def test_int32_travels_bytewise_in_the_float_field():
    save = next(p for p in all_params() if p.id == SAVE_ID)
    assert save.type == INT32
    wire = encode(save, 1)
    assert wire != 1.0 and np.float32(wire).tobytes() == (1).to_bytes(4, "little")
    assert decode(save, wire, INT32) == 1.0
    assert decode(save, 1.0, REAL32) == 1.0          # a station that sends the number as a float


def test_the_set_served_is_the_design_kinds():
    rates = live_for(REPO / "configs" / "sih_quadx.toml", "rates")
    ids = {p.id for p in rates.table}
    states = rates.controller.error_names
    assert "OFB_MAXU_P" in ids and ("OFB_MAXS_P" in ids) == ("p" in states)   # over the design's states
    assert ("OFB_MAXI_X" in ids) == ("int_x" in states) and "OFB_MAXU_MX" not in ids
    assert not any(i.endswith("_WN") for i in ids)
    poles = live_for(REPO / "configs" / "seed.toml", "thrust-torque")
    if poles.kind == "poles":
        assert {"OFB_RLL_WN", "OFB_RLL_ZETA"} <= {p.id for p in poles.table}
    table = params_for("poles", (), ())
    assert [p.id for p in table][:2] == ["OFB_RLL_ZETA", "OFB_RLL_WN"]


def test_values_in_force_are_the_designs():
    live = live_for(REPO / "configs" / "sih_quadx.toml", "rates")
    spec = live.design.spec
    for i, p in enumerate(live.table):
        if p.path and p.path[0] == "max_state":
            assert live.value(i) == pytest.approx(spec["max_state"][p.path[1]])
        if p.path and p.path[0] == "max_input":
            assert live.value(i) == pytest.approx(spec["max_input"][p.path[1]])
    assert live.value(live.index["OFB_TILT_MAX"]) == live.ccfg.max_tilt_deg
    assert math.isnan(live.value(live.index["OFB_LAT_P99"]))       # no flight yet


def test_a_set_designs_anew_and_stages_the_gains():
    live = live_for(REPO / "configs" / "sih_quadx.toml", "rates")
    K_before = live.controller.K.copy()
    r = live.set("OFB_MAXS_PHI", 0.2)
    assert r.ok and r.value == pytest.approx(0.2) and r.staged is not None
    assert live.design.spec["max_state"]["phi"] == pytest.approx(0.2)
    assert np.array_equal(live.controller.K, K_before)            # not before the loop's step
    live.controller.reset()                                        # (on the ground: taken at once)
    assert r.staged.applied.is_set() and not np.allclose(live.controller.K, K_before)


@pytest.mark.parametrize("pid, value, why", [
    ("OFB_TILT_MAX", 120.0, "must be in [1.0, 89.0]"),
    ("OFB_MAXS_PHI", -1.0, "must be > 0"),
    ("OFB_THR_MIN", 0.97, "must be below max_thrust_frac"),
    ("OFB_MAXS_PHI", 0.0003, "too fast for the loop rate"),
    ("OFB_MAXS_PHI", 0.0001, "unstable at 250 Hz"),
    ("OFB_LAT_P99", 1.0, "read-only"),
])
def test_refused_values_keep_the_value_in_force(pid, value, why):
    live = live_for(REPO / "configs" / "sih_quadx.toml", "rates")
    before = live.value(live.index[pid])
    r = live.set(pid, value)
    assert not r.ok and why in r.why, r.why
    assert r.value == before or (math.isnan(r.value) and math.isnan(before))
    assert live.controller._staged is None or live.controller._staged is live.controller._taken


def test_an_unstable_pole_placement_is_refused():
    cfg = load_config(REPO / "configs" / "seed.toml")
    ccfg = dataclasses.replace(cfg.controller, design="poles")
    live = LiveParams(cfg, Controller(design(cfg.vehicle, ccfg, "poles"), cfg.vehicle, ccfg, "thrust-torque"))
    r = live.set("OFB_RLL_WN", 5000.0)
    assert not r.ok and "unstable at" in r.why, r.why
    assert live.value(live.index["OFB_RLL_WN"]) == cfg.controller.poles["roll"].wn_rad_s
    assert live.set("OFB_RLL_WN", 10.0).ok
    problems = closed_loop_problems(design(cfg.vehicle, dataclasses.replace(
        ccfg, poles={**DEFAULT_POLES, "roll": LoopSpec(0.7, 5000.0)}), "poles", analyse=False))
    assert any("unstable" in p for p in problems)


def _flying(ctl: Controller, steps: int = 100):
    ref = hold_reference(np.array([0.0, 0.0, -2.0]), 0.3)
    q = tuple(float(x) for x in euler_to_quat(0.05, -0.03, 0.4))
    st = VehicleState(0.0, (0.3, -0.2, -1.8), (0.1, 0.2, 0.0), q, (0.1, 0.0, 0.05))
    for _ in range(steps):
        ctl.command(st, ref, 0.004)
    return st, ref


@pytest.mark.parametrize("mode, kind, integral", [("rates", "rates", False), ("rates", "rates", True),
                                                  ("thrust-torque", "lqi", False),
                                                  ("thrust-torque", "poles", False)])
def test_a_swap_at_a_step_leaves_the_command_continuous(mode, kind, integral):
    cfg = load_config(REPO / "configs" / "sih_quadx.toml")
    ccfg = dataclasses.replace(cfg.controller, integral=integral)
    ctl = Controller(design(cfg.vehicle, ccfg, kind), cfg.vehicle, ccfg, mode)
    st, ref = _flying(ctl)
    u0 = ctl.last_info().command_unlimited
    new = dataclasses.replace(ccfg, poles={**DEFAULT_POLES, "roll": LoopSpec(0.7, 12.0)},
                              max_state={"phi": 0.15, "x": 0.3})
    staged = ctl.stage(design(cfg.vehicle, new, kind, analyse=False), new)
    ctl.command(st, ref, 0.004)
    u1 = ctl.last_info().command_unlimited
    without = max(staged.step_without_reseed)
    assert staged.applied.is_set() and without > 0.05
    # The swap's own step is nothing (round-off); between the two steps only what one more step
    # of integration makes.
    assert max(staged.jump) < 1e-9 * max(1.0, without)
    assert float(np.max(np.abs(u1 - u0))) < 0.05 * without
    # And the new law is in force once the blend has faded.
    for _ in range(200):
        ctl.command(st, ref, 0.004)
    assert ctl._blend is None and ctl.ccfg is new


def test_save_writes_the_values_set_and_keeps_comments(tmp_path):
    path = copy_config(tmp_path)
    text = path.read_text()
    assert "#" in text
    live = live_for(path, "rates")
    assert live.set("OFB_MAXS_PHI", 0.25).ok and live.set("OFB_TILT_MAX", 30.0).ok
    r = live.set(SAVE_ID, encode(live.table[live.index[SAVE_ID]], 1) and 1.0)
    assert r.ok
    after = path.read_text()
    for line in text.splitlines():
        if line.strip().startswith("#"):
            assert line in after
    cfg = load_config(path)
    assert cfg.controller.max_state["phi"] == 0.25 and cfg.controller.max_tilt_deg == 30.0
    assert not list(tmp_path.glob(".*.tmp"))
    again = live_for(path, "rates")
    assert again.value(again.index["OFB_MAXS_PHI"]) == pytest.approx(0.25)


def test_save_rewrites_stored_gains_so_they_still_apply(tmp_path):
    path = copy_config(tmp_path)
    cfg = load_config(path)
    write_gains(cfg, design(cfg.vehicle, cfg.controller, "rates"))
    live = live_for(path, "rates")
    assert live.design.from_gains
    assert live.set("OFB_MAXS_PHI", 0.25).ok
    assert "[gains]" in live.save()
    d = load_or_design(load_config(path), "rates")
    assert d.from_gains and not d.stale_gains
    assert np.allclose(d.K, live.design.K)


def test_params_cli_lists_every_parameter(capsys):
    assert main(["params", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["params"]
    assert [r["id"] for r in rows] == [p.id for p in all_params()]
    assert all(r["meaning"] and "unit" in r and "min" in r and "max" in r for r in rows)
    assert main(["params", "--config", str(REPO / "configs" / "sih_quadx.toml"), "--mode", "rates", "--json"]) == 0
    served = json.loads(capsys.readouterr().out)["params"]
    tilt = next(r for r in served if r["id"] == "OFB_TILT_MAX")
    assert tilt["value"] == 35.0 and [r["index"] for r in served] == list(range(len(served)))


def test_readme_holds_the_same_table():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert markdown_table() in readme, "README's parameter table differs: paste offboard.params.markdown_table()"


def test_params_cli_bad_file_is_one_line(tmp_path, capsys):
    assert main(["params", "--config", str(tmp_path / "none.toml")]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0


def test_a_bad_gcs_url_is_one_line(tmp_path, capsys):
    assert main(["run", "--config", str(REPO / "configs" / "x500.toml"), "--gcs", "bogus:thing"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("offboard: error: --gcs: 'bogus:thing'") and "\n" not in err


def test_a_busy_gcs_port_is_one_line(tmp_path, capsys):
    import socket
    from offboard.cli.demo import free_udp_port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        busy = s.getsockname()[1]
        code = main(["run", "--config", str(REPO / "configs" / "x500.toml"), "--connect",
                     f"udpin:127.0.0.1:{free_udp_port()}", "--gcs", f"udpin:127.0.0.1:{busy}",
                     "--log-dir", str(tmp_path / "log")])
    assert code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert lines == [f"offboard: error: --gcs: cannot open 'udpin:127.0.0.1:{busy}': [Errno 98] Address already in use"]


def test_the_envelope_is_set_through_its_owner_and_saved(tmp_path):
    path = copy_config(tmp_path)
    live = live_for(path, "rates")
    asked = []

    def apply(fc):
        asked.append(fc)
        return "the planned figure8 would leave it" if fc.max_speed_m_s < 1.0 else None

    live.on_flight_config = apply
    assert live.value(live.index["OFB_ENV_TILT"]) == live.fc.max_tilt_deg
    r = live.set("OFB_ENV_SPEED", 0.5)
    assert not r.ok and "would leave it" in r.why and live.fc.max_speed_m_s != 0.5
    assert live.set("OFB_ENV_SPEED", 4.0).ok and asked[-1].max_speed_m_s == 4.0 and live.fc is asked[-1]
    assert not live.set("OFB_ENV_TILT", 95.0).ok                        # the file's own range
    live.save()
    assert FlightConfig.from_config(load_config(path)).max_speed_m_s == 4.0
