"""``srpt report RUN_DIR [RUN_DIR ...]``: figures (PNG) and a markdown table from run folders.

Works from the run folders alone (``summary.json``, ``vehicle_traj.csv``, ``config.toml``):
no Rerun, no re-run. Several runs are compared side by side: paths over the map, ΔY
along the track, ΔY/V_x/δ/a_y against time, region-wise max |ΔY| and RMS ΔY bars, and
``report.md`` with a row per run and the region table; EKF runs also get
``ekf_states.png`` (estimated against actual β, ψ̇, F_yF, F_yR) and ``ekf_window.png``
(0.3 s relative-pose window errors), zoomed into regions F and H. Output: ``--out DIR``,
by default ``RUN_DIR/report`` for one run and ``./report`` for several.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="figures and a markdown table from run folders",
                       description=__doc__)
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="run folder(s)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.reports.run import write_report

    out = args.out or (args.run_dirs[0] / "report" if len(args.run_dirs) == 1
                       else Path("report"))
    paths = write_report(args.run_dirs, out)
    for path in paths.values():
        print(f"wrote {path}")
    return 0
