"""The paper's experiment from run folders (tools/reports/experiment.py, srpt experiment-report)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import matplotlib.image as mpimg
import numpy as np
import pytest

from common.config import load_config
from tools import cli, runner
from tools.experiment import EXPERIMENT_GRID
from tools.reports.experiment import (
    EXPERIMENT_FIGURES,
    ekf_figure_runs,
    fig11_runs,
    write_experiment_report,
)
from tools.reports.run import write_report
from tools.reports.runs import fmt

SHORT = ["vehicle.s_end_m=50"]  # regions A and B, ~8 s simulated
CASES = [dict(mode="lad", delay="none"), dict(mode="srpt-actual", delay="paper"),
         dict(mode="srpt-ekf", noise_set=1, delay="paper")]
LABELS = ["lad, none", "srpt-actual, paper", "srpt-ekf n1, paper"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three short runs: the look-ahead driver without delay, SRPT on actual states and on
    the EKF (noise set 1) with the paper's delay."""
    tmp = tmp_path_factory.mktemp("experiment")
    return [runner.run(load_config(None, SHORT, transport="inprocess", out_dir=str(tmp),
                                   **case)) for case in CASES]


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("exp_report")
    return write_experiment_report([s["run_dir"] for s in runs], out)


def _csv(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="") as f:
        return {row["run_id"]: row for row in csv.DictReader(f)}


