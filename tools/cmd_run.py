"""``srpt run``: one teleoperation run — vehicle, delay proxy and operator — and its summary.

By default the three nodes run as separate processes talking over Zenoh on loopback, on
the virtual clock (simulated time, deterministic). ``--transport inprocess`` runs the
same nodes in one process; ``--clock wall`` runs in real time. The run folder
(``runs/<run id>/``) receives the config, every node's message log, the vehicle's
trajectory and ``summary.json``. ``--viewer``, ``--rrd FILE`` and ``--viz-connect URL`` log
the run to Rerun alongside (``tools/viz.py``; its cost goes to ``viz_stats.json``).

The whole configuration (link file, track, TLS files, endpoints) is checked before any node
starts. Exit codes: 0 the lap completed; 1 it did not (off course, time limit); 2 a
mistake in the input, told in one line; 3 a node failed (its own message is printed);
130 interrupted (Ctrl-C or SIGTERM: every node stops, the summary so far is written,
marked "interrupted": true).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from common import jsonio
from tools.cli_common import (
    EXIT_INTERRUPTED,
    EXIT_LAP_INCOMPLETE,
    EXIT_NODE_FAILED,
    EXIT_USER_ERROR,
    StopSignals,
    add_config_args,
)

START_IN_S = 10.0
"""``--operator human``: seconds from launch to the run's start by default."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run vehicle, proxy and operator; print region-wise dY",
                       description=__doc__)
    add_config_args(p)
    p.add_argument("--mode", default=None,
                   help="srpt-actual (default), srpt-ekf or lad")
    p.add_argument("--delay", default=None,
                   help="link preset (none, paper, urban5g, w2s5g, rural5g, lossy) or a link "
                        "TOML file (default paper)")
    p.add_argument("--transport", choices=("zenoh", "inprocess"), default=None,
                   help="zenoh: three processes (default); inprocess: one process")
    p.add_argument("--clock", choices=("virtual", "wall"), default=None,
                   help="virtual: simulated time (default); wall: real time")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 1)")
    p.add_argument("--noise-set", type=int, default=None, choices=range(1, 6), metavar="1..5",
                   help="srpt-ekf: measurement-noise set (SPEC §4, default 1)")
    p.add_argument("--track", default=None, help="track file (default: the paper's course)")
    p.add_argument("--out-dir", default=None, help="where run folders go (default runs)")
    p.add_argument("--summary", type=Path, default=None, help="also write summary JSON here")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    v = p.add_argument_group("Rerun (live view; see srpt viz)")
    v.add_argument("--viewer", action="store_true", help="spawn a Rerun viewer and stream "
                   "the run to it")
    v.add_argument("--rrd", default=None, metavar="FILE", help="save the run as a Rerun "
                   "recording")
    v.add_argument("--viz-connect", action="append", default=[], metavar="URL",
                   help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--mcap", type=Path, default=None, metavar="FILE",
                   help="also record the telemetry and write the run as an MCAP file "
                        "(srpt export)")
    p.add_argument("--operator", choices=("model", "human"), default="model",
                   help="model: the look-ahead driver or the human model (default); human: "
                        "a person drives from the station's web page (srpt station; wall "
                        "clock)")
    p.add_argument("--start-in", type=float, default=None, metavar="S",
                   help="--operator human: seconds from launch to the run's start, to open "
                        "the page (default 10)")
    from tools.cmd_station import add_station_args

    add_station_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with StopSignals() as signals:
        return _run(args, signals)


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _write_summary(path: Path | None, summary: dict) -> str:
    """The summary as JSON text, also written to ``path`` (``--summary``) if given."""
    text = jsonio.dumps(summary, indent=2)
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    return text


def _export_mcap(args: argparse.Namespace, run_dir: str) -> None:
    """``--mcap FILE``: the run folder as an MCAP recording."""
    if args.mcap is None:
        return
    from tools.cmd_export import print_export
    from tools.mcap_export import export_mcap

    result = export_mcap(run_dir, args.mcap)
    if not args.json:
        print_export(result, args.mcap)


