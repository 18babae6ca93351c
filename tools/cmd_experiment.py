"""``srpt experiment-report RUN_DIR... --out DIR``: the paper's results table and figures.

From run folders alone (``summary.json``, ``vehicle_traj.csv``, ``config.toml``), typically
the 14 runs of the paper's grid (:data:`tools.experiment.EXPERIMENT_GRID`): ``results.csv``
and ``results.md`` (one row per run: mode, noise set, delay, completed, region-wise max
|ΔY|, RMS ΔY and mean speed A–H, lap figures, EKF errors for the lap and in F and H) and
figures in the spirit of the paper's Figs. 11–16. A folder that cannot be read is listed
as missing in ``results.md``; a run without ``summary.json`` (killed) is reported from its
trajectory. Running the grid is the sweep engine's job (``srpt sweep``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment-report", help="the paper's results table and figures "
                       "from run folders", description=__doc__)
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="run folder(s)")
    p.add_argument("--out", type=Path, default=Path("experiment"), metavar="DIR",
                   help="output folder (default: ./experiment)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.experiment import write_experiment_report

    paths = write_experiment_report(args.run_dirs, args.out)
    for path in paths.values():
        print(f"wrote {path}")
    text = paths["results.md"].read_text()
    if "\n## Missing\n" in text:  # say so here too, not only in the file
        section = text.split("\n## Missing\n", 1)[1].split("\n## ", 1)[0].strip()
        print(f"missing or incomplete runs:\n{section}")
    return 0
