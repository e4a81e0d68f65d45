"""The picture of a robustness sweep: error distributions, success against each varied factor,
the worst trajectories."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_sweep(r, traces, path: Path) -> None:
    """``r`` a robust.SweepResult; ``traces`` [(trial, states (K+1, 13), ref (3, K+1), failure)]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .robust import FACTORS, FAILURE_NAMES, success_by_factor

    fig, ax = plt.subplots(2, 2, figsize=(13, 9))
    ok = r.success
    rms = r.metrics["rms_error_m"]
    mx = r.metrics["max_error_m"]
    a = ax[0, 0]
    pos = rms[np.isfinite(rms) & (rms > 0)]
    if len(pos):
        bins = np.logspace(np.log10(max(pos.min(), 1e-4)), np.log10(pos.max() * 1.01), 40)
        a.hist([rms[ok & (rms > 0)], rms[~ok & (rms > 0)]], bins=bins, stacked=True,
               label=[f"succeeded ({ok.sum()})", f"failed ({(~ok).sum()})"], color=["tab:green", "tab:red"])
        a.set_xscale("log")
    a.set_xlabel("RMS position error (m, true position against reference)")
    a.set_ylabel("trials")
    a.set_title(f"{r.spec.mode}, design {r.spec.design.kind}: {100 * r.success_fraction:.1f} % of "
                f"{r.spec.trials} succeed")
    a.legend()
    a = ax[0, 1]
    for name, (x, frac) in success_by_factor(r).items():
        lo, hi = r.spec.ranges[name]
        a.plot((x - lo) / (hi - lo), frac, marker=".", label=f"{name} [{lo:g}, {hi:g}] {FACTORS[name].unit}")
    a.set_xlabel("position of the factor in its range (0 = low end, 1 = high end)")
    a.set_ylabel("success fraction")
    a.set_ylim(-0.02, 1.02)
    a.set_title("success against each varied factor")
    a.legend(fontsize=7, loc="lower left")
    a = ax[1, 0]
    for i, (trial, x, ref, fail) in enumerate(traces):
        if i == 0:
            a.plot(ref[1], ref[0], "k--", lw=1, label="reference")
        a.plot(x[:, 1], x[:, 0], lw=1, label=f"#{trial}: {FAILURE_NAMES[fail] or 'succeeded'}")
    a.set_xlabel("east (m)")
    a.set_ylabel("north (m)")
    a.set_aspect("equal", adjustable="datalim")
    a.set_title("the worst trials (true path, seen from above)")
    a.legend(fontsize=7)
    a = ax[1, 1]
    for sel, label, c in ((ok, "succeeded", "tab:green"), (np.ones_like(ok), "all", "k")):
        v = np.sort(mx[sel & np.isfinite(mx)])
        if len(v):
            a.plot(v, np.arange(1, len(v) + 1) / len(v), color=c, label=label)
    a.set_xscale("log")
    a.set_xlabel("largest position error of a trial (m)")
    a.set_ylabel("fraction of trials below")
    a.set_title("distribution of the largest error")
    a.legend()
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
