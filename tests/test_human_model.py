"""Tests of common.pose (SE(2) algebra) and operator_side.human_model (SPEC §7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.pose import Pose2, wrap_angle
from common.track import Track
from operator_side.human_model import (
    HumanModelParams,
    RoundTripEstimate,
    RoundTripFilter,
    decide_reference,
    lookahead_distance,
    round_trip_from_echo,
)

TRACK = Track.default()
STRAIGHT = Track.from_dict({
    "name": "straight",
    "region": {"A": {"mu": 1.0}},
    "segment": [{"region": "A", "type": "straight", "length_m": 20.0}],
})
P = HumanModelParams()
P_REL = HumanModelParams(frame="relative")


def assert_pose(p: Pose2, x: float, y: float, yaw: float, tol: float = 1e-9) -> None:
    assert p.x_m == pytest.approx(x, abs=tol)
    assert p.y_m == pytest.approx(y, abs=tol)
    assert p.yaw_rad == pytest.approx(yaw, abs=tol)


def same_pose_mod_2pi(a: Pose2, b: Pose2, tol: float = 1e-8) -> None:
    assert a.x_m == pytest.approx(b.x_m, abs=tol)
    assert a.y_m == pytest.approx(b.y_m, abs=tol)
    assert abs(wrap_angle(a.yaw_rad - b.yaw_rad)) < tol


def matrix(p: Pose2) -> np.ndarray:
    c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
    return np.array([[c, -s, p.x_m], [s, c, p.y_m], [0.0, 0.0, 1.0]])


def on_track(s_m: float, track: Track = TRACK) -> Pose2:
    x, y, h, _ = track.pose_at(s_m)
    return Pose2(float(x), float(y), float(h))


# --- eq. lookaheaDistance ------------------------------------------------------------------


def test_lookahead_distance_hand_computed():
    assert lookahead_distance(6.0, 0.3, P) == pytest.approx(6 * 0.3 + 6 * 1.0, abs=1e-12)  # 7.8
    assert lookahead_distance(6.0, 0.3, P) == pytest.approx(7.8, abs=1e-12)
    assert lookahead_distance(0.5, 0.3, P) == pytest.approx(0.15 + 1.3, abs=1e-12)  # l_F binds
    assert lookahead_distance(0.0, 0.3, P) == 1.3
    assert lookahead_distance(0.0, 0.0, P) == 1.3
    # Clipping: reversing or a negative τ estimate never shortens below the V≥0, τ≥0 value.
    assert lookahead_distance(-3.0, 0.3, P) == 1.3
    assert lookahead_distance(6.0, -0.1, P) == pytest.approx(6.0, abs=1e-12)
    # The speed at which both terms of the max are equal: l_F / Δt_H = 1.3 m/s.
    assert lookahead_distance(1.3, 0.0, P) == pytest.approx(1.3, abs=1e-12)
    p2 = HumanModelParams(horizon_s=0.5, l_front_m=2.0)
    assert lookahead_distance(10.0, 0.2, p2) == pytest.approx(2.0 + 5.0, abs=1e-12)


# --- straight track, hand-computed -------------------------------------------------------

# C′ = (2, 0.5, 0.1 rad); V = 6 m/s, τ = 0.3 s ⇒ L = 7.8 m, C = (2, 0), D = (9.8, 0, 0).
# P_{C′}^D = R(−0.1)·(9.8 − 2, 0 − 0.5) = (7.8 cos 0.1 − 0.5 sin 0.1,
#                                          −7.8 sin 0.1 − 0.5 cos 0.1), yaw −0.1
C_PRIME = Pose2(2.0, 0.5, 0.1)
REL_X, REL_Y = 7.711115780845187, -1.2762027324842724
# Drifted estimate C′ + (1, −2, 0.2) = (3, −1.5, 0.3) composed with P_{C′}^D: the
# global offset (7.8, −0.5) turned by ψ̂ − ψ = 0.2 rad is added:
# (3 + 7.8 cos 0.2 + 0.5 sin 0.2, −1.5 + 7.8 sin 0.2 − 0.5 cos 0.2), yaw 0.3 − 0.1 = 0.2.
EST_DRIFT = Pose2(3.0, -1.5, 0.3)
GLOBAL_DRIFT = (3 + 7.8 * math.cos(0.2) + 0.5 * math.sin(0.2),
                -1.5 + 7.8 * math.sin(0.2) - 0.5 * math.cos(0.2), 0.2)


def test_relative_pose_hand_numbers():
    c, s = math.cos(0.1), math.sin(0.1)
    assert REL_X == pytest.approx(7.8 * c - 0.5 * s, abs=1e-15)
    assert REL_Y == pytest.approx(-7.8 * s - 0.5 * c, abs=1e-15)
    # 3 + 7.8·0.9800666 + 0.5·0.1986693 and −1.5 + 7.8·0.1986693 − 0.5·0.9800666
    assert GLOBAL_DRIFT[0] == pytest.approx(10.74385397, abs=1e-8)
    assert GLOBAL_DRIFT[1] == pytest.approx(-0.44041251, abs=1e-8)


@pytest.mark.parametrize("track", [STRAIGHT, TRACK], ids=["from_dict", "default-first-10m"])
def test_straight_perfect_estimate(track):
    dec = decide_reference(track, C_PRIME, C_PRIME, 6.0, 0.3, P)
    assert dec.frame == "global"
    assert dec.lookahead_m == pytest.approx(7.8, abs=1e-12)
    assert dec.round_trip_s == 0.3
    assert (dec.c.s_m, dec.c.x_m, dec.c.y_m) == pytest.approx((2.0, 2.0, 0.0), abs=1e-9)
    assert dec.c.dy_m == pytest.approx(0.5, abs=1e-9)
    assert dec.s_d_m == pytest.approx(9.8, abs=1e-9)
    assert_pose(dec.d, 9.8, 0.0, 0.0)
    assert dec.c_prime == C_PRIME
    # eq. humanPerfectStates: with P̂ = P the reference is D.
    assert_pose(dec.pose, 9.8, 0.0, 0.0)


def test_straight_drifted_estimate_global_and_relative():
    dec = decide_reference(STRAIGHT, C_PRIME, EST_DRIFT, 6.0, 0.3, P)
    assert_pose(dec.d, 9.8, 0.0, 0.0)  # D depends on the actual pose only
    assert_pose(dec.pose, *GLOBAL_DRIFT)  # eq. humanModelPredictedStates
    rel = decide_reference(STRAIGHT, C_PRIME, EST_DRIFT, 6.0, 0.3, P_REL)
    assert rel.frame == "relative"
    assert_pose(rel.pose, REL_X, REL_Y, -0.1)
    assert rel.d == dec.d and rel.c == dec.c
    # The vehicle composes the relative pose onto its estimate at the basis time stamp.
    assert_pose(EST_DRIFT.compose(rel.pose), *GLOBAL_DRIFT)
    assert_pose(C_PRIME.compose(rel.pose), 9.8, 0.0, 0.0)


def test_straight_clipped_at_track_end():
    dec = decide_reference(STRAIGHT, Pose2(16.0, -0.3, 0.0), Pose2(16.0, -0.3, 0.0), 6.0, 0.3, P)
    assert dec.lookahead_m == pytest.approx(7.8, abs=1e-12)  # L itself is not clipped
    assert dec.s_d_m == STRAIGHT.length_m == pytest.approx(20.0, abs=1e-9)
    assert_pose(dec.d, 20.0, 0.0, 0.0)
    assert_pose(dec.pose, 20.0, 0.0, 0.0)


# --- default track: region A's R = 15 m arc ------------------------------------------------

# Region A: straight 10 m, then a left arc R = 15 m, 90°, with 3 m clothoids: the
# constant-radius part spans s ∈ [13, 33.56]. Car at s = 15 on the centre line, V = 6,
# τ = 0.3 ⇒ D at s = 22.8; θ = 7.8/15 = 0.52 rad ⇒ P_{C′}^D = (R sin θ, R(1 − cos θ), θ).
ARC_REL = (7.4532020676560515, 1.982712304835252, 0.52)


def test_arc_on_centre_line():
    cp = on_track(15.0)
    assert TRACK.project(cp.x_m, cp.y_m).region == "A"
    assert TRACK.curvature_1pm[np.searchsorted(TRACK.s_m, 22.8)] == pytest.approx(1 / 15)
    dec = decide_reference(TRACK, cp, cp, 6.0, 0.3, P)
    assert dec.c.s_m == pytest.approx(15.0, abs=1e-6)
    assert dec.c.dy_m == pytest.approx(0.0, abs=1e-4)
    assert dec.s_d_m == pytest.approx(22.8, abs=1e-6)
    back = TRACK.project(dec.d.x_m, dec.d.y_m, dec.c.index)
    assert back.dy_m == pytest.approx(0.0, abs=1e-4)  # chord sagitta κΔs²/8 < 1e-4 m
    assert back.s_m - dec.c.s_m == pytest.approx(7.8, abs=1e-4)
    assert back.region == "A"
    # Relative pose against the analytic circle; tolerance: the 0.1 m chord interpolation.
    rel = decide_reference(TRACK, cp, cp, 6.0, 0.3, P_REL).pose
    assert_pose(rel, *ARC_REL, tol=2e-4)
    assert_pose(dec.pose, dec.d.x_m, dec.d.y_m, dec.d.yaw_rad, tol=1e-9)
    assert dec.d.yaw_rad == pytest.approx(dec.c.heading_rad + 0.52, abs=1e-6)


def test_arc_drifted_estimate_relative_equals_global():
    cp = on_track(15.0)
    est = cp.compose(Pose2(0.4, -0.7, -0.05))
    glob = decide_reference(TRACK, cp, est, 6.0, 0.3, P).pose
    rel = decide_reference(TRACK, cp, est, 6.0, 0.3, P_REL).pose
    same_pose_mod_2pi(est.compose(rel), glob, tol=1e-12)
    # X̂_Ref relative to the estimate is the same correction term as D relative to C′.
    same_pose_mod_2pi(glob.relative_to(est), rel, tol=1e-9)


def test_whole_track_centre_line_headings_continuous_and_clipped():
    s_all = np.arange(0.0, TRACK.length_m, 0.5)
    hint, prev = None, None
    for s in s_all:
        cp = on_track(float(s))
        dec = decide_reference(TRACK, cp, cp, 6.0, 0.3, P, hint)
        hint = dec.c.index
        assert dec.s_d_m == pytest.approx(min(s + 7.8, TRACK.length_m), abs=1e-4)
        # eq. humanPerfectStates, heading on the track's unwrapped branch.
        assert_pose(dec.pose, dec.d.x_m, dec.d.y_m, dec.d.yaw_rad, tol=1e-9)
        if prev is not None:
            # 0.5 m steps: |Δψ_D| ≤ κ_max·Δs = 0.125 · 0.5; no 2π jumps anywhere.
            assert abs(dec.d.yaw_rad - prev.d.yaw_rad) < 0.065
            assert abs(dec.pose.yaw_rad - prev.pose.yaw_rad) < 0.065
        prev = dec
    assert prev.s_d_m == TRACK.length_m  # the last ones are clipped at the end
    assert_pose(prev.d, *on_track(TRACK.length_m).to_array())


def test_unwrapped_estimated_heading_branch_is_kept():
    cp = on_track(15.0)
    est = Pose2(cp.x_m, cp.y_m, cp.yaw_rad + 2 * math.pi)  # vehicle heading after one spin
    dec = decide_reference(TRACK, cp, est, 6.0, 0.3, P)
    assert_pose(dec.pose, dec.d.x_m, dec.d.y_m, dec.d.yaw_rad + 2 * math.pi, tol=1e-9)


# --- pose algebra -------------------------------------------------------------------------

coord = st.floats(-1e3, 1e3, allow_nan=False)
yaw = st.floats(-20.0, 20.0, allow_nan=False)  # unwrapped headings, several turns
poses = st.builds(Pose2, coord, coord, yaw)


@settings(max_examples=200, deadline=None)
@given(poses)
def test_compose_with_inverse_is_identity(p):
    same_pose_mod_2pi(p.compose(p.inverse()), Pose2.identity())
    same_pose_mod_2pi(p.inverse().compose(p), Pose2.identity())
    assert -math.pi < p.inverse().yaw_rad <= math.pi
    same_pose_mod_2pi(p.inverse().inverse(), p)


@settings(max_examples=200, deadline=None)
@given(poses, poses)
def test_relative_to_and_compose_round_trip(a, b):
    rel = b.relative_to(a)
    assert -math.pi < rel.yaw_rad <= math.pi
    back = a.compose(rel)
    same_pose_mod_2pi(back, b)
    # compose keeps a's branch: the yaw is a.yaw + wrapped difference, not re-wrapped.
    assert back.yaw_rad == a.yaw_rad + rel.yaw_rad
    same_pose_mod_2pi(a.compose(b).relative_to(a), b)
    same_pose_mod_2pi(rel, a.inverse().compose(b))
    assert b.relative_to(b) == Pose2.identity()


@settings(max_examples=200, deadline=None)
@given(poses, poses, poses)
def test_compose_associative_and_matches_matrices(a, b, c):
    left, right = a.compose(b).compose(c), a.compose(b.compose(c))
    assert left.x_m == pytest.approx(right.x_m, abs=1e-8)
    assert left.y_m == pytest.approx(right.y_m, abs=1e-8)
    assert left.yaw_rad == pytest.approx(right.yaw_rad, abs=1e-12)
    # Equivalence with the homogeneous-matrix product.
    np.testing.assert_allclose(matrix(a.compose(b)), matrix(a) @ matrix(b), atol=1e-9)


def test_pose_hand_numbers_and_unwrapped_compose():
    a = Pose2(1.0, 2.0, math.pi / 2)
    assert_pose(a.compose(Pose2(3.0, 0.0, 0.0)), 1.0, 5.0, math.pi / 2, tol=1e-12)
    assert_pose(a.inverse(), -2.0, 1.0, -math.pi / 2, tol=1e-12)
    assert_pose(Pose2(4.0, 2.0, 0.0).relative_to(a), 0.0, -3.0, -math.pi / 2, tol=1e-12)
    # An unwrapped parent yaw survives composition.
    assert Pose2(0.0, 0.0, 7.0).compose(Pose2(1.0, 0.0, 0.1)).yaw_rad == pytest.approx(7.1)
    # Relative yaw results are wrapped.
    assert Pose2(0.0, 0.0, 7.0).relative_to(Pose2.identity()).yaw_rad == pytest.approx(
        7.0 - 2 * math.pi)


def test_wrap_angle_edges():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(0.1 + 4 * math.pi) == pytest.approx(0.1, abs=1e-14)
    assert wrap_angle(-0.1 - 6 * math.pi) == pytest.approx(-0.1, abs=1e-14)
    assert wrap_angle(1.234) == 1.234  # inside the range: bit-identical
    arr = wrap_angle(np.array([math.pi, -math.pi, 0.1 + 4 * math.pi, -7.0]))
    np.testing.assert_allclose(arr, [math.pi, math.pi, 0.1, -7.0 + 2 * math.pi], atol=1e-13)
    assert wrap_angle(np.array([-1e-300]))[0] > -math.pi  # mod(π + tiny, 2π) edge


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_properties(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert k == pytest.approx(round(k), abs=1e-9)
    assert wrap_angle(w) == w
    w_arr = float(wrap_angle(np.array([a]))[0])  # array path: same angle (±π may differ)
    assert -math.pi < w_arr <= math.pi
    assert abs(math.remainder(w_arr - w, 2 * math.pi)) < 1e-9


def test_pose_arrays_and_validation():
    p = Pose2(1.5, -2.0, 7.0)
    np.testing.assert_array_equal(p.to_array(), [1.5, -2.0, 7.0])
    assert Pose2.from_array(p.to_array()) == p
    assert isinstance(Pose2(np.float64(1.0), 2, 3).x_m, float)
    with pytest.raises(ValueError, match="shape"):
        Pose2.from_array([1.0, 2.0])
    for kw in ("x_m", "y_m", "yaw_rad"):
        args = {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, kw: math.nan}
        with pytest.raises(ValueError, match=f"Pose2.{kw}"):
            Pose2(**args)
    with pytest.raises(ValueError, match="Pose2.x_m"):
        Pose2("1", 0.0, 0.0)
    with pytest.raises(ValueError, match="Pose2.yaw_rad"):
        Pose2(0.0, 0.0, -math.inf)
    assert Pose2(1e308, 1e308, 0.0).y_m == 1e308  # finite, though the sum overflows


# --- round trip ---------------------------------------------------------------------------


def test_round_trip_from_echo_hand_computed():
    # Uplink message sent at 4.60 s, applied by the vehicle, held 0.10 s until this state
    # was sent; the operator processes the state at 5.00 s: τ = 0.40 − 0.10 = 0.30 s.
    assert round_trip_from_echo(5_000_000, 4_600_000, 100_000, 0.5) == pytest.approx(0.3, abs=1e-12)
    assert round_trip_from_echo(2_033_333, 1_733_333, 0, 0.5) == pytest.approx(0.3, abs=1e-12)
    assert round_trip_from_echo(5_000_000, 4_600_000, 400_000, 0.5) == 0.0  # zero is valid


def test_round_trip_from_echo_fallbacks():
    assert round_trip_from_echo(5_000_000, 0, 0, 0.25) == 0.25  # nothing echoed yet
    assert round_trip_from_echo(5_000_000, 4_900_000, 200_000, 0.25) == 0.25  # negative
    assert round_trip_from_echo(4_000_000, 4_600_000, 0, 0.25) == 0.25  # clock fault
    assert round_trip_from_echo(math.nan, 4_600_000, 0, 0.25) == 0.25
    assert math.isnan(round_trip_from_echo(5_000_000, 0, 0, math.nan))


def test_round_trip_filter():
    f = RoundTripFilter(time_constant_s=0.5)
    assert RoundTripFilter.value(None, 0.3) == 0.3
    assert f.update(None, None, 0) is None
    assert f.update(None, math.nan, 0) is None
    e = f.update(None, 0.3, 1_000_000)
    assert e == RoundTripEstimate(0.3, 1_000_000)
    # Δt = T ⇒ α = 1 − e⁻¹ = 0.63212: 0.3 + 0.63212·(0.5 − 0.3) = 0.426424.
    e2 = f.update(e, 0.5, 1_500_000)
    assert e2.round_trip_s == pytest.approx(0.4264241117657115, abs=1e-12)
    assert e2.t_us == 1_500_000
    assert f.value(e2, 9.0) == e2.round_trip_s
    # Missing or invalid measurements leave the estimate unchanged.
    assert f.update(e2, None, 2_000_000) is e2
    assert f.update(e2, -0.1, 2_000_000) is e2
    assert f.update(e2, math.inf, 2_000_000) is e2
    # Time going backwards: no weight, time kept.
    assert f.update(e2, 5.0, 1_000_000) == e2
    # A constant measurement is a fixed point; a step is followed to 95 % after 3·T.
    e3 = e2
    for k in range(1, 46):  # 45 states at 30 Hz ≈ 1.5 s = 3·T
        e3 = f.update(e3, 0.8, 1_500_000 + round(k * 1e6 / 30))
    assert e3.round_trip_s == pytest.approx(0.8 - (0.8 - e2.round_trip_s) * math.exp(-3), abs=1e-9)


# --- validation ---------------------------------------------------------------------------


@pytest.mark.parametrize("kw, match", [
    ({"horizon_s": 0.0}, "HumanModelParams.horizon_s"),
    ({"horizon_s": math.inf}, "HumanModelParams.horizon_s"),
    ({"l_front_m": -1.3}, "HumanModelParams.l_front_m"),
    ({"l_front_m": math.nan}, "HumanModelParams.l_front_m"),
    ({"frame": "ego"}, "HumanModelParams.frame"),
])
def test_params_validation_names_field(kw, match):
    with pytest.raises(ValueError, match=match):
        HumanModelParams(**kw)


def test_other_validation_names_field():
    with pytest.raises(ValueError, match="RoundTripFilter.time_constant_s"):
        RoundTripFilter(time_constant_s=0.0)
    with pytest.raises(ValueError, match="speed_mps"):
        lookahead_distance(math.nan, 0.3, P)
    with pytest.raises(ValueError, match="round_trip_s"):
        lookahead_distance(6.0, math.inf, P)
