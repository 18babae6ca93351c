"""Centre-line CSV tracks (common/track_csv.py): the round trip through ``srpt track export``,
a noisy survey of a known course, laps on it, the road width and every malformed-file error."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.config import load_config
from common.road import off_road_summary
from common.track import Track
from common.track_csv import (
    MIN_RADIUS_M,
    SurveyedTrack,
    load_csv_track,
    local_tangent_plane,
    write_track_csv,
)
from tools import runner
from tools.cli import main

PAPER = Track.default()
EXAMPLE = Path(__file__).resolve().parents[1] / "common" / "data" / "survey_example.csv"
SIGMA_M = 0.03  #: survey noise of the noisy-course test, per axis


def compare(track: Track, ref: Track) -> dict[str, float]:
    """Errors of ``track``'s samples against the course ``ref``: position (distance to its
    centre line), heading and curvature at the foot point."""
    s, dy, _ = ref.project_many(track.x_m, track.y_m)
    dh = np.angle(np.exp(1j * (track.heading_rad - np.interp(s, ref.s_m, ref.heading_rad))))
    dk = track.curvature_1pm - np.interp(s, ref.s_m, ref.curvature_1pm)
    rms = lambda a: float(np.sqrt(np.mean(a * a)))  # noqa: E731
    return {"pos_rms": rms(dy), "pos_max": float(np.max(np.abs(dy))),
            "head_rms_deg": math.degrees(rms(dh)), "head_max_deg": math.degrees(np.max(np.abs(dh))),
            "k_rms": rms(dk), "k_max": float(np.max(np.abs(dk)))}


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The paper course exported at 1 m, and the same points with N(0, SIGMA_M²) noise."""
    tmp = tmp_path_factory.mktemp("csv")
    clean = tmp / "paper.csv"
    write_track_csv(PAPER, clean, 1.0)
    lines = clean.read_text().splitlines()
    rng = np.random.default_rng(16)
    out = [lines[1]]
    for line in lines[2:]:
        x, y, *rest = line.split(",")
        nx, ny = float(x) + rng.normal(0, SIGMA_M), float(y) + rng.normal(0, SIGMA_M)
        out.append(",".join([f"{nx:.4f}", f"{ny:.4f}", *rest]))
    noisy = write(tmp / "paper_noisy.csv", "\n".join(out) + "\n")
    return clean, noisy


# --- round trip and noisy survey --------------------------------------------------------------


def test_export_round_trip_gives_back_the_toml_course(files, tmp_path):
    clean, _ = files
    track = Track.from_file(clean)  # the .csv dispatch
    assert isinstance(track, SurveyedTrack) and track.name == "paper"
    e = compare(track, PAPER)
    # measured: 0.15 mm, 0.018°, 0.0019 1/m (the export puts a point on every joint where
    # the curvature's slope jumps; without them, 1.06 mm, 0.165°, 0.015 1/m in the slalom)
    assert e["pos_max"] < 1e-3 and e["head_max_deg"] < 0.1 and e["k_max"] < 0.01, e
    assert track.length_m == pytest.approx(PAPER.length_m, abs=2e-3)
    assert [(r.name, r.mu) for r in track.regions] == [(r.name, r.mu) for r in PAPER.regions]
    for a, b in zip(track.regions, PAPER.regions, strict=True):
        assert a.s_start_m == pytest.approx(b.s_start_m, abs=2e-3)
    for g in PAPER.gusts:  # gust centres are points: the peak survives
        np.testing.assert_allclose(track.wind_at(g.s_center_m), PAPER.wind_at(g.s_center_m),
                                   atol=2e-3)
    s = np.linspace(0, PAPER.length_m, 2001)
    np.testing.assert_allclose(track.mu_at(s[5:-5]), PAPER.mu_at(s[5:-5]))
    # the GCV fit leaves up to 0.15 mm at the points on clothoid joints (B's R = 8 m)
    assert track.fit.residual_max_m < 3e-4 and track.width_m is None
    # and CSV → CSV
    again = tmp_path / "again.csv"
    write_track_csv(track, again, 1.0)
    e2 = compare(load_csv_track(again), track)
    # measured 1.0 mm, 0.014 1/m (in the slalom): a CSV course has no joints, so this 1 m
    # export drops the points on the TOML course's joints and its spline rounds them
    assert e2["pos_max"] < 2e-3 and e2["k_max"] < 0.02, e2


