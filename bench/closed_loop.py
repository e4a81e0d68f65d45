"""The same nonlinear closed loop simulated by the project and by python-control.

Plant: the x500 rigid body (no drag, no motor lag, no ground), rotor thrusts in. Controller: the
continuous LQR of ``offboard.design`` (kind "lqr"), wrench = u_trim - K (z - z_ref) with the yaw
error wrapped, mixed to rotor thrusts by ``offboard.model.Mixer`` (saturation included). Start:
0.5 m north, 0.3 m west, 0.2 m low, 0.2 rad of yaw and 0.1 rad of roll off a hover at 2 m.

- project: ``sim_bridge.plant.Plant`` (quaternion, RK4, 1 ms), the law applied every step (ZOH);
- python-control: ``NonlinearIOSystem`` of ``offboard.model.QuadModel.f`` (Euler angles) and a
  static ``NonlinearIOSystem`` for the law, joined with ``interconnect``, run by
  ``input_output_response`` (solve_ivp RK45, rtol 1e-6, atol 1e-8), sampled on the same 1 ms grid.

Reported: wall time of each and their ratio, and the largest difference between the two
trajectories (position m, Euler angles rad, velocity m/s).

    python -m bench.closed_loop [--smoke]
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from offboard.config import load_config
from offboard.design import design_from_config
from offboard.model import STATE_ORDER, Mixer, QuadModel

from .common import parser, progress, summarize, table, write_result

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "x500.toml"
DT_S = 1e-3
Z_REF = np.zeros(12)
Z_REF[2] = -2.0
Z0 = Z_REF.copy()
Z0[0], Z0[1], Z0[2], Z0[5], Z0[3] = 0.5, -0.3, -1.8, 0.2, 0.1
RTOL, ATOL = 1e-6, 1e-8


class Law:
    """Rotor thrusts (N) for a 12-state (STATE_ORDER): LQR on the error, then the mixer."""

    def __init__(self, cfg):
        d = design_from_config(cfg, kind="lqr")
        assert tuple(d.state_order) == tuple(STATE_ORDER), d.state_order
        self.K, self.u_trim = np.asarray(d.K, dtype=float), np.asarray(d.u_trim, dtype=float)
        self.mixer = Mixer.for_vehicle(cfg.vehicle)

    def __call__(self, z: np.ndarray) -> np.ndarray:
        e = z - Z_REF
        e[5] = math.atan2(math.sin(e[5]), math.cos(e[5]))
        return self.mixer.mix(self.u_trim - self.K @ e)


def project(cfg, law: Law, duration_s: float) -> tuple[float, np.ndarray]:
    from offboard.frames import euler_to_quat
    from sim_bridge.plant import Plant, plant_params_from_vehicle

    plant = Plant(plant_params_from_vehicle(cfg.vehicle, motor_time_constant_s=0.0, ground=False,
                                            physics_rate_hz=1.0 / DT_S))
    t0 = time.perf_counter()
    plant.set_state(north_m=Z0[0], east_m=Z0[1], down_m=Z0[2], quat=tuple(euler_to_quat(*Z0[3:6])))
    n = int(round(duration_s / DT_S))
    out = np.empty((n + 1, 12))
    z = np.empty(12)
    for k in range(n + 1):
        s = plant
        phi, theta, psi = s.snapshot().euler_rad()
        z[:] = (s.pn, s.pe, s.pd, phi, theta, psi, s.vn, s.ve, s.vd, s.p, s.q, s.r)
        out[k] = z
        if k == n:
            break
        plant.set_rotor_commands(law(z))
        plant.step()
    return time.perf_counter() - t0, out


def python_control(cfg, law: Law, duration_s: float) -> tuple[float, np.ndarray]:
    import control as ct

    model = QuadModel(cfg.vehicle)
    names = list(STATE_ORDER)
    rotors = [f"u{i}" for i in range(1, 5)]
    t0 = time.perf_counter()
    plant = ct.nlsys(lambda t, x, u, p: model.f(x, u), None, inputs=rotors, outputs=names, states=names,
                     name="plant")
    lqr = ct.nlsys(None, lambda t, x, u, p: law(np.asarray(u, dtype=float)), inputs=names, outputs=rotors,
                   name="lqr")
    loop = ct.interconnect([plant, lqr], inplist=[], outlist=names, name="closed_loop")
    n = int(round(duration_s / DT_S))
    T = np.linspace(0.0, n * DT_S, n + 1)
    resp = ct.input_output_response(loop, T, 0.0, X0=Z0, solve_ivp_method="RK45",
                                    solve_ivp_kwargs={"rtol": RTOL, "atol": ATOL})
    return time.perf_counter() - t0, np.asarray(resp.states).T


def differences(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    d = np.abs(a - b)
    ang = np.abs(np.arctan2(np.sin(a[:, 3:6] - b[:, 3:6]), np.cos(a[:, 3:6] - b[:, 3:6])))
    return {"position_m": float(d[:, 0:3].max()), "angle_rad": float(ang.max()),
            "velocity_m_s": float(d[:, 6:9].max()), "rate_rad_s": float(d[:, 9:12].max())}


def main(argv: list[str] | None = None) -> int:
    args = parser(__doc__).parse_args(argv)
    duration_s, runs = (0.5, 1) if args.smoke else (5.0, 3)
    cfg = load_config(CONFIG)
    law = Law(cfg)
    project(cfg, law, 0.01)
    python_control(cfg, law, 0.01)   # warm imports
    t_proj, t_ct, diffs = [], [], []
    for run in range(runs):
        progress(f"closed_loop run {run + 1}/{runs}: {duration_s:g} s, ours and python-control's")
        tp, zp = project(cfg, law, duration_s)
        tc, zc = python_control(cfg, law, duration_s)
        t_proj.append(tp)
        t_ct.append(tc)
        diffs.append(differences(zp, zc))
    ratios = [c / p for c, p in zip(t_ct, t_proj)]
    final = {"project": zp[-1].tolist(), "python_control": zc[-1].tolist()}
    worst = {k: max(d[k] for d in diffs) for k in diffs[0]}
    rows = [{"what": "project (Plant RK4 1 ms + law)", "s": float(np.median(t_proj))},
            {"what": "python-control input_output_response", "s": float(np.median(t_ct))},
            {"what": "ratio python-control / project", "s": float(np.median(ratios))}]
    print(table(rows, [("what", f"{duration_s:g} s of closed loop", "s"), ("s", "median (s or x)", ".3f")]))
    print(table([{"k": k, "v": v} for k, v in worst.items()], [("k", "largest difference", "s"), ("v", "", ".2e")]))
    result = {"config": CONFIG.name, "smoke": args.smoke, "duration_s": duration_s, "dt_s": DT_S,
              "start_state": dict(zip(STATE_ORDER, Z0.tolist())), "reference": dict(zip(STATE_ORDER, Z_REF.tolist())),
              "solve_ivp": {"method": "RK45", "rtol": RTOL, "atol": ATOL},
              "project_s": summarize(t_proj), "python_control_s": summarize(t_ct), "ratio": summarize(ratios),
              "max_difference": worst, "final_state": final}
    path = write_result("closed_loop", result, args.out, args.smoke)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
