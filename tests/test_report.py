"""Reports from run folders (tools/reports/run.py, ``srpt report``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from common.config import load_config
from tools import cli, runner
from tools.reports.run import FIGURES, write_report
from tools.reports.runs import fmt, load_run

SHORT = ["vehicle.s_end_m=50"]  # regions A and B, ~8 s simulated


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The look-ahead driver without delay and with the paper's delay."""
    tmp = tmp_path_factory.mktemp("report")
    out = []
    for delay in ("none", "paper"):
        cfg = load_config(None, SHORT, mode="lad",
                          transport="inprocess", delay=delay, out_dir=str(tmp))
        out.append(runner.run(cfg))
    return out


def _row(text: str, first_cell: str) -> list[str]:
    line = next(x for x in text.splitlines() if x.startswith(f"| {first_cell} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_report_of_two_runs_has_the_figures_and_the_numbers(two_runs, tmp_path):
    paths = write_report([s["run_dir"] for s in two_runs], tmp_path / "rep")
    for name in FIGURES:
        img = mpimg.imread(paths[name])
        assert img.shape[0] > 500 and img.shape[1] > 1000, name  # a real figure, not empty
        assert img[..., :3].std() > 0.05, name
    text = paths["report.md"].read_text()
    for name in FIGURES:
        assert f"]({name})" in text
    for label, s in zip(("lad, none, seed 1", "lad, paper, seed 1"), two_runs, strict=True):
        row = _row(text, label)
        assert row[1:4] == [s["mode"], s["delay"], str(s["seed"])]
        assert row[5] == f"{s['sim_time_s']:.2f}"
        assert row[6] == f"{s['dy_max_m']:.3f}" and row[7] == f"{s['dy_rms_m']:.3f}"
        assert row[10] == str(s["messages"]["sent"])
    # region table: the two runs side by side, regions not reached shown as "–"
    a, b = (s["regions"] for s in two_runs)
    row_a = _row(text, "A")
    assert row_a[1] == "1"
    assert row_a[2:] == [f"{a['A']['dy_max_m']:.3f}", f"{a['A']['dy_rms_m']:.3f}",
                         f"{b['A']['dy_max_m']:.3f}", f"{b['A']['dy_rms_m']:.3f}"]
    assert a["A"]["dy_max_m"] != b["A"]["dy_max_m"]  # the delay shows
    assert _row(text, "H")[2:] == ["–"] * 4


def test_a_run_without_summary_is_reported_from_its_trajectory(two_runs, tmp_path):
    src = Path(two_runs[1]["run_dir"])
    killed = tmp_path / "killed"
    shutil.copytree(src, killed)
    (killed / "summary.json").unlink()
    run = load_run(killed)
    assert not run.from_summary
    full = json.loads((src / "summary.json").read_text())
    for region in ("A", "B"):
        for key in ("dy_max_m", "dy_rms_m"):
            assert run.summary["regions"][region][key] == pytest.approx(
                full["regions"][region][key], rel=1e-12)
    assert run.summary["dy_max_m"] == pytest.approx(full["dy_max_m"], rel=1e-12)
    text = write_report([killed], tmp_path / "rep")["report.md"].read_text()
    assert "no summary.json" in text


def test_cli_report(two_runs, tmp_path, capsys):
    dirs = [s["run_dir"] for s in two_runs]
    assert cli.main(["report", *dirs, "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "report.md").is_file()
    assert "wrote" in capsys.readouterr().out
    assert cli.main(["report", str(tmp_path / "missing")]) == 2


def test_the_report_links_its_figures_not_itself_and_names_a_bad_summary(two_runs, tmp_path):
    text = write_report([s["run_dir"] for s in two_runs], tmp_path / "r")["report.md"]
    assert "(trajectory.png)" in text.read_text() and "(report.md)" not in text.read_text()
    bad = tmp_path / "bad"
    shutil.copytree(two_runs[0]["run_dir"], bad)
    (bad / "summary.json").write_text('{"mode": "la')
    with pytest.raises(ValueError, match=r"bad/summary\.json: not valid JSON"):
        load_run(bad)


def test_fmt():
    assert [fmt(None), fmt(float("nan")), fmt(True), fmt(3), fmt(0.12345)] == \
        ["–", "–", "yes", "3", "0.123"]
