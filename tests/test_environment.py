"""Road environment, look-ahead driver, metrics and the first main job."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.lookahead import LookaheadParams, lookahead_steer
from common.metrics import region_table
from common.track import Track
from vehicle_side.environment import RoadPlant
from vehicle_side.params import VehicleParams
from vehicle_side.plant import E, Plant, initial_state, rate_input, target_input

TRACK = Track.default()
ROAD = RoadPlant(TRACK)


def test_wheels_straddling_a_region_boundary_get_their_own_mu():
    p = VehicleParams()
    b = next(r for r in TRACK.regions if r.name == "B")
    x, y, h, _ = TRACK.pose_at(b.s_start_m)  # CG on the A/B boundary: front in B, rear in A
    env, proj = RoadPlant(TRACK, Plant(p)).environment(
        initial_state(6.0, float(x), float(y), float(h)))
    assert proj.region in ("A", "B")
    assert env[E.MU_FL] == env[E.MU_FR] == pytest.approx(0.7)
    assert env[E.MU_RL] == env[E.MU_RR] == pytest.approx(1.0)


def test_environment_wind_is_the_tracks():
    g = next(g for g in TRACK.gusts if g.region == "F")
    x, y, h, _ = TRACK.pose_at(g.s_center_m)
    env, _ = ROAD.environment(initial_state(6.0, float(x), float(y), float(h)))
    wx, wy = TRACK.wind_at(g.s_center_m)
    assert env[E.WIND_X] == pytest.approx(wx) and env[E.WIND_Y] == pytest.approx(wy)
    assert math.hypot(wx, wy) > 0.99 * 80 / 3.6


def test_lookahead_driver_steers_towards_the_line():
    params = LookaheadParams()
    # On the first straight (heading +x), 0.5 m left of the line, heading straight:
    steer, proj = lookahead_steer(TRACK, 2.0, 0.5, 0.0, 6.0, 0.0, params)
    assert proj.dy_m == pytest.approx(0.5, abs=1e-6)
    assert steer == pytest.approx(-0.213 * 0.5)  # eq. lookaheadDriverModel1: steer right
    # The look-ahead point is k2·V ahead: heading 0.1 rad to the right gives ΔY = −5.4 sin 0.1
    steer, proj = lookahead_steer(TRACK, 2.0, 0.0, -0.1, 6.0, 0.0, params)
    assert proj.dy_m == pytest.approx(-0.9 * 6.0 * math.sin(0.1), abs=1e-6)
    assert steer > 0
    # ... along the velocity ψ + β (issue 14): heading 0.1 rad left, sliding 0.1 rad right
    # of it, the car moves straight along the line and the driver does not steer
    steer, proj = lookahead_steer(TRACK, 2.0, 0.0, 0.1, 6.0, -0.1, params)
    assert proj.dy_m == pytest.approx(0.0, abs=1e-6) and steer == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="k1_radpm"):
        LookaheadParams(k1_radpm=0.0)


def test_region_table_statistics():
    s = np.array([1.0, 2.0, 50.0, 51.0])
    dy = np.array([0.3, -0.4, 0.1, 0.1])
    table = region_table(TRACK, s, dy, np.array([6.0, 6.0, 5.0, 7.0]))
    assert table["A"]["dy_max_m"] == pytest.approx(0.4)
    assert table["A"]["dy_rms_m"] == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
    assert table["B"]["v_mean_mps"] == pytest.approx(6.0)
    assert table["C"]["samples"] == 0 and math.isnan(table["C"]["dy_max_m"])


def test_window_errors_cancel_drift_and_see_gain():
    from common.metrics import window_errors

    t = np.arange(200) * 0.01
    x, y, yaw = 6.0 * t, 0.2 * np.sin(t), 0.05 * t
    # a constant offset of the estimate (unobservable drift) does not show in 0.3 s windows
    dx, dy, dpsi = window_errors(x, y, yaw, x + 1.0, y - 2.0, yaw, lag=30)
    assert max(np.abs(dx).max(), np.abs(dy).max(), np.abs(dpsi).max()) < 1e-12
    # a 5 % speed gain (gainV) does: 0.05 · 6 m/s · 0.3 s along the track
    dx, dy, _ = window_errors(x, 0 * t, 0 * t, 1.05 * x, 0 * t, 0 * t, lag=30)
    assert np.allclose(dx, 0.09) and np.allclose(dy, 0.0)
    assert len(window_errors(x[:10], y[:10], yaw[:10], x[:10], y[:10], yaw[:10], 30)[0]) == 0


def test_environment_agrees_with_the_track_queries():
    # the compiled μ(s) and w(s) against the track's numpy queries, per wheel at the CG's
    # arc length plus the wheel's offset along the track; the projection is Track.project's
    from vehicle_side.plant import Geometry, S

    p = VehicleParams()
    env_of = ROAD.environment
    geo = Geometry.of(p)
    rng = np.random.default_rng(11)
    hint = None
    for s in np.sort(rng.uniform(0.0, TRACK.length_m, 300)):
        x, y, h, _ = TRACK.pose_at(s)
        state = initial_state(6.0, x + rng.normal(0, 1.0), y + rng.normal(0, 1.0),
                              h + rng.normal(0, 0.3))
        env, proj = env_of(state if s < 200 else state.tolist(), hint)
        ref = TRACK.project(float(state[S.X]), float(state[S.Y]), hint)
        assert proj == ref
        rel = float(state[S.YAW]) - ref.heading_rad
        c, sn = math.cos(rel), math.sin(rel)
        mu = [TRACK.mu_at(ref.s_m + wx * c - wy * sn) for wx, wy in zip(geo.x, geo.y,
                                                                           strict=True)]
        np.testing.assert_array_equal(env[:4], mu)
        np.testing.assert_allclose(env[4:], TRACK.wind_at(ref.s_m), rtol=1e-12, atol=1e-15)
        hint = proj.index


def test_road_plant_step_is_the_plant_step_in_the_environment_under_it():
    # one compiled call does what the environment lookup and Plant.step do one after the
    # other, to the last bit, around the centre line and in both input modes
    plant = Plant()
    rng = np.random.default_rng(5)
    hint = None
    for s in np.sort(rng.uniform(0.0, TRACK.length_m, 60)):
        x, y, h, _ = TRACK.pose_at(s)
        state = initial_state(rng.uniform(0.0, 8.0), x + rng.normal(0, 1.0),
                              y + rng.normal(0, 1.0), h + rng.normal(0, 0.3))
        u = (rate_input(rng.normal(0, 0.3), rng.normal(0, 1.0)) if s < 200
             else target_input(rng.normal(0, 0.1), rng.normal(0, 1.0)))
        env, proj = ROAD.environment(state, hint)
        x_next, y_out, proj_step = ROAD.step(state, u, hint)
        x_ref, y_ref = plant.step(state, u, env)
        assert proj_step == proj
        np.testing.assert_array_equal(x_next, x_ref)
        np.testing.assert_array_equal(y_out, y_ref)
        hint = proj.index
    # the returned arrays are copies: the next call does not overwrite them
    a, _, _ = ROAD.step(state, u)
    b, _, _ = ROAD.step(initial_state(6.0, 1.0, 0.0, 0.0), u)
    assert not np.shares_memory(a, b) and not np.array_equal(a, b)


def test_mu_and_wind_expressions_are_the_tracks_functions():
    import casadi as ca

    from vehicle_side.environment import mu_expr, wind_expr

    s = ca.SX.sym("s")
    fun = ca.Function("f", [s], [mu_expr(TRACK, s), *wind_expr(TRACK, s)])
    starts = np.array([r.s_start_m for r in TRACK.regions])
    qs = np.concatenate((starts, np.nextafter(starts, -np.inf), np.nextafter(starts, np.inf),
                         np.linspace(-1.0, TRACK.length_m + 1.0, 500)))
    mu, wx, wy = (np.asarray(v).ravel() for v in fun.map(qs.size)(qs[None, :]))
    np.testing.assert_array_equal(mu, TRACK.mu_at(qs))  # a region starts at its s_start_m
    np.testing.assert_allclose(np.vstack((wx, wy)), TRACK.wind_at(qs), rtol=1e-12, atol=1e-15)


def test_environment_returns_a_fresh_vector():
    env_of = ROAD.environment
    a, _ = env_of(initial_state(6.0, 1.0, 0.0, 0.0))
    b, _ = env_of(initial_state(6.0, 200.0, 40.0, 0.0))
    assert a is not b and not np.shares_memory(a, b)
    a2, _ = env_of(initial_state(6.0, 1.0, 0.0, 0.0))
    np.testing.assert_array_equal(a, a2)


def test_environment_rejects_a_non_finite_position_with_and_without_hint():
    env_of = ROAD.environment
    _, proj = env_of(initial_state(6.0, 1.0, 0.0, 0.0))
    for hint in (None, proj.index):
        with pytest.raises(ValueError, match="non-finite"):
            env_of(initial_state(6.0, math.nan, 0.0, 0.0), hint)
        with pytest.raises(ValueError, match="non-finite"):
            env_of(initial_state(6.0, 1.0, math.inf, 0.0).tolist(), hint)
