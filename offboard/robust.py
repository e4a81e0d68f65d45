"""Monte-Carlo robustness: many vehicles the design might really meet, flown through the batch
closed loop (:mod:`offboard.batch_sim`), in shards that run in this process or on Dask workers.

A sweep (:class:`SweepSpec`) is everything a shard needs: the vehicle, controller config and
design, the output mode, the trajectory, the envelope, the factor ranges, the success criteria and
the seed. Shard ``k`` flies trials ``k*shard_trials ..`` with its own random streams
(``SeedSequence([seed, k, ...])``), so the results depend on the seed and the shard size, never on
how many processes or machines run the shards, nor in which order they finish.

Factors (:data:`FACTORS`) follow the published practice (AdaptiveQuadBench): +-10 % on mass,
inertia, arm, torque coefficient, motor constant and motor lag; rotor efficiency +-30 % per rotor;
payload up to 50 % of the mass with its centre of mass off-centre; wind 0-3 m/s from any direction
with first-order (Dryden-like) gusts. Drag, estimate noise and delay are centred on the file's
``[sim]`` values. Ranges come from the ``[robust]`` table (``key = [lo, hi]`` or a number) and
flags. A trial succeeds when it keeps the ``[flight]`` envelope (tilt, speed, altitude band,
geofence) and never touches the ground, ends within ``final_error_m`` of the reference, and never
stays saturated longer than ``saturation_runaway_s``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .batch_sim import FAILURES, BatchClosedLoop, Envelope, RefTable, TrialParams
from .config import ConfigError, Field, check_table, in_range, key, non_negative, positive, table_schema
from .controller import Controller
from .model import allocation_matrix, max_collective_n

CANNOT_HOVER = len(FAILURES)
FAILURE_NAMES = FAILURES + ("cannot hover (rotors too weak for the weight)", "saturation runaway",
                            "final error too large")
SATURATION_RUNAWAY, FINAL_ERROR = CANNOT_HOVER + 1, CANNOT_HOVER + 2


@dataclass(frozen=True)
class Factor:
    """One varied quantity: its unit, default range, nominal value and the ramp --when2fail takes."""

    unit: str
    default: tuple[float, float]
    nominal: float
    ramp: tuple[float, float]
    help: str


FACTORS: dict[str, Factor] = {
    "mass_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 3.0), "mass / design mass"),
    "inertia_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 10.0), "inertia / design inertia, each axis drawn apart"),
    "arm_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 0.2), "rotor lever / design lever"),
    "torque_coefficient_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 0.1), "rotor drag torque / design"),
    "motor_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 0.3), "thrust per commanded newton, all rotors"),
    "rotor_efficiency": Factor("-", (0.7, 1.3), 1.0, (1.0, 0.3), "thrust scale of each rotor, drawn apart"),
    "motor_time_constant_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 10.0), "motor lag / design lag"),
    "payload_frac": Factor("-", (0.0, 0.5), 0.0, (0.0, 3.0), "payload mass / design mass"),
    "payload_offset_arm": Factor("-", (0.0, 0.2), 0.0, (0.0, 2.0),
                                 "payload centre of mass off-centre, in arm lengths, any direction"),
    "wind_speed_m_s": Factor("m/s", (0.0, 3.0), 0.0, (0.0, 25.0), "steady horizontal wind, any direction"),
    "gust_std_m_s": Factor("m/s", (0.0, 0.5), 0.0, (0.0, 5.0), "gust 1 sigma per axis"),
    "drag_scale": Factor("-", (0.9, 1.1), 1.0, (1.0, 20.0), "drag / the file's [sim] drag"),
    "delay_s": Factor("s", (math.nan, math.nan), math.nan, (0.0, 0.3),
                      "estimate delay (default: the file's [sim] estimate_delay)"),
}

@dataclass(frozen=True)
class Criteria:
    """When a trial fails: its final position error (m), and how long (s) the commands may stay
    saturated. Each field is its [robust] key (offboard.config.key)."""

    final_error_m: float = key("float", 0.3, positive)
    saturation_runaway_s: float = key("float", 1.0, positive)


ROBUST_SCHEMA = {
    **{name: Field("any") for name in FACTORS},
    "trials": Field("int", default=1000, checks=(in_range(1, 10_000_000),)),
    "shard_trials": Field("int", default=500, checks=(in_range(1, 1_000_000),)),
    **table_schema(Criteria),
    "hold_s": Field("float", default=None, checks=(non_negative,)),
}

# The [sim] keys the sweep centres on (sim_bridge validates the whole table when it flies), with
# sim_bridge's defaults (offboard does not import sim_bridge; tests/test_robust.py holds them
# against sim_bridge.sim_config.SimConfig). None: the vehicle's own value, as in sim_bridge.
SIM_CENTRE = {"drag_linear": None, "drag_quadratic": 0.0, "drag_rotational": None, "position_noise": 0.0,
              "velocity_noise": 0.0, "attitude_noise": 0.0, "rate_noise": 0.0, "estimate_delay": 0.0,
              "gust_time_constant": 2.0, "physics_rate_hz": 1000.0}
VEHICLE_DEFAULT = {"drag_linear": "drag_linear_n_per_m_s", "drag_rotational": "drag_rotational_nm_per_rad_s"}


@dataclass(frozen=True)
class SweepSpec:
    """What every shard carries (a few kB pickled): the closed loop and how to draw its trials."""

    vehicle: Any
    ccfg: Any
    design: Any
    mode: str
    trajectory: str
    trajectory_options: Mapping[str, Any]
    altitude_m: float
    hold_s: float
    envelope: Envelope
    ranges: Mapping[str, tuple[float, float]]
    centre: Mapping[str, float]
    criteria: Criteria
    trials: int
    shard_trials: int
    seed: int
    ramp: tuple[str, float, float] | None = None     # --when2fail: one factor over the trials
    backend: str = "auto"

    @property
    def n_shards(self) -> int:
        return -(-self.trials // self.shard_trials)

    def shard_range(self, k: int) -> tuple[int, int]:
        return k * self.shard_trials, min(self.trials, (k + 1) * self.shard_trials)


# --- ranges ----------------------------------------------------------------------------------------


def parse_range(path, key: str, value: Any) -> tuple[float, float]:
    """``[lo, hi]`` or one number (fixed) -> (lo, hi); ConfigError naming ``key``."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value, value]
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ConfigError(path, key, f"must be [lo, hi] or a number, got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if lo > hi:
        raise ConfigError(path, key, f"lo must be <= hi, got [{lo:g}, {hi:g}]")
    name = key.rsplit(".", 1)[-1]
    positive_only = name.endswith("_scale") or name == "rotor_efficiency"
    if positive_only and lo <= 0.0:
        raise ConfigError(path, key, f"a scale must be > 0, got [{lo:g}, {hi:g}]")
    if not positive_only and lo < 0.0:
        raise ConfigError(path, key, f"must be >= 0, got [{lo:g}, {hi:g}]")
    return lo, hi


def sim_centre(cfg) -> dict[str, float]:
    """The [sim] values the sweep centres on (sim_bridge's defaults where the file has none: the
    vehicle's drag unless [sim] overrides it)."""
    raw = cfg.raw.get("sim") or {}
    out = {}
    for k, default in SIM_CENTRE.items():
        if default is None:
            default = getattr(cfg.vehicle, VEHICLE_DEFAULT[k])
        v = raw.get(k, default)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise ConfigError(cfg.path, f"sim.{k}", f"must be a finite number >= 0, got {v!r}")
        out[k] = float(v)
    return out


def robust_table(cfg) -> dict[str, Any]:
    return check_table(cfg.path, "robust", cfg.raw.get("robust") or {}, ROBUST_SCHEMA)


def resolve_ranges(cfg, table: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """Each factor's range: flag over [robust] over the default."""
    centre = sim_centre(cfg)
    out = {}
    for name, f in FACTORS.items():
        default = (centre["estimate_delay"],) * 2 if name == "delay_s" else f.default
        if name in overrides:
            out[name] = parse_range(cfg.path, f"--range {name}", overrides[name])
        elif table.get(name) is not None:
            out[name] = parse_range(cfg.path, f"robust.{name}", table[name])
        else:
            out[name] = default
    return out


def check_hover(path, vehicle, ccfg) -> None:
    """A design vehicle that cannot hover within its thrust limit is a bad file, not a sweep."""
    t_max = ccfg.max_thrust_frac * max_collective_n(vehicle)
    if t_max <= vehicle.mass_kg * vehicle.gravity_m_s2:
        raise ConfigError(path, "vehicle.max_rotor_thrust",
                          f"the vehicle cannot hover: {ccfg.max_thrust_frac:g} x {max_collective_n(vehicle):g} N "
                          f"<= its weight {vehicle.mass_kg * vehicle.gravity_m_s2:.3g} N")


# --- drawing the trials ----------------------------------------------------------------------------


def draw_factors(spec: SweepSpec, lo_idx: int, hi_idx: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The factors of trials [lo_idx, hi_idx): uniform in each range; a ramp sets one factor
    evenly over all the sweep's trials and every other one to its nominal value."""
    n = hi_idx - lo_idx
    nr = allocation_matrix(spec.vehicle).shape[1]
    shapes = {"inertia_scale": (n, 3), "rotor_efficiency": (n, nr)}
    out = {}
    for name, f in FACTORS.items():
        lo, hi = spec.ranges[name]
        shape = shapes.get(name, (n,))
        if spec.ramp is not None:
            nominal = spec.centre["estimate_delay"] if name == "delay_s" else f.nominal
            out[name] = np.full(shape, nominal)
        else:
            out[name] = rng.uniform(lo, hi, shape) if hi > lo else np.full(shape, lo)
    out["wind_dir_rad"] = rng.uniform(0.0, 2 * math.pi, n)
    out["payload_dir_rad"] = rng.uniform(0.0, 2 * math.pi, n)
    if spec.ramp is not None:
        name, a, b = spec.ramp
        values = np.linspace(a, b, spec.trials)[lo_idx:hi_idx]
        out[name] = np.broadcast_to(values.reshape((n,) + (1,) * (len(shapes.get(name, (n,))) - 1)),
                                    shapes.get(name, (n,))).copy()
    return out


def trial_params(spec: SweepSpec, fac: Mapping[str, np.ndarray]) -> TrialParams:
    """The physical truth of each trial from its factors."""
    v, c = spec.vehicle, spec.centre
    n = len(fac["mass_scale"])
    G = allocation_matrix(v)
    alloc = np.repeat(G[None], n, axis=0)
    alloc[:, 1:3, :] *= fac["arm_scale"][:, None, None]
    alloc[:, 3, :] *= fac["torque_coefficient_scale"][:, None]
    payload_kg = v.mass_kg * fac["payload_frac"]
    offset_m = fac["payload_offset_arm"] * v.arm_length_m
    w = payload_kg * v.gravity_m_s2
    # The payload's weight at its offset (dx, dy) in the body: moment (dy W, -dx W, 0), held as
    # the level-flight value (a small-tilt approximation).
    dx, dy = offset_m * np.cos(fac["payload_dir_rad"]), offset_m * np.sin(fac["payload_dir_rad"])
    moment = np.stack([dy * w, -dx * w, np.zeros(n)], axis=1)
    ws = fac["wind_speed_m_s"]
    wind = np.stack([ws * np.cos(fac["wind_dir_rad"]), ws * np.sin(fac["wind_dir_rad"]), np.zeros(n)], axis=1)
    d = fac["drag_scale"]
    return TrialParams.nominal(
        v, n, mass_kg=v.mass_kg * fac["mass_scale"] + payload_kg,
        inertia_kg_m2=np.asarray(v.inertia_kg_m2) * fac["inertia_scale"], alloc=alloc,
        rotor_scale=fac["motor_scale"][:, None] * fac["rotor_efficiency"],
        motor_time_constant_s=v.motor_time_constant_s * fac["motor_time_constant_scale"],
        drag_linear_n_per_m_s=c["drag_linear"] * d, drag_quadratic_n_per_m2_s2=c["drag_quadratic"] * d,
        drag_rotational_nm_per_rad_s=c["drag_rotational"] * d, external_moment_body_nm=moment,
        wind_ned_m_s=wind, gust_std_m_s=fac["gust_std_m_s"], gust_time_constant_s=c["gust_time_constant"],
        position_noise_m=c["position_noise"], velocity_noise_m_s=c["velocity_noise"],
        attitude_noise_rad=c["attitude_noise"], rate_noise_rad_s=c["rate_noise"], delay_s=fac["delay_s"])


def reference_table(spec: SweepSpec) -> RefTable:
    """The trajectory (from the hover point ``altitude_m`` above home) at every control tick,
    then ``hold_s`` at its end."""
    from .trajectory import load_trajectory

    traj = load_trajectory(spec.trajectory, (0.0, 0.0, 0.0), spec.altitude_m, **dict(spec.trajectory_options))
    rate = spec.design.rate_hz
    ticks = int(math.ceil((traj.duration_s + spec.hold_s) * rate))
    return RefTable.sample(traj, np.arange(ticks + 1) / rate)


def controller_of(spec: SweepSpec) -> Controller:
    return Controller(spec.design, spec.vehicle, spec.ccfg, spec.mode)


# --- one shard -------------------------------------------------------------------------------------


@dataclass
class ShardResult:
    """Trials [start, stop) of a sweep: per-trial metrics and factors (arrays), the failure code
    (0 success, else an index into :data:`FAILURE_NAMES`) and what it cost."""

    index: int
    start: int
    stop: int
    metrics: dict[str, np.ndarray]
    factors: dict[str, np.ndarray]
    failure: np.ndarray
    vehicle_steps: int
    wall_s: float
    trace: np.ndarray | None = None
    trace_ref: np.ndarray | None = None


def shard_rngs(seed: int, k: int) -> tuple[np.random.Generator, np.random.Generator]:
    return (np.random.default_rng(np.random.SeedSequence([seed, k, 0])),
            np.random.default_rng(np.random.SeedSequence([seed, k, 1])))


def simulate_shard(spec: SweepSpec, k: int, record: tuple[int, ...] = ()) -> ShardResult:
    """Fly shard ``k`` of the sweep (``record``: trial numbers of this shard whose states to keep)."""
    t0 = time.perf_counter()
    start, stop = spec.shard_range(k)
    rng_draw, rng_fly = shard_rngs(spec.seed, k)
    fac = draw_factors(spec, start, stop, rng_draw)
    tp = trial_params(spec, fac)
    ctl = controller_of(spec)
    physics_hz = spec.centre["physics_rate_hz"]
    loop = BatchClosedLoop(ctl, tp, physics_rate_hz=physics_hz, envelope=spec.envelope, backend=spec.backend)
    ref = reference_table(spec)
    res = loop.run(ref, rng_fly, record=[i - start for i in record])
    failure = res.failure.copy()
    # The strongest each trial's rotors can push (N) against its weight.
    t_max = (tp.alloc[:, 0, :] * tp.rotor_scale).sum(axis=1) * spec.vehicle.max_rotor_thrust_n
    weak = t_max <= tp.mass_kg * spec.vehicle.gravity_m_s2
    ok = failure == 0
    failure[ok & (res.longest_saturation_s >= spec.criteria.saturation_runaway_s)] = SATURATION_RUNAWAY
    failure[(failure == 0) & (res.final_error_m > spec.criteria.final_error_m)] = FINAL_ERROR
    failure[weak & (failure != 0)] = CANNOT_HOVER
    metrics = {"rms_error_m": res.rms_error_m, "max_error_m": res.max_error_m, "final_error_m": res.final_error_m,
               "max_tilt_deg": res.max_tilt_deg, "max_speed_m_s": res.max_speed_m_s,
               "saturated_fraction": res.saturated_fraction, "longest_saturation_s": res.longest_saturation_s,
               "failure_time_s": res.failure_time_s}
    return ShardResult(index=k, start=start, stop=stop, metrics=metrics, factors=fac, failure=failure,
                       vehicle_steps=res.vehicle_steps, wall_s=time.perf_counter() - t0,
                       trace=res.trace, trace_ref=res.trace_ref)


# --- running the shards ------------------------------------------------------------------------------


@dataclass
class SweepResult:
    spec: SweepSpec
    metrics: dict[str, np.ndarray]
    factors: dict[str, np.ndarray]
    failure: np.ndarray
    vehicle_steps: int
    wall_s: float
    shard_wall_s: float
    workers: int
    where: str

    @property
    def success(self) -> np.ndarray:
        return self.failure == 0

    @property
    def success_fraction(self) -> float:
        return float(self.success.mean()) if len(self.failure) else math.nan


def _combine(spec: SweepSpec, shards: list[ShardResult], wall_s: float, workers: int, where: str) -> SweepResult:
    shards = sorted(shards, key=lambda s: s.index)
    if [s.index for s in shards] != list(range(spec.n_shards)):
        raise RuntimeError(f"shards missing: got {[s.index for s in shards]} of {spec.n_shards}")
    cat = lambda get: {k: np.concatenate([get(s)[k] for s in shards]) for k in get(shards[0])}  # noqa: E731
    return SweepResult(spec=spec, metrics=cat(lambda s: s.metrics), factors=cat(lambda s: s.factors),
                       failure=np.concatenate([s.failure for s in shards]),
                       vehicle_steps=sum(s.vehicle_steps for s in shards), wall_s=wall_s,
                       shard_wall_s=sum(s.wall_s for s in shards), workers=workers, where=where)


def run_sweep(spec: SweepSpec, workers: int | None = None, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> SweepResult:
    """All shards: in this process (no ``workers``, no ``scheduler``), on a Dask LocalCluster of
    ``workers`` single-threaded processes, or on the Dask cluster at ``scheduler``
    (``tcp://HOST:8786``). A shard whose worker dies is re-run by Dask elsewhere."""
    t0 = time.perf_counter()
    n = spec.n_shards
    if workers is None and scheduler is None:
        shards = []
        for k in range(n):
            shards.append(simulate_shard(spec, k))
            if progress:
                progress(k + 1, n)
        return _combine(spec, shards, time.perf_counter() - t0, 1, "this process")
    with dask_client(workers, scheduler) as client:
        shards = run_on_client(client, spec, progress)
        nw = len(client.scheduler_info().get("workers", {}))
        where = scheduler or f"Dask LocalCluster ({workers} workers)"
    return _combine(spec, shards, time.perf_counter() - t0, nw, where)


class dask_client:
    """A Dask Client on a new LocalCluster (``workers`` processes, one thread each) or on the
    scheduler at ``scheduler``; closes what it opened."""

    def __init__(self, workers: int | None, scheduler: str | None):
        self.workers, self.scheduler = workers, scheduler
        self.cluster = self.client = None

    def __enter__(self):
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - a dependency
            raise ConfigError("--workers", "", "needs dask.distributed (pip install 'dask[distributed]')") from None
        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout="10s")
            except (OSError, TimeoutError) as e:
                raise ConfigError(self.scheduler, "--scheduler", f"no Dask scheduler answers there ({e})") from None
        else:
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=40)
            self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


def run_on_client(client, spec: SweepSpec, progress=None) -> list[ShardResult]:
    """One task per shard, each carrying the spec itself (a few kB, so a task can be re-run
    anywhere with nothing to recover); results as they complete. Dask re-runs the task of a worker
    that dies (up to ``distributed.scheduler.allowed-failures`` times), ``retries`` one that raised."""
    import uuid

    from distributed import as_completed

    tag = uuid.uuid4().hex[:8]
    futures = [client.submit(simulate_shard, spec, k, key=f"offboard-shard-{tag}-{k}", retries=2)
               for k in range(spec.n_shards)]
    out = []
    for fut in as_completed(futures):
        out.append(fut.result())
        if progress:
            progress(len(out), len(futures))
    return out


# --- what a sweep says ---------------------------------------------------------------------------------


def percentiles(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if not len(x):
        return {"p50": math.nan, "p90": math.nan, "p99": math.nan, "max": math.nan}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(x.max())}


def trial_factors(r: SweepResult, i: int) -> dict[str, Any]:
    out = {}
    for k, v in r.factors.items():
        a = v[i]
        out[k] = [round(float(x), 6) for x in a] if np.ndim(a) else round(float(a), 6)
    return out


def worst_trials(r: SweepResult, n: int = 5) -> list[int]:
    """Failed trials first (earliest failure first), then the largest RMS error."""
    fail = ~r.success
    t = np.where(np.isfinite(r.metrics["failure_time_s"]), r.metrics["failure_time_s"], np.inf)
    order = np.lexsort((-r.metrics["rms_error_m"], t, ~fail))
    return [int(i) for i in order[:n]]


def sim_table(spec: SweepSpec, fac: Mapping[str, Any]) -> dict[str, Any]:
    """The [sim] table that makes sim_bridge fly this trial's vehicle (noise realisation aside;
    the payload's moment as a constant body moment, as in the batch plant)."""
    v, c = spec.vehicle, spec.centre
    pf = float(fac["payload_frac"])
    wdir, ws = float(fac["wind_dir_rad"]), float(fac["wind_speed_m_s"])
    off = float(fac["payload_offset_arm"]) * v.arm_length_m
    w = v.mass_kg * pf * v.gravity_m_s2
    pdir = float(fac["payload_dir_rad"])
    d = float(fac["drag_scale"])
    rot = [float(x) for x in np.atleast_1d(fac["rotor_efficiency"])]
    return {
        "mass_scale": float(fac["mass_scale"]) + pf,
        "inertia_scale": [float(x) for x in np.atleast_1d(fac["inertia_scale"])],
        "motor_scale": float(fac["motor_scale"]),
        "rotor_scale": rot,
        "arm_scale": float(fac["arm_scale"]),
        "torque_coefficient_scale": float(fac["torque_coefficient_scale"]),
        "motor_time_constant": v.motor_time_constant_s * float(fac["motor_time_constant_scale"]),
        "drag_linear": c["drag_linear"] * d, "drag_quadratic": c["drag_quadratic"] * d,
        "drag_rotational": c["drag_rotational"] * d,
        "external_moment": [off * math.sin(pdir) * w, -off * math.cos(pdir) * w, 0.0],
        "wind": [ws * math.cos(wdir), ws * math.sin(wdir), 0.0],
        "gust_std": float(fac["gust_std_m_s"]), "gust_time_constant": c["gust_time_constant"],
        "position_noise": c["position_noise"], "velocity_noise": c["velocity_noise"],
        "attitude_noise": c["attitude_noise"], "rate_noise": c["rate_noise"],
        "estimate_delay": float(fac["delay_s"]), "physics_rate_hz": c["physics_rate_hz"],
        "control_rate_hz": float(spec.design.rate_hz),
    }


def ramp_summary(r: SweepResult) -> dict[str, Any]:
    """--when2fail / --delay-margin: where along the ramp the trials start and keep failing."""
    name, a, b = r.spec.ramp
    values = np.linspace(a, b, r.spec.trials)
    fail = ~r.success
    first = float(values[np.argmax(fail)]) if fail.any() else None
    # The last value that still succeeds; beyond it every trial fails.
    ok_idx = np.nonzero(~fail)[0]
    always = float(values[ok_idx[-1] + 1]) if len(ok_idx) and ok_idx[-1] + 1 < len(values) else (
        float(values[0]) if not len(ok_idx) else None)
    return {"factor": name, "unit": FACTORS[name].unit, "from": a, "to": b, "points": r.spec.trials,
            "first_failure": first, "fails_from": always,
            "first_failure_reason": FAILURE_NAMES[int(r.failure[np.argmax(fail)])] if fail.any() else None}


def linear_margins(d) -> dict[str, dict[str, float]]:
    """Gain (dB), phase (deg) and delay (s) margins of each loop of the design, broken at that
    loop's input with the others closed: python-control's stability_margins on K (sI - A)^-1 B."""
    import control

    out = {}
    for name, loop in d.loops.items():
        idx = [d.state_order.index(s) for s in loop.states]
        j = d.input_order.index(loop.input)
        A = d.A[np.ix_(idx, idx)]
        B = d.B[idx, j:j + 1]
        K = np.asarray(loop.K, dtype=float).reshape(1, -1)
        L = control.ss(A, B, K, 0.0, loop.dt_s if loop.dt_s else 0)
        gm, pm, _, _, wc, _ = control.stability_margins(L, returnall=False)
        gm_db = 20 * math.log10(gm) if gm and np.isfinite(gm) and gm > 0 else math.inf
        dm = math.radians(pm) / wc if np.isfinite(pm) and wc and np.isfinite(wc) and wc > 0 else math.inf
        out[name] = {"gain_margin_db": float(gm_db), "phase_margin_deg": float(pm), "crossover_rad_s": float(wc),
                     "delay_margin_s": float(dm)}
    return out


def summary(r: SweepResult) -> dict[str, Any]:
    """The sweep's numbers as one JSON-able dict (``offboard robust --json``)."""
    spec = r.spec
    codes, counts = np.unique(r.failure[r.failure != 0], return_counts=True)
    worst = []
    for i in worst_trials(r):
        worst.append({"trial": i, "failure": FAILURE_NAMES[int(r.failure[i])] or None,
                      "rms_error_m": float(r.metrics["rms_error_m"][i]),
                      "max_error_m": float(r.metrics["max_error_m"][i]),
                      "failure_time_s": (None if not np.isfinite(r.metrics["failure_time_s"][i])
                                         else float(r.metrics["failure_time_s"][i])),
                      "factors": trial_factors(r, i)})
    ok = r.success
    return {
        "trials": spec.trials, "seed": spec.seed, "mode": spec.mode, "design": spec.design.kind,
        "trajectory": spec.trajectory, "success_fraction": r.success_fraction,
        "criteria": dataclasses.asdict(spec.criteria), "envelope": dataclasses.asdict(spec.envelope),
        "ranges": {k: list(v) for k, v in spec.ranges.items()},
        "failures": {FAILURE_NAMES[int(c)]: int(n) for c, n in zip(codes, counts)},
        "rms_error_m": percentiles(r.metrics["rms_error_m"][ok]),
        "max_error_m": percentiles(r.metrics["max_error_m"][ok]),
        "rms_error_all_m": percentiles(r.metrics["rms_error_m"]),
        "worst": worst,
        "vehicle_steps": r.vehicle_steps, "wall_s": r.wall_s,
        "vehicle_steps_per_s": r.vehicle_steps / r.wall_s if r.wall_s > 0 else math.nan,
        "workers": r.workers, "where": r.where, "shard_trials": spec.shard_trials, "shards": spec.n_shards,
    }


def success_by_factor(r: SweepResult, bins: int = 8) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Success fraction against each varied factor (bin centres, fractions); per-rotor and
    per-axis factors by their smallest / largest entry."""
    out = {}
    for name in FACTORS:
        lo, hi = r.spec.ranges[name]
        if not hi > lo:
            continue
        v = r.factors[name]
        if v.ndim > 1:
            v = v.min(axis=1) if name == "rotor_efficiency" else v.max(axis=1)
        edges = np.linspace(v.min(), v.max(), bins + 1)
        which = np.clip(np.digitize(v, edges) - 1, 0, bins - 1)
        frac = np.array([r.success[which == b].mean() if np.any(which == b) else np.nan for b in range(bins)])
        out[name] = (0.5 * (edges[1:] + edges[:-1]), frac)
    return out


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def refly_file(cfg, spec: SweepSpec, r: SweepResult, i: int, out_dir: Path) -> Path:
    """A copy of the vehicle file whose [sim] is trial ``i``'s vehicle: ``sim-bridge --config`` it."""
    import tomllib

    import tomlkit

    doc = tomlkit.parse(Path(cfg.path).read_text(encoding="utf-8"))
    sim = tomlkit.table()
    for k, v in sim_table(spec, {k: r.factors[k][i] for k in r.factors}).items():
        sim[k] = v
    doc["sim"] = sim
    doc.pop("robust", None)
    path = out_dir / f"trial-{i}.toml"
    text = tomlkit.dumps(doc)
    tomllib.loads(text)
    write_text_atomic(path, text)
    return path
