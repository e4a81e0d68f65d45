"""The flight report picture: one PNG from a flight log directory (matplotlib, Agg backend).

Panels: north, east and altitude against their reference; the 3-D path; attitude with the
feedforward tilt and the tilt limit; position error; collective thrust with its limits; the
attitude-channel commands (torques, rates or angles) with theirs; loop timing (compute time and
state age). Flight phases are shaded; the title is the one-line summary.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .logs import FlightSummary, LogData, read_log, summarize

MIN_POSITION_SPAN_M = 0.5
# One hue per flight phase, by name (the same phase has the same shade in every report), from
# matplotlib's tab10: ten hues no two of which look alike once pale. Unknown phases take grey.
PHASE_HUES = {"prestream": "tab:gray", "arm": "tab:olive", "offboard": "tab:cyan", "takeoff": "tab:orange",
              "track": "tab:blue", "land": "tab:green", "touchdown": "tab:purple", "disarm": "tab:red",
              "done": "tab:brown"}
PHASE_ALPHA = 0.16
# The attitude channel is drawn as its mean over this window (s) over the raw steps, faint: at
# 250 Hz the estimate noise through the rate gains makes each step's command a band of noise.
SMOOTH_WINDOW_S = 0.2


def plot_flight(log_dir: str | Path, out_png: str | Path, phases: Sequence[str] | None = None) -> FlightSummary:
    """Render the report of the log in ``log_dir`` to ``out_png``; returns the summary it shows
    (over ``phases`` when given, the picture always shows the whole flight)."""
    data = read_log(log_dir)
    if len(data) == 0:
        raise ValueError(f"{log_dir}: the controller log has no complete row")
    summary = summarize(data, phases)
    render(data, summary, Path(out_png))
    return summary


def render(data: LogData, summary: FlightSummary, out_png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = data.columns
    t = c["t_s"] - c["t_s"][0]
    meta = data.meta
    limits = meta.get("limits", {})
    fig = plt.figure(figsize=(17, 12), dpi=100)
    gs = fig.add_gridspec(3, 3, hspace=0.38, wspace=0.27, left=0.05, right=0.955, top=0.875, bottom=0.05)
    title = (f"{data.directory.name}: {meta.get('mode', '?')} mode, design {meta.get('design', '?')}, "
             f"{meta.get('trajectory', '')} feedforward {'on' if meta.get('feedforward', True) else 'off'}")
    if summary.phases and len(summary.phases) < len(set(data.phase.tolist())):
        title += f" (summary over phase {', '.join(summary.phases)})"
    fig.suptitle(title + "\n" + summary.line(), fontsize=11, y=0.99)

    spans = _phase_spans(t, data.phase)
    time_axes = []

    def axis(pos, ylabel: str, title: str):
        ax = fig.add_subplot(pos)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
        for i, (name, a, b) in enumerate(spans):
            ax.axvspan(a, b, color=phase_color(name), alpha=PHASE_ALPHA, lw=0, zorder=0, label=None)
        time_axes.append(ax)
        return ax

    # Position against reference, per axis (altitude up is easier to read than down).
    for j, (col, label, sign) in enumerate((("x", "north (m)", 1), ("y", "east (m)", 1), ("z", "altitude (m)", -1))):
        ax = axis(gs[0, j], label, f"{label.split(' ')[0]} vs reference")
        ax.plot(t, sign * c[f"ref_{col}_m"], "k--", lw=1.2, label="reference")
        ax.plot(t, sign * c[f"{col}_m"], "C0", lw=1.2, label="vehicle")
        _min_span(ax, MIN_POSITION_SPAN_M)
        ax.legend(loc="best", fontsize=8)
    _phase_legend(fig, spans)

    # 3-D path.
    ax3 = fig.add_subplot(gs[1, 0], projection="3d")
    ax3.plot(c["ref_y_m"], c["ref_x_m"], -c["ref_z_m"], "k--", lw=1.0, label="reference")
    ax3.plot(c["y_m"], c["x_m"], -c["z_m"], "C0", lw=1.2, label="vehicle")
    ax3.set_xlabel("east (m)")
    ax3.set_ylabel("north (m)")
    ax3.set_zlabel("altitude (m)")
    ax3.set_title("3-D path", fontsize=10)
    ax3.legend(loc="upper left", fontsize=8)
    _equal_3d(ax3, np.concatenate([c["y_m"], c["ref_y_m"]]), np.concatenate([c["x_m"], c["ref_x_m"]]),
              -np.concatenate([c["z_m"], c["ref_z_m"]]))

    # Attitude.
    ax = axis(gs[1, 1], "deg", "attitude (dashed: feedforward tilt; dotted: tilt limit)")
    for col, ff, color, name in (("phi_rad", "ff_phi_rad", "C0", "roll"), ("theta_rad", "ff_theta_rad", "C1", "pitch")):
        ax.plot(t, np.degrees(c[col]), color=color, lw=1.1, label=name)
        ax.plot(t, np.degrees(c[ff]), color=color, ls="--", lw=0.9)
    ax.plot(t, np.degrees(np.unwrap(c["psi_rad"])), "C2", lw=1.1, label="yaw")
    ax.plot(t, np.degrees(np.unwrap(c["ref_psi_rad"])), "C2", ls="--", lw=0.9)
    if "max_tilt_deg" in limits:
        for s in (1, -1):
            ax.axhline(s * limits["max_tilt_deg"], color="r", ls=":", lw=1.0)
    ax.legend(loc="best", fontsize=8)

    # Position error.
    ax = axis(gs[1, 2], "m", "position error |p - p_ref| (world frame)")
    err = np.sqrt((c["x_m"] - c["ref_x_m"]) ** 2 + (c["y_m"] - c["ref_y_m"]) ** 2 + (c["z_m"] - c["ref_z_m"]) ** 2)
    ax.plot(t, np.hypot(c["x_m"] - c["ref_x_m"], c["y_m"] - c["ref_y_m"]), "C0", lw=2.2, alpha=0.5, label="horizontal")
    ax.plot(t, np.abs(c["z_m"] - c["ref_z_m"]), "C2", lw=0.9, alpha=0.8, label="vertical")
    ax.plot(t, err, "C3", lw=0.9, label="3-D")
    ax.axhline(summary.rms_position_error_m, color="k", ls=":", lw=1.0, label=f"RMS {summary.rms_position_error_m:.3f} m")
    ax.legend(loc="best", fontsize=8)

    # Thrust with its limits.
    ax = axis(gs[2, 0], "N", "collective thrust (dashed: feedforward; dotted: limits)")
    ax.plot(t, c["cmd_T_n"], "C0", lw=1.1, label="command")
    ax.plot(t, c["ff_thrust_n"], "k--", lw=0.9, label="feedforward")
    for key in ("min_thrust_n", "max_thrust_n"):
        if key in limits:
            ax.axhline(limits[key], color="r", ls=":", lw=1.0)
    hover = meta.get("vehicle", {}).get("hover_thrust_n")
    if hover:
        ax.axhline(hover, color="0.5", ls="-.", lw=0.8, label="hover m g")
    _mark_saturation(ax, t, c.get("sat_thrust"))
    ax.legend(loc="best", fontsize=8)

    # The attitude channel of the mode.
    ax = axis(gs[2, 1], "", "")
    _attitude_channel(ax, t, c, meta, limits)

    # Loop timing.
    ax = axis(gs[2, 2], "compute (us)", "loop timing")
    ax.plot(t, c["compute_us"], "C0", lw=0.6, label=f"compute p50 {summary.compute_p50_us:.0f} p99 "
            f"{summary.compute_p99_us:.0f} us")
    ax2 = ax.twinx()
    ax2.plot(t, c["state_age_s"] * 1e3, "C1", lw=0.6, alpha=0.8,
             label=f"state age p50 {summary.age_p50_ms:.1f} p99 {summary.age_p99_ms:.1f} ms")
    ax2.set_ylabel("state age (ms)")
    misses = c.get("deadline_miss")
    if misses is not None and np.nansum(misses) > 0:
        tm = t[misses > 0]
        ax.plot(tm, np.zeros_like(tm), "rx", ms=4, label=f"{int(np.nansum(misses))} deadline misses")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper right", fontsize=8)
    ax.set_ylim(bottom=0)
    ax2.set_ylim(bottom=0)

    for ax in time_axes:
        ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_png.with_name(f".{out_png.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out_png)


def _attitude_channel(ax, t, c, meta, limits) -> None:
    names = meta.get("command_names") or [n.split("_")[1] for n in c if n.startswith("cmd_")]
    if "Mx" in names:
        peak = max(float(np.nanmax(np.abs(c[col]))) for col in ("sp_roll", "sp_pitch", "sp_yaw"))
        shown = peak > 0.25
        smooth_peak = 0.0
        ax.set_title("torques sent, normalized " + ("(dotted: limits +-1)" if shown else
                     f"(peak {peak:.3f}; limits +-1 off scale)"), fontsize=10)
        for col, label, color in (("sp_roll", "roll", "C0"), ("sp_pitch", "pitch", "C1"), ("sp_yaw", "yaw", "C2")):
            ax.plot(t, c[col], color=color, lw=0.4, alpha=0.12)
            mean = moving_mean(t, c[col], SMOOTH_WINDOW_S)
            ax.plot(t, mean, color=color, lw=1.2, label=label)
            smooth_peak = max(smooth_peak, float(np.nanmax(np.abs(mean))))
        if not shown and smooth_peak > 0:     # scale to the means: the raw band runs off the panel
            ax.set_ylim(-2.0 * smooth_peak, 2.0 * smooth_peak)
        ax.set_xlabel(f"t (s); lines: {SMOOTH_WINDOW_S:g} s mean, faint: each step")
        if shown:
            for s in (1, -1):
                ax.axhline(s, color="r", ls=":", lw=1.0)
        ax.set_ylabel("M / M_max")
    elif "p" in names:
        lim = limits.get("max_rate_dps")
        peak = max(float(np.nanmax(np.abs(np.degrees(c[col])))) for col in ("cmd_p_rad_s", "cmd_q_rad_s", "cmd_r_rad_s"))
        shown = lim is not None and peak > 0.25 * lim
        ax.set_title("body rates commanded " + ("(dotted: rate limit)" if shown or lim is None else
                     f"(rate limit +-{lim:g} deg/s off scale)"), fontsize=10)
        for col, label, color in (("cmd_p_rad_s", "p", "C0"), ("cmd_q_rad_s", "q", "C1"), ("cmd_r_rad_s", "r", "C2")):
            ax.plot(t, np.degrees(c[col]), color=color, lw=0.9, label=label)
            ax.plot(t, np.degrees(c[col.replace("cmd_", "")]), color=color, lw=0.6, alpha=0.5)
        if shown:
            for s in (1, -1):
                ax.axhline(s * limits["max_rate_dps"], color="r", ls=":", lw=1.0)
        ax.set_ylabel("deg/s (faint: measured)")
    else:
        ax.set_title("attitude commanded (dotted: tilt limit)", fontsize=10)
        for col, meas, label, color in (("cmd_phi_rad", "phi_rad", "roll", "C0"), ("cmd_theta_rad", "theta_rad", "pitch", "C1")):
            ax.plot(t, np.degrees(c[col]), color=color, lw=0.9, label=label)
            ax.plot(t, np.degrees(c[meas]), color=color, lw=0.6, alpha=0.5)
        if "max_tilt_deg" in limits:
            for s in (1, -1):
                ax.axhline(s * limits["max_tilt_deg"], color="r", ls=":", lw=1.0)
        ax.set_ylabel("deg (faint: measured)")
    _mark_saturation(ax, t, c.get("sat_attitude"))
    ax.legend(loc="best", fontsize=8)


def _min_span(ax, span: float) -> None:
    """Keep at least ``span`` on the y axis, so millimetre wiggles do not fill the panel."""
    ax.ticklabel_format(axis="y", useOffset=False)
    y0, y1 = ax.get_ylim()
    if y1 - y0 < span:
        mid = 0.5 * (y0 + y1)
        ax.set_ylim(mid - span / 2, mid + span / 2)


def _mark_saturation(ax, t, flags) -> None:
    if flags is None or not np.any(flags > 0):
        return
    y0, y1 = ax.get_ylim()
    ts = t[flags > 0]
    ax.plot(ts, np.full_like(ts, y0), "|", color="r", ms=6, label=f"saturated ({100 * np.mean(flags > 0):.1f} %)")


def _phase_spans(t: np.ndarray, phase: np.ndarray) -> list[tuple[str, float, float]]:
    spans = []
    if len(t) == 0:
        return spans
    start = 0
    for i in range(1, len(t) + 1):
        if i == len(t) or phase[i] != phase[start]:
            end_t = t[i] if i < len(t) else t[-1]
            if phase[start]:
                spans.append((str(phase[start]), float(t[start]), float(end_t)))
            start = i
    return spans


def phase_color(name: str) -> str:
    """The shading hue of a flight phase (``PHASE_HUES``; grey for a phase it does not know)."""
    return PHASE_HUES.get(name, "tab:gray")


def moving_mean(t_s: np.ndarray, y: np.ndarray, window_s: float) -> np.ndarray:
    """``y`` averaged over a centred window of ``window_s`` seconds of ``t_s`` (NaN-free input
    steps only; the window shrinks at the ends)."""
    y = np.asarray(y, dtype=float)
    if len(y) < 3:
        return y.copy()
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.0
    n = max(1, int(round(window_s / dt))) if dt > 0 else 1
    good = np.isfinite(y)
    csum = np.concatenate([[0.0], np.cumsum(np.where(good, y, 0.0))])
    ccount = np.concatenate([[0], np.cumsum(good)])
    i = np.arange(len(y))
    lo, hi = np.clip(i - n // 2, 0, len(y)), np.clip(i + n // 2 + 1, 0, len(y))
    count = ccount[hi] - ccount[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (csum[hi] - csum[lo]) / count, np.nan)


def _phase_legend(fig, spans) -> None:
    """One row under the title: the shading of each flight phase, in flight order."""
    import matplotlib.patches as mpatches
    seen: list[str] = []
    for n, _, _ in spans:
        if n not in seen:
            seen.append(n)
    if not seen:
        return
    handles = [mpatches.Patch(facecolor=phase_color(n), alpha=PHASE_ALPHA, edgecolor="0.6", label=n)
               for n in seen]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.95), ncol=len(seen), fontsize=9,
               frameon=False, title="phases:", title_fontsize=9, alignment="left")


def _equal_3d(ax, x, y, z) -> None:
    x, y, z = (a[np.isfinite(a)] for a in (x, y, z))
    if not len(x):
        return
    mid = [(a.max() + a.min()) / 2 for a in (x, y, z)]
    half = max(max(a.max() - a.min() for a in (x, y, z)) / 2, 0.5)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(max(mid[2] - half, min(0.0, z.min())), mid[2] + half)


def plot_swarm(flights: Sequence[tuple[str, str | Path, tuple[float, float, float]]], out_png: str | Path,
               title: str = "") -> Path:
    """One picture of several vehicles' flights (``offboard swarm``): each ``(label, log_dir,
    slot_ned_m)`` drawn in the formation's frame (its local positions moved to its slot, m):
    the paths from above against their references, and altitude against time. Vehicles whose log
    has no row are left out. Returns ``out_png``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_png = Path(out_png)
    fig, (top, alt) = plt.subplots(1, 2, figsize=(15, 6.5), dpi=100, gridspec_kw={"width_ratios": [1.1, 1]})
    fig.suptitle(title, fontsize=11)
    for k, (label, log_dir, slot) in enumerate(flights):
        data = read_log(log_dir)
        if len(data) == 0:
            continue
        c, color = data.columns, f"C{k % 10}"
        sn, se, sd = slot
        top.plot(c["ref_y_m"] + se, c["ref_x_m"] + sn, color=color, ls="--", lw=0.9, alpha=0.7)
        top.plot(c["y_m"] + se, c["x_m"] + sn, color=color, lw=1.4, label=label)
        top.plot(c["y_m"][-1] + se, c["x_m"][-1] + sn, "o", color=color, ms=6)
        t = c["t_s"] - c["t_s"][0]
        alt.plot(t, -(c["ref_z_m"] + sd), color=color, ls="--", lw=0.9, alpha=0.7)
        alt.plot(t, -(c["z_m"] + sd), color=color, lw=1.3, label=label)
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_title("paths from above (dashed: references; dot: where each log ends)", fontsize=10)
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, alpha=0.3)
    top.legend(loc="best", fontsize=8)
    alt.set_xlabel("t since the vehicle's first step (s)")
    alt.set_ylabel("altitude (m)")
    alt.set_title("altitude (dashed: references)", fontsize=10)
    alt.grid(True, alpha=0.3)
    alt.legend(loc="best", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    out_png.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_png.with_name(f".{out_png.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out_png)
    return out_png
