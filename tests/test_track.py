"""Tests of common.track: the default course, projection, the file format and the CLI."""

from __future__ import annotations

import copy
import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

import common.track as track_mod
from common.track import Track

TRACK = Track.default()
DATA = Path(track_mod.__file__).parent / "data"


def region(name: str, tr: Track = TRACK):
    return next(r for r in tr.regions if r.name == name)


def left_normal(heading):
    return -np.sin(heading), np.cos(heading)


# --- the default (paper) track -------------------------------------------------------------


def test_default_length_and_regions():
    assert TRACK.length_m == pytest.approx(438.0, abs=1.0)
    assert [r.name for r in TRACK.regions] == list("ABCDEFGH")
    assert TRACK.regions[0].s_start_m == 0.0
    assert TRACK.regions[-1].s_end_m == TRACK.length_m
    for a, b in zip(TRACK.regions[:-1], TRACK.regions[1:], strict=True):
        assert a.s_end_m == b.s_start_m
        assert b.s_end_m > b.s_start_m
    mu = {r.name: r.mu for r in TRACK.regions}
    assert mu == {"A": 1.0, "B": 0.7, "C": 1.0, "D": 0.5, "E": 1.0, "F": 1.0, "G": 0.33, "H": 1.0}
    assert region("C").s_end_m - region("C").s_start_m == pytest.approx(125.0, abs=1e-9)


def test_samples_spacing_and_heading_continuity():
    ds = np.diff(TRACK.s_m)
    assert ds.max() <= 0.1 + 1e-12 and ds.min() > 0.05
    dh = np.diff(TRACK.heading_rad)
    assert np.abs(dh).max() < 0.013  # κ_max·Δs = 0.125 · 0.1
    # Heading is ∫κ ds (trapezoid of the stored curvature) and never wrapped.
    k = TRACK.curvature_1pm
    np.testing.assert_allclose(dh, 0.5 * (k[1:] + k[:-1]) * ds, atol=2e-5)
    # Net turn: +90 (A) −90 (B) +90 (D) −180 (G) = −90°.
    assert TRACK.heading_rad[-1] == pytest.approx(-math.pi / 2, abs=1e-9)
    # Position is ∫(cos ψ, sin ψ) ds.
    dx, dy = np.diff(TRACK.x_m), np.diff(TRACK.y_m)
    np.testing.assert_allclose(np.hypot(dx, dy), ds, rtol=2e-5)


def test_arrays_read_only():
    with pytest.raises(ValueError):
        TRACK.x_m[0] = 1.0


def _plateau_length(kappa: np.ndarray, s: np.ndarray, value: float) -> float:
    on = np.isclose(kappa, value, rtol=1e-9)
    return float(s[on][-1] - s[on][0])


@pytest.mark.parametrize(("name", "radius", "angle"), [("A", 15.0, 90.0), ("B", -8.0, -90.0),
                                                       ("D", 10.0, 90.0), ("G", -15.0, -180.0)])
def test_corner_curvature(name, radius, angle):
    r = region(name)
    m = (TRACK.s_m >= r.s_start_m) & (TRACK.s_m <= r.s_end_m)
    k, s = TRACK.curvature_1pm[m], TRACK.s_m[m]
    extreme = k.max() if radius > 0 else k.min()
    assert extreme == pytest.approx(1.0 / radius, rel=1e-12)
    # Constant-radius part: R·(|angle| − 2 clothoid angles of T/(2R)), T = 3 m.
    expected = abs(radius) * math.radians(abs(angle)) - 3.0
    assert _plateau_length(k, s, 1.0 / radius) == pytest.approx(expected, abs=0.11)
    turn = np.interp(r.s_end_m, TRACK.s_m, TRACK.heading_rad) - np.interp(
        r.s_start_m, TRACK.s_m, TRACK.heading_rad)
    assert turn == pytest.approx(math.radians(angle), abs=1e-12)


