"""`offboard tune` as a user runs it: the table (golden file), --json keys, overrides, --plot, --write."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.cli import build_parser, main
from offboard.config import ConfigError, load_config
from offboard.gains_file import load_or_design

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "golden"


def tune(*args, capsys):
    code = main(["tune", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_seed_poles_json_has_the_seed_001_numbers(capsys):
    code, out, _ = tune("--config", str(ROOT / "configs/seed.toml"), "--design", "poles", "--json", capsys=capsys)
    assert code == 0
    j = json.loads(out)
    for key in ("state_order", "input_order", "K", "poles", "controllable", "loops"):
        assert key in j
    assert j["state_order"] == ["x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "p", "q", "r"]
    assert j["input_order"] == ["T", "Mx", "My", "Mz"]
    assert np.array(j["K"]).shape == (4, 12)
    assert j["controllable"] is True
    roll = j["loops"]["roll"]
    assert np.allclose(roll["K"], [0.00175, 0.00049], rtol=1e-9, atol=0)
    assert np.allclose(sorted(roll["poles"]), [[-3.5, -3.5707], [-3.5, 3.5707]], atol=1e-4)
    assert roll["zeta"] == pytest.approx(0.7) and roll["wn"] == pytest.approx(5.0)
    assert roll["overshoot_pct"] == pytest.approx(4.6, abs=0.05)
    assert roll["settling_s"] == pytest.approx(1.2, abs=0.05)
    for name in ("roll", "pitch", "yaw", "vertical", "lateral", "longitudinal"):
        assert set(j["loops"][name]) >= {"K", "poles", "zeta", "wn", "overshoot_pct", "settling_s"}


def test_table_matches_golden_file(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    code, out, _ = tune("--config", "configs/seed.toml", "--design", "poles", capsys=capsys)
    assert code == 0
    assert out == (GOLDEN / "tune_seed_poles.txt").read_text()


@pytest.mark.parametrize("kind", ["poles", "lqr", "dlqr", "lqi", "rates", "attitude"])
def test_every_design_kind_prints(kind, capsys):
    code, out, _ = tune("--config", str(ROOT / "configs/x500.toml"), "--design", kind, "--json", capsys=capsys)
    j = json.loads(out)
    assert code == 0 and j["design"] == kind and j["controllable"]
    assert all(p[0] < 0 for p in j["poles"]) or (kind == "dlqr" and all(np.hypot(*p) < 1 for p in j["poles"]))


def test_overrides_change_the_design(capsys):
    _, out, _ = tune("--config", str(ROOT / "configs/seed.toml"), "--design", "poles", "--zeta", "roll=0.9",
                     "--wn", "roll=6", "--json", capsys=capsys)
    roll = json.loads(out)["loops"]["roll"]
    assert roll["zeta"] == pytest.approx(0.9) and roll["wn"] == pytest.approx(6.0)
    _, out, _ = tune("--config", str(ROOT / "configs/x500.toml"), "--design", "lqr", "--json", capsys=capsys)
    _, out2, _ = tune("--config", str(ROOT / "configs/x500.toml"), "--design", "lqr", "--max-state", "x=0.05",
                      "--r", "Mx=100", "--json", capsys=capsys)
    assert json.loads(out)["K"] != json.loads(out2)["K"]
    _, out, _ = tune("--config", str(ROOT / "configs/x500.toml"), "--design", "dlqr", "--rate-hz", "50",
                     "--json", capsys=capsys)
    assert json.loads(out)["dt_s"] == pytest.approx(0.02)


@pytest.mark.parametrize("flag,value,problem", [("--zeta", "rol=0.7", "unknown name 'rol'"),
                                                ("--wn", "roll=fast", "not a number"),
                                                ("--max-state", "x=-1", "must be > 0"),
                                                ("--rate-hz", "0", "must be in")])
def test_bad_override_is_a_clear_error(flag, value, problem, capsys):
    code, _, err = tune("--config", str(ROOT / "configs/seed.toml"), flag, value, capsys=capsys)
    assert code == 2 and problem in err and flag in err


def test_analysis_shows_modes_and_open_vs_closed_loop(capsys):
    _, out, _ = tune("--config", str(ROOT / "configs/seed.toml"), "--design", "poles", "--analysis",
                     "--initial", "phi=0.1", "--json", capsys=capsys)
    a = json.loads(out)["analysis"]["roll"]
    assert a["x0"] == [0.1, 0.0]
    assert len(a["eigenvectors"]) == 2
    assert abs(a["closed_loop_x_end"][0]) < 1e-3
    assert a["open_loop_x_end"][0] == pytest.approx(0.1)   # double integrator: error stays (or grows)


def test_plot_writes_a_png(tmp_path, capsys):
    png = tmp_path / "tune.png"
    code, _, _ = tune("--config", str(ROOT / "configs/x500.toml"), "--design", "dlqr", "--plot", str(png),
                      capsys=capsys)
    assert code == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_write_stores_gains_keeps_comments_and_loads_back(tmp_path, capsys):
    path = tmp_path / "x500.toml"
    shutil.copy(ROOT / "configs/x500.toml", path)
    before = path.read_text()
    code, out, _ = tune("--config", str(path), "--design", "lqi", "--max-state", "x=0.2", "--write", "--json",
                        capsys=capsys)
    assert code == 0
    after = path.read_text()
    assert after.startswith(before.rstrip("\n"))                 # every line of the user's file kept
    assert "# Where the numbers come from" in after and "[gains]" in after
    assert list(tmp_path.iterdir()) == [path]                     # no temporary file left behind
    cfg = load_config(path)
    d = load_or_design(cfg, "lqi")
    assert d.from_gains
    assert np.allclose(d.K, json.loads(out)["K"])                 # the tuned gains, not the file's defaults
    assert d.spec["max_state"]["x"] == 0.2
    # writing again replaces the table rather than adding another
    tune("--config", str(path), "--design", "lqi", "--write", capsys=capsys)
    assert path.read_text().count("[gains]") == 1
    # a changed vehicle makes the stored gains stale: a fresh design is used
    path.write_text(path.read_text().replace("mass = 2.0", "mass = 2.2"))
    assert not load_or_design(load_config(path), "lqi").from_gains



def _written(tmp_path, capsys, *extra) -> Path:
    path = tmp_path / "x500.toml"
    shutil.copy(ROOT / "configs/x500.toml", path)
    assert tune("--config", str(path), "--design", "lqi", "--write", *extra, capsys=capsys)[0] == 0
    return path


def test_stored_gains_are_fingerprinted_on_parsed_values(tmp_path, capsys):
    # The same numbers written another way are the same vehicle: the stored gains still apply.
    path = _written(tmp_path, capsys)
    path.write_text(path.read_text().replace("mass = 2.0 ", "mass = 2   "))
    cfg = load_config(path)
    assert cfg.raw["vehicle"]["mass"] == 2 and isinstance(cfg.raw["vehicle"]["mass"], int)
    d = load_or_design(cfg, "lqi")
    assert d.from_gains and d.stale_gains == ""


def test_an_lqr_edit_after_write_makes_the_stored_gains_stale_and_says_so(tmp_path, capsys):
    path = _written(tmp_path, capsys)
    stored = load_or_design(load_config(path), "lqi")
    assert stored.from_gains
    path.write_text(path.read_text().replace("max_state = { x = 0.3,", "max_state = { x = 0.6,"))
    d = load_or_design(load_config(path), "lqi")
    assert not d.from_gains
    assert d.stale_gains == "stored [gains] not used: the [controller] settings changed since offboard tune --write"
    assert not np.allclose(d.K, stored.K)                  # designed anew from the edited weights
    # offboard run says it on the console.
    from offboard.cli.run import setup_flight
    import argparse
    setup_flight(argparse.Namespace(config=str(path), mode="thrust-torque", trajectory=None, rate_hz=None,
                                    no_feedforward=False))
    err = capsys.readouterr().err
    assert f"{path}: stored [gains] not used: the [controller] settings changed" in err


def test_malformed_stored_gains_are_an_error_whatever_design_is_flown(tmp_path, capsys):
    path = _written(tmp_path, capsys)
    text = path.read_text()
    start = text.index("K = [")
    end = text.index("]\n", text.index("]", start) + 1) + 2
    path.write_text(text[:start] + "K = [[1.0, 2.0]]\n" + text[end:])
    for kind in ("lqi", "lqr"):       # a table for another design is checked too, before any design
        with pytest.raises(ConfigError) as e:
            load_or_design(load_config(path), kind)
        assert e.value.key == "gains.K" and "finite 4 x 16 matrix" in e.value.problem


def test_every_documented_option_exists():
    """Each option the README and --help examples use is accepted by the parser."""
    parser = build_parser()
    tune_help = parser._subparsers._group_actions[0].choices["tune"].format_help()
    for opt in ("--config", "--design", "--rate-hz", "--zeta", "--wn", "--max-state", "--max-input",
                "--max-integral", "--q", "--r", "--json", "--plot", "--write", "--analysis", "--initial"):
        assert opt in tune_help
    readme = (ROOT / "README.md").read_text()
    commands = [line.split("#")[0].split() for line in readme.splitlines()
                if line.strip().startswith("offboard ")]
    assert len(commands) >= 8
    for words in commands:
        parser.parse_args(words[1:])      # SystemExit (status 2) on an unknown option


def test_console_script_help():
    exe = shutil.which("offboard") or str(Path(sys.executable).parent / "offboard")
    p = subprocess.run([exe, "tune", "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "examples:" in p.stdout and "u = u_trim - K" in p.stdout


def test_stored_gains_that_apply_are_used_without_designing(tmp_path, capsys, monkeypatch):
    # Gains done once: with a [gains] table that applies, no gain is computed (no place, lqr or
    # dlqr call); the stored K is flown as stored, analysed on the kind's model.
    path = _written(tmp_path, capsys)
    fresh = load_or_design(load_config(path), "lqi")
    import offboard.design as design_mod

    def refuse(*_a, **_k):
        raise AssertionError("a gain was computed although the stored gains apply")

    for name in ("lqr", "dlqr", "place", "acker"):
        monkeypatch.setattr(design_mod.control, name, refuse)
    d = load_or_design(load_config(path), "lqi")
    assert d.from_gains and d.stale_gains == ""
    np.testing.assert_array_equal(d.K, fresh.K)
    np.testing.assert_allclose(d.poles, fresh.poles)
    # A stale table needs a design: that one is computed (and here refused).
    path.write_text(path.read_text().replace("mass = 2.0", "mass = 2.2"))
    with pytest.raises(AssertionError, match="a gain was computed"):
        load_or_design(load_config(path), "lqi")
