"""The road and the air around the car, read from the track (SPEC §3).

The plant takes the friction coefficient under each wheel and the global wind velocity as
inputs (:class:`vehicle_side.plant.E`); this module computes them from the track's region
μ and crosswind gusts. A wheel's arc length is the CG's projected arc length plus the
wheel's offset along the track direction, exact on straights and within a few centimetres
on the course's arcs (R ≥ 8 m), which is far below the region lengths.

μ(s) and the gust profile w(s) are CasADi expressions of the track's data, compiled
together with the CG's projection (:mod:`common.projection`) and the plant's step into one
function (:class:`RoadPlant`): per tick Python stages the state and the input and makes one
call.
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
from vehicle_side.plant import N_INPUTS, N_STATES, Geometry, Plant, S

_X, _Y, _YAW = int(S.X), int(S.Y), int(S.YAW)
ROAD_PARAMS = projection.N_PARAMS + N_STATES + N_INPUTS
"""Length of :func:`road_step_function`'s parameter vector."""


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


def road_step_function(track: Track, params: VehicleParams, step: ca.Function) -> ca.Function:
    """MX Function ``p[ROAD_PARAMS] -> (proj[N_OUT], x_next, y, env[N_ENV])``: the plant's step
    (``step`` of :func:`vehicle_side.plant.plant_functions`) in the environment of the state
    it starts from, which holds over the step (SPEC §3).

    ``p = (q_x, q_y, h, forced, x[N_STATES], u[N_INPUTS])``: the first four as in
    :func:`common.projection.local_function` (q the CG's position, x's own X and Y), then the
    plant's state and input. One compiled call per tick does the CG's projection, μ under
    each wheel, the wind and the plant's RK4 steps; it calls ``step`` and the environment as
    they are, so its numbers are theirs called one after the other.
    """
    n_p = projection.N_PARAMS
    p = ca.MX.sym("p", ROAD_PARAMS)
    x, u = p[n_p:n_p + N_STATES], p[n_p + N_STATES:]
    proj, env = environment_function(track, params)(ca.vertcat(p[:n_p], x[_YAW]))
    x_next, y = step(x, u, env)
    return ca.Function("road_plant_step", [p], [proj, x_next, y, env], ["p"],
                       ["proj", "x_next", "y", "env"])


class RoadPlant:
    """The plant driving on one track: the road under it looked up in the same compiled call
    as its step (:func:`road_step_function`). Pure with respect to the state, as
    :class:`~vehicle_side.plant.Plant`: holds compiled code and scratch buffers only.

    ``plant``: whose parameters and step to use (its uncompiled ``step_function``).
    """

    def __init__(self, track: Track, plant: Plant | None = None):
        self.track = track
        self.plant = plant or Plant()
        self.params = self.plant.params
        self._locate = Locator(track, road_step_function(track, self.params,
                                                         self.plant.step_function))
        staged = np.frombuffer(self._locate.params)  # the compiled code reads it in place
        self._x_in = staged[projection.N_PARAMS:projection.N_PARAMS + N_STATES]
        self._u_in = staged[projection.N_PARAMS + N_STATES:]
        self._x_next, self._y, self._env = (np.frombuffer(o) for o in self._locate.outputs[1:])

    def step(self, x: np.ndarray, u: np.ndarray, hint: int | None = None
             ) -> tuple[np.ndarray, np.ndarray, Projection]:
        """Advance ``x`` by the plant's step with input ``u`` on the road under the CG;
        returns copies (x_next, y) and the CG's projection at ``x`` (the start of the step).

        Pass the previous projection's ``index`` as ``hint`` for a fast local search.
        """
        self._x_in[:] = x
        self._u_in[:] = u
        proj = self._locate(x[_X], x[_Y], hint)
        return self._x_next.copy(), self._y.copy(), proj

    def environment(self, x: np.ndarray | list[float], hint: int | None = None
                    ) -> tuple[np.ndarray, Projection]:
        """The environment vector (layout :class:`~vehicle_side.plant.E`) under ``x`` and the
        CG's projection: what :meth:`step` drives on (the same call, with a zero input)."""
        self._u_in[:] = 0.0
        self._x_in[:] = x
        proj = self._locate(x[_X], x[_Y], hint)
        return self._env.copy(), proj