def test_double_lane_change_offsets_exact():
    c0 = region("C").s_start_m
    # sections 15 / 14.75 / 25 / 14.75 / 55.5 m (issue 14: short enough to bind the rate limit)
    x, y, h, k = TRACK.pose_at(np.array([c0, c0 + 15, c0 + 29.75, c0 + 54.75, c0 + 69.5,
                                         c0 + 125]))
    np.testing.assert_allclose(h, 0.0, atol=1e-12)  # C runs along +x
    np.testing.assert_allclose(k, 0.0, atol=1e-12)  # κ = 0 at lane-change ends
    assert y[2] - y[1] == pytest.approx(3.5, abs=1e-9)
    assert y[3] - y[2] == pytest.approx(0.0, abs=1e-12)
    assert y[4] - y[3] == pytest.approx(-3.5, abs=1e-9)
    assert y[5] == pytest.approx(y[0], abs=1e-9)
    # κ = K sin(2πs/L), K 2.5 % above the small-angle value 2π·offset/L² (peak heading 28°)
    k_peak = np.max(TRACK.curvature_1pm[(TRACK.s_m > c0 + 15) & (TRACK.s_m < c0 + 29.75)])
    assert k_peak == pytest.approx(2 * math.pi * 3.5 / 14.75**2, rel=0.03)


def test_lane_change_amplitude_is_the_root_of_sin_a_j0_a():
    """The closed-form J0 series and Newton's root against scipy (an independent reference)."""
    from scipy.special import j0, j1

    a = np.linspace(0.0, 1.0, 201)
    got = np.array([track_mod._bessel_j(v) for v in a])
    np.testing.assert_allclose(got[:, 0], j0(a), rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[:, 1], j1(a), rtol=0, atol=1e-15)
    for ratio in (1e-6, 0.01, 3.5 / 30, 3.5 / 25, 0.3, 0.45, 0.49):
        amp = track_mod._lane_change_amplitude(ratio)
        assert 0.0 < amp < 0.75
        assert math.sin(amp) * j0(amp) == pytest.approx(ratio, rel=0, abs=2e-16)


def test_nearest_sample_matches_a_kd_tree():
    rng = np.random.default_rng(3)
    qx = rng.uniform(TRACK.x_m.min() - 20, TRACK.x_m.max() + 20, 3000)
    qy = rng.uniform(TRACK.y_m.min() - 20, TRACK.y_m.max() + 20, 3000)
    tree = cKDTree(np.column_stack((TRACK.x_m, TRACK.y_m)))
    np.testing.assert_array_equal(TRACK.nearest_sample(qx, qy), tree.query(
        np.column_stack((qx, qy)))[1])
    assert TRACK.nearest_sample(TRACK.x_m[17], TRACK.y_m[17]).tolist() == [17]
    assert TRACK.nearest_sample([], []).shape == (0,)


def test_slalom_cones():
    cones = TRACK.cones_xy_m
    assert cones.shape == (7, 2)
    gaps = np.hypot(*np.diff(cones, axis=0).T)
    np.testing.assert_allclose(gaps, 13.580, atol=2e-3)  # weaves of 14.25 m arc length
    s, dy, _ = TRACK.project_many(cones[:, 0], cones[:, 1])
    np.testing.assert_allclose(np.abs(dy), 1.75, atol=1e-3)
    assert np.all(np.sign(dy) == [1, -1, 1, -1, 1, -1, 1])
    assert np.all(TRACK.region_index(s) == 7)


def test_wind_at_gust_centres():
    for name, kph, side in (("E", 60.0, "left"), ("F", 80.0, "right")):
        g = next(g for g in TRACK.gusts if g.region == name)
        r = region(name)
        assert g.s_center_m == pytest.approx(0.5 * (r.s_start_m + r.s_end_m))
        wx, wy = TRACK.wind_at(g.s_center_m)
        # The other gust is one region length away: exp(−L/8) of its peak, opposite direction.
        other = next(o for o in TRACK.gusts if o is not g)
        leak = other.peak_speed_mps * math.exp(-abs(other.s_center_m - g.s_center_m) / 8.0)
        assert math.hypot(wx, wy) == pytest.approx(kph / 3.6 - leak, abs=1e-9)
        _, _, h, _ = TRACK.pose_at(g.s_center_m)
        nx, ny = left_normal(h)
        lateral = wx * nx + wy * ny
        along = wx * math.cos(h) + wy * math.sin(h)
        assert along == pytest.approx(0.0, abs=1e-9)
        # From the right = blowing towards the left (+normal), and vice versa.
        assert lateral == pytest.approx((1 if side == "right" else -1) * math.hypot(wx, wy))


