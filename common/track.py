"""Track model: centre line, regions with road friction, crosswind gusts, projection.

The track is data (SPEC §3): a TOML file, format in ``common/data/TRACK_FORMAT.md``, lists
the centre line as geometric segments (straight, arc with optional clothoid transitions,
lane change, slalom), each tagged with a region that carries the friction coefficient μ.
The loader integrates curvature over arc length, so heading is continuous by construction
and stored unwrapped, and keeps samples at most ``SAMPLE_STEP_M`` apart.

Crosswind gusts use a symmetric "Chinese hat" profile along arc length (SPEC §3 decision;
the EN 14067-6 formula is not available): w(s) = w_peak · exp(−|s − s_c| / L_g).

Projection treats the samples as a polyline whose normals are interpolated linearly
between samples, so the foot point and the normal move continuously along the track; on
an arc the remaining error is the chord sagitta κ·Δs²/8 (< 0.2 mm for R = 8 m, Δs = 0.1 m).
The foot-point computation is written once, in CasADi, in :mod:`common.projection`; the
track passes it the rows of its samples near the query point and compiles it on first use.
"""

from __future__ import annotations

import bisect
import math
from array import array
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from common import projection as _pj

try:  # numpy's compiled interpolation: what np.interp calls after checking its arguments
    from numpy._core.multiarray import interp as _interp
except ImportError:  # numpy < 2
    _interp = np.interp

SAMPLE_STEP_M = 0.1  #: largest spacing of the stored centre-line samples, m
FINE_PER_SAMPLE = 10  #: integration steps per sample interval (0.01 m steps)
MU_MAX = 1.5  #: largest accepted road friction coefficient, -
LOCAL_WINDOW = 16  #: samples either side of the hint searched by ``project`` (≈ 1.6 m)
LOCAL_MAX_DIST_M = 5.0  #: a local result farther than this falls back to the global search
_LC_A_MAX = 0.75  # lane-change amplitude bound: peak heading 2·A = 1.5 rad
SEGMENT_TYPES = ("arc", "lane_change", "slalom", "straight")


@dataclass(frozen=True)
class Region:
    """A stretch of track with one surface: arc length [s_start_m, s_end_m), friction μ."""

    name: str
    s_start_m: float
    s_end_m: float
    mu: float
    manoeuvre: str


@dataclass(frozen=True)
class Gust:
    """Chinese-hat crosswind, w(s) = peak_speed_mps · exp(−|s − s_center_m| / decay_length_m).

    ``toward_rad`` is the direction the wind blows towards, global frame, CCW from +x.
    """

    region: str
    s_center_m: float
    peak_speed_mps: float
    decay_length_m: float
    toward_rad: float


class Projection(NamedTuple):
    """Foot point of a query point on the centre line (an immutable record).

    ``dy_m`` is the signed cross-track error, + to the left looking along increasing s;
    ``index`` is the polyline segment [index, index + 1] holding the foot point.
    """

    s_m: float
    dy_m: float
    x_m: float
    y_m: float
    heading_rad: float
    curvature_1pm: float
    index: int
    region: str


@dataclass(frozen=True)
class _Piece:
    """Curvature primitive κ(u) = k0 + (k1 − k0)·u/L + k_sin·sin(2πu/L), u ∈ [0, L]."""

    length_m: float
    k0: float = 0.0
    k1: float = 0.0
    k_sin: float = 0.0

    def curvature(self, u: np.ndarray) -> np.ndarray:
        L = self.length_m
        return self.k0 + (self.k1 - self.k0) * u / L + self.k_sin * np.sin(2 * np.pi * u / L)

    def heading_change(self, u: np.ndarray) -> np.ndarray:
        """∫₀ᵘ κ du, analytic."""
        L = self.length_m
        return (self.k0 * u + (self.k1 - self.k0) * u**2 / (2 * L)
                + self.k_sin * L / (2 * np.pi) * (1 - np.cos(2 * np.pi * u / L)))


def _bessel_j(a: float) -> tuple[float, float]:
    """(J0(a), J1(a)) by their power series, exact to rounding for |a| ≤ 1.

    J0(a) = Σ (−1)ᵏ (a/2)²ᵏ / (k!)², J1(a) = Σ (−1)ᵏ (a/2)²ᵏ⁺¹ / (k! (k+1)!); for |a| ≤ 1
    the terms fall by at least 1/(4(k+1)²) each, so 12 terms leave < 1e-30.
    """
    q = -0.25 * a * a
    t0, t1 = 1.0, 0.5 * a  # the k-th terms
    j0, j1 = t0, t1
    for k in range(1, 12):
        t0 *= q / (k * k)
        t1 *= q / (k * (k + 1))
        j0 += t0
        j1 += t1
    return j0, j1


