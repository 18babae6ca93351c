"""``srpt track``: inspect and plot a track file (default: the paper's 438 m course)."""

from __future__ import annotations

import argparse
import json
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from common.track import Track


def register(subparsers) -> None:
    """Add ``track info`` and ``track plot`` to the ``srpt`` dispatcher."""
    p = subparsers.add_parser("track", help="inspect or plot a track file",
                              description="Inspect or plot a track (TOML, see TRACK_FORMAT.md).")
    sub = p.add_subparsers(dest="track_command", metavar="SUBCOMMAND")
    sub.required = True
    track_help = ("track file: TOML segments or a centre-line CSV (default: the embedded "
                  "paper track)")

    info = sub.add_parser("info", help="length, regions, mu, gusts")
    info.add_argument("--track", metavar="FILE", help=track_help)
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.set_defaults(func=cmd_info)

    plot = sub.add_parser("plot", help="draw the track to a PNG")
    plot.add_argument("out", metavar="OUT.png", help="output image file")
    plot.add_argument("--track", metavar="FILE", help=track_help)
    plot.set_defaults(func=cmd_plot)

    export = sub.add_parser("export", help="write the track as a centre-line CSV",
                            description="Write any track as a centre-line CSV (x_m, y_m, "
                            "region, mu, crosswind_mps, width_m), loadable with --track.")
    export.add_argument("out", metavar="OUT.csv", help="output CSV file")
    export.add_argument("--track", metavar="FILE", help=track_help)
    export.add_argument("--step-m", type=float, default=1.0,
                        help="point spacing along the track, m (default 1; region starts and "
                             "gust centres are points too)")
    export.set_defaults(func=cmd_export)


def _load(args: argparse.Namespace) -> Track:
    from common.track import Track

    return Track.from_file(args.track) if args.track else Track.default()


def track_summary(track: Track) -> dict:
    """JSON-ready description: length, regions with μ and manoeuvre, gusts, min radius."""
    return {
        "name": track.name,
        "length_m": round(track.length_m, 4),
        "min_radius_m": round(track.min_radius_m, 4) if math.isfinite(track.min_radius_m)
        else None,
        "regions": [{"name": r.name, "s_start_m": round(r.s_start_m, 4),
                     "s_end_m": round(r.s_end_m, 4), "mu": r.mu, "manoeuvre": r.manoeuvre}
                    for r in track.regions],
        "gusts": [{"region": g.region, "s_center_m": round(g.s_center_m, 4),
                   "peak_speed_mps": round(g.peak_speed_mps, 4),
                   "peak_speed_kph": round(g.peak_speed_mps * 3.6, 4),
                   "decay_length_m": g.decay_length_m,
                   "toward_deg": round(math.degrees(g.toward_rad), 4)} for g in track.gusts],
        "cones": len(track.cones_xy_m),
        "width_m": None if track.width_m is None else {
            "min": round(float(track.width_m.min()), 4),
            "max": round(float(track.width_m.max()), 4)},
        "fit": None if getattr(track, "fit", None) is None else {
            "points": track.fit.points, "residual_rms_m": round(track.fit.residual_rms_m, 5),
            "residual_max_m": round(track.fit.residual_max_m, 5),
            "residual_max_line": track.fit.residual_max_row},
    }