def test_wind_far_from_gusts_is_zero():
    s = np.array([0.0, 50.0, 150.0, 400.0, 438.0])
    wx, wy = TRACK.wind_at(s)
    assert wx.shape == s.shape
    assert np.hypot(wx, wy).max() < 1e-3


def test_region_queries_vectorised():
    s = np.array([-1.0, 0.0, 41.0, 42.0, 288.0, 289.0, TRACK.length_m, TRACK.length_m + 1])
    np.testing.assert_array_equal(TRACK.region_index(s), [-1, 0, 0, 1, 5, 6, 7, -1])
    np.testing.assert_allclose(TRACK.mu_at(s), [1.0, 1.0, 1.0, 0.7, 1.0, 0.33, 1.0, 1.0])
    assert TRACK.mu_at(200.0) == 0.5 and isinstance(TRACK.mu_at(200.0), float)
    assert TRACK.region_at(region("G").s_start_m).name == "G"
    assert TRACK.region_at(1e6).name == "H"


def test_course_clear_of_itself():
    idx = TRACK.region_index(TRACK.s_m)
    pts = np.column_stack((TRACK.x_m, TRACK.y_m))
    gaps = []
    for i in range(len(TRACK.regions)):
        for j in range(i + 2, len(TRACK.regions)):
            gaps.append(cKDTree(pts[idx == j]).query(pts[idx == i])[0].min())
    assert min(gaps) > 17.0


# --- projection ------------------------------------------------------------------------------

S_INNER = st.floats(1.0, TRACK.length_m - 1.0)
D_SAFE = st.floats(-0.5 * TRACK.min_radius_m, 0.5 * TRACK.min_radius_m)


@settings(max_examples=300, deadline=None)
@given(S_INNER, D_SAFE)
def test_projection_inverts_offset(s, d):
    x, y, h, k = TRACK.pose_at(s)
    nx, ny = left_normal(h)
    p = TRACK.project(x + d * nx, y + d * ny)
    assert p.s_m == pytest.approx(s, abs=1e-5)
    assert p.dy_m == pytest.approx(d, abs=1e-6)
    assert (p.x_m, p.y_m) == pytest.approx((x, y), abs=1e-5)
    assert p.heading_rad == pytest.approx(h, abs=1e-6)
    assert p.curvature_1pm == pytest.approx(k, abs=1e-5)
    assert p.region == TRACK.region_at(p.s_m).name
    assert TRACK.s_m[p.index] <= p.s_m <= TRACK.s_m[p.index + 1]


@settings(max_examples=200, deadline=None)
@given(S_INNER, D_SAFE, st.integers(-40, 40))
def test_projection_hint_matches_global(s, d, shift):
    x, y, h, _ = TRACK.pose_at(s)
    nx, ny = left_normal(h)
    q = (x + d * nx, y + d * ny)
    p = TRACK.project(*q)
    assert TRACK.project(*q, hint=p.index) == p
    assert TRACK.project(*q, hint=max(0, p.index + shift)) == p
    assert TRACK.project(*q, hint=0) == p  # a wrong hint falls back to the global search


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, TRACK.length_m))
def test_point_on_centre_line_has_zero_offset(s):
    x, y, _, _ = TRACK.pose_at(s)
    p = TRACK.project(x, y)
    assert p.dy_m == pytest.approx(0.0, abs=1e-9)
    assert p.s_m == pytest.approx(s, abs=1e-6)


