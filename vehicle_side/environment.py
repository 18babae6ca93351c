"""The road and the air around the car, read from the track (SPEC §3).

The plant takes the friction coefficient under each wheel and the global wind velocity as
inputs (:class:`vehicle_side.plant.E`); this module computes them from the track's region
μ and crosswind gusts. A wheel's arc length is the CG's projected arc length plus the
wheel's offset along the track direction, exact on straights and within a few centimetres
on the course's arcs (R ≥ 8 m), which is far below the region lengths.
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np

from common.track import Projection, Track
from vehicle_side.params import VehicleParams
from vehicle_side.plant import Geometry, S

_XY_YAW = [int(S.X), int(S.Y), int(S.YAW)]


class RoadEnvironment:
    """Environment lookup for one car on one track; holds geometry only, no state."""

    def __init__(self, track: Track, params: VehicleParams | None = None):
        self.track = track
        geo = Geometry.of(params or VehicleParams())
        self._wheels = tuple(zip(geo.x, geo.y, strict=True))
        # region starts and μ as plain lists: Track.mu_at's scalar lookup, inlined (100 Hz)
        self._starts = [r.s_start_m for r in track.regions]
        self._mu = [r.mu for r in track.regions]

    def __call__(self, x: np.ndarray | list[float], hint: int | None = None
                 ) -> tuple[np.ndarray, Projection]:
        """Environment vector (layout :class:`~vehicle_side.plant.E`) and the CG's projection.

        ``x``: the plant state, an array or the list of its floats. Pass the previous
        projection's ``index`` as ``hint`` for a fast local search.
        """
        track = self.track
        if type(x) is list:
            px, py, yaw = x[_XY_YAW[0]], x[_XY_YAW[1]], x[_XY_YAW[2]]
        else:
            px, py, yaw = x[_XY_YAW].tolist()
        proj = track.project(px, py, hint)
        s_cg = proj.s_m
        rel = yaw - proj.heading_rad
        c, s = math.cos(rel), math.sin(rel)
        starts, mus = self._starts, self._mu
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = self._wheels
        wx, wy = track.wind_at(s_cg)
        return np.array([  # μ under each wheel, as track.mu_at(s_wheel)
            mus[max(bisect_right(starts, s_cg + x0 * c - y0 * s) - 1, 0)],
            mus[max(bisect_right(starts, s_cg + x1 * c - y1 * s) - 1, 0)],
            mus[max(bisect_right(starts, s_cg + x2 * c - y2 * s) - 1, 0)],
            mus[max(bisect_right(starts, s_cg + x3 * c - y3 * s) - 1, 0)],
            wx, wy]), proj
