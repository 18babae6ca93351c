"""Parameter sweeps (tools/sweep.py, tools/sweep_spec.py, tools/reports/sweep.py, srpt sweep)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tools import cli, runner
from tools import sweep as sw
from tools.reports.sweep import select_best, thresholds, write_sweep_report
from tools.sweep_spec import parse_spec, point_config, point_id

# A few seconds of driving each: the look-ahead driver (the fastest mode) over region A.
SMALL = {
    "name": "small",
    "seeds": [1, 2],
    "base": {"mode": "lad", "vehicle": {"s_end_m": 25.0}},
    "grid": {"downlink.delay.loc_s": [0.2, 0.25]},
}


def _comparable(row: dict) -> dict:
    return {k: v for k, v in row.items() if not sw.is_wall_column(k) and k != "run_dir"}


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    rows = sw.run_sweep(parse_spec(SMALL), out, workers=0, progress=False)
    return out, rows


# --- spec --------------------------------------------------------------------------------
@pytest.mark.parametrize("spec, message", [
    ({"grdi": {}}, "unknown key(s) grdi"),
    ({"base": {"vehicle": {"speed": 3}}}, "unknown setting(s) in [vehicle]: speed"),
    ({"grid": {"opertor.k1_radpm": [0.2]}}, "grid.opertor.k1_radpm: unknown setting"),
    ({"grid": {"run_id": ["a"]}}, "run_id is set by the sweep itself"),
    ({"base": {"mode": ["lad", "srpt-actual"]}}, "base.mode is a list"),
    ({"grid": {"mode": "lad"}}, "grid.mode must be a non-empty list"),
    ({"grid": {"mode": []}}, "grid.mode must be a non-empty list"),
    ({"grid": {"mode": ["lad"]}, "cases": [{"mode": "lad"}]}, "mode is swept by both"),
    ({"grid": {"seed": [1, 2]}}, "sweep seeds with the top-level seeds list"),
    ({"seeds": [1, 1]}, "seeds: 1 is listed twice"),
    ({"grid": {"operator.k1_radpm": [0.2, 0.21, 0.20]}}, "grid.operator.k1_radpm: 0.2 is "
                                                          "listed twice"),
    ({"grid": {"operator.k1_radpm": {"start": 0.1, "stop": 0.35, "step": 0.1}}},
     "stop 0.35 is not start + a whole number of steps (the last value would be 0.3)"),
    ({"cases": [{"mode": "lad"}, {"mode": "lad"}]}, "cases[1] is cases[0] again"),
    ({"base": {"track": "nope.toml"}}, "track file not found: nope.toml"),
    ({"seeds": [1.5]}, "seeds must be integers"),
    ({"grid": {"operator.k1_radpm": {"start": 0.3, "stop": 0.2, "step": 0.01}}},
     "need step > 0 and stop >= start"),
    ({"grid": {"operator.k1_radpm": {"start": 0.2, "stop": 0.3}}},
     "a range needs exactly start, stop and step"),
    ({"grid": {"operator.k1_radpm": [0.2, -0.1]}}, "k1_radpm must be positive"),
    ({"grid": {"mode": ["lad", "teleport"]}}, "mode must be one of"),
    ({"grid": {"downlink.delay.loc_s": [0.05]}}, "downlink.delay.low_s, high_s: the window"),
    ({"grid": {"downlink.jitter.std_s": [0.01]}}, "a link key is <downlink|uplink>.<table>"),
    ({"grid": {"uplink.delay.value_s": [-0.01]}}, "uplink.delay.value_s must be >= 0"),
    ({"grid": {"uplink.delay.model": ["normal"]}}, "mean_s is required by the delay model"),
    ({"base": {"delay": "nosuchpreset"}}, "unknown link preset 'nosuchpreset'"),
    ({"zip": {"z": {"operator.k1_radpm": [0.2, 0.3], "operator.k2_s": [1.0]}}},
     "zip.z: the lists must have equal lengths"),
    ({"random": {"n": 0, "seed": 1, "operator.k1_radpm": {"uniform": [0.1, 0.2]}}},
     "random.n must be an integer >= 1"),
    ({"random": {"n": 3, "seed": 1, "operator.k1_radpm": {"gauss": [0.1, 0.2]}}},
     "random.operator.k1_radpm.gauss"),
    ({"random": {"n": 3, "seed": 1, "operator.k1_radpm": {"uniform": [0.3, 0.2]}}},
     "must be [lo, hi] with lo < hi"),
    ({"select": {"by": "operator.k1_radpm"}}, "select.by: operator.k1_radpm is not a swept key"),
])
def test_bad_specs_are_rejected_naming_the_key(spec, message):
    with pytest.raises(ValueError) as err:
        parse_spec(spec)
    assert message in str(err.value)


def test_bad_value_names_the_point():
    with pytest.raises(ValueError, match=r"point \(.*operator\.k1_radpm=-0\.1.*\): operator"):
        parse_spec({"grid": {"operator.k1_radpm": [-0.1]}})


def test_unknown_spec_file_lists_the_presets():
    with pytest.raises(FileNotFoundError, match="k1-tuning"):
        sw.load_spec("no-such-sweep")


def test_presets_expand_as_documented():
    grid = sw.load_spec("paper-grid").points()
    assert len(grid) == 14
    modes = {(p.settings["mode"], p.settings.get("noise_set"), p.settings["delay"])
             for p in grid}
    assert ("lad", None, "none") in modes and ("srpt-ekf", 5, "paper") in modes
    assert {p.settings["seed"] for p in grid} == {1}
    k1 = sw.load_spec("k1-tuning")
    values = [p.settings["operator.k1_radpm"] for p in k1.points()]
    assert len(values) == 66 and values[0] == 0.17 and values[-1] == 0.3
    assert values[21] == 0.212  # exact decimals, not 0.17 + 21 * 0.002 in binary
    assert all(p.settings["vehicle.s_end_m"] == 187.1 for p in k1.points())
    assert k1.select.by == "operator.k1_radpm"
    ds = sw.load_spec("delay-scaling").points()
    locs = sorted({p.settings["downlink.delay.loc_s"] for p in ds})
    assert locs[0] == 0.0 and locs[-1] == 0.6 and len(locs) == 13
    assert len(ds) == 13 * 7 * 2
    # the loc = 0.2 s point's downlink is the paper's
    p = next(p for p in ds if p.settings["downlink.delay.loc_s"] == 0.2)
    _, link = point_config(p.settings)
    assert link["downlink"]["delay"] == {"model": "gev", "shape": 0.29, "loc_s": 0.2,
                                         "scale_s": 0.009, "low_s": 0.169, "high_s": 0.3}


def test_point_ids_hash_the_resolved_settings():
    a = parse_spec({"grid": {"downlink.delay.loc_s": [0.2]}, "base": {"vehicle.speed_kph": 22}})
    b = parse_spec({"grid": {"vehicle.speed_kph": [22.0]}, "base": {"downlink.delay.loc_s": 0.2}})
    assert a.points()[0].point_id == b.points()[0].point_id  # 22 and 22.0 are one setting
    c = parse_spec({"grid": {"downlink.delay.loc_s": [0.2, 0.21]}, "seeds": [1, 2]}).points()
    assert len({p.point_id for p in c}) == 4
    assert c[0].point_id == point_id(c[0].settings)


def test_random_samples_are_reproducible():
    spec = {"random": {"n": 5, "seed": 3, "uplink.delay.value_s": {"uniform": [0.02, 0.1]},
                       "mode": {"choice": ["lad", "srpt-actual"]}}}
    a, b = parse_spec(spec).points(), parse_spec(spec).points()
    assert [p.settings for p in a] == [p.settings for p in b]
    values = [p.settings["uplink.delay.value_s"] for p in a]
    assert all(0.02 <= v <= 0.1 for v in values) and len(set(values)) == 5
    spec["random"]["seed"] = 4
    assert [p.settings for p in parse_spec(spec).points()] != [p.settings for p in a]


def test_model_switch_starts_the_link_table_afresh():
    spec = parse_spec({"base": {"delay": "paper"}, "cases": [
        {"downlink.delay.model": "constant", "downlink.delay.value_s": 0.1}]})
    _, link = point_config(spec.points()[0].settings)
    assert link["downlink"]["delay"] == {"model": "constant", "value_s": 0.1}
    assert link["uplink"]["delay"] == {"model": "constant", "value_s": 0.06}


def test_dry_run_lists_the_points(capsys, tmp_path):
    assert cli.main(["sweep", "k1-tuning", "--dry-run", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "66 points" in out and "operator.k1_radpm=0.212" in out
    assert cli.main(["sweep", str(tmp_path / "missing.toml")]) == 2


# --- execution ---------------------------------------------------------------------------
def test_serial_sweep_writes_rows_and_tables(serial):
    out, rows = serial
    assert [r["status"] for r in rows] == ["ok"] * 4
    assert [(r["downlink.delay.loc_s"], r["seed"]) for r in rows] == [
        (0.2, 1), (0.2, 2), (0.25, 1), (0.25, 2)]
    for r in rows:
        summary = json.loads((Path(r["run_dir"]) / "summary.json").read_text())
        assert r["dy_max_m"] == summary["dy_max_m"]
        assert r["A_dy_rms_m"] == summary["regions"]["A"]["dy_rms_m"]
        link = Path(summary["delay"])
        assert link.parent == out / "links" and f"loc_s = {r['downlink.delay.loc_s']}" in \
            link.read_text()
    # seeds differ in the drawn delays, so in the result
    assert rows[0]["dy_rms_m"] != rows[1]["dy_rms_m"]
    table = pq.read_table(out / "results.parquet").to_pylist()
    assert [t["point_id"] for t in table] == [r["point_id"] for r in rows]
    assert table[2]["A_dy_max_m"] == rows[2]["A_dy_max_m"]
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["point_id", "status", "error", "run_dir"]
    assert "downlink.delay.loc_s" in header and "seed" in header


@pytest.mark.slow
def test_two_worker_cluster_gives_the_serial_results(serial, tmp_path):
    _, rows = serial
    par = sw.run_sweep(parse_spec(SMALL), tmp_path, workers=2, progress=False)
    assert [_comparable(r) for r in par] == [_comparable(r) for r in rows]
    assert len({r["worker"] for r in par}) >= 1


def test_rerun_skips_finished_points(serial, monkeypatch):
    out, rows = serial
    calls = []
    monkeypatch.setattr(sw, "run_point", lambda p: calls.append(p) or {})
    again = sw.run_sweep(parse_spec(SMALL), out, workers=0, progress=False)
    assert calls == [] and again == rows


def test_rows_carry_the_code_version_and_a_resume_by_other_code_says_so(serial, tmp_path,
                                                                      monkeypatch, capsys):
    out, rows = serial
    assert {r["code_version"] for r in rows} == {sw.code_version()}
    assert sw.code_version().startswith("0.") and sw.is_wall_column("code_version")
    shutil.copytree(out, tmp_path / "copy")
    monkeypatch.setattr(sw, "code_version", lambda: "9.9.9")
    calls = []
    monkeypatch.setattr(sw, "run_point", lambda p: calls.append(p) or {})
    again = sw.run_sweep(parse_spec(SMALL), tmp_path / "copy", workers=0, progress=False)
    assert calls == [] and [r["point_id"] for r in again] == [r["point_id"] for r in rows]
    err = capsys.readouterr().err
    assert f"{len(rows)} finished point(s)" in err and "computed by other code" in err
    assert "now 9.9.9" in err


def test_resume_after_an_interruption(tmp_path, monkeypatch):
    spec = parse_spec(SMALL)
    real = sw.run_point
    calls = []

    def interrupted_on_third(p):
        calls.append(p["point_id"])
        if len(calls) == 3:  # Ctrl-C while the third point runs: its folder is half made
            (tmp_path / "runs" / p["point_id"]).mkdir(parents=True)
            (tmp_path / "runs" / p["point_id"] / "vehicle.log").write_text("cut short")
            raise KeyboardInterrupt
        return real(p)

    monkeypatch.setattr(sw, "run_point", interrupted_on_third)
    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(spec, tmp_path, workers=0, progress=False)
    kept = sw.read_rows(tmp_path / "results.jsonl")
    assert list(kept) == calls[:2]
    assert len(pq.read_table(tmp_path / "results.parquet")) == 2  # tables written on the way out

    calls.clear()
    monkeypatch.setattr(sw, "run_point", lambda p: calls.append(p["point_id"]) or real(p))
    rows = sw.run_sweep(spec, tmp_path, workers=0, progress=False)
    points = [p.point_id for p in spec.points()]
    assert calls == points[2:]  # only the unfinished ones
    assert [r["point_id"] for r in rows] == points and all(r["status"] == "ok" for r in rows)
    assert [rows[i]["finished_unix_s"] for i in (0, 1)] == [kept[p]["finished_unix_s"]
                                                            for p in points[:2]]
    third = tmp_path / "runs" / points[2]
    assert (third / "summary.json").exists() and (third / "vehicle.log").read_bytes() != \
        b"cut short"


FAILING = {  # a point whose run raises: its end is beyond the track's (the vehicle refuses)
    "name": "failing",
    "base": {"vehicle": {"s_end_m": 15.0}, "delay": "none"},
    "cases": [{"mode": "lad"},
              {"mode": "srpt-actual", "vehicle.s_end_m": 9999.0},
              {"mode": "lad", "operator.k1_radpm": 0.2}],
}


@pytest.mark.parametrize("workers", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_a_point_that_raises_is_recorded_and_the_sweep_goes_on(tmp_path, workers):
    rows = sw.run_sweep(parse_spec(FAILING), tmp_path, workers=workers, progress=False)
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    bad = rows[1]
    assert "beyond the track" in bad["error"] and bad["vehicle.s_end_m"] == 9999.0
    assert "Traceback" in (tmp_path / "errors" / f"{bad['point_id']}.txt").read_text()
    table = pq.read_table(tmp_path / "results.parquet").to_pylist()
    assert [t["status"] for t in table] == ["ok", "failed", "ok"]
    assert cli.main(["sweep-report", str(tmp_path), "--out", str(tmp_path / "rep")]) == 0
    assert "9999" in (tmp_path / "rep" / "report.md").read_text()


@pytest.mark.slow
def test_a_killed_workers_point_is_retried_once_then_failed(tmp_path):
    """SIGKILL the worker each time it starts the watched point: after the second death
    the point is failed; the other point is unaffected."""
    from distributed import Client

    spec = parse_spec({"name": "kill", "base": {"mode": "lad", "delay": "none",
                                                "vehicle.s_end_m": 60.0},
                       "grid": {"operator.k1_radpm": [0.2, 0.21]}})
    watched = spec.points()[0].point_id
    cluster = sw.make_local_cluster(1)
    kills: list[float] = []
    stop = threading.Event()

    def killer():
        with Client(cluster) as c:
            folder = tmp_path / "runs" / watched
            while not stop.is_set() and len(kills) < 2:
                try:  # the point's folder made (again) since the last kill
                    started = folder.stat().st_mtime > (kills[-1] if kills else 0)
                except FileNotFoundError:  # not yet, or removed for the retry meanwhile
                    started = False
                if started:
                    for pid in c.run(os.getpid).values():
                        os.kill(pid, signal.SIGKILL)
                    kills.append(time.time())
                stop.wait(0.005)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    try:
        rows = sw.run_sweep(spec, tmp_path, scheduler=cluster.scheduler_address,
                            progress=False)
    finally:
        stop.set()
        t.join(10)
        cluster.close()
    assert len(kills) == 2
    by_id = {r["point_id"]: r for r in rows}
    assert by_id[watched]["status"] == "failed" and by_id[watched]["attempt"] == 1
    assert "died" in by_id[watched]["error"] and "KilledWorker" in by_id[watched]["error"]
    other = next(p for p in by_id if p != watched)
    assert by_id[other]["status"] == "ok"


@pytest.mark.slow
def test_reused_solvers_give_the_fresh_run(tmp_path):
    """A worker's plant and NMPC, reused across points, leave no trace between runs."""
    spec = parse_spec({"base": {"mode": "srpt-actual", "vehicle.s_end_m": 20.0},
                       "grid": {"downlink.delay.loc_s": [0.25, 0.2]}})
    rows = sw.run_sweep(spec, tmp_path / "sweep", workers=0, progress=False)
    assert rows[1]["status"] == "ok"
    cfg, _ = point_config(spec.points()[1].settings, run_id="fresh", transport="inprocess",
                          out_dir=str(tmp_path / "fresh"),
                          delay=str(tmp_path / "sweep" / "links" / f"{rows[1]['point_id']}.toml"))
    fresh = sw.flatten_summary(runner.run(cfg))
    assert {k: v for k, v in fresh.items() if not sw.is_wall_column(k)} == {
        k: rows[1][k] for k in fresh if not sw.is_wall_column(k)}