def test_project_many_agrees_with_project():
    rng = np.random.default_rng(7)
    s = rng.uniform(0.0, TRACK.length_m, 500)
    d = rng.uniform(-6.0, 6.0, 500)
    x, y, h, _ = TRACK.pose_at(s)
    nx, ny = left_normal(h)
    qx = np.concatenate((x + d * nx, [-5.0, 300.0, 100.0]))  # + off-track points
    qy = np.concatenate((y + d * ny, [-5.0, 300.0, 60.0]))
    s_many, dy_many, idx_many = TRACK.project_many(qx, qy)
    single = [TRACK.project(a, b) for a, b in zip(qx, qy, strict=True)]
    np.testing.assert_allclose(s_many, [p.s_m for p in single], atol=1e-9)
    np.testing.assert_allclose(dy_many, [p.dy_m for p in single], atol=1e-9)
    np.testing.assert_array_equal(idx_many, [p.index for p in single])


def test_projection_beyond_the_ends():
    p = TRACK.project(-3.0, 2.0)  # behind the start (heading +x)
    assert p.s_m == 0.0 and p.dy_m == pytest.approx(2.0) and p.index == 0
    x, y, h, _ = TRACK.pose_at(TRACK.length_m)
    p = TRACK.project(x + 4 * math.cos(h), y + 4 * math.sin(h))
    assert p.s_m == TRACK.length_m and p.dy_m == pytest.approx(0.0, abs=1e-9)
    assert TRACK.project(p.x_m, p.y_m, hint=10**6) == TRACK.project(p.x_m, p.y_m, hint=-5)
    with pytest.raises(ValueError, match="non-finite"):
        TRACK.project(math.nan, 0.0)
    for bad in ((math.nan, 0.0), (0.0, math.inf), (-math.inf, 1.0)):  # near a hint too
        with pytest.raises(ValueError, match="non-finite"):
            TRACK.project(*bad, hint=100)


def _doc(regions: str, segments: str, extra: str = "") -> dict:
    return tomllib.loads(f'name = "t"\n{regions}\n{segments}\n{extra}')


ARC_TRACK = """
[start]
x_m = 0.0

[region.A]
mu = 1.0
manoeuvre = "approach"

[region.B]
mu = 0.5

[[segment]]
region = "A"
type = "straight"
length_m = 10.0

[[segment]]
region = "B"
type = "arc"
radius_m = 20.0
angle_deg = 90.0

[[gust]]
region = "B"
peak_speed_mps = 10.0
decay_length_m = 5.0
toward_deg = 45.0
"""


def test_analytic_arc_projection():
    tr = Track.from_dict(tomllib.loads(ARC_TRACK))
    # Left arc R = 20 from (10, 0): centre (10, 20). A point at radius r and polar angle φ
    # (from the −y axis) projects to s = 10 + 20φ, dy = 20 − r (chord sagitta ≤ 6e-5 m).
    rng = np.random.default_rng(3)
    for phi, r in zip(rng.uniform(0.05, 1.5, 50), rng.uniform(12.0, 28.0, 50), strict=True):
        p = tr.project(10 + r * math.sin(phi), 20 - r * math.cos(phi))
        assert p.s_m == pytest.approx(10 + 20 * phi, abs=2e-5)
        assert p.dy_m == pytest.approx(20 - r, abs=1e-4)
        assert p.curvature_1pm == pytest.approx(1 / 20) and p.region == "B"


# --- file format -----------------------------------------------------------------------------


def test_small_track_geometry_and_file_round_trip(tmp_path):
    d = tomllib.loads(ARC_TRACK)
    tr = Track.from_dict(d)
    assert tr.length_m == pytest.approx(10 + 10 * math.pi, abs=1e-12)
    x, y, h, k = tr.pose_at(np.array([0.0, 10.0, tr.length_m]))
    np.testing.assert_allclose(x, [0, 10, 30], atol=1e-7)
    np.testing.assert_allclose(y, [0, 0, 20], atol=1e-7)
    np.testing.assert_allclose(h, [0, 0, math.pi / 2], atol=1e-12)
    assert [(r.name, r.s_start_m, r.mu, r.manoeuvre) for r in tr.regions] == [
        ("A", 0.0, 1.0, "approach"), ("B", 10.0, 0.5, "")]
    g = tr.gusts[0]
    assert g.s_center_m == pytest.approx(10 + 5 * math.pi)
    assert g.toward_rad == pytest.approx(math.pi / 4)
    w = np.hypot(*tr.wind_at(np.array([g.s_center_m, g.s_center_m + 5.0, g.s_center_m - 10])))
    np.testing.assert_allclose(w, [10.0, 10 / math.e, 10 / math.e**2], rtol=1e-12)
    # Same document through a file.
    path = tmp_path / "arc.toml"
    path.write_text('name = "t"\n' + ARC_TRACK)
    tf = Track.from_file(path)
    for field in ("s_m", "x_m", "y_m", "heading_rad", "curvature_1pm"):
        np.testing.assert_array_equal(getattr(tf, field), getattr(tr, field))
    assert tf.regions == tr.regions and tf.gusts == tr.gusts and tf.name == "t"
    assert d == tomllib.loads(ARC_TRACK)  # the input document is not modified