def _lane_change_amplitude(ratio: float) -> float:
    """The root A ∈ (0, _LC_A_MAX) of f(A) = sin(A)·J0(A) − ratio, for 0 < ratio < f(A_MAX).

    Newton's method from A = ratio: f(A) ≈ A − 5A³/12 is increasing and concave on
    [0, 0.75], so f(ratio) ≤ 0 and the iterates rise monotonically to the root; the
    iteration stops when a step no longer raises A (the root to rounding).
    """
    a = ratio
    for _ in range(100):
        j0, j1 = _bessel_j(a)
        f = math.sin(a) * j0 - ratio
        df = math.cos(a) * j0 - math.sin(a) * j1  # J0' = −J1
        step = -f / df
        if not step > 0.0:
            break
        a += step
    return a


def _lane_change(length_m: float, offset_m: float, where: str) -> _Piece:
    """κ = K sin(2πs/L) with K such that the lateral offset is exactly ``offset_m``.

    With A = K·L/(2π) the heading is A·(1 − cos 2πs/L) and the offsets after L are
    Δy = L·sin(A)·J0(A), Δx = L·cos(A)·J0(A) (integral form of the Bessel function J0);
    the small-angle root is K = 2π·offset/L². Δy(A) is monotone for A ≤ 0.75.
    """
    ratio = abs(offset_m) / length_m
    if ratio >= math.sin(_LC_A_MAX) * _bessel_j(_LC_A_MAX)[0]:
        raise ValueError(f"{where}.offset_m: |{offset_m}| too large for length_m {length_m}")
    a = _lane_change_amplitude(ratio)
    return _Piece(length_m, k_sin=math.copysign(2 * np.pi * a / length_m, offset_m))