# --- reports -----------------------------------------------------------------------------
def test_sweep_report_plots_and_tables(serial, tmp_path):
    out, rows = serial
    paths = write_sweep_report(out, tmp_path)
    import matplotlib.image as mpimg

    img = mpimg.imread(paths["downlink.delay.loc_s.png"])
    assert img.shape[0] > 400 and img.shape[1] > 400  # one column: the whole run
    md = paths["report.md"].read_text()
    assert "| lad |" in md and "first exceeding" in md
    # the same from the CSV table alone (types parsed back, swept keys found from the rows)
    csv_md = write_sweep_report(out / "results.csv", tmp_path / "csv")["report.md"].read_text()
    assert csv_md.split("## Against")[1] == md.split("## Against")[1]


def test_threshold_and_selection_arithmetic():
    rows = [{"status": "ok", "mode": "lad", "x": x, "seed": s, "completed": c, "dy_max_m": m,
             "dy_rms_m": r}
            for x, s, c, m, r in [(0.1, 1, True, 0.5, 0.2), (0.1, 2, True, 0.7, 0.2),
                                  (0.2, 1, True, 0.9, 0.1), (0.2, 2, True, 1.2, 0.1),
                                  (0.3, 1, False, 0.4, 0.05), (0.3, 2, True, 0.4, 0.05)]]
    t = thresholds(rows, ["x", "seed"], "x", 1.0)["lad"]
    assert t == {"first_exceeding": 0.2, "last_below": 0.1, "values": 3}
    res = select_best(rows, "x", ["dy_rms_m", "dy_max_m"])
    # 0.3 did not complete; 0.1: 0.2/0.1 + 0.6/0.6 = 3; 0.2: 0.1/0.1 + 1.05/0.6 = 2.75
    assert res["best"] == 0.2 and res["argmin"] == {"dy_rms_m": 0.2, "dy_max_m": 0.1}
    assert res["best_row"]["score"] == pytest.approx(2.75) and not res["at_edge"]
    # a count whose best is 0 is divided by its largest (0.1: 0/2, 0.2: 2/2); a name that
    # is no column, or no value whose runs all completed: no selection, and why
    for r, stops in zip(rows, (0, 0, 2, 2, 0, 0), strict=True):
        r["safe_stops"] = stops
    res = select_best(rows, "x", ["dy_max_m", "safe_stops"])  # 0.1: 1 + 0; 0.2: 1.75 + 1
    assert res["best"] == 0.1 and res["best_row"]["score"] == pytest.approx(1.0)
    assert select_best(rows, "x", ["dy_rms"])["why"] == "not a result column: dy_rms"
    late = [{**r, "completed": False} for r in rows]
    assert select_best(late, "x", ["dy_rms_m"])["why"] == "no value of x completed all its runs"
    assert select_best(late, "x", ["dy_rms_m"])["at_edge"] is False