def test_transition_arc_and_start_pose():
    d = tomllib.loads(ARC_TRACK)
    d["segment"][1]["transition_m"] = 4.0
    d["start"] = {"x_m": 1.0, "y_m": 2.0, "heading_deg": 90.0}
    tr = Track.from_dict(d)
    assert tr.length_m == pytest.approx(10 + 10 * math.pi + 4.0, abs=1e-12)
    assert (tr.x_m[0], tr.y_m[0], tr.heading_rad[0]) == pytest.approx((1, 2, math.pi / 2))
    assert tr.heading_rad[-1] == pytest.approx(math.pi, abs=1e-12)
    assert np.abs(np.diff(tr.curvature_1pm)).max() < 1.01 * 0.1 / (20 * 4.0)  # no κ jump


def test_slalom_and_lane_change_segments():
    tr = Track.from_dict(_doc("[region.A]\nmu = 1.0", """
[[segment]]
region = "A"
type = "lane_change"
length_m = 20.0
offset_m = -2.0

[[segment]]
region = "A"
type = "slalom"
cones = 4
spacing_m = 10.0
offset_m = 1.0
"""))
    x, y, h, k = tr.pose_at(np.array([20.0, 30.0, 40.0, 50.0]))
    np.testing.assert_allclose(y, [-2.0, -1.0, -2.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(h, 0.0, atol=1e-12)
    np.testing.assert_allclose(tr.cones_xy_m[:, 1], [-1.5, -1.5, -1.5, -1.5], atol=1e-9)
    assert tr.length_m == pytest.approx(50.0, abs=1e-12)


def test_documented_example_loads():
    text = (DATA / "TRACK_FORMAT.md").read_text()
    example = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    tr = Track.from_dict(tomllib.loads(example))
    assert [r.name for r in tr.regions] == ["A", "B"] and len(tr.cones_xy_m) == 4
    assert tr.gusts[0].peak_speed_mps == pytest.approx(50 / 3.6)


def _mutate(path: str, value, base: str = ARC_TRACK) -> dict:
    d = tomllib.loads(base)
    keys = path.split("/")
    node = d
    for key in keys[:-1]:
        node = node[int(key)] if isinstance(node, list) else node[key]
    if value is _DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return d


_DELETE = object()


@pytest.mark.parametrize(("path", "value", "message"), [
    ("segment/1/type", "spiral", "segment[1].type: unknown segment type 'spiral'"),
    ("segment/0/length_m", -1.0, "segment[0].length_m must be > 0"),
    ("segment/0/length_m", "10", "segment[0].length_m must be a finite number"),
    ("segment/1/radius_m", _DELETE, "segment[1].radius_m is required"),
    ("segment/1/angle_deg", 0.0, "segment[1].angle_deg must be non-zero"),
    ("segment/1/transition_m", 40.0, "segment[1].transition_m"),
    ("segment/0/lenght_m", 3.0, "segment[0]: unknown field(s) lenght_m"),
    ("segment/0/region", "Z", "segment[0].region: unknown region 'Z'"),
    ("region/A/mu", 0.0, "region.A.mu must be in (0, 1.5]"),
    ("region/B/mu", 1.6, "region.B.mu must be in (0, 1.5]"),
    ("region/C", {"mu": 1.0}, "region.C: no [[segment]] belongs"),
    ("gust/0/region", "Q", "gust[0].region: unknown region 'Q'"),
    ("gust/0/peak_speed_kph", 3.0, "exactly one of peak_speed_kph, peak_speed_mps"),
    ("gust/0/decay_length_m", 0.0, "gust[0].decay_length_m must be > 0"),
    ("gust/0/from", "left", "exactly one of from, toward_deg"),
    ("gust/0/at_m", 100.0, "gust[0].at_m must be in [0, 31.416]"),
    ("start/heading_rad", 1.0, "start: unknown field(s) heading_rad"),
    ("format_version", 2, "track.format_version must be 1"),
    ("colour", "red", "track: unknown field(s) colour"),
])
def test_validation_names_the_field(path, value, message):
    d = _mutate(path, value)
    with pytest.raises(ValueError) as err:
        Track.from_dict(d)
    assert message in str(err.value)


def test_validation_region_order_and_contiguity():
    d = tomllib.loads(ARC_TRACK)
    d["segment"].append(copy.deepcopy(d["segment"][0]))  # A, B, A
    with pytest.raises(ValueError, match="regions not contiguous"):
        Track.from_dict(d)
    d = tomllib.loads(ARC_TRACK)
    d["region"] = {"B": d["region"]["B"], "A": d["region"]["A"]}  # tables in order B, A
    with pytest.raises(ValueError, match="region order"):
        Track.from_dict(d)


@pytest.mark.parametrize(("segment", "message"), [
    ({"type": "lane_change", "length_m": 10.0, "offset_m": 6.0}, "offset_m"),
    ({"type": "lane_change", "length_m": 10.0, "offset_m": 0.0}, "offset_m must be non-zero"),
    ({"type": "slalom", "cones": 1, "spacing_m": 10.0, "offset_m": 1.0}, "cones must be an int"),
    ({"type": "slalom", "cones": 2.5, "spacing_m": 10.0, "offset_m": 1.0}, "cones"),
    ({"type": "slalom", "cones": 3, "spacing_m": -1.0, "offset_m": 1.0}, "spacing_m"),
    ({"type": "arc", "radius_m": -5.0, "angle_deg": 90.0}, "segment[0].radius_m must be > 0"),
])
def test_validation_segment_parameters(segment, message):
    d = {"region": {"A": {"mu": 1.0}}, "segment": [{"region": "A", **segment}]}
    with pytest.raises(ValueError) as err:
        Track.from_dict(d)
    assert message in str(err.value)


def test_from_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        Track.from_file(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[region.A\nmu = 1")
    with pytest.raises(ValueError, match="not valid TOML"):
        Track.from_file(bad)
    bad.write_text('[region.A]\nmu = 2.0\n[[segment]]\nregion = "A"\ntype = "straight"\n'
                   "length_m = 1.0\n")
    with pytest.raises(ValueError, match=r"bad\.toml: region\.A\.mu"):
        Track.from_file(bad)


def test_default_file_is_the_embedded_track():
    tr = Track.from_file(DATA / "paper_track.toml")
    np.testing.assert_array_equal(tr.x_m, TRACK.x_m)
    assert tr.regions == TRACK.regions


# --- CLI -------------------------------------------------------------------------------------


@pytest.fixture
def cli():
    """tools.cli.main (a track command registers the track commands alone)."""
    import tools.cli

    return tools.cli.main


def test_cli_info_json(cli, capsys):
    assert cli(["track", "info", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["length_m"] == pytest.approx(TRACK.length_m, abs=1e-3)
    assert [r["name"] for r in out["regions"]] == list("ABCDEFGH")
    for r, ref in zip(out["regions"], TRACK.regions, strict=True):
        assert set(r) >= {"name", "s_start_m", "s_end_m", "mu"}
        assert (r["s_start_m"], r["s_end_m"], r["mu"]) == pytest.approx(
            (ref.s_start_m, ref.s_end_m, ref.mu), abs=1e-3)
    assert out["min_radius_m"] == pytest.approx(8.0)
    assert [g["peak_speed_kph"] for g in out["gusts"]] == pytest.approx([60.0, 80.0])


def test_cli_info_table_and_custom_track(cli, capsys, tmp_path):
    assert cli(["track", "info"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^G\s+288\.84\s+345\.46\s+56\.62\s+0\.33", out, re.M)
    path = tmp_path / "arc.toml"
    path.write_text(ARC_TRACK)
    assert cli(["track", "info", "--track", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["length_m"] == pytest.approx(10 + 10 * math.pi)


def test_cli_bad_track_file(cli, capsys, tmp_path):
    assert cli(["track", "info", "--track", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text(ARC_TRACK.replace('type = "arc"', 'type = "loop"'))
    assert cli(["track", "plot", str(tmp_path / "x.png"), "--track", str(bad)]) == 2
    assert "segment[1].type" in capsys.readouterr().err


def test_cli_plot_writes_png(cli, tmp_path):
    out = tmp_path / "track.png"
    assert cli(["track", "plot", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_wind_at_is_the_sum_of_the_gust_formula():
    s = np.array([0.0, 100.0, 250.3, TRACK.gusts[0].s_center_m, TRACK.length_m])
    wx = sum(g.peak_speed_mps * np.exp(-np.abs(s - g.s_center_m) / g.decay_length_m)
             * math.cos(g.toward_rad) for g in TRACK.gusts)
    wy = sum(g.peak_speed_mps * np.exp(-np.abs(s - g.s_center_m) / g.decay_length_m)
             * math.sin(g.toward_rad) for g in TRACK.gusts)
    got = TRACK.wind_at(s)
    np.testing.assert_allclose(got, (wx, wy), rtol=1e-12, atol=1e-15)
    for i, si in enumerate(s.tolist()):  # a scalar gets floats, the array's numbers
        w = TRACK.wind_at(si)
        assert all(type(v) is float for v in w)
        assert w == (got[0][i], got[1][i])


def _foot_reference(xs, ys, nxs, nys, qx, qy, k):
    """The foot-point formula (common.projection) written out in Python floats."""
    best = None
    for jj in range(k - 2, k + 2):
        x0, y0, x1, y1 = (float(v) for v in (xs[jj], ys[jj], xs[jj + 1], ys[jj + 1]))
        n0x, n0y, n1x, n1y = (float(v) for v in (nxs[jj], nys[jj], nxs[jj + 1], nys[jj + 1]))
        dpx, dpy, dnx, dny = x1 - x0, y1 - y0, n1x - n0x, n1y - n0y
        rx, ry = qx - x0, qy - y0
        a = dpx * dny - dpy * dnx
        b = dnx * ry - dny * rx - (n0x * dpy - n0y * dpx)
        c = n0x * ry - n0y * rx
        disc = b * b - 4 * a * c
        den = b + math.copysign(math.sqrt(max(disc, 0.0)), b)
        tt = -2 * c / den if den != 0 else math.nan
        valid = disc >= 0 and -1e-9 <= tt <= 1 + 1e-9
        tt = min(max(0.0 if math.isnan(tt) else tt, 0.0), 1.0)
        ex, ey = rx - tt * dpx, ry - tt * dpy
        score = ex * ex + ey * ey + (0.0 if valid else 1e12)
        if best is None or score < best[0]:
            mx, my = n0x + tt * dnx, n0y + tt * dny
            best = (score, jj, tt, (ex * mx + ey * my) / math.hypot(mx, my))
    return best[1:]


def test_foot_point_matches_its_formula_on_many_points():
    from common.projection import BLOCK, Out, foot_function

    rng = np.random.default_rng(3)
    xs, ys, nxs, nys = TRACK.x_m, TRACK.y_m, -np.sin(TRACK.heading_rad), np.cos(TRACK.heading_rad)
    cols = (TRACK.s_m, xs, ys, nxs, nys, TRACK.heading_rad, TRACK.curvature_1pm)
    fun = foot_function()
    for k in rng.integers(2, TRACK.s_m.size - 3, 200).tolist():
        qx = float(xs[k] + rng.normal(0, 1.0))
        qy = float(ys[k] + rng.normal(0, 1.0))
        rows = np.column_stack(cols)[k - 2:k - 2 + BLOCK].ravel()
        out = np.asarray(fun([qx, qy], rows, k, TRACK.s_m.size)).ravel()
        j, t, dy = _foot_reference(xs, ys, nxs, nys, qx, qy, k)
        assert out[Out.INDEX] == j and out[Out.K] == k and out[Out.OK] == 1
        assert out[Out.T] == pytest.approx(t, abs=1e-12)
        assert out[Out.DY] == pytest.approx(dy, abs=1e-12)  # hypot: libm's against Python's
        assert out[Out.S] == pytest.approx(TRACK.s_m[j] + t * (TRACK.s_m[j + 1] - TRACK.s_m[j]),
                                           abs=1e-12)


def test_projection_on_a_track_shorter_than_the_search_window():
    doc = _doc('[region.A]\nmu = 1.0', '[[segment]]\nregion = "A"\ntype = "straight"\n'
               'length_m = 0.25')
    tr = Track.from_dict(doc)
    assert tr.s_m.size < track_mod.LOCAL_WINDOW
    for qx, qy, s, dy in ((0.1, 0.5, 0.1, 0.5), (-1.0, -0.2, 0.0, -0.2), (3.0, 0.0, 0.25, 0.0)):
        for hint in (None, 0, 1, 2, 50):
            p = tr.project(qx, qy, hint)
            assert (p.s_m, p.dy_m, p.region) == (pytest.approx(s), pytest.approx(dy), "A")
        s_many, dy_many, _ = tr.project_many([qx], [qy])
        assert (s_many[0], dy_many[0]) == (pytest.approx(s), pytest.approx(dy))


def test_interpreted_projection_equals_the_compiled(monkeypatch):
    # without a C compiler CasADi's virtual machine evaluates the same graph
    doc = tomllib.loads(ARC_TRACK)
    compiled, interpreted = Track.from_dict(doc), Track.from_dict(copy.deepcopy(doc))
    monkeypatch.setenv("SRPT_NO_COMPILE", "1")
    rng = np.random.default_rng(5)
    hint = None
    for s in np.sort(rng.uniform(0.0, compiled.length_m, 50)).tolist():
        x, y, h, _ = compiled.pose_at(s)
        qx, qy = x + rng.normal(0, 1.0), y + rng.normal(0, 1.0)
        a = interpreted.project(qx, qy, hint)
        monkeypatch.delenv("SRPT_NO_COMPILE")
        b = compiled.project(qx, qy, hint)
        monkeypatch.setenv("SRPT_NO_COMPILE", "1")
        assert a.index == b.index and a.region == b.region
        np.testing.assert_allclose(a[:6], b[:6], rtol=0, atol=1e-12)
        hint = b.index


def test_scalar_pose_at_gives_np_interps_numbers():
    """A scalar gets floats, np.interp's numbers: random points, every sample, its
    neighbours, beyond both ends, ±inf and NaN."""
    s = TRACK.s_m
    rng = np.random.default_rng(3)
    qs = np.concatenate([rng.uniform(-5, TRACK.length_m + 5, 2000), s,
                         np.nextafter(s, np.inf), np.nextafter(s, -np.inf),
                         [-np.inf, np.inf, np.nan, -0.0]])
    cols = (TRACK.x_m, TRACK.y_m, TRACK.heading_rad, TRACK.curvature_1pm)
    for q in qs.tolist():
        got = TRACK.pose_at(q)
        want = [float(np.interp(q, s, c)) for c in cols]
        assert all(type(g) is float for g in got)
        assert np.array_equal(got, want, equal_nan=True), q
    assert TRACK.pose_at(3) == TRACK.pose_at(3.0)
    np.testing.assert_array_equal(np.array(TRACK.pose_at(qs)), [np.interp(qs, s, c) for c in cols])


def test_track_pickles_after_projection():
    import pickle

    tr = Track.from_dict(tomllib.loads(ARC_TRACK))
    p = tr.project(12.0, 1.0)
    back = pickle.loads(pickle.dumps(tr))
    assert back.project(12.0, 1.0) == p
    np.testing.assert_array_equal(back.s_m, tr.s_m)