def test_noisy_survey_gives_back_the_course_within_tolerance(files):
    """Points of the paper course 1 m apart with σ = 3 cm of noise per axis. Tolerances
    (about 1.5x the values measured with this seed: position RMS 1.5 cm / max 4.7 cm,
    heading RMS 0.65° / max 2.15°, curvature RMS 0.014 1/m / max 0.059 1/m; the tightest
    curvature is 1/8 m): position RMS 2.5 cm / max 8 cm, heading RMS 1.0° / max 3.2°,
    curvature RMS 0.02 1/m / max 0.09 1/m, length ±5 cm, region starts ±15 cm.

    The heading and curvature errors are larger than on the issue-16 course (ISO lane
    changes, 18.5 m weaves: 0.47° / 1.9°, 0.008 / 0.030 1/m) everywhere, the straights
    included: the tighter lane changes and weaves of issue 14 are rougher data, so GCV picks
    a smaller λ for the whole course (residual RMS 19.5 mm, was 22.1 mm, both with the
    export of issue 16) and passes more of the noise. Noise seeds 1-5 give heading max
    1.9-3.1° and curvature max 0.045-0.063 1/m."""
    _, noisy = files
    track = load_csv_track(noisy)
    e = compare(track, PAPER)
    assert e["pos_rms"] < 0.025 and e["pos_max"] < 0.08, e
    assert e["head_rms_deg"] < 1.0 and e["head_max_deg"] < 3.2, e
    assert e["k_rms"] < 0.02 and e["k_max"] < 0.09, e
    assert track.length_m == pytest.approx(PAPER.length_m, abs=0.05)
    for a, b in zip(track.regions, PAPER.regions, strict=True):
        assert a.name == b.name and a.mu == b.mu
        assert a.s_start_m == pytest.approx(b.s_start_m, abs=0.15)
    # the residual is the noise across the line, less what the spline follows
    assert 0.5 * SIGMA_M < track.fit.residual_rms_m < 1.1 * SIGMA_M
    assert track.fit.residual_max_m < 4 * SIGMA_M
    assert MIN_RADIUS_M < track.min_radius_m < 8.0


def _lap(track_file, tmp_path, extra=()):
    sets = [f"out_dir={tmp_path}"] + ([f"track={track_file}"] if track_file else [])
    cfg = load_config(None, sets + list(extra), transport="inprocess", delay="paper")
    return runner.run(cfg)


@pytest.mark.slow
def test_lap_on_the_noisy_survey_matches_the_lap_on_the_clean_course(files, tmp_path):
    """SRPT (actual states, the paper's delay): region-wise max |ΔY| within 4.5 cm and RMS
    ΔY within 1.5 cm of the lap on the TOML course (ΔY measured from each run's own centre
    line; measured with this seed: ≤ 2.9 cm, in G's μ = 0.33 U-turn, and ≤ 0.4 cm; noise
    seeds 1-3: ≤ 2.7 cm and ≤ 1.2 cm). On the issue-16 course it was ≤ 1.0 cm and ≤ 0.45 cm;
    on the issue-14 course, before the export put points on the joints, 1.6 cm and 0.56 cm
    (seeds 1, 2: ≤ 2.7 cm, ≤ 1.0 cm): the noise on the unevenly spaced points around G's
    clothoid joints moves its lap by 1.7-2.9 cm instead of 0.3-0.7 cm."""
    _, noisy = files
    ref, lap = _lap(None, tmp_path), _lap(noisy, tmp_path)
    assert ref["completed"] and lap["completed"]
    for name, r in ref["regions"].items():
        got = lap["regions"][name]
        assert abs(got["dy_max_m"] - r["dy_max_m"]) < 0.045, (name, got, r)
        assert abs(got["dy_rms_m"] - r["dy_rms_m"]) < 0.015, (name, got, r)
    assert abs(lap["dy_max_m"] - ref["dy_max_m"]) < 0.045
    assert lap["off_road"] is None  # no width column


# --- the format: lat/lon, width, crosswind, regions -------------------------------------------


def test_lat_lon_projects_to_the_local_tangent_plane(tmp_path):
    lat0, lon0 = 45.0, 7.0
    lat = lat0 + np.linspace(0, 0.004, 41)  # ≈ 444 m due north
    f = write(tmp_path / "ll.csv", "lat_deg,lon_deg\n" + "".join(
        f"{a:.9f},{lon0:.9f}\n" for a in lat))
    track = load_csv_track(f)
    e2 = 0.00669437999014
    meridian = 6378137.0 * (1 - e2) / (1 - e2 * math.sin(math.radians(lat0)) ** 2) ** 1.5
    assert track.length_m == pytest.approx(meridian * math.radians(0.004), rel=2e-4)
    np.testing.assert_allclose(track.heading_rad, math.pi / 2, atol=1e-6)
    east, north = local_tangent_plane(np.array([lat0, lat0]), np.array([lon0, lon0 + 0.001]))
    n = 6378137.0 / math.sqrt(1 - e2 * math.sin(math.radians(lat0)) ** 2)
    assert east[1] == pytest.approx(n * math.cos(math.radians(lat0)) * math.radians(0.001),
                                    rel=1e-6)
    assert abs(north[1]) < 1e-3  # the parallel drops below the tangent plane's east axis


