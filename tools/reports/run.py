"""``srpt report``: PNG figures and a markdown table from run folders alone.

The run folders are read by :mod:`tools.reports.runs` (no Rerun, no Zenoh, no re-run).

Figures, every run side by side in one colour each (an EKF run also gets a table of its
summary's ``ekf`` figures):

- ``trajectory.png`` — the paths over the map (centre line by region, width growing as μ
  falls) and ΔY along the track (arc length s) with the regions shaded;
- ``timeseries.png`` — ΔY, V_x, δ and a_y against simulated time (safe stops shaded), and
  the estimate's lateral error when a run's estimate differs from its actual state;
- ``regions.png`` — region-wise max |ΔY| and RMS ΔY as grouped bars;
- EKF runs only (:mod:`tools.reports.ekf`): ``ekf_states.png`` — estimated against actual
  β, ψ̇, F_yF, F_yR (paper Fig. 14) and ``ekf_window.png`` — the 0.3 s relative-pose window
  and its errors (Figs. 15–16), each over the lap and zoomed into regions F and H.
"""

from __future__ import annotations

from pathlib import Path

from tools.reports.ekf import EKF_FIGURES, has_estimate, plot_ekf_states, plot_ekf_window
from tools.reports.figures import plot_regions, plot_timeseries, plot_trajectory
from tools.reports.runs import RunData, fmt, load_run, md_table, require_one_track, run_labels

FIGURES = ("trajectory.png", "timeseries.png", "regions.png")


def markdown(runs: list[RunData], labels: list[str], figures: list[str]) -> str:
    """The report text: a row per run, a region table comparing runs, the figures."""
    header = ["run", "mode", "delay", "seed", "completed", "sim time [s]", "max abs(ΔY) [m]",
              "RMS ΔY [m]", "max V_x [m/s]", "max steer rate [rad/s]", "messages sent",
              "delivered", "dropped", "rejected", "safe stops"]
    rows = []
    for label, r in zip(labels, runs, strict=True):
        s, m = r.summary, r.summary.get("messages", {})
        rows.append([label, str(s.get("mode")), str(s.get("delay")), str(s.get("seed")),
                     fmt(s.get("completed")), fmt(s.get("sim_time_s"), 2),
                     fmt(s.get("dy_max_m")), fmt(s.get("dy_rms_m")),
                     fmt(s.get("speed_max_mps"), 2), fmt(s.get("steer_rate_max_radps")),
                     fmt(m.get("sent")), fmt(m.get("delivered")), fmt(m.get("dropped")),
                     fmt(m.get("rejected")), fmt(s.get("safe_stops"))])
    track = runs[0].track
    reg_header = ["region", "μ"] + [f"{lab}: {what}" for lab in labels
                                    for what in ("max abs(ΔY) [m]", "RMS ΔY [m]")]
    reg_rows = []
    for region in track.regions:
        row = [region.name, f"{region.mu:g}"]
        for r in runs:
            v = r.summary.get("regions", {}).get(region.name, {})
            row += [fmt(v.get("dy_max_m")), fmt(v.get("dy_rms_m"))]
        reg_rows.append(row)
    notes = [f"- {lab}: `{r.run_dir}`" + ("" if r.from_summary else
                                          " (no summary.json: numbers from vehicle_traj.csv)")
             for lab, r in zip(labels, runs, strict=True)]
    parts = ["# Run report", "", *notes, "", "## Runs", "", md_table(header, rows), "",
             f"## Region-wise ΔY ({track.name})", "", md_table(reg_header, reg_rows), ""]
    ekf_rows = [[label, fmt(e.get("noise_set")), fmt(e.get("beta_err_max_deg")),
                 fmt(e.get("yawrate_err_max_radps"), 4),
                 fmt(e.get("window_0p3s", {}).get("dx_max_m")),
                 fmt(e.get("window_0p3s", {}).get("dy_max_m")),
                 fmt(e.get("window_0p3s", {}).get("dpsi_max_deg")), fmt(e.get("resets"))]
                for label, r in zip(labels, runs, strict=True)
                if isinstance(e := r.summary.get("ekf"), dict)]
    if ekf_rows:
        parts += ["## State estimate (EKF runs)", "", md_table(
            ["run", "noise set", "max β error [deg]", "max yaw-rate error [rad/s]",
             "0.3 s window: max Δx [m]", "max Δy [m]", "max Δψ [deg]", "resets"], ekf_rows),
            ""]
    parts += ["## Figures", ""]
    parts += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(parts) + "\n"


def write_report(run_dirs: list[str | Path], out_dir: str | Path) -> dict[str, Path]:
    """Figures and ``report.md`` for ``run_dirs`` in ``out_dir``; returns the paths (the EKF
    figures only when an srpt-ekf run is among them)."""
    import matplotlib

    matplotlib.use("Agg")
    if not run_dirs:
        raise ValueError("no run folders given")
    runs = [load_run(d) for d in run_dirs]
    require_one_track(runs)
    labels = run_labels(runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in FIGURES}
    plot_trajectory(runs, labels, paths["trajectory.png"])
    plot_timeseries(runs, labels, paths["timeseries.png"])
    plot_regions(runs, labels, paths["regions.png"])
    ekf = [(r, lab) for r, lab in zip(runs, labels, strict=True) if has_estimate(r)]
    if ekf:
        ekf_runs, ekf_labels = [r for r, _ in ekf], [lab for _, lab in ekf]
        paths.update({name: out / name for name in EKF_FIGURES})
        plot_ekf_states(ekf_runs, ekf_labels, paths["ekf_states.png"])
        plot_ekf_window(ekf_runs, ekf_labels, paths["ekf_window.png"])
    figures = [p.name for p in paths.values()]  # (the report itself is none of them)
    paths["report.md"] = out / "report.md"
    paths["report.md"].write_text(markdown(runs, labels, figures))
    return paths