@pytest.mark.slow
def test_zenoh_transport_gives_the_inprocess_results(tmp_path):
    """--transport zenoh: each point as three processes over loopback, from a worker of the
    local cluster (which may start them: not a daemonic process); same numbers."""
    spec = parse_spec({"base": {"mode": "lad", "vehicle.s_end_m": 15.0},
                       "grid": {"uplink.delay.value_s": [0.08]}})
    a = sw.run_sweep(spec, tmp_path / "a", workers=0, progress=False)
    b = sw.run_sweep(spec, tmp_path / "b", workers=1, transport="zenoh", progress=False)
    assert b[0]["status"] == "ok", b[0]["error"]
    assert b[0]["transport"] == "zenoh" and a[0]["transport"] == "inprocess"
    assert (Path(b[0]["run_dir"]) / "netem.stderr").exists()  # the proxy ran as a process
    same = {k: v for k, v in _comparable(a[0]).items() if k != "transport"}
    assert same == {k: v for k, v in _comparable(b[0]).items() if k != "transport"}


def test_a_link_file_edited_between_two_runs_gives_its_points_new_ids(tmp_path):
    link = tmp_path / "mylink.toml"
    link.write_text('[uplink.delay]\nmodel = "constant"\nvalue_s = 0.06\n')
    spec = {"base": {"mode": "lad", "delay": "mylink.toml"},
            "grid": {"operator.k1_radpm": [0.2]}}
    before = parse_spec(spec, base_dir=str(tmp_path)).points()[0]
    link.write_text('[uplink.delay]\nmodel = "constant"\nvalue_s = 0.25\n')
    after = parse_spec(spec, base_dir=str(tmp_path)).points()[0]
    assert before.settings == after.settings and before.point_id != after.point_id


