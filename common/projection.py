"""Foot point of a query point on a sampled centre line, written once in CasADi.

:meth:`common.track.Track.project` (one point, searched near a hint) and
:meth:`~common.track.Track.project_many` (whole runs) both evaluate the functions built
here, compiled to C by :func:`common.casadi_cache.compile_cached`; the vehicle's road
environment calls the same graph inside its own compiled function
(:mod:`vehicle_side.environment`). The functions hold no track data: a track passes the
rows it needs, so one compiled object serves every track.

A row holds one sample's ``ROW`` columns (arc length, position, unit left normal, heading,
curvature). The polyline's normals are interpolated linearly between samples, so the foot
point and the normal move continuously along the track. On segment j the foot
p(t) = p_j + t·Δp satisfies q − p(t) ∥ n(t) = n_j + t·Δn, a quadratic a·t² + b·t + c = 0
in t; its small root is taken in the stable form t = −2c / (b + sign(b)·√(b² − 4ac)).
Segments j = k−2 … k+1 around the nearest sample k are tried; a root in [0, 1] wins, the
nearest clipped foot otherwise (beyond the track ends).
"""

from __future__ import annotations

from enum import IntEnum
from functools import cache

ROW = 7  #: columns of a sample row: s, x, y, n_x, n_y, heading, curvature
COLUMNS = ("s_m", "x_m", "y_m", "nx", "ny", "heading_rad", "curvature_1pm")
BLOCK = 5  #: rows k−2 … k+2 that the foot-point search around sample k reads
_INVALID_PENALTY_M2 = 1e12  # added to the squared distance of a foot outside its segment


class Out(IntEnum):
    """Output layout of the projection functions (floats; indices are exact integers)."""

    OK = 0  # 1 if the local search found an interior nearest sample within reach, else 0
    K = 1  # nearest sample
    INDEX = 2  # segment [index, index + 1] holding the foot point
    T = 3  # foot parameter on that segment, [0, 1]
    DY = 4  # signed cross-track error, + to the left, m
    S = 5  # arc length of the foot point, m
    X = 6
    Y = 7
    HEADING = 8  # rad, unwrapped
    CURVATURE = 9  # 1/m


N_OUT = len(Out)
N_PARAMS = 4  #: the local function's parameter vector: q_x, q_y, h (hint), forced


def window_rows(half_width: int) -> int:
    """Rows passed to the local search: the hint ± ``half_width`` samples searched, and two
    more on each side read by the foot-point search (2·half_width + 6)."""
    return 2 * half_width + 6


def _foot_expr(ca, qx, qy, rows, k, n):
    """Foot point on the segments around sample k (module docstring): CasADi expressions.

    ``rows`` holds the BLOCK rows k−2 … k+2 (row-major, ROW columns each); rows outside
    the track (j < 0 or j > n − 1) may hold anything finite, they are never chosen.
    """
    def col(r, c):
        return rows[r * ROW + c]

    best = ca.inf
    chosen = None
    for d in range(BLOCK - 1):  # segment j = k − 2 + d from row d to row d + 1
        j = k - 2 + d
        px, py, nx0, ny0 = col(d, 1), col(d, 2), col(d, 3), col(d, 4)
        dpx, dpy = col(d + 1, 1) - px, col(d + 1, 2) - py
        dnx, dny = col(d + 1, 3) - nx0, col(d + 1, 4) - ny0
        rx, ry = qx - px, qy - py
        a = dpx * dny - dpy * dnx
        b = dnx * ry - dny * rx - (nx0 * dpy - ny0 * dpx)
        c = nx0 * ry - ny0 * rx
        disc = b * b - 4 * a * c
        den = b + ca.copysign(ca.sqrt(ca.fmax(disc, 0.0)), b)
        root = ca.if_else(den != 0, -2 * c / den, 0.0)  # den = 0: far beyond R, no root
        valid = ca.logic_and(ca.logic_and(den != 0, disc >= 0),
                             ca.logic_and(root >= -1e-9, root <= 1 + 1e-9))
        t = ca.fmin(ca.fmax(root, 0.0), 1.0)
        ex, ey = rx - t * dpx, ry - t * dpy
        d2 = ex * ex + ey * ey
        score = ca.if_else(valid, d2, d2 + _INVALID_PENALTY_M2)
        score = ca.if_else(ca.logic_and(j >= 0, j <= n - 2), score, ca.inf)
        take = score < best  # the first of equal scores wins
        here = (d, t, ex, ey, nx0 + t * dnx, ny0 + t * dny)
        if chosen is None:
            best, chosen = score, list(here)
            continue
        best = ca.if_else(take, score, best)
        chosen = [ca.if_else(take, new, old) for new, old in zip(here, chosen, strict=True)]
    d, t, ex, ey, mx, my = chosen
    dy = (ex * mx + ey * my) / ca.hypot(mx, my)

    def interp(c):  # the column at the foot point, linear on the chosen segment
        lo = sum(ca.if_else(d == r, col(r, c), 0.0) for r in range(BLOCK - 1))
        hi = sum(ca.if_else(d == r, col(r + 1, c), 0.0) for r in range(BLOCK - 1))
        return lo + t * (hi - lo)

    return [k - 2 + d, t, dy, interp(0), interp(1), interp(2), interp(5), interp(6)]


