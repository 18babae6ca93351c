"""The paper's figures that the experiment report lacked, and its claims table (issue 14).

Called from :func:`tools.reports.experiment.write_experiment_report` (two hook lines there):

- ``exp_fig08_noise.png`` — paper Fig. 8: the measurements the EKF is fed (a_y, ψ̇, V_x, δ)
  against the actual values in region B, for the paper's noise sets ii, iii, v (our sets
  1, 2, 4). The measurements are drawn again from the run's recorded truth with the
  vehicle's own sensor model (:func:`vehicle_side.sensors.measure`, seeded), so the figure
  shows exactly the error model of each set.
- ``exp_fig10b_k1.png`` — paper Fig. 10b: ΔY_RMS and ΔY_max over A–C against k₁ from the
  ``k1-tuning`` sweep, the selection (:func:`tools.reports.sweep.select_best`) and the
  paper's 0.213 marked. Only when the sweep's folder is given.
- ``exp_fig11_modes.png`` — paper Fig. 11 with all seven modes: one panel per mode, the path
  under the paper's delay (solid) and without (dashed) over the centre line and the cones.
- ``exp_fig12_obs.png`` — paper Fig. 12 reduced to the regions of the observations (C, G,
  H), SRPT modes against the look-ahead driver without and with delay, with the paper's
  "Obs II" and "Obs III" boxes.

:func:`claims_markdown` is the side-by-side table of each claim of the paper, our number
and a verdict, appended to ``results.md``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tools.reports.runs import CASE_COLOURS, case_key

PAPER_FIGURES = {
    "exp_fig08_noise.png": "measurements fed to the EKF against the actual values in region B, "
                           "noise sets ii, iii, v of the paper (our 1, 2, 4) (paper Fig. 8)",
    "exp_fig10b_k1.png": "RMS ΔY and max |ΔY| over A–C without delay against k₁ (k1-tuning "
                         "sweep), the selected k₁ and the paper's 0.213 marked (paper Fig. 10b)",
    "exp_fig11_modes.png": "paths of all seven modes, one panel each, paper delay solid, none "
                           "dashed (paper Fig. 11)",
    "exp_fig12_obs.png": "max |ΔY| and RMS ΔY in C, G, H, SRPT modes against the look-ahead "
                         "driver, with the paper's Obs II and Obs III boxes (paper Fig. 12)",
}
"""The figures of this module and what each shows (joined to the experiment's list)."""

MODES7 = (("lad", None), ("srpt-actual", None)) + tuple(("srpt-ekf", n) for n in range(1, 6))
"""The paper's seven modes: the look-ahead driver, SRPT on actual states, noise sets 1–5."""


def _key(run):
    return case_key(run.summary)


def _colour(mode, ns):
    return CASE_COLOURS.get((mode, ns), "tab:gray")


def _name(mode, ns):
    return mode if ns is None else f"{mode} n{ns}"


# --- Fig. 8 ----------------------------------------------------------------------------------
def plot_noise_sets(run, path: Path, region: str = "B", sets=(1, 2, 4), seed: int = 1) -> None:
    """Fig. 8: measurements of noise sets ``sets`` against the truth of ``run`` in ``region``."""
    import matplotlib.pyplot as plt

    from vehicle_side.sensors import measure, noise_set

    tr, track = run.traj, run.track
    names = [r.name for r in track.regions]
    m = track.region_index(tr["s_m"]) == names.index(region)
    truth = np.column_stack([tr["ay_mps2"][m], tr["yaw_rate_radps"][m], tr["speed_mps"][m],
                             tr["steer_rad"][m]])
    t = tr["t_s"][m]
    labels = ("a_y [m/s²]", "ψ̇ [deg/s]", "V_x [m/s]", "δ [deg]")
    scale = (1.0, math.degrees(1.0), 1.0, math.degrees(1.0))
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True, layout="constrained")
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
    for k, n in enumerate(sets):
        z = measure(truth, noise_set(n), np.random.default_rng(seed))
        for i, ax in enumerate(axes):
            ax.plot(t, z[:, i] * scale[i], lw=0.7, alpha=0.8, color=colours[k % 5],
                    label=f"noise set {n} (paper {('i', 'ii', 'iii', 'iv', 'v', 'vi')[n]})")
    for i, ax in enumerate(axes):
        ax.plot(t, truth[:, i] * scale[i], color="k", lw=1.6, label="actual")
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"measurements fed to the EKF vs actual, region {region} "
                 f"({_name(*_key(run)[:2])}, {_key(run)[2]} delay) (paper Fig. 8)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- Fig. 10b --------------------------------------------------------------------------------