def test_the_report_takes_the_regions_in_the_tracks_order():
    from tools.reports.sweep import regions_with_data

    rows = [{"status": "failed"},
            {"status": "ok", "approach_dy_max_m": 0.1, "lane_change_dy_max_m": 0.3,
             "exit_dy_max_m": 0.2, "ekf_approach_dy_max_m": 0.0}]
    assert regions_with_data(rows) == ["approach", "lane_change", "exit"]


def test_the_tables_mode_delay_and_noise_set_are_filled_when_not_given(tmp_path):
    spec = parse_spec({"base": {"mode": "srpt-ekf", "vehicle.s_end_m": 10.0},
                       "grid": {"operator.k1_radpm": [0.2]}})
    (row,) = sw.run_sweep(spec, tmp_path, workers=0, progress=False)
    assert (row["status"], row["mode"], row["delay"], row["noise_set"]) == (
        "ok", "srpt-ekf", "paper", 1)


def test_line_labels_keep_keys_apart_and_the_table_keeps_the_noise_set():
    from tools.reports.sweep import line_label, point_table

    keys = ["downlink.delay.loc_s", "uplink.delay.loc_s", "operator.k1_radpm"]
    row = {"mode": "lad", "downlink.delay.loc_s": 0.2, "uplink.delay.loc_s": 0.05,
           "operator.k1_radpm": 0.2}
    assert line_label(row, keys, "operator.k1_radpm") == (
        "lad downlink.delay.loc_s=0.2 uplink.delay.loc_s=0.05")
    rows = [{"mode": "srpt-ekf", "noise_set": n, "completed": True, "dy_max_m": 0.1,
             "dy_rms_m": 0.05} for n in (1, 2)]
    head = point_table(rows, ["noise_set"])[2]
    assert head.startswith("| noise_set |")
