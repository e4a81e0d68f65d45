"""The picture of a design: step response of each loop and the closed-loop pole map."""
from __future__ import annotations

import math

import control
import numpy as np

from .design import Design, LoopReport

UNITS = {"x": "m", "y": "m", "z": "m", "phi": "rad", "theta": "rad", "psi": "rad"}


def step_of(loop: LoopReport, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit step of the loop's output reference through its closed loop, by python-control."""
    if loop.dt_s:
        t = np.arange(0.0, horizon_s + loop.dt_s, loop.dt_s)
    else:
        t = np.linspace(0.0, horizon_s, 600)
    r = control.step_response(loop.system(), T=t)
    return np.asarray(r.time), np.asarray(r.outputs).ravel()


def plot_design(d: Design, path: str, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loops = list(d.loops.values())
    ncols = 3
    nrows = math.ceil(len(loops) / ncols)
    fig = plt.figure(figsize=(15, 3.2 * nrows + 3.6))
    gs = fig.add_gridspec(nrows + 1, ncols, height_ratios=[1.0] * nrows + [1.1])
    for i, loop in enumerate(loops):
        ax = fig.add_subplot(gs[i // ncols, i % ncols])
        settle = loop.settling_s if math.isfinite(loop.settling_s) else 5.0
        t, y = step_of(loop, max(2.0 * settle, 0.5))
        out = loop.states[0]
        (ax.step if d.discrete else ax.plot)(t, y, lw=1.6)
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.axhspan(0.98, 1.02, color="g", alpha=0.12)
        ax.set_title(f"{loop.name}: {out} step ({loop.input} drives)", fontsize=10)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{out} ({UNITS.get(out, '')}) per unit step")
        ax.text(0.98, 0.05, f"zeta {loop.zeta:.2f}, wn {loop.wn_rad_s:.3g} rad/s\n"
                f"overshoot {loop.overshoot_pct:.1f} %, 2 % settling {loop.settling_s:.2f} s",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=8,
                bbox=dict(fc="white", ec="0.8"))
        ax.grid(alpha=0.3)
    ax = fig.add_subplot(gs[nrows, :])
    poles = d.poles
    if d.discrete:
        poles = np.log(poles.astype(complex)) / d.dt_s
    ax.scatter(poles.real, poles.imag, marker="x", s=60, color="C3", label="closed-loop poles")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("real part (1/s)")
    ax.set_ylabel("imaginary part (rad/s)")
    ax.set_title("pole map" + (" (continuous equivalents ln(z)/dt of the discrete poles)" if d.discrete else ""),
                 fontsize=10)
    for zeta in (0.4, 0.7, 0.9):
        r = np.linspace(0, np.max(np.abs(poles)) * 1.05 + 1e-9, 2)
        a = math.acos(zeta)
        for s in (1, -1):
            ax.plot(-r * math.cos(a), s * r * math.sin(a), color="0.7", lw=0.6, ls=":")
        ax.text(-r[-1] * math.cos(a), r[-1] * math.sin(a), f"zeta {zeta}", fontsize=7, color="0.5")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(title or f"design {d.kind}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
