"""The road edge: where a track has a width (``Track.width_m``), leaving the road means the
car's CG crossing an edge, |ΔY| > width / 2 (the road is centred on the centre line).

Without a width there is no edge, and "off the road" is only the run-ending
``vehicle.off_course_m`` bound. Leaving the road does not end a run: it is counted.
"""

from __future__ import annotations

import numpy as np

from common.track import Track


def road_edges_xy(track: Track) -> tuple[np.ndarray, ...] | None:
    """(left x, left y, right x, right y) of the road edges at the samples; None without a
    width."""
    if track.width_m is None:
        return None
    half = 0.5 * track.width_m
    nx, ny = -np.sin(track.heading_rad), np.cos(track.heading_rad)
    return (track.x_m + half * nx, track.y_m + half * ny,
            track.x_m - half * nx, track.y_m - half * ny)


def beyond_edge_m(track: Track, s_m, dy_m) -> np.ndarray | None:
    """How far the CG is beyond the nearer road edge, m (≤ 0 on the road); None without a
    width."""
    half = track.width_at(np.asarray(s_m, dtype=float))
    if half is None:
        return None
    return np.abs(np.asarray(dy_m, dtype=float)) - 0.5 * half


def off_road_summary(track: Track, s_m, dy_m, dt_s: float) -> dict | None:
    """``{"left_road", "time_s", "first_s_m", "max_beyond_edge_m"}`` of equally spaced
    samples ``dt_s`` apart; None when the track has no width."""
    beyond = beyond_edge_m(track, s_m, dy_m)
    if beyond is None:
        return None
    off = beyond > 0
    first = int(np.argmax(off)) if off.any() else None
    return {"left_road": bool(off.any()), "time_s": float(off.sum() * dt_s),
            "first_s_m": None if first is None else float(np.asarray(s_m)[first]),
            "max_beyond_edge_m": float(beyond.max()) if beyond.size else float("nan")}
