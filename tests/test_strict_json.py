"""Run files are strict JSON: a non-finite number (a region never reached) is ``null``."""

from __future__ import annotations

import json
import math

import pytest

from common import jsonio
from common.config import load_config
from tools import runner


def strict_loads(text: str):
    def no_constant(name):
        raise ValueError(f"non-strict JSON constant {name}")
    return json.loads(text, parse_constant=no_constant)


def test_non_finite_floats_become_null_at_any_depth():
    obj = {"a": math.nan, "b": [1.0, math.inf, {"c": -math.inf, "d": (2, math.nan)}], "e": "x"}
    assert strict_loads(jsonio.dumps(obj)) == {"a": None, "b": [1.0, None, {"c": None,
                                                                          "d": [2, None]}],
                                               "e": "x"}
    with pytest.raises(ValueError):
        strict_loads(json.dumps(obj))  # what Python's json writes by default


def test_a_short_runs_files_are_strict_json(tmp_path):
    s = runner.run(load_config(None, ["vehicle.s_end_m=30.0"], mode="lad", delay="none",
                               transport="inprocess", out_dir=str(tmp_path)))
    run_dir = tmp_path / s["run_id"]
    summary = strict_loads((run_dir / "summary.json").read_text())
    unreached = [r for r, v in summary["regions"].items() if v["dy_max_m"] is None]
    assert "H" in unreached and summary["regions"]["A"]["dy_max_m"] is not None
    assert s["regions"]["H"]["dy_max_m"] is None  # the returned summary is the file's
    for name in ("vehicle_result.json", "operator_result.json", "netem_stats.json"):
        if (run_dir / name).exists():
            strict_loads((run_dir / name).read_text())