def k1_table(sweep_dir: str | Path) -> tuple[list[dict], dict]:
    """(rows of the k1 sweep sorted by k₁, selection) from a ``k1-tuning`` sweep folder."""
    from tools.reports.sweep import read_results, select_best

    rows, _ = read_results(sweep_dir)
    rows = sorted((r for r in rows if r.get("operator.k1_radpm") is not None),
                  key=lambda r: r["operator.k1_radpm"])
    return rows, select_best(rows, "operator.k1_radpm", ["dy_rms_m", "dy_max_m"])


def plot_k1(sweep_dir: str | Path, path: Path) -> float | None:
    """Fig. 10b; returns the selected k₁."""
    import matplotlib.pyplot as plt

    rows, sel = k1_table(sweep_dir)
    k1 = np.array([r["operator.k1_radpm"] for r in rows])
    ok = np.array([r.get("status") == "ok" and bool(r.get("completed", True)) for r in rows])
    best = sel.get("best") if isinstance(sel, dict) else None
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, layout="constrained")
    for ax, key, lab in zip(axes, ("dy_rms_m", "dy_max_m"), ("RMS ΔY [m]", "max |ΔY| [m]"),
                            strict=True):
        v = np.array([math.nan if r.get(key) is None else float(r[key]) for r in rows])
        ax.plot(k1[ok], v[ok], ".-", color="tab:red", label="look-ahead driver, A–C, no delay")
        if (~ok).any():
            ax.plot(k1[~ok], v[~ok], "x", color="k", label="left the road")
        if best is not None:
            ax.axvline(best, color="tab:green", label=f"selected k₁ = {best:.3f}")
        ax.axvline(0.213, color="k", ls=":", label="paper k₁ = 0.213")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("k₁ [rad/m]")
    fig.suptitle("tuning of k₁ (k₂ = 0.9 s) over regions A–C (paper Fig. 10b)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return best


# --- Fig. 11 ---------------------------------------------------------------------------------
def plot_modes(runs: list, path: Path, zoom=("C", "H")) -> None:
    """Fig. 11, all seven modes: one row per mode, the whole course (to scale) and the
    regions ``zoom`` stretched across the track (the oscillations are tenths of a metre)."""
    import matplotlib.pyplot as plt

    by = {}
    for r in runs:
        mode, ns, delay, _ = _key(r)
        by.setdefault((mode, ns), {}).setdefault(delay, r)
    modes = [m for m in MODES7 if m in by]
    if not modes:
        return
    track = runs[0].track
    names = [g.name for g in track.regions]
    zoom = [g for g in zoom if g in names]
    fig, axes = plt.subplots(len(modes), 1 + len(zoom), figsize=(5 + 5 * len(zoom),
                             2.6 * len(modes)), squeeze=False, layout="constrained",
                             gridspec_kw={"width_ratios": [1] + [1.4] * len(zoom)})
    cones = getattr(track, "cones_xy_m", None)
    idx = track.region_index(track.s_m)
    for i, (row, (mode, ns)) in enumerate(zip(axes, modes, strict=True)):
        for j, ax in enumerate(row):
            ax.plot(track.x_m, track.y_m, color="0.6", lw=2, alpha=0.6,
                    label="centre line" if j == 0 else None)
            if cones is not None and len(cones):
                ax.plot(cones[:, 0], cones[:, 1], "^", color="orange", ms=4,
                        label="cones" if j == 0 else None)
            for delay, ls in (("none", "--"), ("paper", "-")):
                r = by[(mode, ns)].get(delay)
                if r is None:
                    continue
                done = r.summary.get("completed")
                ax.plot(r.traj["x_m"], r.traj["y_m"], ls, lw=1.0, color=_colour(mode, ns),
                        label=None if j else f"delay {delay}" + (
                            "" if done or done is None else " (left the road)"))
            if j == 0:
                ax.set_aspect("equal")
                ax.set_ylabel(_name(mode, ns))
                ax.legend(fontsize=6, loc="lower right")
            else:
                m = idx == names.index(zoom[j - 1])
                xs, ys = track.x_m[m], track.y_m[m]
                pad = 2.0
                ax.set_xlim(xs.min() - pad, xs.max() + pad)
                ax.set_ylim(ys.min() - pad, ys.max() + pad)
                if i == 0:
                    ax.set_title(f"region {zoom[j - 1]} (stretched across)")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
    axes[0, 0].set_title("the course (to scale)")
    fig.suptitle("trajectories of the seven modes, paper delay solid, none dashed "
                 "(paper Fig. 11)")
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --- Fig. 12 with the observation boxes ------------------------------------------------------
def _region_value(run, region: str, key: str) -> float:
    v = run.summary.get("regions", {}).get(region, {}).get(key)
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan


def plot_observations(runs: list, path: Path, regions=("C", "G", "H")) -> None:
    """Max |ΔY| (wide, light) and RMS ΔY (narrow, dark) in C, G, H for every mode, no delay
    and delay side by side; boxes: Obs II (C and H under delay: SRPT ≪ the look-ahead
    driver) and Obs III (G: SRPT delay ≈ no delay)."""
    import matplotlib.patches as mpatches
    import matplotlib.pyplot as plt

    sel = {(*_key(r)[:3],): r for r in runs}
    modes = [m for m in MODES7 if any((*m, d) in sel for d in ("none", "paper"))]
    if not modes:
        return
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.8), sharey=True, layout="constrained")
    width = 0.8 / len(modes)
    top = 0.0
    for ax, delay in zip(axes, ("none", "paper"), strict=True):
        for k, m in enumerate(modes):
            r = sel.get((*m, delay))
            if r is None:
                continue
            xs = np.arange(len(regions)) + (k - (len(modes) - 1) / 2) * width
            vmax = np.array([_region_value(r, g, "dy_max_m") for g in regions])
            vrms = np.array([_region_value(r, g, "dy_rms_m") for g in regions])
            top = max(top, np.nanmax(vmax) if np.isfinite(vmax).any() else 0.0)
            ax.bar(xs, np.nan_to_num(vmax), width * 0.92, color=_colour(*m), alpha=0.35,
                   label=_name(*m))
            ax.bar(xs, np.nan_to_num(vrms), width * 0.45, color=_colour(*m))
        ax.set_xticks(np.arange(len(regions)), regions)
        ax.set_title(f"delay: {delay}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("ΔY [m]")
    srpt = [k for k, m in enumerate(modes) if m[0] != "lad"]
    if srpt:
        lo = min(srpt) - (len(modes) - 1) / 2
        hi = max(srpt) - (len(modes) - 1) / 2
        for ax in axes:  # Obs III: SRPT in G, the same with and without delay
            g = regions.index("G") if "G" in regions else None
            if g is not None:
                ys = [_region_value(sel[(*m, d)], "G", "dy_max_m") for m in modes[1:]
                      for d in ("none", "paper") if (*m, d) in sel]
                h = 1.15 * max((y for y in ys if math.isfinite(y)), default=0.3)
                ax.add_patch(mpatches.Rectangle((g + (lo - 0.6) * width, 0),
                                                (hi - lo + 1.2) * width, h, fill=False,
                                                ec="k", lw=1.5, ls="--"))
                ax.text(g + lo * width, h, "Obs III", va="bottom", fontsize=9)
        for g_name in ("C", "H"):  # Obs II: under delay, SRPT much lower than the driver
            if g_name in regions:
                g = regions.index(g_name)
                ax = axes[1]
                h = 1.05 * max((_region_value(sel[(*m, "paper")], g_name, "dy_max_m")
                                for m in modes if (*m, "paper") in sel), default=0.3)
                ax.add_patch(mpatches.Rectangle((g - 0.45, 0), 0.9, h, fill=False, ec="tab:red",
                                                lw=1.5))
                ax.text(g - 0.43, h, "Obs II", va="bottom", fontsize=9, color="tab:red")
    axes[1].set_ylim(0, 1.2 * top if top > 0 else 1.0)
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8)
    fig.suptitle("regions of the observations: max |ΔY| (wide, light), RMS ΔY (narrow, dark) "
                 "(paper Fig. 12, Obs II and III)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- entry -----------------------------------------------------------------------------------
def write_paper_figures(runs: list, out: Path, k1_sweep: str | Path | None = None
                        ) -> dict[str, Path]:
    """The figures of :data:`PAPER_FIGURES` that the runs (and the k1 sweep) allow."""
    out = Path(out)
    paths: dict[str, Path] = {}
    ekf = sorted((r for r in runs if _key(r)[0] == "srpt-ekf"), key=lambda r: (
        _key(r)[2] != "paper", -(_key(r)[1] or 0)))
    base = ekf[0] if ekf else next((r for r in runs if _key(r)[0] == "srpt-actual"), None)
    if base is not None and "B" in [g.name for g in base.track.regions]:
        paths["exp_fig08_noise.png"] = out / "exp_fig08_noise.png"
        plot_noise_sets(base, paths["exp_fig08_noise.png"])
    if k1_sweep is not None and Path(k1_sweep).exists():
        paths["exp_fig10b_k1.png"] = out / "exp_fig10b_k1.png"
        plot_k1(k1_sweep, paths["exp_fig10b_k1.png"])
    if any(_key(r)[0] in ("lad", "srpt-actual", "srpt-ekf") for r in runs):
        paths["exp_fig11_modes.png"] = out / "exp_fig11_modes.png"
        plot_modes(runs, paths["exp_fig11_modes.png"])
        paths["exp_fig12_obs.png"] = out / "exp_fig12_obs.png"
        plot_observations(runs, paths["exp_fig12_obs.png"])
    return paths


# --- the claims table ------------------------------------------------------------------------
def _rows(rows, mode=None, delay=None):
    return [r for r in rows if (mode is None or r["mode"] == mode)
            and (delay is None or r["delay"] == delay)]


def _vals(rows, key):
    v = [r.get(key) for r in rows]
    return [float(x) for x in v if isinstance(x, int | float) and math.isfinite(x)]


SAME_TOL_M = 0.05
"""Tolerance of the paper's "hardly changes" claims (Obs I: noise sets; Obs III: delay) on a
region's max |ΔY|, m: the issue-14 bound. One criterion for every claim of that kind: the
change must be ≤ max(SAME_TOL_M, 2 × the seed-to-seed range of one configuration): two
configurations each varying over that range by seed alone can differ by twice it, so a
change the seeds alone produce never fails it (the range is known only when the rows hold
two or more seeds of a configuration; with one seed the tolerance is SAME_TOL_M)."""


def _case(r) -> tuple:
    return (r["mode"], r.get("noise_set"), r["delay"])


def seed_floor(rows: list[dict], regions: list[str]) -> float:
    """The largest range over seeds of one configuration's (mode, noise set, delay) max |ΔY|
    in one region, m; NaN when no configuration has two seeds in ``rows``."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(_case(r), []).append(r)
    ranges = [max(v) - min(v) for g in groups.values() if len(g) > 1 for k in regions
              if len(v := _vals(g, f"{k}_dy_max_m")) > 1]
    return max(ranges) if ranges else math.nan


def _spread_of(rows: list[dict], region: str) -> float:
    """Range over the configurations of their seed-mean max |ΔY| in ``region``, m."""
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        v = _vals([r], f"{region}_dy_max_m")
        if v:
            groups.setdefault(_case(r), []).append(v[0])
    means = [sum(v) / len(v) for v in groups.values()]
    return max(means) - min(means) if means else math.nan


def _largest_delay_change(rows: list[dict], regions: list[str]) -> tuple | None:
    """(change, region, mode name) of the largest |max |ΔY| with the paper's delay − without|
    over the runs of ``rows`` that have a twin (same mode, noise set, seed) with no delay."""
    sn, sp = _rows(rows, delay="none"), _rows(rows, delay="paper")
    diffs = []
    for r in sp:
        twin = [q for q in sn if (q["mode"], q["noise_set"], q.get("seed")) ==
                (r["mode"], r["noise_set"], r.get("seed"))]
        if twin:
            diffs += [(abs(r[f"{g}_dy_max_m"] - twin[0][f"{g}_dy_max_m"]), g, _name(
                r["mode"], r["noise_set"])) for g in regions
                if isinstance(r.get(f"{g}_dy_max_m"), float)
                and isinstance(twin[0].get(f"{g}_dy_max_m"), float)]
    return max(diffs, default=None)


def claims_markdown(rows: list[dict], k1_sweep: str | Path | None = None) -> str:
    """``## Paper claims against ours``: each claim, our number, a verdict (from the rows of
    :func:`tools.experiment.result_row`, seed by seed as given).

    The "hardly changes" claims (Obs I across the SRPT modes, per delay, on the seed means
    of each mode; Obs III delay against none, seed by seed) share one criterion, stated in
    the row: the largest change of a region's max |ΔY| ≤ max(:data:`SAME_TOL_M`, 2 × the
    seed-to-seed range, :func:`seed_floor`)."""
    def rng(v, d=3):
        return "–" if not v else (f"{v[0]:.{d}f}" if len(v) == 1 else
                                  f"{min(v):.{d}f}–{max(v):.{d}f}")

    out = ["## Paper claims against ours", "",
           "| claim (paper) | ours | verdict |", "|---|---|---|"]

    def add(claim, ours, ok):
        verdict = "holds" if ok else "no data" if ok is None else "does not hold"
        out.append(f"| {claim} | {ours} | {verdict} |")

    srpt = [r for r in rows if r["mode"] in ("srpt-actual", "srpt-ekf")]
    regions = [k[:-len("_v_mean_mps")] for k in rows[0] if k.endswith("_v_mean_mps")] \
        if rows else []
    floor = seed_floor(srpt, regions)
    tol = max(SAME_TOL_M, 2.0 * floor) if math.isfinite(floor) else SAME_TOL_M
    crit = (f"holds if ≤ {tol:.3f} m = max({SAME_TOL_M} m, 2 × seed-to-seed range "
            + (f"{floor:.3f} m)" if math.isfinite(floor) else "– one seed in these rows)"))
    for d in ("none", "paper"):
        sel = _rows(srpt, delay=d)
        if sel:
            worst = max(((_spread_of(sel, g), g) for g in regions), default=(math.nan, "–"))
            add(f"Obs I: noise sets hardly change SRPT's ΔY (delay {d})",
                f"largest spread of max abs(ΔY) over the SRPT modes in a region: {worst[0]:.3f} m "
                f"({worst[1]}); {crit}", worst[0] <= tol)
    lad_d, act_d = _rows(rows, "lad", "paper"), _rows(rows, "srpt-actual", "paper")
    def lap(r) -> str:  # a run that ended early (vehicle.s_end_m) has regions without bars
        if not r["completed"]:
            return "left the road"
        missing = [g for g in regions if not isinstance(r.get(f"{g}_dy_max_m"), float)]
        return f"ended before {missing[0]}" if missing else "completed"

    add("the look-ahead driver completes the delayed lap (Fig. 11, bars in every region)",
        ", ".join(f"seed {r.get('seed', '?')}: {lap(r)}" for r in lad_d) or "–",
        all(lap(r) == "completed" for r in lad_d) if lad_d else None)
    for g in ("C", "H"):
        if lad_d and act_d:
            lv, av = _vals(lad_d, f"{g}_dy_max_m"), _vals(act_d, f"{g}_dy_max_m")
            ratio = min(lv) / max(av) if lv and av else math.nan
            add(f"Obs II: with delay, SRPT much better than the driver in {g}",
                f"max abs(ΔY) driver {rng(lv)} m, srpt-actual {rng(av)} m"
                + (f" (ratio ≥ {ratio:.1f})" if math.isfinite(ratio) else ""),
                ratio >= 2.0 if math.isfinite(ratio) else None)
    lad_n = _rows(rows, "lad", "none")
    for d, sel_lad in (("none", lad_n), ("paper", lad_d)):
        sa = _rows(srpt, delay=d)
        if sel_lad and sa:
            lv, sv = _vals(sel_lad, "G_dy_max_m"), _vals(sa, "G_dy_max_m")
            add(f"Obs III: SRPT slightly worse than the driver in G (delay {d})",
                f"max abs(ΔY) in G: driver {rng(lv)} m, SRPT {rng(sv)} m",
                (min(sv) > max(lv)) if lv and sv else None)
    for claim, modes in (("Obs III: SRPT with delay ≈ SRPT without", None),
                         ("Obs III: SRPT with delay ≈ SRPT without, on actual states "
                          "(srpt-actual; the EKF modes add their window error, README)",
                          "srpt-actual")):
        sub = _rows(srpt, modes)
        if _rows(sub, delay="none") and _rows(sub, delay="paper"):
            worst = _largest_delay_change(sub, regions)
            add(claim, f"largest change of a region's max abs(ΔY): {worst[0]:.3f} m "
                f"({worst[2]}, {worst[1]}); {crit}" if worst else "–",
                worst[0] <= tol if worst else None)
    hv = _vals(_rows(rows, "srpt-actual"), "H_v_mean_mps")
    if hv:
        add("speed modulation, especially in H (Fig. 13)",
            f"srpt-actual mean speed in H {rng(hv, 2)} m/s (V_Ref 6.11 m/s; the minimum is "
            "asserted in tests/test_srpt.py)", max(hv) < 0.97 * 22 / 3.6)
    ekf = _rows(rows, "srpt-ekf")
    b = _vals(ekf, "ekf_F_beta_err_max_deg")
    if b:
        add("β error in F ≲ 1.5°", f"{rng(b, 2)}°", max(b) <= 1.6)
    y = _vals(ekf, "ekf_F_win_dy_max_m")
    if y:
        add("0.3 s window error y ≈ 8 cm in F", f"{rng(y)} m (body frame; see the issue-14 "
            "note: with global-frame windows the 5 % speed gain alone gives 9 cm on a straight "
            "along y)", max(y) >= 0.04)
    x = _vals(ekf, "ekf_H_win_dx_max_m")
    if x:
        add("0.3 s window error x ≈ 0.2 m in H", f"{rng(x)} m", max(x) >= 0.1)
    if k1_sweep is not None and Path(k1_sweep).exists():
        _, sel = k1_table(k1_sweep)
        best = sel.get("best") if isinstance(sel, dict) else None
        add("k₁ = 0.213 is the optimum of [0.17 : 0.002 : 0.30] on A–C",
            f"selected k₁ = {best:.3f}" if best is not None else "–",
            best is not None and 0.19 <= best <= 0.24)
    return "\n".join(out) + "\n"