class _Table:
    """Fields of one TOML table; every error names the field."""

    def __init__(self, data: Any, where: str):
        if not isinstance(data, dict):
            raise ValueError(f"{where} must be a table")
        self.data, self.where = dict(data), where

    def num(self, key: str, default: float | None = None, *, check=None, what="") -> float:
        if key not in self.data:
            if default is None:
                raise ValueError(f"{self.where}.{key} is required")
            return default
        v = self.data.pop(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{self.where}.{key} must be a finite number, got {v!r}")
        if check is not None and not check(v):
            raise ValueError(f"{self.where}.{key} must be {what}, got {v}")
        return float(v)

    def text(self, key: str, default: str | None = None) -> str:
        if key not in self.data:
            if default is None:
                raise ValueError(f"{self.where}.{key} is required")
            return default
        v = self.data.pop(key)
        if not isinstance(v, str):
            raise ValueError(f"{self.where}.{key} must be a string, got {v!r}")
        return v

    def done(self) -> None:
        if self.data:
            raise ValueError(f"{self.where}: unknown field(s) {', '.join(sorted(self.data))}")


def _positive(v: float) -> bool:
    return v > 0


def _nonzero(v: float) -> bool:
    return v != 0


def _expand_segment(t: _Table, kind: str) -> tuple[list[_Piece], list[tuple[float, float]]]:
    """Pieces of one segment and its cones as (s within segment, lateral offset) pairs."""
    w = t.where
    if kind == "straight":
        return [_Piece(t.num("length_m", check=_positive, what="> 0"))], []
    if kind == "arc":
        r = t.num("radius_m", check=_positive, what="> 0")
        ang = math.radians(t.num("angle_deg", check=lambda v: 0 < abs(v) <= 360,
                                 what="non-zero, |angle| <= 360"))
        tr = t.num("transition_m", 0.0, check=lambda v: v >= 0, what=">= 0")
        k = math.copysign(1.0 / r, ang)
        body = r * abs(ang) - tr  # each clothoid turns tr/(2r), both are part of the angle
        if body < 0:
            raise ValueError(f"{w}.transition_m: {tr} too long for radius_m and angle_deg")
        pieces = [_Piece(tr, 0.0, k), _Piece(body, k, k), _Piece(tr, k, 0.0)]
        return [p for p in pieces if p.length_m > 0], []
    if kind == "lane_change":
        length = t.num("length_m", check=_positive, what="> 0")
        return [_lane_change(length, t.num("offset_m", check=_nonzero, what="non-zero"), w)], []
    if kind == "slalom":
        n = t.num("cones", check=lambda v: v >= 2 and v == int(v), what="an integer >= 2")
        spacing = t.num("spacing_m", check=_positive, what="> 0")
        off = t.num("offset_m", check=_nonzero, what="non-zero")
        lc = _lane_change(spacing, off, w)
        pieces = [_Piece(spacing, k_sin=lc.k_sin * (-1) ** i) for i in range(int(n) - 1)]
        # The path alternates between its entry line and the line offset_m to the side;
        # cones stand on the mid line at every joint, half an offset from the path.
        cones = [(i * spacing, off / 2 * (-1) ** i) for i in range(int(n))]
        return pieces, cones
    raise ValueError(f"{w}.type: unknown segment type {kind!r} "
                     f"(expected one of {', '.join(SEGMENT_TYPES)})")


def _integrate(pieces: list[_Piece], x0: float, y0: float, psi0: float):
    """Sample the pieces every ≤ SAMPLE_STEP_M, positions by the trapezoidal rule on a 10×
    finer grid (its error term h²/12·[f']ᵃᵇ vanishes where κ = 0, e.g. lane-change ends)."""
    s_out, x_out, y_out, h_out, k_out = [[0.0]], [[x0]], [[y0]], [[psi0]], [[0.0]]
    s, x, y, psi = 0.0, x0, y0, psi0
    for p in pieces:
        n = max(1, math.ceil(p.length_m / SAMPLE_STEP_M - 1e-9))
        u = np.linspace(0.0, p.length_m, n * FINE_PER_SAMPLE + 1)
        hf = psi + p.heading_change(u)
        du = u[1] - u[0]
        xf = x + np.concatenate(([0.0], np.cumsum(0.5 * du * (np.cos(hf[1:]) + np.cos(hf[:-1])))))
        yf = y + np.concatenate(([0.0], np.cumsum(0.5 * du * (np.sin(hf[1:]) + np.sin(hf[:-1])))))
        pick = slice(FINE_PER_SAMPLE, None, FINE_PER_SAMPLE)
        s_out.append(s + u[pick])
        x_out.append(xf[pick])
        y_out.append(yf[pick])
        h_out.append(hf[pick])
        k_out.append(p.curvature(u[pick]))
        s, x, y, psi = s + p.length_m, float(xf[-1]), float(yf[-1]), float(hf[-1])
    k_out[0] = [pieces[0].k0 if pieces else 0.0]
    return tuple(np.concatenate(a) for a in (s_out, x_out, y_out, h_out, k_out))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _scalar_or_array(v: np.ndarray, like: Any):
    return float(v) if np.ndim(like) == 0 else v


@dataclass(frozen=True, eq=False)
class Track:
    """A centre line sampled every ≤ 0.1 m with its regions, gusts and slalom cones.

    Arrays are read-only. ``heading_rad`` is unwrapped (continuous, may leave [−π, π]).
    """

    name: str
    s_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray
    regions: tuple[Region, ...]
    gusts: tuple[Gust, ...] = ()
    cones_xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    width_m: np.ndarray | None = None
    """Road width at each sample, m (centred on the centre line), or None: no road edge."""
    joints_s_m: tuple[float, ...] = ()
    """Arc lengths where one piece of a TOML course meets the next (straight, clothoid, arc,
    lane change, slalom weave): the curvature is continuous there but its slope may jump, so
    :func:`common.track_csv.export_points` puts a point on each (a smoothing spline through
    points that straddle such a joint rounds it). Empty for a CSV course."""

    def __post_init__(self):
        names = ("s_m", "x_m", "y_m", "heading_rad", "curvature_1pm")
        arrays = [np.array(getattr(self, n), dtype=float) for n in names]
        if arrays[0].ndim != 1 or arrays[0].size < 2 or np.any(np.diff(arrays[0]) <= 0):
            raise ValueError("s_m must be a strictly increasing 1-D array of >= 2 samples")
        if any(a.shape != arrays[0].shape for a in arrays):
            raise ValueError("track sample arrays must all have the shape of s_m")
        r = self.regions
        if not r or r[0].s_start_m != arrays[0][0] or not math.isclose(
                r[-1].s_end_m, arrays[0][-1], abs_tol=1e-9) or any(
                a.s_end_m != b.s_start_m for a, b in zip(r[:-1], r[1:], strict=True)):
            raise ValueError("regions must be contiguous and cover [s_m[0], s_m[-1]]")
        cones = np.array(self.cones_xy_m, dtype=float).reshape(-1, 2)
        if self.width_m is not None:
            width = np.array(self.width_m, dtype=float)
            if width.shape != arrays[0].shape or not np.all(width > 0):
                raise ValueError("width_m must be > 0 at every sample of s_m")
            width.flags.writeable = False
            object.__setattr__(self, "width_m", width)
        for n, a in (*zip(names, arrays, strict=True), ("cones_xy_m", cones)):
            a.flags.writeable = False
            object.__setattr__(self, n, a)
        object.__setattr__(self, "_nx", -np.sin(arrays[3]))  # unit left normal
        object.__setattr__(self, "_ny", np.cos(arrays[3]))
        object.__setattr__(self, "_starts", [r.s_start_m for r in self.regions])
        object.__setattr__(self, "_names", [r.name for r in self.regions])
        object.__setattr__(self, "_mu", np.array([r.mu for r in self.regions]))
        # The sample rows the foot-point functions read (common.projection.COLUMNS), padded
        # at both ends with rows far away from any query point, so that every window of
        # ``project`` is a plain slice; row i + _PAD is sample i.
        table = np.column_stack((arrays[0], arrays[1], arrays[2], self._nx, self._ny,
                                 arrays[3], arrays[4]))
        far = np.full((_PAD, _pj.ROW), _FAR_M)
        table = np.concatenate((far, table, far))
        table.flags.writeable = False
        object.__setattr__(self, "_table", table)
        object.__setattr__(self, "_table_flat", table.ravel())
        object.__setattr__(self, "_local", None)  # compiled on the first ``project``
        # writable copies for np.interp, which copies a read-only array on every call
        object.__setattr__(self, "_interp", tuple(a.copy() for a in arrays))

    def __getstate__(self) -> dict:  # pickle the data, not the compiled projection
        return {**self.__dict__, "_local": None}

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Track:
        """Build a track from the parsed TOML document (see TRACK_FORMAT.md)."""
        top = _Table(d, "track")
        name = top.text("name", "track")
        top.text("description", "")
        top.num("format_version", 1.0, check=lambda v: v == 1, what="1")
        start = _Table(top.data.pop("start", {}), "start")
        x0, y0 = start.num("x_m", 0.0), start.num("y_m", 0.0)
        psi0 = math.radians(start.num("heading_deg", 0.0))
        start.done()
        reg_tbl = top.data.pop("region", None)
        if not isinstance(reg_tbl, dict) or not reg_tbl:
            raise ValueError("region: at least one [region.NAME] table is required")
        reg_info = {}
        for rname, rd in reg_tbl.items():
            t = _Table(rd, f"region.{rname}")
            reg_info[rname] = (t.num("mu", check=lambda v: 0 < v <= MU_MAX,
                                     what=f"in (0, {MU_MAX}]"), t.text("manoeuvre", ""))
            t.done()
        segs = top.data.pop("segment", None)
        if not isinstance(segs, list) or not segs:
            raise ValueError("segment: at least one [[segment]] is required")
        pieces, cones, seg_regions, s = [], [], [], 0.0
        for i, sd in enumerate(segs):
            t = _Table(sd, f"segment[{i}]")
            rname, kind = t.text("region"), t.text("type")
            if rname not in reg_info:
                raise ValueError(f"segment[{i}].region: unknown region {rname!r}")
            new, seg_cones = _expand_segment(t, kind)
            t.done()
            cones += [(s + u, lat) for u, lat in seg_cones]
            s_begin = s
            for p in new:  # accumulate as _integrate does, so region ends are sample s values
                s += p.length_m
            pieces += new
            if seg_regions and seg_regions[-1][0] == rname:
                seg_regions[-1][2] = s
            else:
                seg_regions.append([rname, s_begin, s])
        order = [r for r, _, _ in seg_regions]
        unused = [r for r in reg_info if r not in order]
        if unused:
            raise ValueError(f"region.{unused[0]}: no [[segment]] belongs to this region")
        if len(order) != len(set(order)):
            raise ValueError(f"segment[].region: regions not contiguous, order {order}")
        if order != list(reg_info):
            raise ValueError(f"segment[].region: region order {order} must match the "
                             f"[region.*] tables in file order {list(reg_info)}")
        regions = tuple(Region(r, a, b, *reg_info[r]) for r, a, b in seg_regions)
        s_m, x_m, y_m, h_m, k_m = _integrate(pieces, x0, y0, psi0)
        c_s = np.array([c[0] for c in cones])
        c_l = np.array([c[1] for c in cones])
        cxy = np.column_stack((np.interp(c_s, s_m, x_m) - c_l * np.sin(np.interp(c_s, s_m, h_m)),
                               np.interp(c_s, s_m, y_m) + c_l * np.cos(np.interp(c_s, s_m, h_m))))
        gust_list = top.data.pop("gust", [])
        if not isinstance(gust_list, list):
            raise ValueError("gust must be an array of tables ([[gust]])")
        gusts = tuple(cls._gust(g, i, regions, s_m, h_m) for i, g in enumerate(gust_list))
        top.done()
        joints = tuple(float(v) for v in np.cumsum([p.length_m for p in pieces])[:-1])
        return cls(name, s_m, x_m, y_m, h_m, k_m, regions, gusts, cxy, joints_s_m=joints)

    @staticmethod
    def _gust(gd: Any, i: int, regions: tuple[Region, ...], s_m, h_m) -> Gust:
        t = _Table(gd, f"gust[{i}]")
        rname = t.text("region")
        reg = next((r for r in regions if r.name == rname), None)
        if reg is None:
            raise ValueError(f"gust[{i}].region: unknown region {rname!r}")
        span = reg.s_end_m - reg.s_start_m
        at = t.num("at_m", span / 2, check=lambda v: 0 <= v <= span, what=f"in [0, {span:.3f}]")
        nonneg = {"check": lambda v: v >= 0, "what": ">= 0"}
        if ("peak_speed_kph" in t.data) == ("peak_speed_mps" in t.data):
            raise ValueError(f"gust[{i}]: give exactly one of peak_speed_kph, peak_speed_mps")
        peak = (t.num("peak_speed_kph", **nonneg) / 3.6 if "peak_speed_kph" in t.data
                else t.num("peak_speed_mps", **nonneg))
        decay = t.num("decay_length_m", check=_positive, what="> 0")
        if ("from" in t.data) == ("toward_deg" in t.data):
            raise ValueError(f"gust[{i}]: give exactly one of from, toward_deg")
        if "from" in t.data:
            side = t.text("from")
            if side not in ("left", "right"):
                raise ValueError(f"gust[{i}].from must be 'left' or 'right', got {side!r}")
            heading = float(np.interp(reg.s_start_m + at, s_m, h_m))
            toward = heading - math.pi / 2 if side == "left" else heading + math.pi / 2
        else:
            toward = math.radians(t.num("toward_deg"))
        t.done()
        return Gust(rname, reg.s_start_m + at, peak, decay, _wrap(toward))

    @classmethod
    def from_file(cls, path: str | Path) -> Track:
        """Load a TOML track file, or a surveyed centre line if the name ends in ``.csv``
        (:mod:`common.track_csv`); raises FileNotFoundError or ValueError (named field)."""
        from common.config import read_toml

        if str(path).lower().endswith(".csv"):
            from common.track_csv import load_csv_track

            return load_csv_track(path)

        d = read_toml(path, "track file")
        try:
            return cls.from_dict(d)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from exc

    @classmethod
    def default(cls) -> Track:
        """The paper's 438 m A–H course, ``common/data/paper_track.toml``."""
        ref = resources.files("common").joinpath("data", "paper_track.toml")
        with resources.as_file(ref) as path:
            return cls.from_file(path)

    # -- queries ------------------------------------------------------------------------
    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    @property
    def min_radius_m(self) -> float:
        """Smallest radius of curvature, m (inf for a straight track)."""
        k = float(np.max(np.abs(self.curvature_1pm)))
        return math.inf if k == 0 else 1.0 / k

    def width_at(self, s_m):
        """Road width at s (linear interpolation, clipped to [0, length]), m; None if the
        track has no width."""
        if self.width_m is None:
            return None
        return _scalar_or_array(np.interp(s_m, self.s_m, self.width_m), s_m)

    def pose_at(self, s_m):
        """(x_m, y_m, heading_rad, curvature_1pm) at arc length s, clipped to [0, length].

        Linear interpolation of the samples (``np.interp``'s compiled function, called
        directly: the sample columns are known to be real arrays); arrays in, arrays out,
        and a scalar in, floats out.
        """
        s, *cols = self._interp
        pose = [_interp(s_m, s, a) for a in cols]
        return tuple(pose) if isinstance(pose[0], np.ndarray) else tuple(map(float, pose))

    def region_index(self, s_m) -> np.ndarray:
        """Index into ``regions`` for each s; -1 outside [0, length]."""
        s = np.asarray(s_m, dtype=float)
        idx = np.searchsorted(self._starts, s, side="right") - 1
        return np.where((s < self.s_m[0]) | (s > self.s_m[-1]), -1, idx)

    def region_at(self, s_m: float) -> Region:
        """Region at arc length s, clipped to [0, length]."""
        return self.regions[int(self.region_index(np.clip(s_m, self.s_m[0], self.s_m[-1])))]

    def mu_at(self, s_m):
        """Road friction μ at s (clipped to [0, length]), float or array like s."""
        idx = self.region_index(np.clip(s_m, self.s_m[0], self.s_m[-1]))
        return _scalar_or_array(self._mu[idx], s_m)

    def wind_at(self, s_m):
        """Global-frame wind velocity (wx_mps, wy_mps) at s: sum of all gusts."""
        s = np.asarray(s_m, dtype=float)
        wx, wy = np.zeros_like(s), np.zeros_like(s)
        for g in self.gusts:
            w = g.peak_speed_mps * np.exp(-np.abs(s - g.s_center_m) / g.decay_length_m)
            wx, wy = wx + w * math.cos(g.toward_rad), wy + w * math.sin(g.toward_rad)
        return _scalar_or_array(wx, s_m), _scalar_or_array(wy, s_m)

    # -- projection ---------------------------------------------------------------------
    def project(self, x_m: float, y_m: float, hint: int | None = None) -> Projection:
        """Project one point on the centre line.

        With ``hint`` (a previous ``Projection.index``) only ±LOCAL_WINDOW samples are
        searched; the global search (:meth:`nearest_sample`) is used without a hint, or
        when the local nearest sample is at the window edge or farther than
        LOCAL_MAX_DIST_M (so the result equals the global one unless the track comes
        within ~2·LOCAL_MAX_DIST_M of itself).
        """
        if self._local is None:  # the compiled function is shared by all tracks
            object.__setattr__(self, "_local", Locator(self, _pj.local_function(
                LOCAL_WINDOW, LOCAL_MAX_DIST_M), windowed=True))
        return self._local(x_m, y_m, hint)

    def projection_of(self, out: list[float]) -> Projection:
        """The :class:`Projection` of a foot-point function's output (layout ``Out``)."""
        s = out[5]  # layout Out: S, DY, X, Y, HEADING, CURVATURE, INDEX
        return _new_tuple(Projection, (s, out[4], out[6], out[7], out[8], out[9], int(out[2]),
                                       self._names[bisect.bisect_right(self._starts, s) - 1]))

    def window_expr(self, h):
        """The window rows of :func:`common.projection.local_function` for sample h (a
        CasADi MX scalar) with this track's samples as constants, and n."""
        import casadi as ca

        first = (h - LOCAL_WINDOW - 2 + _PAD) * _pj.ROW
        count = _pj.window_rows(LOCAL_WINDOW) * _pj.ROW
        table = ca.MX(ca.DM(self._table_flat))
        return table[first + ca.DM(list(range(count)))], float(self.s_m.size)

    def nearest_sample(self, xs_m, ys_m) -> np.ndarray:
        """Index of the sample nearest to each query point (the global search), an array.

        A brute-force argmin of the squared distances to all samples, in blocks of
        queries small enough to stay in the CPU cache; the first of equally near samples
        wins.
        """
        qx = np.asarray(xs_m, dtype=float).reshape(-1, 1)
        qy = np.asarray(ys_m, dtype=float).reshape(-1, 1)
        x, y = self._interp[1], self._interp[2]
        out = np.empty(qx.shape[0], dtype=np.intp)
        step = max(1, _NEAREST_BLOCK // x.size)
        for i in range(0, qx.shape[0], step):  # (x − qx)² + (y − qy)², in place
            d2 = np.subtract(x, qx[i:i + step])
            d2 *= d2
            dy = np.subtract(y, qy[i:i + step])
            dy *= dy
            d2 += dy
            out[i:i + step] = d2.argmin(axis=1)
        return out

    def project_many(self, xs_m, ys_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised global projection: arrays (s_m, dy_m, index) for whole runs."""
        qx, qy = np.asarray(xs_m, dtype=float).ravel(), np.asarray(ys_m, dtype=float).ravel()
        if qx.size == 0:
            return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
        k = self.nearest_sample(qx, qy)
        rows = self._table[(k + _PAD - 2)[:, None] + np.arange(_pj.BLOCK)]
        fun = _compiled(_pj.foot_function()).map(qx.size)
        out = np.asarray(fun(np.vstack((qx, qy)), rows.reshape(qx.size, -1).T, k[None, :],
                             float(self.s_m.size)))
        return out[_pj.Out.S], out[_pj.Out.DY], out[_pj.Out.INDEX].astype(int)


_new_tuple = tuple.__new__  # Projection's fields in order, without its __new__'s frame
_PAD = LOCAL_WINDOW + 4  # padding rows at each end of Track._table (whole windows)
_FAR_M = 1e150  # coordinate of a padding row: farther than any query point
_NEAREST_BLOCK = 1 << 16  # distances per block of Track.nearest_sample (512 KiB)


def _compiled(fun):
    from common.casadi_cache import FAST_FLAGS, compile_cached

    return compile_cached(fun, flags=FAST_FLAGS)


class Locator:
    """Calls a compiled local-projection function for one query point at a time.

    ``fun`` is :func:`common.projection.local_function` (``windowed``: this object stages
    the window rows from the track's samples) or a function of one parameter vector
    ``(q_x, q_y, h, forced, *extra)`` whose window comes from :meth:`Track.window_expr`
    (the caller sets the extra entries in ``params`` before the call); its first output
    follows the layout :class:`common.projection.Out`. When the local search reports
    failure it calls again with the global nearest sample (:meth:`Track.nearest_sample`), and
    returns the :class:`Projection` of the first output. Holds the function's buffers: not
    for concurrent use from several threads.
    """

    def __init__(self, track: Track, fun, windowed: bool = False):
        fun = _compiled(fun)
        self.track = track
        self._n = track.s_m.size
        self._last = self._n - 1
        self._buf, self._eval = fun.buffer()
        # the parameter vector and the outputs as array.array, whose item access is the
        # cheapest from Python; the compiled code reads and writes them in place
        self.params = array("d", bytes(8 * fun.nnz_in(0)))
        self._buf.set_arg(0, memoryview(self.params))
        self.outputs = [array("d", bytes(8 * fun.nnz_out(i))) for i in range(fun.n_out())]
        for i, o in enumerate(self.outputs):
            self._buf.set_res(i, memoryview(o))
        self._out = self.outputs[0]
        self._projection_of = track.projection_of
        if windowed:
            self._rows = _pj.window_rows(LOCAL_WINDOW) * _pj.ROW
            self._win = np.zeros(self._rows)
            self._n_in = np.array([float(self._n)])
            self._buf.set_arg(1, memoryview(self._win))
            self._buf.set_arg(2, memoryview(self._n_in))
            self._buf_eval, self._eval = self._eval, self._eval_windowed

    def __call__(self, x_m: float, y_m: float, hint: int | None = None) -> Projection:
        """The :class:`Projection` of the first output (the others stay in ``outputs``).

        A non-finite point fails the local search (its distances are not ≤ the reach), so
        it is rejected on the way to the global search, off the common path."""
        p = self.params
        p[0] = x_m
        p[1] = y_m
        if hint is not None:
            h = int(hint)
            p[2] = h if 0 <= h <= self._last else (0 if h < 0 else self._last)
            p[3] = 0.0
            self._eval()
            if self._out[0]:  # Out.OK: found near the hint
                return self._projection_of(self._out.tolist())
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            raise ValueError(f"project: non-finite point ({x_m}, {y_m})")
        p[2] = self._global(x_m, y_m)
        p[3] = 1.0
        self._eval()
        return self._projection_of(self._out.tolist())

    def _global(self, x_m: float, y_m: float) -> int:
        return int(self.track.nearest_sample(x_m, y_m)[0])

    def _eval_windowed(self) -> None:
        first = (int(self.params[2]) - LOCAL_WINDOW - 2 + _PAD) * _pj.ROW
        self._win[:] = self.track._table_flat[first:first + self._rows]
        self._buf_eval()
