"""``srpt experiment paper`` and ``srpt experiment-report``: the paper's experiment.

``srpt experiment paper`` runs the paper's grid — the sweep preset ``paper-grid``
(``tools/sweeps/paper-grid.toml``: lad, srpt-actual, srpt-ekf noise sets 1–5, each with
delay none and paper; 14 laps) — on the sweep engine (a Dask local cluster, one worker per
core, in-process runs on the virtual clock; resumable: rerun to finish an interrupted
grid), then writes the report below into ``--out`` with ``experiment.json`` (wall time,
workers, points). ``srpt experiment-report RUN_DIR... --out DIR`` writes the report alone:

From run folders alone (``summary.json``, ``vehicle_traj.csv``, ``config.toml``), typically
the 14 runs of the paper's grid (:data:`tools.experiment.EXPERIMENT_GRID`): ``results.csv``
and ``results.md`` (one row per run: mode, noise set, delay, completed, region-wise max
|ΔY|, RMS ΔY and mean speed A–H, lap figures, EKF errors for the lap and in F and H) and
figures in the spirit of the paper's Figs. 11–16. A folder that cannot be read is listed
as missing in ``results.md``; a run without ``summary.json`` (killed) is reported from its
trajectory.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tools.cli_common import at_least


def register(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser("experiment", help="run the paper's experiment grid and report it",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("which", choices=("paper",), help="the experiment (paper: SPEC §9's grid)")
    e.add_argument("--out", type=Path, default=Path("runs") / "experiment-paper",
                   metavar="DIR", help="output folder (default runs/experiment-paper); the "
                   "runs go to DIR/sweep, reuse DIR to resume")
    e.add_argument("--workers", type=at_least(0), default=None, metavar="N",
                   help="local worker processes (default: one per core); 0 = one after "
                        "another in this process")
    e.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="a running Dask scheduler to use instead of a local cluster")
    e.add_argument("--transport", choices=("inprocess", "zenoh"), default="inprocess",
                   help="inprocess (default) or zenoh (three processes per run)")
    e.add_argument("--no-progress", action="store_true", help="no progress line")
    e.set_defaults(func=run_experiment)

    p = sub.add_parser("experiment-report", help="the paper's results table and figures "
                       "from run folders", description=__doc__)
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="run folder(s)")
    p.add_argument("--out", type=Path, default=Path("experiment"), metavar="DIR",
                   help="output folder (default: ./experiment)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.reports.experiment import write_experiment_report

    paths = write_experiment_report(args.run_dirs, args.out)
    for path in paths.values():
        print(f"wrote {path}")
    text = paths["results.md"].read_text()
    if "\n## Missing\n" in text:  # say so here too, not only in the file
        section = text.split("\n## Missing\n", 1)[1].split("\n## ", 1)[0].strip()
        print(f"missing or incomplete runs:\n{section}")
    return 0


def _case_label(row: dict) -> str:
    """A sweep row's case as the report labels it: "srpt-ekf n3, paper (p…)"."""
    from tools.reports.runs import delay_name, mode_name

    return f"{mode_name(row)}, {delay_name(row)} ({row['point_id']})"


def run_experiment(args: argparse.Namespace) -> int:
    import json
    import os
    import time

    from tools.reports.experiment import write_experiment_report
    from tools.sweep import run_sweep

    t0 = time.perf_counter()
    try:
        rows = run_sweep("paper-grid", args.out / "sweep", workers=args.workers,
                         scheduler=args.scheduler, transport=args.transport,
                         progress=not args.no_progress)
        # the k1 tuning of the look-ahead driver (SPEC §8, paper Fig. 10b; issue 14)
        k1_rows = run_sweep("k1-tuning", args.out / "k1-tuning", workers=args.workers,
                            scheduler=args.scheduler, transport=args.transport,
                            progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"srpt experiment: interrupted; finished runs are kept in {args.out}; "
              f"rerun the same command to continue")
        return 130
    wall_s = time.perf_counter() - t0
    ok = [r["run_dir"] for r in rows if r["status"] == "ok"]
    failed = [(_case_label(r), r.get("error") or "failed") for r in rows if r["status"] != "ok"]
    failed += [(f"k1-tuning ({r['point_id']})", r.get("error") or "failed") for r in k1_rows
               if r["status"] != "ok"]
    paths = write_experiment_report(ok, args.out, failed, k1_sweep=args.out / "k1-tuning")
    info = {"experiment": args.which, "wall_time_s": wall_s, "points": len(rows),
            "ok": len(ok), "failed": len(failed), "transport": args.transport,
            "workers": (None if args.scheduler else
                        args.workers if args.workers is not None else os.cpu_count()),
            "scheduler": args.scheduler, "cpu_count": os.cpu_count()}
    (args.out / "experiment.json").write_text(json.dumps(info, indent=2) + "\n")
    for path in paths.values():
        print(f"wrote {path}")
    where = (f"the cluster at {args.scheduler}" if args.scheduler
             else f"{info['workers']} local worker(s)" if info["workers"] else "this process")
    print(f"experiment {args.which}: {len(ok)} runs ok, {len(failed)} failed, "
          f"{wall_s:.0f} s wall on {where}; table in {paths['results.md']}")
    for label, error in failed:
        print(f"  failed: {label}: {error}")
    return 0 if not failed else 1
