"""``srpt sweep`` and ``srpt sweep-report``: many runs over a grid of settings, and their plots.

``srpt sweep SPEC.toml|PRESET`` expands the spec (format: ``tools/sweep_spec.py``; presets
in ``tools/sweeps/``: paper-grid, k1-tuning, delay-scaling) into points and runs each as one
run with its own run folder, on a Dask local cluster with one single-threaded worker
process per core (``--workers N``), on a running cluster (``--scheduler ADDRESS``) or one
after another in this process (``--workers 0``). Results go to ``DIR/results.jsonl``
(appended as points finish) and ``DIR/results.parquet`` / ``results.csv``; rerunning the
same command skips finished points, Ctrl-C stops keeping them. ``--dry-run`` lists the
points and runs nothing.

``srpt sweep-report RESULTS`` plots max |ΔY| and RMS ΔY per region against each swept
parameter, one line per mode, seeds as min-max bands, and writes ``report.md`` with the
delay at which each mode first exceeds ``--threshold`` metres and, for a spec with
``[select]`` (k1-tuning), the chosen value.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tools.cli_common import at_least


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a parameter sweep (Dask distributed, resumable)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", metavar="SPEC", help="sweep spec TOML file or preset name "
                   "(paper-grid, k1-tuning, delay-scaling)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="sweep folder (default runs/sweeps/<spec name>); reuse it to resume")
    p.add_argument("--workers", type=at_least(0), default=None, metavar="N",
                   help="local worker processes (default: one per core); 0 = serial in "
                        "this process, without Dask")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="use a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (its "
                        "workers need srpt-teleop installed and DIR on a shared disk)")
    p.add_argument("--transport", choices=("inprocess", "zenoh"), default="inprocess",
                   help="inprocess: a point's nodes in one process (default); zenoh: three "
                        "processes per point over Zenoh on loopback")
    p.add_argument("--dry-run", action="store_true", help="list the points, run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=run_sweep_cmd)

    r = sub.add_parser("sweep-report", help="plots and tables from a sweep's results",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("results", type=Path, metavar="RESULTS",
                   help="sweep folder or its results.parquet / results.csv")
    r.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default <sweep folder>/report)")
    r.add_argument("--threshold", type=float, default=1.0, metavar="M",
                   help="max |dY| limit for the 'first exceeding' table, m (default 1)")
    r.set_defaults(func=run_report_cmd)


def run_sweep_cmd(args: argparse.Namespace) -> int:
    from tools.reports.sweep import select_best
    from tools.sweep import load_spec, run_sweep

    spec = load_spec(args.spec)
    out = args.out or Path("runs") / "sweeps" / spec.name
    if args.dry_run:
        from tools.sweep import read_rows

        done = read_rows(out / "results.jsonl")
        points = spec.points()
        print(f"sweep {spec.name}: {len(points)} points, swept {', '.join(spec.swept_keys)}"
              f" (out {out})")
        for p in points:
            status = done.get(p.point_id, {}).get("status", "todo")
            shown = " ".join(f"{k}={p.settings[k]}" for k in spec.swept_keys if k in p.settings)
            print(f"{p.point_id}  {status:<6} {shown}")
        return 0
    try:
        rows = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler,
                         transport=args.transport, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"srpt sweep: interrupted; finished points are kept in {out}; rerun the same "
              f"command to continue")
        return 130
    failed = [r for r in rows if r["status"] != "ok"]
    if spec.select:
        res = select_best([r for r in rows if r["status"] == "ok"], spec.select.by,
                          spec.select.minimise)
        if res["best"] is None:
            print(f"nothing to select: {res['why']}")
        else:
            print(f"best {spec.select.by} = {res['best']} (minimising "
                  f"{' + '.join(spec.select.minimise)}, each over its minimum; alone: "
                  + ", ".join(f"{f} -> {v}" for f, v in res["argmin"].items()) + ")"
                  + ("; at the edge of the swept range" if res["at_edge"] else ""))
    print(f"results: {Path(out) / 'results.parquet'} (and .csv); plots: srpt sweep-report "
          f"{out}")
    return 1 if failed else 0


def run_report_cmd(args: argparse.Namespace) -> int:
    from tools.reports.sweep import write_sweep_report

    paths = write_sweep_report(args.results, args.out, limit_m=args.threshold)
    for path in paths.values():
        print(f"wrote {path}")
    return 0