def _run(args: argparse.Namespace, signals: StopSignals) -> int:
    from common.config import load_config

    if args.summary is not None and args.summary.is_dir():  # found before the lap, not after
        raise ValueError(f"--summary {args.summary} is a folder: give a file to write")
    station = None
    given = [f"--{k.replace('_', '-')}" for k in ("station_config", "host", "port", "token",
                                                  "start_in") if getattr(args, k) is not None]
    if given and args.operator != "human":  # the page's options would do nothing
        raise ValueError(f"{', '.join(given)}: for --operator human only")
    if args.operator == "human":
        from operator_side.station.config import require_wall_clock
        from tools.cmd_station import station_config

        require_wall_clock(args.clock)
        args.clock, station = "wall", station_config(args)
    cfg = load_config(args.config, args.overrides, mode=args.mode, delay=args.delay,
                      transport=args.transport, clock=args.clock, seed=args.seed,
                      noise_set=args.noise_set,
                      track=args.track, out_dir=args.out_dir)
    if cfg.transport == "zenoh":  # the nodes' fork server imports beside what follows
        from tools.node_process import start_server

        start_server()
    from tools import runner

    if station is not None and station.port == 0:  # the page's address is printed first
        station = dataclasses.replace(station, port=runner.free_port())
    if station is not None:
        args.start_in = START_IN_S if args.start_in is None else args.start_in
        if args.start_in < 0:
            raise ValueError(f"--start-in must be ≥ 0, got {args.start_in}")
        cfg = dataclasses.replace(cfg, wall_origin_unix_us=time.time_ns() // 1000
                                  + int((runner.WALL_START_S + args.start_in) * 1e6))
        print(f"srpt run: the station's page: {station.url()} (the run starts in "
              f"{runner.WALL_START_S + args.start_in:.0f} s)", file=sys.stderr, flush=True)
    viz = None
    if args.viewer or args.rrd or args.viz_connect:
        from tools.viz import VizOptions

        viz = VizOptions(spawn=args.viewer, save=args.rrd, connect=tuple(args.viz_connect))
    try:
        summary = runner.run(cfg, viz=viz, telemetry_log=args.mcap is not None,
                             stop=signals.event, station=station)
    except runner.NodeFailed as exc:  # the node's own message, no launcher traceback
        print(f"srpt run: {exc}", file=sys.stderr)
        if exc.summary is not None:
            _write_summary(args.summary, exc.summary)
            if exc.summary["sim_time_s"] > 0:  # (a node refusing its input ran no tick)
                print(f"srpt run: the lap so far ({exc.summary['sim_time_s']:.2f} s "
                      f"simulated) in {Path(exc.summary['run_dir']) / 'summary.json'}",
                      file=sys.stderr)
            _export_mcap(args, exc.summary["run_dir"])
        return EXIT_USER_ERROR if exc.user_error else EXIT_NODE_FAILED
    from common.metrics import format_region_table  # numpy: after the node processes started

    text = _write_summary(args.summary, summary)
    if args.json:
        print(text)
    else:
        m = summary["messages"]
        print(f"mode {summary['mode']}, delay {summary['delay']}, seed {summary['seed']}, "
              f"{summary['transport']}, {summary['clock']} clock")
        print(format_region_table(summary["regions"]))
        print(f"lap: max|dY| {_fmt(summary['dy_max_m'], '.3f')} m, RMS dY "
              f"{_fmt(summary['dy_rms_m'], '.3f')} m, "
              f"{summary['sim_time_s']:.1f} s simulated in {summary['wall_time_s']:.1f} s "
              f"wall; messages sent {m['sent']}, delivered {m['delivered']}, dropped "
              f"{m['dropped']}, rejected {m['rejected']}; safe stops {summary['safe_stops']}"
              + ("  (INTERRUPTED)" if summary["interrupted"] else
                 "" if summary["completed"] else "  (DID NOT COMPLETE)"))
        road = summary.get("off_road")
        if road is not None:
            print("left the road: " + (f"{road['time_s']:.2f} s beyond an edge, first at "
                                       f"s = {road['first_s_m']:.1f} m, at most "
                                       f"{road['max_beyond_edge_m']:.2f} m"
                                       if road["left_road"] else "never"))
        viz_stats = Path(summary["run_dir"]) / "viz_stats.json"
        if viz is not None and viz_stats.exists():
            from tools.viz import format_cost

            print(format_cost(json.loads(viz_stats.read_text())))
        print(f"run folder: {summary['run_dir']}")
    _export_mcap(args, summary["run_dir"])  # (an interrupted run's too: the lap so far)
    if summary["interrupted"]:
        print(f"srpt run: interrupted by {signals.name or 'a stop'} after "
              f"{summary['sim_time_s']:.2f} s simulated; partial summary in "
              f"{Path(summary['run_dir']) / 'summary.json'}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0 if summary["completed"] else EXIT_LAP_INCOMPLETE
