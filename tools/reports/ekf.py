"""EKF figures from run folders (paper Figs. 14–16), for ``srpt report`` and the experiment.

From a run's ``vehicle_traj.csv`` alone (columns of :data:`vehicle_side.node.TRAJ_COLUMNS`):
the actual β, ψ̇, F_yF, F_yR against the EKF's ``est_*`` (Fig. 14), and the 0.3 s window
errors of the relative pose (:func:`common.metrics.window_errors`, Figs. 15–16), each over
the whole lap and zoomed into the regions the paper discusses (:data:`HIGHLIGHT`: F, strong
cross-wind, where it quotes the β error and the y and ψ window errors; H, slalom, where it
quotes the x window error).

Kept apart from :mod:`tools.reports.run` to keep one kind of figure per module (STYLE 1);
:func:`tools.reports.run.write_report` calls it for EKF runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.metrics import window_errors
from common.track import Track
from tools.reports.figures import region_spans, run_colours

WINDOW_S = 0.3
"""Window of the relative-pose errors, s: the paper's maximum round trip (Figs. 15–16)."""
HIGHLIGHT = ("F", "H")
"""Regions zoomed in the EKF figures (paper §5: β error and y, ψ window errors in F; x window
error in H)."""
EKF_FIGURES = ("ekf_states.png", "ekf_window.png")

STATES = (("beta_rad", "est_beta_rad", "β [deg]", math.degrees(1.0)),
          ("yaw_rate_radps", "est_yaw_rate_radps", "ψ̇ [rad/s]", 1.0),
          ("fy_front_n", "est_fy_front_n", "F_yF [kN]", 1e-3),
          ("fy_rear_n", "est_fy_rear_n", "F_yR [kN]", 1e-3))
"""(actual column, estimate column, axis label, display scale) of Fig. 14's states."""


def has_estimate(run) -> bool:
    """True for an EKF run whose trajectory has the estimate columns."""
    return run.summary.get("mode") == "srpt-ekf" and "est_beta_rad" in run.traj


def window_lag(traj: dict[str, np.ndarray]) -> int:
    """Samples in :data:`WINDOW_S` at the trajectory's rate (30 at 100 Hz)."""
    t = traj["t_s"]
    if t.size < 2:
        return 1
    return max(1, int(round(WINDOW_S / float(np.median(np.diff(t))))))


def relative_pose(x_m, y_m, yaw_rad, lag: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose at k relative to the pose at k − lag (paper Fig. 15's Δx, Δy, Δψ): position
    in the frame of the earlier pose, m, and heading change, rad; for k ≥ lag."""
    x, y, yaw = (np.asarray(v, dtype=float) for v in (x_m, y_m, yaw_rad))
    if lag < 1 or x.size <= lag:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    dx, dy = x[lag:] - x[:-lag], y[lag:] - y[:-lag]
    c, s = np.cos(yaw[:-lag]), np.sin(yaw[:-lag])
    return c * dx + s * dy, -s * dx + c * dy, np.angle(np.exp(1j * (yaw[lag:] - yaw[:-lag])))


def window_series(traj: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Arc length at the window's end and the actual relative pose and its estimate error
    (estimate − actual) over :data:`WINDOW_S`: keys s_m, dx_m, dy_m, dpsi_rad, err_dx_m,
    err_dy_m, err_dpsi_rad."""
    lag = window_lag(traj)
    ex, ey, epsi = window_errors(traj["x_m"], traj["y_m"], traj["yaw_rad"], traj["est_x_m"],
                                 traj["est_y_m"], traj["est_yaw_rad"], lag)
    ax, ay, apsi = relative_pose(traj["x_m"], traj["y_m"], traj["yaw_rad"], lag)
    return {"s_m": traj["s_m"][lag:] if ex.size else np.zeros(0), "dx_m": ax, "dy_m": ay,
            "dpsi_rad": apsi, "err_dx_m": ex, "err_dy_m": ey, "err_dpsi_rad": epsi}


def ekf_stats(track: Track, traj: dict[str, np.ndarray]) -> dict:
    """The summary's ``ekf`` figures computed from a trajectory (for a run killed before its
    summary; resets are not in the trajectory: None). Same definitions as the vehicle node's:
    max |β̂ − β| in deg, max |ψ̂̇ − ψ̇|, max |window error| of Δx, Δy (m) and Δψ (deg), for the
    lap and per region (a window belongs to the region of its end)."""
    w = window_series(traj)
    beta_err = np.abs(traj["est_beta_rad"] - traj["beta_rad"])
    r_err = np.abs(traj["est_yaw_rate_radps"] - traj["yaw_rate_radps"])
    reg, win_reg = track.region_index(traj["s_m"]), track.region_index(w["s_m"])

    def mx(a, m):
        return float(np.max(a[m])) if np.any(m) else math.nan

    def stats(sel, wsel):
        return {"beta_err_max_deg": math.degrees(mx(beta_err, sel)),
                "yawrate_err_max_radps": mx(r_err, sel),
                "window_0p3s": {"dx_max_m": mx(np.abs(w["err_dx_m"]), wsel),
                                "dy_max_m": mx(np.abs(w["err_dy_m"]), wsel),
                                "dpsi_max_deg": math.degrees(mx(np.abs(w["err_dpsi_rad"]),
                                                                wsel))}}

    out = stats(np.ones(reg.shape, bool), np.ones(win_reg.shape, bool))
    out["resets"] = None
    out["regions"] = {r.name: stats(reg == k, win_reg == k)
                      for k, r in enumerate(track.regions)}
    return out


# --- figures --------------------------------------------------------------------------
def _columns(track: Track) -> list[tuple[str, tuple[float, float] | None]]:
    """(title, s range or None for the whole lap) of the figure columns."""
    cols: list[tuple[str, tuple[float, float] | None]] = [("whole lap", None)]
    for r in track.regions:
        if r.name in HIGHLIGHT:
            cols.append((f"region {r.name}, μ={r.mu:g}\n{r.manoeuvre}", (r.s_start_m, r.s_end_m)))
    return cols


def _draw(ax, s, v, span, **kw) -> bool:
    """Plot v(s), only the part within span (so that the y axis fits it); True if any."""
    if span is not None:
        sel = (s >= span[0]) & (s <= span[1])
        s, v = s[sel], v[sel]
    if s.size:
        ax.plot(s, v, **kw)
    return bool(s.size)


def _finish_columns(axes, track: Track, cols, ylabels: list[str], drawn) -> None:
    for j, (title, span) in enumerate(cols):
        for i, ylabel in enumerate(ylabels):
            ax = axes[i, j]
            ax.grid(alpha=0.3)
            if span is None:
                region_spans(ax, track)
                ax.set_xlim(0, track.length_m)
            else:
                ax.set_xlim(*span)
                if not drawn[j]:
                    ax.text(0.5, 0.5, "not reached", transform=ax.transAxes, ha="center",
                            va="center", color="0.4")
            if j == 0:
                ax.set_ylabel(ylabel)
        axes[0, j].set_title(title, pad=16 if span is None else 6)
        axes[-1, j].set_xlabel("s [m]")


ACTUAL = {"lw": 3.0, "alpha": 0.45, "zorder": 5}
"""Line style of an actual state: wide and light, in the run's colour (the actual states
differ between runs: the car drives on its own estimate); drawn over the estimates, which
are noisier."""
ESTIMATE = {"lw": 0.9, "zorder": 4}
"""Line style of an estimate (and of an error): thin, in the run's colour."""


def _legend(fig, ax, actual: bool = True) -> None:
    """One legend for the figure, below the panels: a colour per run, and the two styles."""
    from matplotlib.lines import Line2D

    handles, labels = ax.get_legend_handles_labels()
    if actual:
        handles += [Line2D([], [], color="0.3", **ACTUAL), Line2D([], [], color="0.3",
                                                                  **ESTIMATE)]
        labels += ["actual (wide, light)", "estimate (thin)"]
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 7),
               fontsize=9)