def test_crosswind_width_and_regions_from_columns(tmp_path):
    rows = ["x_m,y_m,region,mu,width_m,crosswind_mps"]
    for i in range(61):
        reg, mu = ("dry", 1.0) if i < 30 else ("wet", 0.4)
        rows.append(f"{i},0,{reg},{mu},{3.0 + (i >= 40)},{5.0 if 20 <= i <= 25 else 0.0}")
    track = load_csv_track(write(tmp_path / "c.csv", "\n".join(rows) + "\n"))
    assert [(r.name, r.s_start_m, r.mu) for r in track.regions] == [
        ("dry", 0.0, 1.0), ("wet", pytest.approx(30.0), 0.4)]
    assert track.wind_at(22.0) == pytest.approx((0.0, 5.0))  # + blows towards the left
    assert track.wind_at(10.0) == (0.0, 0.0)
    wx, wy = track.wind_at(np.array([22.0, 19.5]))
    np.testing.assert_allclose(wy, [5.0, 2.5])
    assert track.width_at(10.0) == pytest.approx(3.0) and track.width_at(50.0) == pytest.approx(4)
    s = np.array([10.0, 10.0, 50.0, 50.0])
    road = off_road_summary(track, s, np.array([1.4, -1.6, 1.9, 2.5]), 0.01)
    assert road == {"left_road": True, "time_s": pytest.approx(0.02), "first_s_m": 10.0,
                    "max_beyond_edge_m": pytest.approx(0.5)}
    assert off_road_summary(PAPER, s, np.zeros(4), 0.01) is None
    # without region or mu columns: one region of μ = 1; mu alone: runs of equal μ
    plain = load_csv_track(write(tmp_path / "p.csv", "x_m,y_m\n" + "".join(
        f"{i},0\n" for i in range(10))))
    assert [(r.name, r.mu) for r in plain.regions] == [("R1", 1.0)]
    mu_only = load_csv_track(write(tmp_path / "m.csv", "x_m, y_m, mu\n" + "".join(
        f"{i}, 0, {0.5 if 3 <= i < 6 else 1.0}\n" for i in range(10))))
    assert [(r.name, r.mu) for r in mu_only.regions] == [("R1", 1.0), ("R2", 0.5), ("R3", 1.0)]


def _loop():
    """East 30 m, a left arc of R = 10 m through 270°, then south across the first line."""
    pts = [(x, 0.0) for x in np.arange(0, 30, 0.5)]
    pts += [(30 + 10 * math.sin(a), 10 - 10 * math.cos(a)) for a in np.arange(0, 1.5 * math.pi,
                                                                               0.05)]
    return pts + [(20.0, y) for y in np.arange(10, -10, -0.5)]


