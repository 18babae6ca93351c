"""The road and the air around the car, read from the track (SPEC §3).

The plant takes the friction coefficient under each wheel and the global wind velocity as
inputs (:class:`vehicle_side.plant.E`); this module computes them from the track's region
μ and crosswind gusts. A wheel's arc length is the CG's projected arc length plus the
wheel's offset along the track direction, exact on straights and within a few centimetres
on the course's arcs (R ≥ 8 m), which is far below the region lengths.

μ(s) and the gust profile w(s) are CasADi expressions of the track's data, compiled
together with the CG's projection (:mod:`common.projection`) into one function: per tick
Python stages the CG's position and the window rows and makes one call.
:meth:`common.track.Track.mu_at` and :meth:`~common.track.Track.wind_at` are the same
functions in numpy, for plots and checks.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from common import projection
from common.track import LOCAL_MAX_DIST_M, LOCAL_WINDOW, Locator, Projection, Track
from vehicle_side.params import VehicleParams
from vehicle_side.plant import Geometry, S

_XY_YAW = [int(S.X), int(S.Y), int(S.YAW)]
_X, _Y, _YAW = _XY_YAW
_YAW_AT = projection.N_PARAMS  # the yaw's entry in the parameter vector


def mu_expr(track: Track, s):
    """Road friction μ at arc length s as a CasADi expression: the region holding s
    (a region starts at its ``s_start_m``; before the first, the first region's μ)."""
    mu = track.regions[0].mu
    for r in track.regions[1:]:
        mu = ca.if_else(s >= r.s_start_m, r.mu, mu)
    return mu


def wind_expr(track: Track, s):
    """Global wind velocity (w_x, w_y) at s as CasADi expressions: the sum of the track's
    Chinese-hat gusts, w(s) = w_peak · exp(−|s − s_c| / L_g) towards ``toward_rad``."""
    wx = wy = 0.0
    for g in track.gusts:
        w = g.peak_speed_mps * ca.exp(-ca.fabs(s - g.s_center_m) / g.decay_length_m)
        wx, wy = wx + w * math.cos(g.toward_rad), wy + w * math.sin(g.toward_rad)
    return wx, wy


def environment_function(track: Track, params: VehicleParams) -> ca.Function:
    """MX Function ``p[N_PARAMS + 1] -> (proj[N_OUT], env[N_ENV])`` for one track and car.

    ``p`` is the parameter vector of :func:`common.projection.local_function` with the
    CG's yaw appended; the window rows are the track's samples, held as constants
    (:meth:`~common.track.Track.window_expr`). ``proj`` is the CG's projection, ``env``
    the plant's environment vector (layout :class:`vehicle_side.plant.E`) at it.
    """
    n_p = projection.N_PARAMS
    p = ca.MX.sym("p", n_p + 1)
    win, n = track.window_expr(p[2])
    proj = projection.local_function(LOCAL_WINDOW, LOCAL_MAX_DIST_M)(p[:n_p], win, n)
    # the environment from the projection, as SX (one flat C function)
    ps, yaw = ca.SX.sym("proj", projection.N_OUT), ca.SX.sym("yaw")
    s_cg = ps[projection.Out.S]
    rel = yaw - ps[projection.Out.HEADING]
    c, s = ca.cos(rel), ca.sin(rel)
    geo = Geometry.of(params)
    mu = [mu_expr(track, s_cg + x * c - y * s) for x, y in zip(geo.x, geo.y, strict=True)]
    env = ca.Function("road_env_of", [ps, yaw], [ca.vertcat(*mu, *wind_expr(track, s_cg))])
    return ca.Function("road_environment", [p], [proj, env(proj, p[n_p])], ["p"],
                       ["proj", "env"])


class RoadEnvironment:
    """Environment lookup for one car on one track; holds compiled code only, no state."""

    def __init__(self, track: Track, params: VehicleParams | None = None):
        self.track = track
        self._locate = Locator(track, environment_function(track, params or VehicleParams()))
        self._yaw = self._locate.params  # its entry N_PARAMS is the CG's yaw
        self._env = np.frombuffer(self._locate.outputs[1])

    def __call__(self, x: np.ndarray | list[float], hint: int | None = None
                 ) -> tuple[np.ndarray, Projection]:
        """Environment vector (layout :class:`~vehicle_side.plant.E`) and the CG's projection.

        ``x``: the plant state, an array or the list of its floats. Pass the previous
        projection's ``index`` as ``hint`` for a fast local search.
        """
        if type(x) is list:
            px, py, self._yaw[_YAW_AT] = x[_X], x[_Y], x[_YAW]
        else:
            px, py, self._yaw[_YAW_AT] = x[_XY_YAW].tolist()
        proj = self._locate(px, py, hint)
        return self._env.copy(), proj