def plot_ekf_states(runs, labels: list[str], path: Path, colours=None) -> None:
    """Paper Fig. 14: actual (black) and estimated (a colour per run) β, ψ̇, F_yF, F_yR along
    the track; the whole lap and zooms into :data:`HIGHLIGHT`."""
    import matplotlib.pyplot as plt

    colours = colours or run_colours(len(runs))
    track = runs[0].track
    cols = _columns(track)
    fig, axes = plt.subplots(len(STATES), len(cols), figsize=(18, 11), squeeze=False,
                             width_ratios=[2.2] + [1] * (len(cols) - 1), layout="constrained")
    drawn = [False] * len(cols)
    for colour, label, run in zip(colours, labels, runs, strict=True):
        t = run.traj
        for i, (act, est, _, scale) in enumerate(STATES):
            for j, (_, span) in enumerate(cols):
                ax = axes[i, j]
                drawn[j] |= _draw(ax, t["s_m"], scale * t[act], span, **ACTUAL, color=colour)
                _draw(ax, t["s_m"], scale * t[est], span, **ESTIMATE, color=colour,
                      label=label)
    _finish_columns(axes, track, cols, [s[2] for s in STATES], drawn)
    _legend(fig, axes[0, 0])
    fig.suptitle("EKF estimate against the actual state (paper Fig. 14)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_ekf_window(runs, labels: list[str], path: Path, colours=None) -> None:
    """Paper Figs. 15–16: the relative pose over the 0.3 s window, actual (black) and
    estimated (a colour per run) over the lap (Fig. 15), and the estimate's error over the
    lap and in :data:`HIGHLIGHT` (Fig. 16)."""
    import matplotlib.pyplot as plt

    colours = colours or run_colours(len(runs))
    track = runs[0].track
    cols = [("0.3 s relative pose, whole lap (Fig. 15)", None)] + [
        (f"error (estimate − actual): {t}" if span is None else f"error in {t}", span)
        for t, span in
        _columns(track)]
    rows = (("dx_m", "err_dx_m", "Δx [m]", 1.0), ("dy_m", "err_dy_m", "Δy [m]", 1.0),
            ("dpsi_rad", "err_dpsi_rad", "Δψ [deg]", math.degrees(1.0)))
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(20, 9.5), squeeze=False,
                             width_ratios=[1.6, 1.6] + [1] * (len(cols) - 2),
                             layout="constrained")
    drawn = [False] * len(cols)
    for colour, label, run in zip(colours, labels, runs, strict=True):
        w = window_series(run.traj)
        for i, (act, err, _, scale) in enumerate(rows):
            drawn[0] |= _draw(axes[i, 0], w["s_m"], scale * w[act], None, **ACTUAL,
                              color=colour)
            _draw(axes[i, 0], w["s_m"], scale * (w[act] + w[err]), None, **ESTIMATE,
                  color=colour, label=label)
            for j, (_, span) in enumerate(cols[1:], start=1):
                drawn[j] |= _draw(axes[i, j], w["s_m"], scale * w[err], span, **ESTIMATE,
                                  color=colour)
    for i in range(len(rows)):
        for j in range(1, len(cols)):
            axes[i, j].axhline(0.0, color="k", lw=0.6)
    _finish_columns(axes, track, cols, [r[2] for r in rows], drawn)
    _legend(fig, axes[0, 0])
    fig.suptitle(f"EKF: pose change over a {WINDOW_S:g} s window (the round trip) and its "
                 "error, estimate − actual (paper Figs. 15–16)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
