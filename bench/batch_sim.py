"""Batch simulator speed: the full nonlinear closed loop vectorised over trials, beside the scalar
closed loop it must equal, in one run.

- scalar: sim_bridge.closed_loop.fly (sim_bridge's Plant at 1 kHz RK4, its Estimator and
  FlightStack, offboard's Controller at the file's 250 Hz), one x500 in thrust-torque mode on the
  figure-8; ``scalar_steps_per_s`` is its physics steps per wall second (the scalar plant alone is
  ``scalar_plant_steps_per_s``).
- batch, in this process: offboard.batch_sim.BatchClosedLoop on the same loop with ``--trials``
  vehicles hovering in the sweep's wind, gusts and noise, on each backend: fused (the whole loop
  one compiled kernel per control tick, offboard.batch_fused), numba (the plant compiled, the rest
  numpy), numpy; then fused and numba with the controller at 1 kHz, and at the sweep's shard size;
  a vehicle-step is one trial advanced by one 1 ms physics step, its controller, flight stack
  and estimate included at their rates.
- sweep: ``offboard robust``'s run_sweep for 10,000 trials of a 20 s flight (figure-8 then hover)
  on a Dask LocalCluster of 1 and of 2 single-threaded workers (``--sweep-backends``, default
  fused; ``fused,numba`` adds the older kernel's pair): wall time and vehicle-steps/s;
  ``vehicle_steps_per_s`` is the first backend's 2-worker figure (the whole machine).

The trials are x500s drawn from the published practice's ranges except rotor efficiency (+-5 %) and
payload (up to 20 %), so that nearly all fly the whole 20 s (a failed trial stops costing steps; the
count is of the steps flown). ``load_1min`` is the host's load average before each part: on a
shared machine a figure is worth only its side-by-side ratio.

    python -m bench.batch_sim [--json] [--smoke] [--trials N] [--sweep-trials N]
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from .common import parser, table, write_result

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "x500.toml"
FLIGHT_S = 20.0


def load() -> float:
    return os.getloadavg()[0]


def sweep_spec(trials: int, shard_trials: int, flight_s: float = FLIGHT_S):
    from offboard.cli import build_parser
    from offboard.cli.robust import build_spec

    args = build_parser().parse_args(["robust", "--config", str(CONFIG), "--trials", str(trials),
                                      "--shard-trials", str(shard_trials), "--range", "rotor_efficiency=0.95:1.05",
                                      "--range", "payload_frac=0:0.2"])
    spec = build_spec(args)[1]
    from offboard.robust import reference_table
    duration = (len(reference_table(dataclasses.replace(spec, hold_s=0.0)).t_s) - 1) / spec.design.rate_hz
    return dataclasses.replace(spec, hold_s=max(0.0, flight_s - duration))


def scalar_rates(spec, seconds: float) -> dict:
    """The scalar closed loop and the scalar plant alone, physics steps per wall second."""
    from offboard.robust import controller_of
    from offboard.trajectory import load_trajectory
    from sim_bridge.closed_loop import fly
    from sim_bridge.plant import EstimateParams, Plant, plant_params_from_vehicle

    ctl = controller_of(spec)
    v = spec.vehicle
    pp = plant_params_from_vehicle(v, drag_linear_n_per_m_s=0.3, wind_ned_m_s=(1.0, 0.0, 0.0), gust_std_m_s=0.3)
    traj = load_trajectory(spec.trajectory, (0.0, 0.0, 0.0), spec.altitude_m, **dict(spec.trajectory_options))
    ticks = int(seconds * spec.design.rate_hz)
    t0 = time.perf_counter()
    fly(ctl, pp, EstimateParams(position_noise_m=0.002), traj, ticks)
    loop_s = time.perf_counter() - t0
    steps = ticks * int(round(pp.physics_rate_hz / spec.design.rate_hz))
    plant = Plant(pp)
    plant.set_state(down_m=-2.0, rotors_n=[v.mass_kg * v.gravity_m_s2 / 4] * 4)
    rotors = list(plant.rotor_n)
    t0 = time.perf_counter()
    for _ in range(steps):
        plant.set_rotor_commands(rotors)
        plant.step()
    plant_s = time.perf_counter() - t0
    return {"scalar_steps_per_s": steps / loop_s, "scalar_plant_steps_per_s": steps / plant_s, "scalar_steps": steps}


def batch_rate(spec, trials: int, seconds: float, backend: str, rate_hz: float | None = None) -> dict:
    """One shard of ``trials`` in this process hovering ``seconds`` (in the sweep's wind, gusts and
    noise)."""
    from offboard.robust import simulate_shard

    s = dataclasses.replace(spec, trials=trials, shard_trials=trials, backend=backend)
    if rate_hz is not None:
        s = dataclasses.replace(s, design=dataclasses.replace(s.design, rate_hz=rate_hz),
                                ccfg=dataclasses.replace(s.ccfg, rate_hz=rate_hz))
    # Warm: imports, numba's compile (or its cache), numpy's first calls.
    simulate_shard(dataclasses.replace(s, trials=8, shard_trials=8, trajectory="hover",
                                       trajectory_options={"duration_s": 0.05}, hold_s=0.0), 0)
    s = dataclasses.replace(s, trajectory="hover", trajectory_options={"duration_s": seconds}, hold_s=0.0)
    la = load()
    t0 = time.perf_counter()
    r = simulate_shard(s, 0)
    wall = time.perf_counter() - t0
    return {"backend": backend, "trials": trials, "flight_s": seconds, "control_rate_hz": s.design.rate_hz,
            "vehicle_steps": r.vehicle_steps, "wall_s": wall, "vehicle_steps_per_s": r.vehicle_steps / wall,
            "failed": int((r.failure != 0).sum()), "load_1min": la}


def sweep_rate(spec, workers: int, flight_s: float, backend: str) -> dict:
    from offboard.robust import dask_client, run_on_client, _combine, simulate_shard

    spec = dataclasses.replace(spec, backend=backend)
    la = load()
    with dask_client(workers, None) as client:
        # Warm every worker (imports, numba's cache) before the clock starts.
        warm = dataclasses.replace(spec, trials=workers, shard_trials=1, trajectory="hover",
                                   trajectory_options={"duration_s": 0.05}, hold_s=0.0)
        client.gather([client.submit(simulate_shard, warm, k, pure=False) for k in range(workers)])
        t0 = time.perf_counter()
        r = _combine(spec, run_on_client(client, spec), 0.0, workers, "bench")
        wall = time.perf_counter() - t0
    return {"backend": backend, "workers": workers, "trials": spec.trials, "flight_s": flight_s, "shard_trials": spec.shard_trials,
            "vehicle_steps": r.vehicle_steps, "wall_s": wall, "vehicle_steps_per_s": r.vehicle_steps / wall,
            "success_fraction": r.success_fraction, "load_1min": la}


def main(argv=None) -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--trials", type=int, default=4000, help="trials of the in-process runs (default 4000)")
    p.add_argument("--sweep-trials", type=int, default=10000, help="trials of the Dask sweeps (default 10000)")
    p.add_argument("--no-sweep", action="store_true", help="skip the Dask sweeps")
    p.add_argument("--sweep-backends", default="fused",
                   help="comma-separated backends of the Dask sweeps, each on 1 and 2 workers (default fused)")
    args = p.parse_args(argv)
    smoke = args.smoke
    trials = 64 if smoke else args.trials
    sweep_trials = 40 if smoke else args.sweep_trials
    seconds = 0.2 if smoke else 5.0
    flight_s = 0.5 if smoke else FLIGHT_S
    spec = sweep_spec(sweep_trials, 20 if smoke else min(1250, max(1, sweep_trials // 8)), flight_s=flight_s)
    rows = []
    la = load()
    sc = scalar_rates(spec, 0.2 if smoke else 4.0)
    sc["load_1min"] = la
    short = min(seconds, 2.0)
    batch = [batch_rate(spec, trials, seconds, "fused"), batch_rate(spec, trials, seconds, "numba"),
             batch_rate(spec, trials, short, "numpy"),
             batch_rate(spec, trials, short, "fused", rate_hz=1000.0),
             batch_rate(spec, trials, short, "numba", rate_hz=1000.0),
             batch_rate(spec, spec.shard_trials, seconds, "fused"), batch_rate(spec, spec.shard_trials, seconds, "numba")]
    backends = [b for b in args.sweep_backends.split(",") if b]
    sweeps = [] if args.no_sweep else [sweep_rate(spec, w, flight_s, b) for b in backends for w in (1, 2)]
    rows.append({"what": "scalar closed loop (sim_bridge + Controller)", "steps_s": sc["scalar_steps_per_s"],
                 "wall_s": sc["scalar_steps"] / sc["scalar_steps_per_s"], "load": sc["load_1min"]})
    for b in batch:
        rows.append({"what": f"batch in process, {b['backend']}, {b['trials']} trials, control {b['control_rate_hz']:g} Hz",
                     "steps_s": b["vehicle_steps_per_s"], "wall_s": b["wall_s"], "load": b["load_1min"]})
    for s in sweeps:
        rows.append({"what": f"sweep {s['trials']} x {s['flight_s']:g} s, {s['backend']}, Dask {s['workers']} worker(s)",
                     "steps_s": s["vehicle_steps_per_s"], "wall_s": s["wall_s"], "load": s["load_1min"]})
    headline = sweeps[1]["vehicle_steps_per_s"] if sweeps else batch[0]["vehicle_steps_per_s"]
    result = {"smoke": smoke, "vehicle_steps_per_s": headline, "scalar_steps_per_s": sc["scalar_steps_per_s"],
              "speedup_vs_scalar": headline / sc["scalar_steps_per_s"], "scalar": sc, "batch": batch,
              "sweeps": sweeps,
              "scaling_1_to_2_workers": (sweeps[1]["vehicle_steps_per_s"] / sweeps[0]["vehicle_steps_per_s"]
                                         if len(sweeps) >= 2 else None),
              "numba_over_numpy": batch[1]["vehicle_steps_per_s"] / batch[2]["vehicle_steps_per_s"],
              "fused_over_numba": batch[0]["vehicle_steps_per_s"] / batch[1]["vehicle_steps_per_s"],
              "fused_over_numba_shard": batch[5]["vehicle_steps_per_s"] / batch[6]["vehicle_steps_per_s"]}
    path = write_result("batch_sim", result, args.out, args.smoke)
    if args.json:
        print(json.dumps(result))
    else:
        print(table(rows, [("what", "run", "s"), ("steps_s", "vehicle-steps/s", ".3g"), ("wall_s", "wall s", ".1f"),
                           ("load", "load 1 min", ".1f")]))
    print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