@cache
def foot_function():
    """SX Function ``(q[2], rows[BLOCK·ROW], k, n) -> out[N_OUT]`` (layout :class:`Out`,
    OK = 1): the foot point near sample k of a track of n samples."""
    import casadi as ca

    q = ca.SX.sym("q", 2)
    rows = ca.SX.sym("rows", BLOCK * ROW)
    k, n = ca.SX.sym("k"), ca.SX.sym("n")
    foot = _foot_expr(ca, q[0], q[1], rows, k, n)
    out = ca.vertcat(1.0, k, *foot)
    return ca.Function("track_foot", [q, rows, k, n], [out], ["q", "rows", "k", "n"], ["out"])


@cache
def local_function(half_width: int, reach_m: float):
    """MX Function ``(p[N_PARAMS], win[L·ROW], n) -> out[N_OUT]``, L = window_rows(half_width).

    ``p = (q_x, q_y, h, forced)``; ``win`` holds the rows of samples h − half_width − 2
    … h + half_width + 3 of a track of n samples (rows outside the track must be finite
    and far away). Unless ``forced``, the nearest sample among h ± half_width (clipped to
    the track) is searched first; OK is 0 when it lies on the window's edge (not at a
    track end) or farther than ``reach_m``, and the caller must then search globally and
    call again with the global nearest sample as h and ``forced`` = 1 (k = h).
    """
    import casadi as ca

    n_rows = window_rows(half_width)
    ps, ws, ns = ca.SX.sym("p", N_PARAMS), ca.SX.sym("win", n_rows * ROW), ca.SX.sym("n")
    qx, qy, h = ps[0], ps[1], ps[2]
    base = h - half_width - 2  # sample index of row 0
    best, i_best = ca.inf, 0.0
    for r in range(2, n_rows - 2):  # the searched rows: h − half_width … h + half_width + 1
        d2 = (ws[r * ROW + 1] - qx) ** 2 + (ws[r * ROW + 2] - qy) ** 2
        take = d2 < best  # the first of equal distances wins
        best = d2 if r == 2 else ca.if_else(take, d2, best)
        i_best = r if r == 2 else ca.if_else(take, r, i_best)
    lo, hi = ca.fmax(0.0, h - half_width), ca.fmin(ns, h + half_width + 2)
    k_local = base + i_best
    edge = ca.logic_or(ca.logic_and(k_local == lo, lo > 0),
                       ca.logic_and(k_local == hi - 1, hi < ns))
    ok = ca.logic_and(ca.logic_not(edge), best <= reach_m**2)
    search = ca.Function("track_search", [ps, ws, ns], [k_local, ok])

    p, win, n = ca.MX.sym("p", N_PARAMS), ca.MX.sym("win", n_rows * ROW), ca.MX.sym("n")
    k_found, ok_found = search(p, win, n)
    forced = p[3]
    k = ca.if_else(forced, p[2], k_found)
    first = (k - (p[2] - half_width - 2) - 2) * ROW  # row k − 2 within the window
    rows = win[first + ca.DM(list(range(BLOCK * ROW)))]
    out = foot_function()(p[:2], rows, k, n)
    out = ca.vertcat(ca.logic_or(forced, ok_found), out[1:])
    return ca.Function(f"track_local{half_width}", [p, win, n], [out], ["p", "win", "n"],
                       ["out"])
