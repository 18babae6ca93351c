"""The paper's experiment (§5) from run folders: its results table and figures.

The runs are those of :data:`tools.experiment.EXPERIMENT_GRID` (the sweep engine,
``tools/sweep.py``, runs them); :func:`write_experiment_report` turns the run folders into
the results, from the folders alone:

- ``results.csv`` and ``results.md`` — one row per run: mode, noise set, delay, completed,
  per region A–H max |ΔY|, RMS ΔY and mean speed, the lap's figures, and for EKF runs the
  summary's ``ekf`` figures (lap, and regions F and H where the paper quotes them);
- ``exp_trajectory.png`` (paper Fig. 11), ``exp_timeseries.png`` (Fig. 13),
  ``exp_regions.png`` (Fig. 12), ``exp_ekf_states.png`` (Fig. 14) and
  ``exp_ekf_window.png`` (Figs. 15–16): see :data:`EXPERIMENT_FIGURES`.

Which runs go on which figure (14 runs on one axis are unreadable): Figs. 11 and 13
compare lad and srpt-actual without and with delay, plus srpt-ekf noise set 5 (the worst
case) with delay; Fig. 12 shows every run as bars, one panel per delay; Figs. 14–16 show
noise sets 1–5 under the paper's delay (under no delay when no paper-delay EKF run is
given). The plotting pieces are in :mod:`tools.reports.figures` and
:mod:`tools.reports.ekf`. A new figure is one entry in :data:`EXPERIMENT_FIGURES` and one
block in :func:`write_figures`.

Entry point for the sweep runner: :func:`write_experiment_report` on the folders of the
runs that finished (a folder without ``summary.json`` is reported from its trajectory and
marked; a missing folder is listed as missing in ``results.md``).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from tools.experiment import EXPERIMENT_GRID, ExperimentCase
from tools.reports.ekf import HIGHLIGHT, has_estimate, plot_ekf_states, plot_ekf_window
from tools.reports.figures import plot_timeseries, plot_trajectory, region_bars
from tools.reports.runs import (
    CASE_COLOURS,
    case_key,
    delay_name,
    fmt,
    load_run,
    md_table,
    mode_name,
    require_one_track,
)

MODE_ORDER = ("lad", "srpt-actual", "srpt-ekf")
DELAY_ORDER = ("none", "paper")
EKF_KEYS = (("beta_err_max_deg", ("beta_err_max_deg",)),
            ("yawrate_err_max_radps", ("yawrate_err_max_radps",)),
            ("win_dx_max_m", ("window_0p3s", "dx_max_m")),
            ("win_dy_max_m", ("window_0p3s", "dy_max_m")),
            ("win_dpsi_max_deg", ("window_0p3s", "dpsi_max_deg")))
"""(CSV column suffix, path in the summary's ``ekf`` dict) of the EKF figures."""
LAP_KEYS = ("sim_time_s", "dy_max_m", "dy_rms_m", "speed_max_mps", "steer_rate_max_radps",
            "safe_stops")
REGION_KEYS = ("dy_max_m", "dy_rms_m", "v_mean_mps")
EXPERIMENT_FIGURES = {
    "exp_trajectory.png": "paths over the map and ΔY along the track: lad and srpt-actual "
                          "without delay (dashed) and with the paper's delay (solid), and "
                          "srpt-ekf with the worst noise set under delay (paper Fig. 11)",
    "exp_timeseries.png": "ΔY, V_x, δ, a_y along the track (arc length, so that runs at "
                          "different speeds line up), the same runs (paper Fig. 13)",
    "exp_regions.png": "region-wise max |ΔY| (wide, light) and RMS ΔY (narrow, dark) of every "
                       "run, one panel per delay (paper Fig. 12)",
    "exp_ekf_states.png": "EKF estimate against the actual β, ψ̇, F_yF, F_yR, noise sets 1–5 "
                          "under the paper's delay, zoomed into F and H (paper Fig. 14)",
    "exp_ekf_window.png": "0.3 s relative pose and its estimate error, the same runs, zoomed "
                          "into F and H (paper Figs. 15–16)",
}
"""The experiment's figures and what each shows."""


def _order(run) -> tuple:
    mode, ns, delay, seed = case_key(run.summary)
    return (MODE_ORDER.index(mode) if mode in MODE_ORDER else len(MODE_ORDER), ns or 0,
            DELAY_ORDER.index(delay) if delay in DELAY_ORDER else len(DELAY_ORDER), str(delay),
            str(seed), str(run.run_dir))


def experiment_labels(runs: list) -> list[str]:
    """"mode, delay" ("srpt-ekf n3, paper"), with the seed when the runs' seeds differ and
    the run id where labels would still repeat."""
    seeds = {r.summary.get("seed") for r in runs}
    base = [f"{mode_name(r.summary)}, {delay_name(r.summary)}"
            + (f", seed {r.summary.get('seed')}" if len(seeds) > 1 else "") for r in runs]
    return [f"{b} ({r.run_id})" if base.count(b) > 1 else b
            for b, r in zip(base, runs, strict=True)]


def _get(d, path: tuple[str, ...]):
    for k in path:
        d = d.get(k) if isinstance(d, dict) else None
    return d


def result_row(run, label: str) -> dict[str, object]:
    """One run's row of ``results.csv`` (None: not available)."""
    s = run.summary
    mode, ns, delay, seed = case_key(s)
    row: dict[str, object] = {"run": label, "run_id": run.run_id, "mode": mode,
                              "noise_set": ns, "delay": delay, "seed": seed,
                              "completed": s.get("completed"),
                              "has_summary": run.from_summary}
    row.update({k: s.get(k) for k in LAP_KEYS})
    for r in run.track.regions:
        reg = s.get("regions", {}).get(r.name, {})
        row.update({f"{r.name}_{k}": reg.get(k) for k in REGION_KEYS})
    ekf = s.get("ekf") if isinstance(s.get("ekf"), dict) else {}
    row.update({f"ekf_{name}": _get(ekf, path) for name, path in EKF_KEYS})
    row["ekf_resets"] = ekf.get("resets")
    for region in _highlight(run.track):
        row.update({f"ekf_{region}_{name}": _get(ekf, ("regions", region, *path))
                    for name, path in EKF_KEYS})
    return row


def _highlight(track) -> list[str]:
    return [r.name for r in track.regions if r.name in HIGHLIGHT]


def _csv_value(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def write_csv(rows: list[dict], path: Path) -> None:
    """``results.csv``: a header, then one row per run; floats at full precision, missing
    values empty."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(rows[0]))
        for row in rows:
            w.writerow([_csv_value(v) for v in row.values()])


# --- results.md -----------------------------------------------------------------------
def _spread(values: list[float]) -> str:
    """"min–max (range)" of finite values, m."""
    v = [x for x in values if isinstance(x, int | float) and math.isfinite(x)]
    if not v:
        return "–"
    return f"{min(v):.3f}–{max(v):.3f} ({max(v) - min(v):.3f})"


def observations(rows: list[dict], regions: list[str]) -> list[str]:
    """Tables of the numbers behind the paper's Observations I–III, computed from the rows
    (no verdicts: the reader compares)."""
    out: list[str] = []
    srpt = [r for r in rows if r["mode"] in ("srpt-actual", "srpt-ekf")]
    delays = [d for d in DELAY_ORDER if any(r["delay"] == d for r in srpt)]
    if srpt and delays:
        header = ["region"] + [f"{d}: {what}" for d in delays
                               for what in ("max abs(ΔY) min–max (range) [m]",
                                            "RMS ΔY min–max (range) [m]")]
        body = []
        for name in regions:
            line = [name]
            for d in delays:
                sel = [r for r in srpt if r["delay"] == d]
                line += [_spread([r[f"{name}_dy_max_m"] for r in sel]),
                         _spread([r[f"{name}_dy_rms_m"] for r in sel])]
            body.append(line)
        n = {d: sum(r["delay"] == d for r in srpt) for d in delays}
        out += ["### Observation I: SRPT's ΔY across noise sets", "",
                "Spread over the SRPT runs (srpt-actual and srpt-ekf, runs per delay: "
                + ", ".join(f"{d} {k}" for d, k in n.items()) + ").", "",
                md_table(header, body), ""]
    focus = [g for g in ("C", "G", "H") if g in regions]
    if focus:
        header = ["run"] + [f"{g}: max abs(ΔY) [m]" for g in focus] + \
            [f"{g}: RMS ΔY [m]" for g in focus]
        body = [[r["run"]] + [fmt(r[f"{g}_dy_max_m"]) for g in focus]
                + [fmt(r[f"{g}_dy_rms_m"]) for g in focus] for r in rows]
        out += ["### Observations II and III: regions C, H (steering-limited) and G (lowest μ)",
                "", md_table(header, body), ""]
    return out


def markdown(rows: list[dict], regions: list[str], highlight: list[str],
             missing: list[tuple[str, str]], absent: list[ExperimentCase],
             figures: list[str], more_figures: dict[str, str] | None = None) -> str:
    """``results.md``: the table split by topic (one row per run in each), the numbers
    behind Observations I–III, what is missing, the figures."""
    def cells(row, keys, digits=3):
        return [fmt(row[k], digits) for k in keys]

    runs_h = ["run", "mode", "noise set", "delay", "completed", "sim time [s]",
              "max abs(ΔY) [m]", "RMS ΔY [m]", "max V_x [m/s]", "max steer rate [rad/s]",
              "safe stops"]
    runs_b = [[r["run"], str(r["mode"]), fmt(r["noise_set"]), str(r["delay"]),
               fmt(r["completed"]) if r["has_summary"] else "– (no summary.json)",
               fmt(r["sim_time_s"], 2), *cells(r, ("dy_max_m", "dy_rms_m")),
               fmt(r["speed_max_mps"], 2), fmt(r["steer_rate_max_radps"]),
               fmt(r["safe_stops"])] for r in rows]
    parts = ["# Paper experiment: results", "",
             "Runs of the paper's grid (§5; `tools/experiment.py`), from their run folders.",
             "", "## Runs", "", md_table(runs_h, runs_b), ""]
    for key, title, digits in (("dy_max_m", "max abs(ΔY) per region [m]", 3),
                               ("dy_rms_m", "RMS ΔY per region [m]", 3),
                               ("v_mean_mps", "mean speed per region [m/s]", 2)):
        parts += [f"## {title}", "", md_table(
            ["run", *regions], [[r["run"], *cells(r, [f"{g}_{key}" for g in regions], digits)]
                                for r in rows]), ""]
    ekf = [r for r in rows if r["mode"] == "srpt-ekf"]
    if ekf:
        names = ("max β error [deg]", "max ψ̇ error [rad/s]", "0.3 s window: max Δx [m]",
                 "max Δy [m]", "max Δψ [deg]")
        suffixes = [n for n, _ in EKF_KEYS]
        digits = (3, 4, 3, 3, 3)
        parts += ["## State estimate (EKF runs), lap", "", md_table(
            ["run", *names, "resets"],
            [[r["run"], *[fmt(r[f"ekf_{k}"], d) for k, d in zip(suffixes, digits, strict=True)],
              fmt(r["ekf_resets"])] for r in ekf]), ""]
        for region in highlight:
            parts += [f"## State estimate (EKF runs), region {region}", "", md_table(
                ["run", *names],
                [[r["run"], *[fmt(r[f"ekf_{region}_{k}"], d)
                              for k, d in zip(suffixes, digits, strict=True)]] for r in ekf]),
                ""]
    parts += ["## Observations", "", *observations(rows, regions)]
    if missing or absent or any(not r["has_summary"] for r in rows):
        parts += ["## Missing", ""]
        parts += [f"- `{d}`: not reported: {why}" for d, why in missing]
        parts += [f"- {r['run']}: no summary.json (killed?): figures from vehicle_traj.csv, "
                  "completed unknown" for r in rows if not r["has_summary"]]
        if absent:
            parts += ["- paper-grid cases without a run here: "
                      + ", ".join(c.name for c in absent)]
        parts.append("")
    parts += ["## Figures", ""]
    for f in figures:
        what = {**EXPERIMENT_FIGURES, **(more_figures or {})}[f]
        parts += [f"- `{f}`: {what}", "", f"![{Path(f).stem}]({f})", ""]
    return "\n".join(parts)


# --- figures --------------------------------------------------------------------------
def _style(run) -> tuple[str, str]:
    mode, ns, delay, _ = case_key(run.summary)
    return CASE_COLOURS.get((mode, ns), "tab:gray"), "--" if delay == "none" else "-"


def fig11_runs(runs: list) -> list:
    """Runs for Figs. 11 and 13: lad and srpt-actual with every delay, and the srpt-ekf run
    with the highest noise set under the paper's delay (else any delay); all runs when none
    of these is there."""
    pick = [r for r in runs if r.summary.get("mode") in ("lad", "srpt-actual")]
    ekf = sorted((r for r in runs if r.summary.get("mode") == "srpt-ekf"),
                 key=lambda r: (case_key(r.summary)[2] == "paper", case_key(r.summary)[1] or 0))
    if ekf:
        pick.append(ekf[-1])
    return pick or list(runs)


def ekf_figure_runs(runs: list) -> list:
    """Runs for Figs. 14–16: the srpt-ekf runs under the paper's delay, by noise set (those
    without delay if there are none with it; else any delay's)."""
    ekf = [r for r in runs if has_estimate(r)]
    for delay in DELAY_ORDER[::-1]:
        sel = [r for r in ekf if case_key(r.summary)[2] == delay]
        if sel:
            return sel
    return ekf


def dy_limit(runs: list, labels: list[str]) -> tuple[float, list[str]]:
    """A ΔY axis limit that keeps the completed runs readable: 1.25 × their largest |ΔY|,
    and the labels of the runs beyond it (a run that left the road would flatten the rest
    to a line)."""

    def peak(r):
        v = r.summary.get("dy_max_m")
        return float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan

    done = [peak(r) for r in runs if r.summary.get("completed")]
    done = [v for v in done if math.isfinite(v)]
    if not done:
        return math.nan, []
    lim = 1.25 * max(done)
    return lim, [lab for lab, r in zip(labels, runs, strict=True) if peak(r) > lim]


def plot_experiment_regions(runs: list, labels: list[str], path: Path) -> None:
    """Fig. 12: one panel per delay, every run's region bars in its mode's colour."""
    import matplotlib.pyplot as plt

    delays = sorted({case_key(r.summary)[2] for r in runs},
                    key=lambda d: (DELAY_ORDER.index(d) if d in DELAY_ORDER else 9, d))

    def peaks(sel):
        v = [x.get("dy_max_m") for r in sel for x in r.summary.get("regions", {}).values()]
        return np.array([x for x in v if isinstance(x, int | float) and math.isfinite(x)])

    # a run that left the road would flatten everything else: cap the axis at 1.15 × the
    # completed runs' largest bar and label the bars above it with their value
    done, every = peaks([r for r in runs if r.summary.get("completed")]), peaks(runs)
    ymax = None
    if done.size and every.max() > 1.15 * done.max():
        ymax = 1.15 * float(done.max())
    fig, axes = plt.subplots(len(delays), 1, figsize=(14, 4.6 * len(delays)), squeeze=False,
                             sharex=True, sharey=True, layout="constrained")
    for ax, delay in zip(axes[:, 0], delays, strict=True):
        sel = [(r, lab) for r, lab in zip(runs, labels, strict=True)
               if case_key(r.summary)[2] == delay]
        region_bars(ax, [r for r, _ in sel], [lab for _, lab in sel],
                    [_style(r)[0] for r, _ in sel], ymax_m=ymax)
        ax.set_title(f"delay: {delay}")
        ax.set_ylabel("ΔY [m]")
        ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8)
    fig.suptitle("region-wise max |ΔY| (wide, light) and RMS ΔY (narrow, dark); "
                 "× region not reached (paper Fig. 12)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_figures(runs: list, labels: list[str], out: Path) -> dict[str, Path]:
    """The experiment's figures (:data:`EXPERIMENT_FIGURES`) that the runs allow."""
    lab = dict(zip(map(id, runs), labels, strict=True))
    paths: dict[str, Path] = {}
    sel = fig11_runs(runs)
    colours, styles = zip(*(_style(r) for r in sel), strict=True)
    sel_labels = [lab[id(r)] for r in sel]
    lim, clipped = dy_limit(sel, sel_labels)
    note = f"\nΔY axis clipped at ±{lim:.2f} m: {'; '.join(clipped)} beyond" if clipped else ""
    paths["exp_trajectory.png"] = out / "exp_trajectory.png"
    plot_trajectory(sel, sel_labels, paths["exp_trajectory.png"], list(colours), list(styles),
                    f"trajectories, delay none dashed, paper solid (paper Fig. 11){note}",
                    dy_lim_m=lim if clipped else None)
    paths["exp_timeseries.png"] = out / "exp_timeseries.png"
    plot_timeseries(sel, sel_labels, paths["exp_timeseries.png"], list(colours), list(styles),
                    "ΔY, V_x, δ, a_y along the track, delay none dashed, paper solid "
                    f"(paper Fig. 13; shaded: safe stop){note}", x="s_m",
                    dy_lim_m=lim if clipped else None, estimate_panel=False)
    paths["exp_regions.png"] = out / "exp_regions.png"
    plot_experiment_regions(runs, labels, paths["exp_regions.png"])
    ekf = ekf_figure_runs(runs)
    if ekf:
        colours = [_style(r)[0] for r in ekf]
        paths["exp_ekf_states.png"] = out / "exp_ekf_states.png"
        plot_ekf_states(ekf, [lab[id(r)] for r in ekf], paths["exp_ekf_states.png"], colours)
        paths["exp_ekf_window.png"] = out / "exp_ekf_window.png"
        plot_ekf_window(ekf, [lab[id(r)] for r in ekf], paths["exp_ekf_window.png"], colours)
    return paths


# --- entry point ----------------------------------------------------------------------
def load_runs(run_dirs) -> tuple[list, list[tuple[str, str]]]:
    """The readable run folders (grid order) and (folder, reason) of those that are not."""
    runs, missing = [], []
    for d in run_dirs:
        try:
            runs.append(load_run(d))
        except (FileNotFoundError, ValueError, OSError) as exc:
            missing.append((str(d), str(exc)))
    return sorted(runs, key=_order), missing


def write_experiment_report(run_dirs, out_dir, failed=(), k1_sweep=None) -> dict[str, Path]:
    """``results.csv``, ``results.md`` and the figures of the paper's experiment in
    ``out_dir``, from the run folders ``run_dirs`` alone; returns name → path.

    This is what ``srpt experiment paper`` calls on the folders of the sweep's finished
    runs, with ``failed`` = (point, error) of the points that failed (listed in
    ``results.md``). A folder that cannot be read (missing, no trajectory) is listed there
    with the reason; one without ``summary.json`` (killed) is reported from its trajectory
    and marked. ValueError when no folder can be read. ``k1_sweep``: the folder of a
    ``k1-tuning`` sweep, for Fig. 10b (:mod:`tools.reports.paper`).
    """
    import matplotlib

    from tools.reports.paper import PAPER_FIGURES, claims_markdown, write_paper_figures

    matplotlib.use("Agg")
    runs, missing = load_runs(run_dirs)
    missing += [(str(name), f"run failed: {error}") for name, error in failed]
    if not runs:
        why = "; ".join(f"{d}: {m}" for d, m in missing) or "no run folders given"
        raise ValueError(f"no run folder could be read: {why}")
    require_one_track(runs)
    regions = [r.name for r in runs[0].track.regions]
    labels = experiment_labels(runs)
    rows = [result_row(r, lab) for r, lab in zip(runs, labels, strict=True)]
    have = {case_key(r.summary) for r in runs}
    absent = [c for c in EXPERIMENT_GRID
              if (c.mode, c.noise_set, c.delay, c.seed) not in have]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = write_figures(runs, labels, out)
    paths.update(write_paper_figures(runs, out, k1_sweep))  # Figs. 8, 10b, 11, 12
    paths["results.csv"] = out / "results.csv"
    write_csv(rows, paths["results.csv"])
    paths["results.md"] = out / "results.md"
    paths["results.md"].write_text(markdown(
        rows, regions, _highlight(runs[0].track), missing, absent,
        [p.name for p in paths.values() if p.suffix == ".png"], PAPER_FIGURES)
        + "\n" + claims_markdown(rows, k1_sweep))
    return paths
