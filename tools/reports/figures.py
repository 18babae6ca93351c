"""The run figures shared by the reports: paths over the map, time series, region bars.

Every run side by side in one colour each; regions shaded along the track (bluer: lower μ).
:func:`region_bars` draws the paper's Fig. 12 style (max |ΔY| as wide light bars, RMS ΔY as
narrow dark bars inside) on one axis, for :mod:`tools.reports.experiment`. matplotlib is
imported inside the functions that draw.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from common.road import road_edges_xy

if TYPE_CHECKING:
    from common.track import Track
    from tools.reports.runs import RunData


def run_colours(n: int):
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _mu_rgb(mu: float, i: int, light: bool = False) -> tuple[float, float, float]:
    """Grey (two shades, alternating by region) at μ ≥ 1, icy blue at μ ≤ 0.3."""
    w = min(max((1.0 - mu) / 0.7, 0.0), 1.0)
    g = (0.86 if i % 2 else 0.93) if light else (0.55 if i % 2 else 0.7)
    blue = (0.70, 0.82, 1.0) if light else (0.45, 0.68, 1.0)
    return tuple(g + w * (b - g) for b in blue)


def region_spans(ax, track: Track, names: bool = True) -> None:
    """Regions shaded along an s axis (bluer: lower μ), named above the axis."""
    for i, r in enumerate(track.regions):
        ax.axvspan(r.s_start_m, r.s_end_m, color=_mu_rgb(r.mu, i, light=True), lw=0, zorder=0)
    for r in track.regions if names else ():
        ax.text(0.5 * (r.s_start_m + r.s_end_m), 1.0, r.name, transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=9, fontweight="bold")


def _styles(runs: list[RunData], colours, linestyles) -> list[tuple]:
    """(colour, line style) per run: by default a tab10 colour each, solid."""
    colours = colours or run_colours(len(runs))
    return list(zip(colours, linestyles or ["-"] * len(runs), strict=True))


def plot_trajectory(runs: list[RunData], labels: list[str], path: Path, colours=None,
                    linestyles=None, title: str = "", dy_lim_m: float | None = None) -> None:
    """Paths over the map and ΔY along the track (paper Fig. 11); ``dy_lim_m`` clips the ΔY
    axis to ±dy_lim_m."""
    import matplotlib.pyplot as plt

    track = runs[0].track
    fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(16, 6.5), width_ratios=(1.2, 1),
                                   layout="constrained")
    idx = track.region_index(track.s_m)
    for i, r in enumerate(track.regions):
        sel = np.flatnonzero(idx == i)
        stop = min(int(sel[-1]) + 2, track.s_m.size)
        ax.plot(track.x_m[sel[0]:stop], track.y_m[sel[0]:stop], color=_mu_rgb(r.mu, i),
                lw=3 + 6 * (1 - r.mu), solid_capstyle="butt", zorder=1)
        x, y, h, _ = track.pose_at(0.5 * (r.s_start_m + r.s_end_m))
        ax.annotate(f"{r.name} μ={r.mu:g}", (x, y), xytext=(-18 * math.sin(h), 18 * math.cos(h)),
                    textcoords="offset points", ha="center", va="center", fontsize=9)
    for (colour, ls), label, run in zip(_styles(runs, colours, linestyles), labels, runs,
                                        strict=True):
        t = run.traj
        ax.plot(t["x_m"], t["y_m"], color=colour, ls=ls, lw=1.3, label=label, zorder=2)
        if t["x_m"].size:
            ax.plot(t["x_m"][-1], t["y_m"][-1], "o", color=colour, ms=5, zorder=3)
        ax_s.plot(t["s_m"], t["dy_m"], color=colour, ls=ls, lw=1.2, label=label)
    edges = road_edges_xy(track)
    if edges is not None:  # the road's edges; ΔY beyond ±width/2 is off the road
        for ex, ey in (edges[:2], edges[2:]):
            ax.plot(ex, ey, color="0.35", lw=0.8, zorder=1)
        half = 0.5 * track.width_m
        ax_s.plot(track.s_m, half, color="0.35", lw=0.8, label="road edge")
        ax_s.plot(track.s_m, -half, color="0.35", lw=0.8)
    ax.plot(track.x_m[0], track.y_m[0], "k>", ms=7, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.08)
    ax.set(xlabel="x [m]", ylabel="y [m]",
           title=f"paths over {track.name} (dot: end; blue, wider road: lower μ)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    region_spans(ax_s, track)
    ax_s.axhline(0.0, color="k", lw=0.6)
    ax_s.set(xlabel="s [m]", ylabel="ΔY [m]", xlim=(0, track.length_m))
    if dy_lim_m is not None:
        ax_s.set_ylim(-dy_lim_m, dy_lim_m)
    ax_s.set_title("cross-track error along the track", pad=16)
    ax_s.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_timeseries(runs: list[RunData], labels: list[str], path: Path, colours=None,
                    linestyles=None, title: str = "", x: str = "t_s",
                    dy_lim_m: float | None = None, estimate_panel: bool = True) -> None:
    """ΔY, V_x, δ, a_y against simulated time (paper Fig. 13), or against arc length with
    ``x="s_m"`` (runs at different speeds then line up by manoeuvre, regions shaded);
    ``dy_lim_m`` clips the ΔY axis to ±dy_lim_m; ``estimate_panel``: the estimate's lateral
    error as a last panel when a run has one."""
    import matplotlib.pyplot as plt

    panels = [("dy_m", "ΔY [m]"), ("speed_mps", "V_x [m/s]"), ("steer_rad", "δ [rad]"),
              ("ay_mps2", "a_y [m/s²]")]
    errors = {id(r): _estimate_error(r.traj) for r in runs}
    if estimate_panel and any(e is not None and np.any(e != 0) for e in errors.values()):
        panels.append(("est_lat_err_m", "estimate − actual,\nlateral [m]"))
    fig, axes = plt.subplots(len(panels), 1, figsize=(12, 2.5 * len(panels)), sharex=True,
                             layout="constrained")
    for (colour, ls), label, run in zip(_styles(runs, colours, linestyles), labels, runs,
                                        strict=True):
        t = dict(run.traj)
        if errors[id(run)] is not None:
            t["est_lat_err_m"] = errors[id(run)]
        stop = t["safe_stop"] > 0
        for ax, (col, _) in zip(axes, panels, strict=True):
            if col in t:
                ax.plot(t[x], t[col], color=colour, ls=ls, lw=1.1, label=label)
            if stop.any():
                ax.fill_between(t[x], 0, 1, where=stop, color=colour, alpha=0.12,
                                transform=ax.get_xaxis_transform(), lw=0)
    for i, (ax, (_, name)) in enumerate(zip(axes, panels, strict=True)):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        if x == "s_m":
            region_spans(ax, runs[0].track, names=i == 0)
            ax.set_xlim(0, runs[0].track.length_m)
    axes[0].axhline(0.0, color="k", lw=0.6)
    if dy_lim_m is not None:
        axes[0].set_ylim(-dy_lim_m, dy_lim_m)
    axes[0].legend(loc="best", fontsize=8)
    against = "arc length" if x == "s_m" else "simulated time"
    axes[0].set_title(title or f"vehicle trajectory against {against} (shaded: safe stop)",
                      pad=16 if x == "s_m" else 6)
    axes[-1].set_xlabel("s [m]" if x == "s_m" else "t [s]")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _estimate_error(traj: dict[str, np.ndarray]) -> np.ndarray | None:
    """Lateral error of the estimated position in the actual vehicle frame, m (None when
    the trajectory has no estimate columns)."""
    if "est_x_m" not in traj:
        return None
    dx, dy = traj["est_x_m"] - traj["x_m"], traj["est_y_m"] - traj["y_m"]
    return -np.sin(traj["yaw_rad"]) * dx + np.cos(traj["yaw_rad"]) * dy


def plot_regions(runs: list[RunData], labels: list[str], path: Path) -> None:
    import matplotlib.pyplot as plt

    names = [r.name for r in runs[0].track.regions]
    x = np.arange(len(names))
    width = 0.8 / len(runs)
    fig, axes = plt.subplots(2, 1, figsize=(12, 7.5), sharex=True, layout="constrained")
    for ax, key, title in zip(axes, ("dy_max_m", "dy_rms_m"),
                              ("max |ΔY| per region [m] (–: region not reached)",
                               "RMS ΔY per region [m]"), strict=True):
        for k, (colour, label, run) in enumerate(zip(run_colours(len(runs)), labels, runs,
                                                     strict=True)):
            reg = run.summary.get("regions", {})
            v = np.array([_num(reg.get(n, {}).get(key)) for n in names])
            bars = ax.bar(x + (k - (len(runs) - 1) / 2) * width, np.nan_to_num(v, nan=0.0),
                          width, color=colour, label=label)
            ax.bar_label(bars, labels=[f"{vi:.2f}" if math.isfinite(vi) else "" for vi in v],
                         fontsize=7, padding=1)
            for xi, vi in zip(x, v, strict=True):
                if not math.isfinite(vi):  # region not reached
                    ax.text(xi + (k - (len(runs) - 1) / 2) * width, 0, "–", ha="center",
                            va="bottom", color=colour)
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xticks(x, [f"{n}\nμ={r.mu:g}" for n, r in zip(names, runs[0].track.regions,
                                                                strict=True)])
    fig.savefig(path, dpi=110)
    plt.close(fig)


def region_bars(ax, runs: list[RunData], labels: list[str], colours,
                ymax_m: float | None = None) -> None:
    """Paper Fig. 12 on one axis: per region a group of bars, one per run: max |ΔY| wide and
    light, RMS ΔY narrow and dark inside it; "×" on the axis where a run did not reach the
    region. ``ymax_m`` caps the axis; a bar above it is labelled with its value."""
    regions = runs[0].track.regions
    x = np.arange(len(regions))
    width = 0.84 / len(runs)
    for k, (colour, label, run) in enumerate(zip(colours, labels, runs, strict=True)):
        reg = run.summary.get("regions", {})
        vmax = np.array([_num(reg.get(r.name, {}).get("dy_max_m")) for r in regions])
        vrms = np.array([_num(reg.get(r.name, {}).get("dy_rms_m")) for r in regions])
        xk = x + (k - (len(runs) - 1) / 2) * width
        ax.bar(xk, np.nan_to_num(vmax), width * 0.92, color=colour, alpha=0.35, label=label)
        ax.bar(xk, np.nan_to_num(vrms), width * 0.45, color=colour)
        for xi, vi in zip(xk, vmax, strict=True):
            if not math.isfinite(vi):
                ax.text(xi, 0, "×", ha="center", va="bottom", color=colour, fontsize=9)
            elif ymax_m is not None and vi > ymax_m:
                ax.text(xi, 0.98 * ymax_m, f"{vi:.2f} ↑", ha="center", va="top", rotation=90,
                        fontsize=8, color="k", zorder=5,
                        bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})
    if ymax_m is not None:
        ax.set_ylim(0, ymax_m)
    ax.set_xticks(x, [f"{r.name}\nμ={r.mu:g}" for r in regions])
    ax.grid(axis="y", alpha=0.3)


def _num(v) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan
