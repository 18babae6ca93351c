"""Surveyed centre-line tracks: a CSV of points in, a smooth :class:`~common.track.Track` out.

Proving-ground courses are delivered as surveyed points (GNSS, total station), not as
geometric segments. The format is in ``common/data/TRACK_FORMAT.md`` ("Centre-line CSV"):
a header with ``x_m, y_m`` (local metric) or ``lat_deg, lon_deg`` (WGS84, projected to the
local tangent plane at the first point), and the optional per-point columns ``mu``,
``width_m``, ``crosswind_mps`` and ``region``.

Survey points are noisy, and heading and curvature are first and second derivatives of
them, so the loader fits a cubic smoothing spline x(u), y(u) to the points
(:func:`scipy.interpolate.make_smoothing_spline`, λ by generalised cross-validation, so no
noise level has to be given), with u the chord length of the points. The spline's second
derivative is continuous, so heading and curvature are. The fit is resampled at
≤ ``SAMPLE_STEP_M`` of arc length like a TOML track; the residuals (distance of each
point from the fitted line) are reported.

A course is rejected with an error naming the rows when it has too few points, repeats a
point, turns back on itself (points out of order), turns tighter than a car can
(``MIN_RADIUS_M``) or crosses itself.

:func:`write_track_csv` writes any track (TOML ones too) in the same format, so that a round
trip is testable.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import make_smoothing_spline
from scipy.spatial import cKDTree

from common.track import MU_MAX, SAMPLE_STEP_M, Region, Track

POSITION_COLUMNS = (("x_m", "y_m"), ("lat_deg", "lon_deg"))
OPTIONAL_COLUMNS = ("mu", "width_m", "crosswind_mps", "region")
MIN_POINTS = 5
"""Fewest points: a cubic smoothing spline needs 5 (scipy)."""
MIN_RADIUS_M = 4.5
"""Smallest accepted radius of the fitted centre line, m: a passenger car's CG turns no
tighter than about wheelbase / tan(max steer) = 2.7 m / tan(31°) ≈ 4.5 m (kerb-to-kerb
turning circles of compact cars are ≈ 10-11 m across)."""
MAX_TURN_DEG = 120.0
"""A direction change between consecutive chords larger than this means points out of order
(a real course, sampled at a spacing larger than its noise, turns far less per point)."""
CROSSING_NEAR_M = 0.3
"""Samples this close but more than ``CROSSING_MIN_ARC_M`` apart along s are tested for a
crossing (a crossing of 0.1 m polyline segments brings samples within 0.2 m)."""
CROSSING_MIN_ARC_M = 1.0
FINE_PER_SAMPLE = 10
DEFAULT_MU = 1.0  #: friction where the file has no ``mu`` column (SPEC §3 default)
WGS84_A_M = 6378137.0
WGS84_F = 1 / 298.257223563


@dataclass(frozen=True)
class SurveyFit:
    """How well the smoothed centre line fits the surveyed points."""

    points: int
    residual_rms_m: float
    """RMS distance of the points from the fitted centre line, m."""
    residual_max_m: float
    residual_max_row: int
    """Line number in the file of the point farthest from the fit."""


@dataclass(frozen=True, eq=False)
class SurveyedTrack(Track):
    """A :class:`Track` fitted to surveyed points, with the file's crosswind profile.

    ``crosswind_s_m``, ``crosswind_mps``: arc length of each surveyed point on the fitted line
    and the wind speed across the direction of travel there, + blowing towards the left
    (empty without such a column); :meth:`wind_at` interpolates them linearly (between the
    points, not between the 0.1 m samples, so a peak at a point is kept). ``fit``: the
    residuals of the smoothing fit.
    """

    crosswind_s_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    crosswind_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fit: SurveyFit | None = None

    def __post_init__(self):
        super().__post_init__()
        s, w = (np.array(a, dtype=float) for a in (self.crosswind_s_m, self.crosswind_mps))
        if s.shape != w.shape or s.ndim != 1 or np.any(np.diff(s) <= 0):
            raise ValueError("crosswind_s_m must increase strictly, crosswind_mps match it")
        for name, a in (("crosswind_s_m", s), ("crosswind_mps", w)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        object.__setattr__(self, "_has_wind", bool(np.any(w != 0)))

    def wind_at(self, s_m):
        """Global-frame wind (wx_mps, wy_mps) at s: the crosswind profile along the left
        normal of the centre line, plus any gusts (none from a CSV file)."""
        gx, gy = super().wind_at(s_m)
        if not self._has_wind:
            return gx, gy
        w = np.interp(s_m, self.crosswind_s_m, self.crosswind_mps)
        h = np.interp(s_m, self.s_m, self.heading_rad)
        wx, wy = gx - w * np.sin(h), gy + w * np.cos(h)
        if np.ndim(s_m) == 0:
            return float(wx), float(wy)
        return wx, wy


# --- reading --------------------------------------------------------------------------------


def _read_rows(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header and (line number, cells) rows; ``#`` lines and blank lines are skipped."""
    with open(path, newline="") as f:
        lines = [(i + 1, line) for i, line in enumerate(f)
                 if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ValueError("no header line")
    parsed = list(csv.reader([line for _, line in lines], skipinitialspace=True))
    header = [h.strip() for h in parsed[0]]
    return header, [(n, [c.strip() for c in cells])
                    for (n, _), cells in zip(lines[1:], parsed[1:], strict=True)]


def _columns(header: list[str]) -> tuple[tuple[str, str], dict[str, int]]:
    known = {c for pair in POSITION_COLUMNS for c in pair} | set(OPTIONAL_COLUMNS)
    unknown = [h for h in header if h not in known]
    if unknown:
        raise ValueError(f"unknown column(s) {', '.join(map(repr, unknown))} (expected x_m, y_m "
                         f"or lat_deg, lon_deg, and optionally {', '.join(OPTIONAL_COLUMNS)})")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ValueError(f"column(s) {', '.join(map(repr, dup))} given twice")
    given = [pair for pair in POSITION_COLUMNS if any(c in header for c in pair)]
    if len(given) != 1:
        raise ValueError("give the position as x_m, y_m or as lat_deg, lon_deg"
                         + (" (not both)" if given else ": missing column x_m"))
    missing = [c for c in given[0] if c not in header]
    if missing:
        raise ValueError(f"missing column {missing[0]!r}")
    return given[0], {h: i for i, h in enumerate(header)}


def _numbers(rows, col: int, name: str) -> np.ndarray:
    out = np.empty(len(rows))
    for k, (line, cells) in enumerate(rows):
        text = cells[col] if col < len(cells) else ""
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v):
            raise ValueError(f"line {line}, column {name}: {text!r} is not a finite number")
        out[k] = v
    return out


def local_tangent_plane(lat_deg: np.ndarray, lon_deg: np.ndarray) -> tuple[np.ndarray, ...]:
    """(east_m, north_m) of WGS84 points (height 0) in the tangent plane at the first point.

    Geodetic → ECEF → ENU, exact for the ellipsoid (no small-area approximation).
    """
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    e2 = WGS84_F * (2 - WGS84_F)
    n = WGS84_A_M / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    ecef = np.stack((n * np.cos(lat) * np.cos(lon), n * np.cos(lat) * np.sin(lon),
                     n * (1 - e2) * np.sin(lat)))
    d = ecef - ecef[:, :1]
    sp, cp, sl, cl = np.sin(lat[0]), np.cos(lat[0]), np.sin(lon[0]), np.cos(lon[0])
    east = -sl * d[0] + cl * d[1]
    north = -sp * cl * d[0] - sp * sl * d[1] + cp * d[2]
    return east, north


# --- checks ---------------------------------------------------------------------------------


def _check_order(x: np.ndarray, y: np.ndarray, lines: list[int]) -> None:
    dx, dy = np.diff(x), np.diff(y)
    chord = np.hypot(dx, dy)
    same = np.flatnonzero(chord < 1e-6)
    if same.size:
        k = int(same[0])
        raise ValueError(f"lines {lines[k]} and {lines[k + 1]}: the same point twice")
    turn = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(dy, dx))))))
    back = np.flatnonzero(turn > MAX_TURN_DEG)
    if back.size:
        k = int(back[0])
        raise ValueError(f"points out of order near lines {lines[k]}-{lines[k + 2]}: the path "
                         f"turns back by {turn[k]:.0f}° (more than {MAX_TURN_DEG:.0f}°)")


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return d1 * d2 <= 0 and d3 * d4 <= 0


def find_crossing(s_m: np.ndarray, x_m: np.ndarray, y_m: np.ndarray
                  ) -> tuple[float, float] | None:
    """(s_a, s_b) where the sampled centre line crosses (or touches) itself, or None."""
    pts = np.column_stack((x_m, y_m))
    for i, j in sorted(cKDTree(pts).query_pairs(CROSSING_NEAR_M)):
        if abs(s_m[j] - s_m[i]) <= CROSSING_MIN_ARC_M:
            continue
        for a in range(max(i - 1, 0), min(i + 1, len(pts) - 2) + 1):
            for b in range(max(j - 1, 0), min(j + 1, len(pts) - 2) + 1):
                if abs(a - b) > 1 and _segments_cross(pts[a], pts[a + 1], pts[b], pts[b + 1]):
                    return float(s_m[a]), float(s_m[b])
    return None


# --- fitting --------------------------------------------------------------------------------


def _fit(u: np.ndarray, xy: np.ndarray):
    """Smoothing splines x(u), y(u), each with its GCV-chosen λ."""
    return [make_smoothing_spline(u, xy[:, k]) for k in (0, 1)]


def _arc_length(splines, u_end: float, n: int):
    """Fine grid u, its arc length s(u) (trapezoid of |r'(u)|)."""
    u = np.linspace(0.0, u_end, n)
    speed = np.hypot(splines[0](u, 1), splines[1](u, 1))
    s = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(u))))
    return u, s


def fit_centre_line(x: np.ndarray, y: np.ndarray):
    """Smoothing splines x(u), y(u) on the chord length u of the points, each with its
    GCV-chosen λ; returns (splines, u of the points, fine grid u, its arc length s).

    (A second fit on the arc length of the first at the points' feet changed position,
    heading and curvature errors by < 1 % on the noisy-survey test and doubled the time.)
    """
    u = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))))
    splines = [make_smoothing_spline(u, v) for v in (x, y)]
    n = max(FINE_PER_SAMPLE * int(math.ceil(u[-1] / SAMPLE_STEP_M)) + 1, 101)
    uf = np.linspace(0.0, u[-1], n)
    speed = np.hypot(splines[0](uf, 1), splines[1](uf, 1))
    sf = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(uf))))
    return splines, u, uf, sf


# --- the loader -----------------------------------------------------------------------------


def _regions(names: list[str] | None, mu: np.ndarray | None, s_pts: np.ndarray,
             lines: list[int], length_m: float) -> tuple[Region, ...]:
    n = len(s_pts)
    if mu is not None:
        bad = np.flatnonzero((mu <= 0) | (mu > MU_MAX))
        if bad.size:
            raise ValueError(f"line {lines[bad[0]]}, column mu: {mu[bad[0]]} is not in "
                             f"(0, {MU_MAX}]")
    mu = np.full(n, DEFAULT_MU) if mu is None else mu
    if names is None:  # runs of equal μ
        keys, labels = list(mu), None
    else:
        keys, labels = names, names
    starts = [0] + [k for k in range(1, n) if keys[k] != keys[k - 1]]
    out, seen = [], set()
    for r, a in enumerate(starts):
        b = starts[r + 1] if r + 1 < len(starts) else n
        name = labels[a] if labels is not None else f"R{r + 1}"
        if not name:
            raise ValueError(f"line {lines[a]}, column region: empty region name")
        if name in seen:
            raise ValueError(f"line {lines[a]}, column region: region {name!r} appears again "
                             f"after another region (regions must be consecutive)")
        seen.add(name)
        mus = np.unique(mu[a:b])
        if mus.size > 1:
            k = a + int(np.flatnonzero(mu[a:b] != mu[a])[0])
            raise ValueError(f"line {lines[k]}, column mu: μ changes from {mu[a]:g} to "
                             f"{mu[k]:g} inside region {name!r}; give each friction its own "
                             f"region name")
        s_start = 0.0 if r == 0 else float(s_pts[a])
        s_end = length_m if b == n else float(s_pts[b])
        out.append(Region(name, s_start, s_end, float(mus[0]), ""))
    return tuple(out)


