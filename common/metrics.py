"""Region-wise evaluation of a run: cross-track error and speed (paper Fig. 12_DeltaY).

ΔY is the signed lateral distance of the CG from the centre line (SPEC §3). Samples are
assigned to regions by their projected arc length; statistics use equally spaced time
samples, so RMS is a time RMS as in the paper.
"""

from __future__ import annotations

import math

import numpy as np

from common.track import Track


def region_table(track: Track, s_m: np.ndarray, dy_m: np.ndarray,
                 speed_mps: np.ndarray) -> dict[str, dict[str, float]]:
    """``{region: {"dy_max_m", "dy_rms_m", "v_mean_mps", "samples"}}`` for every region.

    Regions without samples (the run stopped early) report NaN statistics and 0 samples.
    """
    s_m, dy_m, speed_mps = (np.asarray(a, dtype=float) for a in (s_m, dy_m, speed_mps))
    idx = track.region_index(s_m)
    table = {}
    for k, region in enumerate(track.regions):
        sel = idx == k
        n = int(sel.sum())
        if n:
            d = dy_m[sel]
            table[region.name] = {
                "dy_max_m": float(np.max(np.abs(d))),
                "dy_rms_m": float(np.sqrt(np.mean(d * d))),
                "v_mean_mps": float(np.mean(speed_mps[sel])),
                "samples": n,
            }
        else:
            table[region.name] = {"dy_max_m": math.nan, "dy_rms_m": math.nan,
                                  "v_mean_mps": math.nan, "samples": 0}
    return table


def format_region_table(table: dict[str, dict[str, float]]) -> str:
    """The region table as aligned text, one row per region."""
    lines = [f"{'region':<7}{'max|dY| m':>11}{'RMS dY m':>10}{'v mean m/s':>12}"]
    for name, row in table.items():
        lines.append(f"{name:<7}{_num(row['dy_max_m'], 11, 3)}{_num(row['dy_rms_m'], 10, 3)}"
                     f"{_num(row['v_mean_mps'], 12, 2)}")
    return "\n".join(lines)


def _num(v: float | None, width: int, digits: int) -> str:
    """``v`` right-aligned, or "-" for a region not reached (NaN, or null in JSON)."""
    ok = v is not None and math.isfinite(v)
    return f"{v:>{width}.{digits}f}" if ok else f"{'-':>{width}}"


def window_errors(x_m, y_m, yaw_rad, est_x_m, est_y_m, est_yaw_rad, lag: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative-pose errors of an estimate over a sliding window (paper §2 "Prediction noise").

    For each sample k ≥ lag, the pose at k relative to the pose at k − lag is formed for the
    actual and for the estimated trajectory (position in the frame of the earlier pose, and
    heading change); the errors are estimated − actual: (Δx, Δy) in m, Δψ in rad (wrapped).
    With 100 Hz samples, ``lag = 30`` is the paper's 0.3 s round-trip window (Figs. 15-16);
    the unobservable absolute drift of x, y, ψ cancels.
    """
    a = [np.asarray(v, dtype=float) for v in (x_m, y_m, yaw_rad)]
    e = [np.asarray(v, dtype=float) for v in (est_x_m, est_y_m, est_yaw_rad)]
    if lag < 1 or len(a[0]) <= lag:
        empty = np.zeros(0)
        return empty, empty, empty

    def relative(x, y, yaw):
        dx, dy = x[lag:] - x[:-lag], y[lag:] - y[:-lag]
        c, s = np.cos(yaw[:-lag]), np.sin(yaw[:-lag])
        return c * dx + s * dy, -s * dx + c * dy, yaw[lag:] - yaw[:-lag]

    ax, ay, apsi = relative(*a)
    ex, ey, epsi = relative(*e)
    dpsi = np.angle(np.exp(1j * (epsi - apsi)))
    return ex - ax, ey - ay, dpsi


def lap_summary(track: Track, tr: dict[str, np.ndarray]) -> dict:
    """Scores of a recorded lap (``vehicle_side.recorder.TRAJ_COLUMNS``): the region table
    (paper Fig. 12_DeltaY), max and RMS ΔY, the extremes of speed, steer rate and the
    acceleration command; NaN for an empty trajectory."""
    n = len(tr["t_s"])
    dy = tr["dy_m"]

    def stat(f, a):
        return float(f(a)) if n else math.nan

    return {
        "regions": {k: {m: v[m] for m in ("dy_max_m", "dy_rms_m", "v_mean_mps")}
                    for k, v in region_table(track, tr["s_m"], dy, tr["speed_mps"]).items()},
        "dy_max_m": stat(np.max, np.abs(dy)),
        "dy_rms_m": float(np.sqrt(np.mean(dy * dy))) if n else math.nan,
        "speed_max_mps": stat(np.max, tr["speed_mps"]),
        "steer_rate_max_radps": stat(np.max, np.abs(tr["steer_rate_radps"])),
        "accel_min_mps2": stat(np.min, tr["accel_cmd_mps2"]),
        "accel_max_mps2": stat(np.max, tr["accel_cmd_mps2"]),
    }


def ekf_summary(track: Track, tr: dict[str, np.ndarray], lag: int) -> dict | None:
    """Estimation errors of a recorded lap (paper Figs. 14-16): β and ψ̇ errors and the
    ``lag``-sample window errors of the relative pose (:func:`window_errors`), for the lap
    and per region. None for an empty trajectory."""
    if not len(tr["t_s"]):
        return None
    dx, dy, dpsi = window_errors(tr["x_m"], tr["y_m"], tr["yaw_rad"], tr["est_x_m"],
                                 tr["est_y_m"], tr["est_yaw_rad"], lag)
    beta_err = np.abs(tr["est_beta_rad"] - tr["beta_rad"])
    r_err = np.abs(tr["est_yaw_rate_radps"] - tr["yaw_rate_radps"])
    win_region = track.region_index(tr["s_m"][lag:])
    reg = track.region_index(tr["s_m"])

    def mx(a, m, scale=1.0):  # math.nan itself when empty: summaries compare equal
        return scale * float(np.max(a[m])) if np.any(m) else math.nan

    deg = 180.0 / math.pi

    def stats(sel, wsel):
        return {"beta_err_max_deg": mx(beta_err, sel, deg),
                "yawrate_err_max_radps": mx(r_err, sel),
                "window_0p3s": {"dx_max_m": mx(np.abs(dx), wsel),
                                "dy_max_m": mx(np.abs(dy), wsel),
                                "dpsi_max_deg": mx(np.abs(dpsi), wsel, deg)}}

    out = stats(np.ones_like(reg, bool), np.ones_like(win_region, bool))
    out["regions"] = {r.name: stats(reg == k, win_region == k)
                      for k, r in enumerate(track.regions)}
    return out


def nmpc_summary(solve_times_s, period_ms: float, failures: int, stops: int,
                 unplaceable: int) -> dict:
    """Solve-time statistics (wall clock, ms) and failure counts of the NMPC."""
    t = np.asarray(solve_times_s, dtype=float) * 1e3
    return {
        "solves": int(t.size),
        "solve_ms_p50": float(np.percentile(t, 50)) if t.size else None,
        "solve_ms_p99": float(np.percentile(t, 99)) if t.size else None,
        "solve_ms_max": float(t.max()) if t.size else None,
        "failures": failures,
        "stops": stops,
        "deadline_misses": int(np.sum(t > period_ms)),
        "unplaceable_references": unplaceable,
    }