def _section(text: str, title: str) -> str:
    return text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def _row(text: str, first_cell: str) -> list[str]:
    line = next(x for x in text.splitlines() if x.startswith(f"| {first_cell} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_the_grid_is_the_papers():
    assert len(EXPERIMENT_GRID) == 14
    assert len({c.name for c in EXPERIMENT_GRID}) == 14
    got = {(c.mode, c.noise_set, c.delay, c.seed) for c in EXPERIMENT_GRID}
    want = {(m, ns, d, 1) for m, ns in [("lad", None), ("srpt-actual", None)]
            + [("srpt-ekf", k) for k in range(1, 6)] for d in ("none", "paper")}
    assert got == want
    for case in EXPERIMENT_GRID:  # each case is a valid run configuration
        cfg = load_config(None, [], **case.settings())
        assert (cfg.mode, cfg.delay, cfg.seed) == (case.mode, case.delay, 1)
        if case.mode == "srpt-ekf":
            assert cfg.noise_set == case.noise_set


def test_csv_holds_the_summaries_figures(runs, report):
    rows = _csv(report["results.csv"])
    assert len(rows) == 3
    for s in runs:
        row = rows[s["run_id"]]
        assert (row["mode"], row["delay"], row["seed"]) == (s["mode"], s["delay"], "1")
        assert row["completed"] == ("true" if s["completed"] else "false")
        assert row["has_summary"] == "true"
        for key in ("sim_time_s", "dy_max_m", "dy_rms_m", "speed_max_mps"):
            assert float(row[key]) == s[key]  # full precision, not rounded
        for region in ("A", "B"):
            for key in ("dy_max_m", "dy_rms_m", "v_mean_mps"):
                assert float(row[f"{region}_{key}"]) == s["regions"][region][key]
        assert row["H_dy_max_m"] == "" and row["F_v_mean_mps"] == ""  # not reached
        if s["mode"] == "srpt-ekf":
            e = s["ekf"]
            assert row["noise_set"] == "1"
            assert float(row["ekf_beta_err_max_deg"]) == e["beta_err_max_deg"]
            assert float(row["ekf_yawrate_err_max_radps"]) == e["yawrate_err_max_radps"]
            for k in ("dx", "dy", "dpsi"):
                unit = "deg" if k == "dpsi" else "m"
                assert float(row[f"ekf_win_{k}_max_{unit}"]) == \
                    e["window_0p3s"][f"{k}_max_{unit}"]
            assert row["ekf_resets"] == str(e["resets"])
            assert row["ekf_F_beta_err_max_deg"] == ""  # region F not reached in 50 m
            assert 0 < float(row["ekf_beta_err_max_deg"]) < 10
        else:
            assert row["noise_set"] == "" and row["ekf_beta_err_max_deg"] == ""


def test_markdown_holds_the_summaries_figures(runs, report):
    text = report["results.md"].read_text()
    by_label = dict(zip(LABELS, runs, strict=True))
    for label, s in by_label.items():
        row = _row(_section(text, "Runs"), label)
        assert row[1:5] == [s["mode"], "1" if s["mode"] == "srpt-ekf" else "–", s["delay"],
                            fmt(s["completed"])]
        assert row[6:8] == [fmt(s["dy_max_m"]), fmt(s["dy_rms_m"])]
        reg = s["regions"]
        assert _row(_section(text, "max abs(ΔY) per region [m]"), label)[1:] == \
            [fmt(reg["A"]["dy_max_m"]), fmt(reg["B"]["dy_max_m"])] + ["–"] * 6
        assert _row(_section(text, "RMS ΔY per region [m]"), label)[1:3] == \
            [fmt(reg["A"]["dy_rms_m"]), fmt(reg["B"]["dy_rms_m"])]
        assert _row(_section(text, "mean speed per region [m/s]"), label)[1:3] == \
            [fmt(reg["A"]["v_mean_mps"], 2), fmt(reg["B"]["v_mean_mps"], 2)]
    e = by_label["srpt-ekf n1, paper"]["ekf"]
    assert _row(_section(text, "State estimate (EKF runs), lap"), "srpt-ekf n1, paper")[1:] == [
        fmt(e["beta_err_max_deg"]), fmt(e["yawrate_err_max_radps"], 4),
        fmt(e["window_0p3s"]["dx_max_m"]), fmt(e["window_0p3s"]["dy_max_m"]),
        fmt(e["window_0p3s"]["dpsi_max_deg"]), fmt(e["resets"])]
    assert "lad" not in _section(text, "State estimate (EKF runs), lap")
    # Observation I: the spread over the SRPT runs with the paper's delay, region A
    a = [by_label[k]["regions"]["A"]["dy_max_m"] for k in LABELS[1:]]
    assert _row(_section(text, "Observations"), "A")[1] == \
        f"{min(a):.3f}–{max(a):.3f} ({max(a) - min(a):.3f})"
    # the grid cases without a run are named
    missing = _section(text, "Missing")
    assert "srpt-ekf-n5-paper-s1" in missing and "lad-none-s1" not in missing


def test_figures_are_written(report):
    text = report["results.md"].read_text()
    for name in EXPERIMENT_FIGURES:
        img = mpimg.imread(report[name])
        assert img.shape[0] > 500 and img.shape[1] > 1000, name  # a real figure, not empty
        assert img[..., :3].std() > 0.05, name
        assert f"]({name})" in text


def test_paper_figures_and_claims_are_written(report, runs, tmp_path):
    """Issue 14: Figs. 8, 11 (seven-mode panels) and 12 (observation boxes) and the claims
    table; Fig. 10b only with a k1 sweep, here a stand-in results table of three points."""
    from tools.reports.paper import PAPER_FIGURES, k1_table, plot_k1

    text = report["results.md"].read_text()
    for name in ("exp_fig08_noise.png", "exp_fig11_modes.png", "exp_fig12_obs.png"):
        img = mpimg.imread(report[name])
        assert img.shape[0] > 400 and img[..., :3].std() > 0.05, name
        assert f"]({name})" in text and PAPER_FIGURES[name] in text
    assert "exp_fig10b_k1.png" not in report
    claims = _section(text, "Paper claims against ours")
    assert "| claim (paper) | ours | verdict |" in claims and "Obs I" in claims
    sweep = tmp_path / "k1"
    sweep.mkdir()
    with open(sweep / "results.csv", "w") as f:
        f.write("point_id,status,operator.k1_radpm,completed,dy_rms_m,dy_max_m\n"
                "a,ok,0.17,True,0.21,0.65\nb,ok,0.2,True,0.18,0.51\nc,ok,0.3,True,0.24,0.70\n")
    rows, sel = k1_table(sweep)
    assert [r["operator.k1_radpm"] for r in rows] == [0.17, 0.2, 0.3] and sel["best"] == 0.2
    assert plot_k1(sweep, tmp_path / "k1.png") == 0.2
    assert mpimg.imread(tmp_path / "k1.png")[..., :3].std() > 0.05


def test_killed_and_missing_runs_are_reported_as_such(runs, tmp_path):
    src = Path(runs[2]["run_dir"])
    killed = tmp_path / "killed"
    shutil.copytree(src, killed)
    (killed / "summary.json").unlink()
    gone = tmp_path / "never-ran"
    paths = write_experiment_report([runs[0]["run_dir"], killed, gone], tmp_path / "rep")
    rows = _csv(paths["results.csv"])
    row = rows[runs[2]["run_id"]]  # the run id comes from config.toml
    assert row["has_summary"] == "false" and row["completed"] == ""
    full = json.loads((src / "summary.json").read_text())
    assert float(row["A_dy_max_m"]) == pytest.approx(full["regions"]["A"]["dy_max_m"],
                                                     rel=1e-12)
    # the EKF figures recomputed from the trajectory equal the vehicle's own summary
    e = full["ekf"]
    assert float(row["ekf_beta_err_max_deg"]) == pytest.approx(e["beta_err_max_deg"], rel=1e-9)
    assert float(row["ekf_win_dy_max_m"]) == pytest.approx(e["window_0p3s"]["dy_max_m"],
                                                           rel=1e-9)
    assert float(row["ekf_win_dpsi_max_deg"]) == pytest.approx(
        e["window_0p3s"]["dpsi_max_deg"], rel=1e-9)
    assert row["ekf_resets"] == ""  # not in the trajectory
    text = paths["results.md"].read_text()
    missing = _section(text, "Missing")
    assert f"`{gone}`: not reported: run folder not found" in missing
    assert "srpt-ekf n1, paper: no summary.json (killed?)" in missing
    assert _row(_section(text, "Runs"), "srpt-ekf n1, paper")[4] == "– (no summary.json)"
    with pytest.raises(ValueError, match="no run folder could be read"):
        write_experiment_report([gone], tmp_path / "rep2")


def test_cli_experiment_report(runs, tmp_path, capsys):
    dirs = [s["run_dir"] for s in runs[:2]]
    assert cli.main(["experiment-report", *dirs, str(tmp_path / "gone"),
                     "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "wrote" in out and "results.csv" in out and "missing or incomplete" in out
    assert (tmp_path / "r" / "results.md").is_file()
    assert not (tmp_path / "r" / "exp_ekf_states.png").exists()  # no EKF run given
    assert cli.main(["experiment-report", str(tmp_path / "gone")]) == 2


def test_srpt_report_shows_the_ekf_figures_for_an_ekf_run(runs, tmp_path):
    paths = write_report([runs[2]["run_dir"]], tmp_path / "rep")
    for name in ("ekf_states.png", "ekf_window.png"):
        assert mpimg.imread(paths[name])[..., :3].std() > 0.05
    assert "ekf_states.png" not in write_report([runs[0]["run_dir"]], tmp_path / "lad")


def _fake(mode, delay, ns=None):
    return SimpleNamespace(summary={"mode": mode, "delay": delay, "seed": 1, "noise_set": ns},
                           traj={"est_beta_rad": np.zeros(1)}, run_dir=Path("x"))


def test_which_runs_go_on_which_figure():
    grid = [_fake(c.mode, c.delay, c.noise_set) for c in EXPERIMENT_GRID]
    fig11 = [(r.summary["mode"], r.summary["delay"], r.summary["noise_set"])
             for r in fig11_runs(grid)]
    assert fig11 == [("lad", "none", None), ("lad", "paper", None),
                     ("srpt-actual", "none", None), ("srpt-actual", "paper", None),
                     ("srpt-ekf", "paper", 5)]
    ekf = [(r.summary["delay"], r.summary["noise_set"]) for r in ekf_figure_runs(grid)]
    assert ekf == [("paper", k) for k in range(1, 6)]
    only_none = [r for r in grid if r.summary["delay"] == "none"]
    assert [r.summary["noise_set"] for r in ekf_figure_runs(only_none)] == [1, 2, 3, 4, 5]
    assert ekf_figure_runs([_fake("lad", "paper")]) == []
    only_ekf = [_fake("srpt-ekf", "none", 2), _fake("srpt-ekf", "none", 3)]
    assert fig11_runs(only_ekf) == [only_ekf[1]]  # the highest noise set


def test_the_sweep_preset_runs_exactly_the_grid():
    """``srpt experiment paper`` runs the sweep preset paper-grid: the same 14 cases."""
    from tools.sweep import load_spec

    got = set()
    for p in load_spec("paper-grid").points():
        cfg = load_config(None, [], **{k: v for k, v in p.settings.items()
                                       if k in ("mode", "delay", "seed", "noise_set")})
        got.add((cfg.mode, cfg.noise_set if cfg.mode == "srpt-ekf" else None, cfg.delay,
                 cfg.seed))
    assert got == {(c.mode, c.noise_set, c.delay, c.seed) for c in EXPERIMENT_GRID}
    assert len(load_spec("paper-grid").points()) == 14


def test_cli_experiment_paper_reports_what_the_sweep_ran(runs, tmp_path, monkeypatch, capsys):
    """The glue: the sweep's ok rows become the report, a failed row is listed, the exit
    status says a point failed, experiment.json records the wall time (the grid itself is
    the sweep engine's, tested in test_sweep.py; here its result is stood in for)."""
    import tools.sweep

    calls = []

    def fake_run_sweep(spec, out_dir, **kw):
        calls.append((spec, Path(out_dir), kw))
        if spec == "k1-tuning":  # no k1 runs here: the report leaves out Fig. 10b
            return []
        rows = [{"point_id": f"p{i}", "status": "ok", "error": None, "run_dir": s["run_dir"],
                 "mode": s["mode"], "delay": s["delay"]} for i, s in enumerate(runs)]
        rows.append({"point_id": "p9", "status": "failed", "error": "RuntimeError: boom",
                     "run_dir": str(tmp_path / "nowhere"), "mode": "srpt-ekf",
                     "delay": "none", "noise_set": 4})
        return rows

    monkeypatch.setattr(tools.sweep, "run_sweep", fake_run_sweep)
    out = tmp_path / "exp"
    rc = cli.main(["experiment", "paper", "--out", str(out), "--workers", "2"])
    assert rc == 1
    kw = {"workers": 2, "scheduler": None, "transport": "inprocess", "progress": True}
    assert calls == [("paper-grid", out / "sweep", kw), ("k1-tuning", out / "k1-tuning", kw)]
    text = capsys.readouterr().out
    assert "3 runs ok, 1 failed" in text and "srpt-ekf n4, none (p9): RuntimeError: boom" in text
    md = (out / "results.md").read_text()
    assert "boom" in md and all(lab in md for lab in LABELS)
    info = json.loads((out / "experiment.json").read_text())
    assert (info["points"], info["ok"], info["failed"], info["workers"]) == (4, 3, 1, 2)
    assert info["wall_time_s"] >= 0


def _claim_row(mode, ns, delay, seed, b):
    return {"mode": mode, "noise_set": ns, "delay": delay, "seed": seed, "completed": True,
            "A_dy_max_m": 0.2, "A_v_mean_mps": 6.0, "B_dy_max_m": b, "B_v_mean_mps": 6.0}


def _verdict(text, claim):
    return _row(text, claim)[-1]


def test_hardly_changes_claims_share_one_criterion():
    """Obs I (noise sets) and Obs III (delay) are judged alike: the largest change of a
    region's max |ΔY| ≤ max(0.05 m, 2 × the seed-to-seed range of one configuration)."""
    from tools.reports.paper import SAME_TOL_M, claims_markdown, seed_floor

    obs1 = "Obs I: noise sets hardly change SRPT's ΔY (delay paper)"
    obs3 = "Obs III: SRPT with delay ≈ SRPT without"
    one = [_claim_row("srpt-actual", None, d, 1, 0.35) for d in ("none", "paper")] + \
        [_claim_row("srpt-ekf", 4, d, 1, b) for d, b in (("none", 0.33), ("paper", 0.29))]
    text = claims_markdown(one)
    assert SAME_TOL_M == 0.05 and "one seed in these rows" in text
    assert _verdict(text, obs1) == "does not hold"  # 0.06 m > 0.05 m
    assert _verdict(text, obs3) == "holds"  # 0.04 m
    # a configuration whose seeds alone range over 0.06 m: the tolerance is twice it
    seeds = one + [_claim_row("srpt-actual", None, "paper", 2, 0.41),
                   _claim_row("srpt-actual", None, "none", 2, 0.35),
                   _claim_row("srpt-ekf", 4, "none", 2, 0.33),
                   _claim_row("srpt-ekf", 4, "paper", 2, 0.29)]
    assert seed_floor(seeds, ["A", "B"]) == pytest.approx(0.06)
    text = claims_markdown(seeds)
    assert "holds if ≤ 0.120 m = max(0.05 m, 2 × seed-to-seed range 0.060 m)" in text
    assert _verdict(text, obs1) == "holds"  # seed means 0.38 against 0.29: 0.09 m
    assert _verdict(text, obs3) == "holds"  # seed 2 of srpt-actual: 0.06 m


def test_the_delay_claim_is_also_judged_on_actual_states_alone():
    """Obs III's delay claim has a second row for srpt-actual alone, so that a miss that only
    the EKF modes make (their window error, README) shows as such."""
    from tools.reports.paper import claims_markdown

    obs3 = "Obs III: SRPT with delay ≈ SRPT without"
    actual = (obs3 + ", on actual states (srpt-actual; the EKF modes add their window "
              "error, README)")
    rows = [_claim_row("srpt-actual", None, d, 1, 0.35) for d in ("none", "paper")] + \
        [_claim_row("srpt-ekf", 1, d, 1, b) for d, b in (("none", 0.35), ("paper", 0.41))]
    text = claims_markdown(rows)
    assert _verdict(text, obs3) == "does not hold" and "srpt-ekf n1, B" in _row(text, obs3)[1]
    assert _verdict(text, actual) == "holds" and "0.000 m (srpt-actual, " in _row(text, actual)[1]
    assert actual not in claims_markdown(rows[2:])  # no srpt-actual rows: no such claim