def load_csv_track(path: str | Path, name: str | None = None) -> SurveyedTrack:
    """Load a centre-line CSV (format in TRACK_FORMAT.md); ValueError names the problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"track file not found: {path}")
    try:
        return _load(path, name or path.stem)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def _load(path: Path, name: str) -> SurveyedTrack:
    header, rows = _read_rows(path)
    pos, col = _columns(header)
    if len(rows) < MIN_POINTS:
        raise ValueError(f"too few points: {len(rows)} (at least {MIN_POINTS})")
    lines = [line for line, _ in rows]
    width = len(header)
    for line, cells in rows:
        if len(cells) != width:
            raise ValueError(f"line {line}: {len(cells)} values for {width} columns")
    a, b = (_numbers(rows, col[c], c) for c in pos)
    if pos == ("lat_deg", "lon_deg"):
        if np.any(np.abs(a) > 90) or np.any(np.abs(b) > 180):
            raise ValueError("lat_deg must be in [-90, 90] and lon_deg in [-180, 180]")
        x, y = local_tangent_plane(a, b)
    else:
        x, y = a, b
    opt = {c: _numbers(rows, col[c], c) for c in ("mu", "width_m", "crosswind_mps") if c in col}
    names = [cells[col["region"]] for _, cells in rows] if "region" in col else None
    if "width_m" in opt and np.any(opt["width_m"] <= 0):
        k = int(np.flatnonzero(opt["width_m"] <= 0)[0])
        raise ValueError(f"line {lines[k]}, column width_m: must be > 0, got {opt['width_m'][k]}")
    _check_order(x, y, lines)

    splines, u_pts, uf, sf = fit_centre_line(x, y)
    length = float(sf[-1])
    n = max(1, math.ceil(length / SAMPLE_STEP_M - 1e-9))
    s = np.linspace(0.0, length, n + 1)
    u = np.interp(s, sf, uf)
    d1 = [sp(u, 1) for sp in splines]
    d2 = [sp(u, 2) for sp in splines]
    heading = np.unwrap(np.arctan2(d1[1], d1[0]))
    curvature = (d1[0] * d2[1] - d1[1] * d2[0]) / np.hypot(d1[0], d1[1]) ** 3
    xs, ys = splines[0](u), splines[1](u)
    s_pts = np.interp(u_pts, uf, sf)

    k_max = int(np.argmax(np.abs(curvature)))
    if abs(curvature[k_max]) * MIN_RADIUS_M > 1:
        near = lines[int(np.argmin(np.abs(s_pts - s[k_max])))]
        raise ValueError(f"turn too tight: radius {1 / abs(curvature[k_max]):.2f} m at "
                         f"s = {s[k_max]:.1f} m (near line {near}); a car turns no tighter "
                         f"than {MIN_RADIUS_M} m")
    crossing = find_crossing(s, xs, ys)
    if crossing is not None:
        la, lb = (lines[int(np.argmin(np.abs(s_pts - c)))] for c in crossing)
        raise ValueError(f"the course crosses itself at s = {crossing[0]:.1f} m and "
                         f"s = {crossing[1]:.1f} m (near lines {la} and {lb})")
    regions = _regions(names, opt.get("mu"), s_pts, lines, length)

    def along(v):
        return None if v is None else np.interp(s, s_pts, v)

    wind = opt.get("crosswind_mps")
    track = SurveyedTrack(name, s, xs, ys, heading, curvature, regions,
                          width_m=along(opt.get("width_m")),
                          crosswind_s_m=s_pts if wind is not None else np.zeros(0),
                          crosswind_mps=wind if wind is not None else np.zeros(0))
    _, dy, _ = track.project_many(x, y)
    worst = int(np.argmax(np.abs(dy)))
    fit = SurveyFit(len(x), float(np.sqrt(np.mean(dy * dy))), float(abs(dy[worst])),
                    lines[worst])
    object.__setattr__(track, "fit", fit)
    return track


# --- writing --------------------------------------------------------------------------------


def crosswind_profile(track: Track, s_m: np.ndarray) -> np.ndarray:
    """Wind speed across the direction of travel at s, + towards the left, m/s (the
    along-track part of a gust, if any, is not representable in the CSV format)."""
    wx, wy = track.wind_at(np.asarray(s_m, dtype=float))
    h = np.interp(s_m, track.s_m, track.heading_rad)
    return -np.asarray(wx) * np.sin(h) + np.asarray(wy) * np.cos(h)


def export_points(track: Track, step_m: float = 1.0) -> np.ndarray:
    """Arc lengths of the exported points: every ``step_m``, each region start and each gust
    centre (so that region boundaries and gust peaks are points), each joint of the course's
    pieces (``Track.joints_s_m``: where the curvature's slope jumps, which a cubic spline
    can follow only at a point), and the end."""
    if not step_m > 0:
        raise ValueError(f"step_m must be > 0, got {step_m}")
    extra = np.array([r.s_start_m for r in track.regions] +
                     [g.s_center_m for g in track.gusts] + list(track.joints_s_m)
                     + [track.length_m])
    grid = np.arange(0.0, track.length_m, step_m)
    # a grid point closer than step/2 to one of these gives way to it (no spacing < step/2)
    keep = np.min(np.abs(grid[:, None] - extra[None, :]), axis=1) >= step_m / 2
    return np.unique(np.concatenate((grid[keep], extra)))


def write_track_csv(track: Track, path: str | Path, step_m: float = 1.0) -> int:
    """Write ``track`` as a centre-line CSV (x_m, y_m, region, mu, crosswind_mps and, if the
    track has one, width_m); returns the number of points. Cones are not written."""
    s = export_points(track, step_m)
    x, y, _, _ = track.pose_at(s)
    idx = track.region_index(s)
    wind = crosswind_profile(track, s)
    width = track.width_at(s)
    header = ["x_m", "y_m", "region", "mu", "crosswind_mps"] + (
        ["width_m"] if width is not None else [])
    with open(path, "w", newline="") as f:
        f.write(f"# {track.name}: {track.length_m:.3f} m, written by srpt track export\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for k in range(len(s)):
            r = track.regions[idx[k]]
            row = [f"{x[k]:.6f}", f"{y[k]:.6f}", r.name, f"{r.mu:g}", f"{wind[k]:.6f}"]
            if width is not None:
                row.append(f"{width[k]:.4f}")
            w.writerow(row)
    return len(s)
