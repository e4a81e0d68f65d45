"""offboard robust: reproducible sweeps (in process, across Dask worker counts, through a dead
worker), success on the nominal vehicle, bad input refused or reported, the CLI's JSON and picture."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import tomlkit

from offboard.cli import build_parser
from offboard.cli.robust import build_spec
from offboard.robust import FACTORS, SweepSpec, run_on_client, run_sweep
from waiting import until

ROOT = Path(__file__).resolve().parents[1]
# Sweeps and subprocesses on a shared 2-core machine: generous bounds, never timing thresholds.
pytestmark = pytest.mark.timeout(900)
CONFIGS = ROOT / "configs"


def short_config(tmp_path: Path, name: str = "x500.toml", **robust) -> Path:
    """The vehicle file with a 1 s hover instead of the figure-8, so a sweep takes seconds."""
    doc = tomlkit.parse((CONFIGS / name).read_text())
    doc["flight"]["trajectory"] = "hover"
    doc["flight"]["trajectory_options"]["hover"]["duration_s"] = 1.0
    t = tomlkit.table()
    t["hold_s"] = 0.2
    for k, v in robust.items():
        t[k] = v
    doc["robust"] = t
    path = tmp_path / name
    path.write_text(tomlkit.dumps(doc))
    return path


def spec_for(path: Path, *argv: str) -> SweepSpec:
    args = build_parser().parse_args(["robust", "--config", str(path), *argv])
    return build_spec(args)[1]


def same(a, b) -> None:
    np.testing.assert_array_equal(a.failure, b.failure)
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k], err_msg=k)
    for k in a.factors:
        np.testing.assert_array_equal(a.factors[k], b.factors[k], err_msg=k)


def test_same_seed_same_sweep_other_seed_other_vehicles(tmp_path):
    spec = spec_for(short_config(tmp_path), "--trials", "30", "--shard-trials", "8")
    a, b = run_sweep(spec), run_sweep(spec)
    same(a, b)
    c = run_sweep(dataclasses.replace(spec, seed=1))
    assert not np.array_equal(a.factors["mass_scale"], c.factors["mass_scale"])
    assert len(a.failure) == 30 and a.spec.n_shards == 4


@pytest.mark.parametrize("mode", ["thrust-torque", "rates", "attitude"])
def test_the_nominal_vehicle_succeeds_in_every_mode(tmp_path, mode):
    fixed = {name: f.nominal for name, f in FACTORS.items() if name != "delay_s"}
    spec = spec_for(short_config(tmp_path, **fixed), "--trials", "4", "--mode", mode)
    r = run_sweep(spec)
    assert r.success_fraction == 1.0, r.failure
    assert np.all(r.metrics["rms_error_m"] < 0.05)


def test_dask_workers_give_the_single_process_results_even_when_a_worker_dies(tmp_path):
    from distributed import Client, LocalCluster

    spec = spec_for(short_config(tmp_path), "--trials", "24", "--shard-trials", "4")
    alone = run_sweep(spec)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=40) as cluster, Client(cluster) as client:
        same(alone, run_sweep_on(client, spec))
        # Again with a longer flight, and one worker killed while it flies a shard: Dask re-runs it.
        slow = dataclasses.replace(spec, hold_s=3.0, seed=5)
        alone_slow = run_sweep(slow)
        pids = client.run(os.getpid)
        box = {}
        t = threading.Thread(target=lambda: box.update(r=run_sweep_on(client, slow)))
        t.start()
        busy = until(lambda: next((a for a, tasks in client.processing().items() if tasks), None), timeout_s=60,
                     every_s=0.005)
        assert busy, "no shard ever ran on a worker"
        os.kill(pids[busy], signal.SIGKILL)
        t.join(timeout=240)
        assert not t.is_alive()
        same(alone_slow, box["r"])


def run_sweep_on(client, spec):
    from offboard.robust import _combine

    return _combine(spec, run_on_client(client, spec), 0.0, 2, "test")


def test_two_local_workers_through_the_cli_flags(tmp_path):
    spec = spec_for(short_config(tmp_path), "--trials", "10", "--shard-trials", "5")
    same(run_sweep(spec), run_sweep(spec, workers=2))


def cli(*argv, timeout=600):
    return subprocess.run([sys.executable, "-m", "offboard", "robust", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_cli_json_picture_and_refly_files(tmp_path):
    path = short_config(tmp_path, trials=12, shard_trials=6)
    out = tmp_path / "out"
    run = cli("--config", str(path), "--json", "--out", str(out), "--no-progress", "--when2fail", "mass_scale",
              "--delay-margin", "--ramp-points", "12")
    assert run.returncode == 0, run.stderr[-2000:]
    doc = json.loads(run.stdout)
    assert 0.0 <= doc["success_fraction"] <= 1.0 and doc["trials"] == 12
    assert (out / "robust.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "summary.json").read_text())["success_fraction"] == doc["success_fraction"]
    w = doc["worst"][0]
    refly = Path(w["refly"].split()[2])
    from offboard.config import load_config
    from sim_bridge.sim_config import parse_sim_table
    cfg = load_config(refly)                    # sim-bridge reads it: a valid [sim] table
    sim = parse_sim_table(refly, cfg.raw["sim"])
    assert sim.rotor_scale == pytest.approx(w["factors"]["rotor_efficiency"], abs=1e-6)
    assert doc["when2fail"]["mass_scale"]["points"] == 12
    lin = doc["margins"]["linear"]
    assert set(lin) >= {"roll", "pitch", "vertical"} and lin["roll"]["phase_margin_deg"] > 30
    assert "delay_margin_s" in doc["margins"]["measured"]


@pytest.mark.parametrize("argv,names", [
    (["--range", "mass_scale=-1:1"], "mass_scale"),
    (["--range", "bogus=1:2"], "bogus"),
    (["--trials", "0"], "--trials"),
    (["--when2fail", "colour"], "--when2fail"),
    (["--trajectory", "spiral"], "trajectory"),
])
def test_bad_flags_are_one_line_and_exit_2(tmp_path, argv, names):
    run = cli("--config", str(short_config(tmp_path)), *argv, timeout=300)
    assert run.returncode == 2, run.stderr
    line = run.stderr.strip()
    assert "\n" not in line and "Traceback" not in line and names in line


def test_bad_files_are_one_line_and_exit_2(tmp_path):
    neg = tmp_path / "neg.toml"
    neg.write_text((CONFIGS / "x500.toml").read_text().replace("mass = 2.0 ", "mass = -2.0 "))
    weak = tmp_path / "weak.toml"
    weak.write_text((CONFIGS / "x500.toml").read_text().replace("max_rotor_thrust = 8.0", "max_rotor_thrust = 4.0"))
    bad_range = short_config(tmp_path, payload_frac=[0.5, 0.1])
    for path, key in ((neg, "vehicle.mass"), (weak, "vehicle.max_rotor_thrust"), (bad_range, "robust.payload_frac")):
        run = cli("--config", str(path), timeout=300)
        assert run.returncode == 2, run.stderr
        assert key in run.stderr and "Traceback" not in run.stderr and run.stderr.count("\n") == 1


def test_trials_that_cannot_hover_are_reported_not_a_crash(tmp_path):
    spec = spec_for(short_config(tmp_path, motor_scale=0.3, rotor_efficiency=1.0, payload_frac=0.0), "--trials", "6")
    r = run_sweep(spec)
    assert r.success_fraction == 0.0
    from offboard.robust import CANNOT_HOVER
    assert np.all(r.failure == CANNOT_HOVER)


def test_the_sweep_centres_where_the_simulator_flies():
    # sim-bridge flies the vehicle's drag where [sim] has none (sih_quadx: SIH's drag is the
    # vehicle's); the sweep centred on zero drag there. Every other centre default is the
    # simulator's own (offboard keeps a copy, as it does not import sim_bridge).
    from offboard.config import load_config, table_schema
    from offboard.robust import SIM_CENTRE, sim_centre
    from sim_bridge.sim_config import SimConfig, parse_sim_table, plant_params
    cfg = load_config(CONFIGS / "sih_quadx.toml")
    assert "drag_linear" not in cfg.raw["sim"] and cfg.vehicle.drag_linear_n_per_m_s > 0
    centre = sim_centre(cfg)
    plant = plant_params(cfg.vehicle, parse_sim_table(cfg.path, cfg.raw["sim"]))
    assert centre["drag_linear"] == plant.drag_linear_n_per_m_s == cfg.vehicle.drag_linear_n_per_m_s
    assert centre["drag_rotational"] == plant.drag_rotational_nm_per_rad_s
    sim_keys = table_schema(SimConfig)
    for key, default in SIM_CENTRE.items():
        assert sim_keys[key].default == default, key