def cmd_info(args: argparse.Namespace) -> int:
    track = _load(args)
    summary = track_summary(track)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"track {track.name}: {track.length_m:.2f} m, min radius {track.min_radius_m:.2f} m, "
          f"{len(track.cones_xy_m)} cones")
    print(f"{'region':<7}{'s_start_m':>10}{'s_end_m':>10}{'length_m':>10}{'mu':>6}  manoeuvre")
    for r in track.regions:
        print(f"{r.name:<7}{r.s_start_m:>10.2f}{r.s_end_m:>10.2f}"
              f"{r.s_end_m - r.s_start_m:>10.2f}{r.mu:>6.2f}  {r.manoeuvre}")
    for g in track.gusts:
        print(f"gust in {g.region}: s = {g.s_center_m:.2f} m, peak {g.peak_speed_mps * 3.6:.1f} "
              f"km/h, decay {g.decay_length_m:.1f} m, toward {math.degrees(g.toward_rad):.1f}°")
    if summary["width_m"]:
        print(f"road width {summary['width_m']['min']:.2f}-{summary['width_m']['max']:.2f} m")
    fit = getattr(track, "fit", None)
    if fit is not None:
        print(f"smoothing fit to {fit.points} surveyed points: residual RMS "
              f"{fit.residual_rms_m * 100:.2f} cm, max {fit.residual_max_m * 100:.2f} cm "
              f"(line {fit.residual_max_row}); smallest radius {track.min_radius_m:.2f} m")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from common.track_csv import write_track_csv

    track = _load(args)
    n = write_track_csv(track, args.out, args.step_m)
    print(f"wrote {args.out}: {n} points of {track.name} ({track.length_m:.2f} m)")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    track = _load(args)
    fig, axd = plt.subplot_mosaic([["xy", "mu"], ["xy", "k"]], figsize=(15, 7.5),
                                  width_ratios=(1.4, 1), height_ratios=(1.6, 1),
                                  layout="constrained")
    ax, ax_s, ax_k = axd["xy"], axd["mu"], axd["k"]
    colours = plt.get_cmap("tab10")
    idx = track.region_index(track.s_m)
    for i, r in enumerate(track.regions):
        m = idx == i
        last = int(np.flatnonzero(m)[-1])
        m[last + 1:last + 2] = True  # join the line to the next region's first sample
        ax.plot(track.x_m[m], track.y_m[m], color=colours(i % 10), lw=3 + 4 * (1 - r.mu),
                solid_capstyle="butt")
        mid = 0.5 * (r.s_start_m + r.s_end_m)
        x, y, h, _ = track.pose_at(mid)
        # Label on the left of the direction of travel, or downwind of a gust.
        toward = next((g.toward_rad for g in track.gusts if g.region == r.name), h + math.pi / 2)
        ax.annotate(f"{r.name}\nμ={r.mu:g}", (x, y), xytext=(24 * math.cos(toward),
                    24 * math.sin(toward)), textcoords="offset points", ha="center",
                    va="center", fontsize=10, fontweight="bold", color=colours(i % 10))
    from common.road import road_edges_xy

    edges = road_edges_xy(track)
    if edges is not None:
        for ex, ey in (edges[:2], edges[2:]):
            ax.plot(ex, ey, color="0.35", lw=0.8)
    if len(track.cones_xy_m):
        ax.plot(*track.cones_xy_m.T, "^", color="darkorange", mec="k", ms=7, label="cones")
    for g in track.gusts:
        x, y, _, _ = track.pose_at(g.s_center_m)
        scale = 0.5 * g.peak_speed_mps  # 1 m of arrow per 2 m/s
        dx, dy = scale * math.cos(g.toward_rad), scale * math.sin(g.toward_rad)
        ax.annotate("", (x, y), xytext=(x - dx, y - dy),
                    arrowprops={"arrowstyle": "simple", "color": "tab:cyan", "alpha": 0.8})
        ax.annotate(f"{g.peak_speed_mps * 3.6:.0f} km/h", (x - dx / 2, y - dy / 2),
                    xytext=(0, 9), textcoords="offset points", ha="center", va="center", fontsize=9,
                    color="teal")
    ax.plot(track.x_m[0], track.y_m[0], "ko", ms=6)
    ax.annotate("start", (track.x_m[0], track.y_m[0]), xytext=(4, -12),
                textcoords="offset points", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.06)
    ax.set(xlabel="x [m]", ylabel="y [m]",
           title=f"{track.name}: {track.length_m:.1f} m (line width grows as μ falls)")
    ax.grid(alpha=0.3)
    if len(track.cones_xy_m):
        ax.legend(loc="lower right")

    s = track.s_m
    wx, wy = track.wind_at(s)
    ax_s.plot(s, track.mu_at(s), color="k", lw=2, label="μ")
    ax_s.set(ylabel="μ [-]", ylim=(0, 1.6), xlim=(0, track.length_m))
    ax_w = ax_s.twinx()
    ax_w.plot(s, np.hypot(wx, wy) * 3.6, color="tab:cyan", lw=2, label="|wind|")
    ax_w.set_ylabel("wind speed [km/h]", color="teal")
    ax_k.plot(s, track.curvature_1pm, color="tab:purple", lw=1.5)
    ax_k.set(xlabel="s [m]", ylabel="curvature κ [1/m]", xlim=(0, track.length_m))
    ax_k.grid(alpha=0.3)
    for i, r in enumerate(track.regions):
        for a in (ax_s, ax_k):
            a.axvspan(r.s_start_m, r.s_end_m, color=colours(i % 10), alpha=0.15, lw=0)
        ax_s.text(0.5 * (r.s_start_m + r.s_end_m), 1.52, r.name, ha="center", va="center",
                  fontweight="bold", color=colours(i % 10))
    ax_s.set_title("friction and crosswind along the track")
    ax_s.legend(handles=ax_s.get_lines() + ax_w.get_lines(), loc="center right")
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0
