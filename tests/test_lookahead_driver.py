"""The look-ahead driver's k₁ tuning (SPEC §8, paper Fig. 10b; issue 14).

The paper tuned k₁ over [0.17 : 0.002 : 0.30] on regions A–C, minimising ΔY_RMS and ΔY_max,
and found 0.213 inside the range. With the look-ahead point along the CG's velocity
direction (common/lookahead.py) the full sweep (the ``k1-tuning`` preset)
selects 0.194 (RMS minimal at 0.206–0.210, max at 0.188); along the heading it selected
~0.14, below the range. Here five points of that sweep: the selection among them is
inside the range, in [0.19, 0.24].
"""

from __future__ import annotations

import pytest

from common.config import load_config
from tools import runner
from tools.reports.sweep import select_best


@pytest.mark.slow
def test_k1_optimum_lies_inside_the_papers_range(tmp_path):
    rows = []
    for k1 in (0.17, 0.194, 0.213, 0.25, 0.30):
        cfg = load_config(None, mode="lad", delay="none", transport="inprocess",
                          out_dir=str(tmp_path), run_id=f"k1-{k1}",
                          **{"operator.k1_radpm": k1, "vehicle.s_end_m": 187.1})
        s = runner.run(cfg)
        rows.append({"status": "ok", "operator.k1_radpm": k1, **s})
    sel = select_best(rows, "operator.k1_radpm", ["dy_rms_m", "dy_max_m"])
    # measured: RMS 0.213, 0.1855, 0.1836, 0.2033, 0.2409 m; max 0.652, 0.506, 0.532,
    # 0.598, 0.696 m: selected 0.194
    assert not sel["at_edge"]
    assert 0.19 <= sel["best"] <= 0.24
    assert all(r["completed"] for r in rows)