BAD = {
    "missing column": ("x_m,mu\n" + "".join(f"{i},1\n" for i in range(8)),
                       "missing column 'y_m'"),
    "no position": ("mu\n" + "1\n" * 8, "give the position as x_m, y_m or as lat_deg, lon_deg"),
    "both positions": ("x_m,y_m,lat_deg,lon_deg\n" + "1,2,3,4\n" * 8, "not both"),
    "unknown column": ("x_m,y_m,speed_kph\n" + "".join(f"{i},0,30\n" for i in range(8)),
                       "unknown column(s) 'speed_kph'"),
    "NaN": ("x_m,y_m\n" + "".join(f"{i},{'nan' if i == 4 else 0}\n" for i in range(8)),
            "line 6, column y_m: 'nan' is not a finite number"),
    "empty cell": ("x_m,y_m,mu\n" + "".join(f"{i},0,{'' if i == 2 else 1}\n" for i in range(8)),
                   "line 4, column mu: '' is not a finite number"),
    "too few points": ("x_m,y_m\n0,0\n1,0\n2,0\n", "too few points: 3 (at least 5)"),
    "duplicate point": ("x_m,y_m\n" + "".join(f"{min(i, 5)},0\n" for i in range(8)),
                        "lines 7 and 8: the same point twice"),
    "out of order": ("x_m,y_m\n" + "".join(f"{v},0\n" for v in (0, 1, 2, 4, 3, 5, 6, 7)),
                     "points out of order near lines"),
    "self-intersection": ("x_m,y_m\n" + "".join(f"{x:.4f},{y:.4f}\n" for x, y in _loop()),
                          "the course crosses itself at s = 20.0 m and s = "),
    "too tight": ("x_m,y_m\n" + "".join(
        f"{3 * math.sin(t):.4f},{3 - 3 * math.cos(t):.4f}\n"
        for t in np.linspace(0, math.pi, 30)), "turn too tight: radius 2."),
    "mu inside region": ("x_m,y_m,region,mu\n" + "".join(
        f"{i},0,A,{1.0 if i < 4 else 0.5}\n" for i in range(8)),
        "line 6, column mu: μ changes from 1 to 0.5 inside region 'A'"),
    "region again": ("x_m,y_m,region\n" + "".join(
        f"{i},0,{'B' if i in (3, 4) else 'A'}\n" for i in range(8)),
        "line 7, column region: region 'A' appears again"),
    "bad mu": ("x_m,y_m,mu\n" + "".join(f"{i},0,{2.0 if i == 1 else 1}\n" for i in range(8)),
               "line 3, column mu: 2.0 is not in (0, 1.5]"),
    "bad width": ("x_m,y_m,width_m\n" + "".join(f"{i},0,{0 if i == 1 else 3}\n"
                                                for i in range(8)),
                  "line 3, column width_m: must be > 0"),
    "ragged row": ("x_m,y_m\n" + "".join(f"{i},0\n" for i in range(7)) + "7,0,1\n",
                   "line 9: 3 values for 2 columns"),
    "empty file": ("# only a comment\n", "no header line"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_malformed_csv_gives_a_clear_error(case, tmp_path):
    text, message = BAD[case]
    f = write(tmp_path / "bad.csv", text)
    with pytest.raises(ValueError) as err:
        Track.from_file(f)
    assert str(err.value).startswith(f"{f}: ") and message in str(err.value), str(err.value)


def test_missing_file():
    with pytest.raises(FileNotFoundError):
        load_csv_track("/nonexistent/track.csv")


# --- CLI and the example course ---------------------------------------------------------------


def test_cli_info_export_plot(files, tmp_path, capsys):
    _, noisy = files
    assert main(["track", "info", "--track", str(noisy)]) == 0
    out = capsys.readouterr().out
    assert "smoothing fit to 439 surveyed points: residual RMS" in out
    assert "smallest radius" in out
    assert main(["track", "info", "--track", str(EXAMPLE), "--json"]) == 0
    import json

    info = json.loads(capsys.readouterr().out)
    assert info["fit"]["points"] > 300 and info["width_m"] == {"min": 3.0, "max": 3.5}
    out_csv = tmp_path / "exp.csv"
    assert main(["track", "export", str(out_csv), "--track", str(EXAMPLE), "--step-m",
                 "2"]) == 0
    back = load_csv_track(out_csv)
    assert compare(back, load_csv_track(EXAMPLE))["pos_max"] < 2e-3
    assert back.width_m is not None
    assert main(["track", "plot", str(tmp_path / "ex.png"), "--track", str(EXAMPLE)]) == 0
    assert (tmp_path / "ex.png").stat().st_size > 10_000
    bad = write(tmp_path / "b.csv", BAD["unknown column"][0])
    assert main(["track", "info", "--track", str(bad)]) == 2
    assert "unknown column(s) 'speed_kph'" in capsys.readouterr().err


def example_course(seed: int = 2016) -> str:
    """The shipped ``common/data/survey_example.csv``: a course written for this test, not
    from the paper, surveyed every 0.5 m with σ = 2 cm of noise (seeded).

    approach 40 m straight; lane_change: a cosine lane change y = 1.75·(1 − cos(π x / 30 m))
    (3.5 m over 30 m of x) and 20 m straight; crosswind: 40 m straight with a step crosswind
    of 12 m/s from the left for 20 m; wet_corner (μ = 0.6, width 3 m): a left arc of R = 20 m,
    90°; exit: 30 m straight. Road width 3.5 m elsewhere.
    """
    rng = np.random.default_rng(seed)
    pts = []  # (x, y, region, mu, width, crosswind)
    for x in np.arange(0, 40, 0.5):
        pts.append((x, 0.0, "approach", 1.0, 3.5, 0.0))
    for x in np.arange(0, 30, 0.5):
        pts.append((40 + x, 1.75 * (1 - math.cos(math.pi * x / 30)), "lane_change", 1.0, 3.5, 0))
    for x in np.arange(0, 20, 0.5):
        pts.append((70 + x, 3.5, "lane_change", 1.0, 3.5, 0.0))
    for x in np.arange(0, 40, 0.5):
        pts.append((90 + x, 3.5, "crosswind", 1.0, 3.5, -12.0 if 10 <= x < 30 else 0.0))
    r = 20.0
    for a in np.arange(0, math.pi / 2, 0.5 / r):
        pts.append((130 + r * math.sin(a), 3.5 + r * (1 - math.cos(a)), "wet_corner", 0.6, 3.0,
                    0.0))
    for d in np.arange(0, 30.01, 0.5):
        pts.append((150.0, 23.5 + d, "exit", 1.0, 3.5, 0.0))
    lines = ["# survey_example: a course made for srpt-teleop's tests (not the paper's), "
             "surveyed every 0.5 m with 2 cm of Gaussian noise; see tests/test_track_csv.py",
             "x_m,y_m,region,mu,width_m,crosswind_mps"]
    for x, y, reg, mu, w, c in pts:
        x, y = x + rng.normal(0, 0.02), y + rng.normal(0, 0.02)
        lines.append(f"{x:.3f},{y:.3f},{reg},{mu:g},{w:g},{c:g}")
    return "\n".join(lines) + "\n"


def test_the_shipped_example_is_the_documented_course():
    assert EXAMPLE.read_text() == example_course()
    track = load_csv_track(EXAMPLE)
    assert [r.name for r in track.regions] == ["approach", "lane_change", "crosswind",
                                               "wet_corner", "exit"]
    assert track.wind_at(track.regions[2].s_start_m + 20.0) == pytest.approx((0.0, -12.0),
                                                                             abs=0.3)
    assert 16.0 < track.min_radius_m < 20.5  # R = 20 m, entered without a clothoid


def _traj(run_dir):
    import csv

    with open(Path(run_dir) / "vehicle_traj.csv") as f:
        rows = list(csv.DictReader(f))
    return (np.array([float(r[k]) for r in rows]) for k in ("s_m", "dy_m"))


@pytest.mark.slow
def test_laps_on_the_example_course_and_leaving_the_road(tmp_path):
    """SRPT stays on the example course's 3-3.5 m road; the look-ahead driver under the
    paper's delay, driving at 27 km/h on the same course narrowed to 0.6 m, leaves it in the
    wet corner. The summary's ``off_road`` is recomputed from the trajectory file; the
    report draws it.

    Why 27 km/h: at V_Ref = 22 km/h the issue-14 look-ahead law (along the CG's velocity)
    holds the R = 20 m wet corner to 0.12 m, inside the 0.3 m half width. At 27 km/h the
    delayed driver runs 0.47 m wide there (leaves at s ≈ 134 m, 0.17 m beyond the edge,
    ~3.9 s off; measured), while it stays on the road before the corner (≤ 0.14 m);
    25 km/h is marginal (0.016 m beyond), 30 km/h loses the car in the lane change."""
    s = _lap(EXAMPLE, tmp_path)
    assert s["completed"] and list(s["regions"]) == ["approach", "lane_change", "crosswind",
                                                     "wet_corner", "exit"]
    track = load_csv_track(EXAMPLE)
    assert s["off_road"] == off_road_summary(track, *_traj(s["run_dir"]), 0.01)
    assert not s["off_road"]["left_road"] and s["off_road"]["max_beyond_edge_m"] < -1.0
    narrow = tmp_path / "narrow.csv"
    narrow.write_text(EXAMPLE.read_text().replace(",3.5,", ",0.6,").replace(",3,", ",0.6,"))
    lad = _lap(narrow, tmp_path, ["mode=lad", "vehicle.speed_kph=27"])
    road = lad["off_road"]
    assert road == off_road_summary(load_csv_track(narrow), *_traj(lad["run_dir"]), 0.01)
    assert road["left_road"] and road["time_s"] > 0.1 and road["max_beyond_edge_m"] > 0.05
    corner = next(r for r in track.regions if r.name == "wet_corner")
    assert corner.s_start_m - 1.0 < road["first_s_m"] < corner.s_end_m
    from tools.reports.run import write_report

    figures = write_report([lad["run_dir"]], tmp_path / "report")
    assert all(Path(p).stat().st_size > 5000 for p in figures.values() if str(p).endswith(".png"))
