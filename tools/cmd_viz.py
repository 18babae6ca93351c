"""``srpt viz``: watch a run in Rerun — subscribe to its telemetry over Zenoh and log it.

The bridge opens a Zenoh *client* session to the delay proxy (by default the proxy's
endpoint from ``--config``): a peer routes to its clients what its other peers publish,
so one connection sees the vehicle's and the operator's telemetry and events as well as
the proxy's delayed streams, without any change to the nodes. It logs to a viewer it
spawns (``--spawn``), to viewers at URLs (``--connect``), to a file (``--save``) and/or a
gRPC server of its own (``--serve PORT``), several at once, and exits when both the
vehicle and the operator have gone (``--keep-running`` to stay), printing its cost.

From a second host::

    srpt viz --run-id RUN --connect-zenoh tcp/PROXY_HOST:7447 --spawn

Bridges with the same run id share one Rerun recording id, so e.g. one per host (each
``--only`` its node) streaming to one viewer (``--connect rerun+http://VIEWER:9876/proxy``)
fill one recording.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import sys
import threading
import time
from pathlib import Path

from tools.cli_common import add_config_args
from tools.viz_process import connectable, open_viewer_transport


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("viz", help="log a run's telemetry to Rerun (live, over Zenoh)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--run-id", default=None, help="run to watch (default: from --config)")
    p.add_argument("--connect-zenoh", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/192.0.2.10:7447 (default: "
                        "the proxy's listen endpoints from the config)")
    p.add_argument("--zenoh-mode", choices=("client", "peer"), default=None,
                   help="client (default: zenoh.viewer.mode; the proxy routes the nodes' "
                        "samples to it); peer only when connecting to a Zenoh router")
    p.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer on this host "
                   "(the default when no other sink is given)")
    p.add_argument("--spawn-port", type=int, default=9876, help="its port (default 9876)")
    p.add_argument("--connect", action="append", default=[], metavar="URL",
                   help="stream to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--save", default=None, metavar="FILE.rrd", help="write a recording file")
    p.add_argument("--serve", type=int, default=None, metavar="PORT",
                   help="host a gRPC server for viewers (rerun rerun+http://HOST:PORT/proxy)")
    p.add_argument("--recording-id", default=None,
                   help="Rerun recording id (default: derived from the run id)")
    p.add_argument("--only", action="append", default=[], choices=("vehicle", "operator"),
                   help="log only this node's data (one bridge per host, shared recording)")
    p.add_argument("--keep-running", action="store_true",
                   help="do not exit when the vehicle and the operator have gone")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds to keep trying to reach the Zenoh endpoint (default: "
                        "zenoh.startup_timeout_s)")
    p.add_argument("--stats", type=Path, default=None, help="write the cost figures (JSON)")
    p.add_argument("--ready-file", type=Path, default=None,
                   help="create this file once subscribed (for orchestration)")
    p.set_defaults(func=run_viz)


def run_viz(args: argparse.Namespace) -> int:
    from common.config import load_config
    from tools import runner
    from tools.viz import RerunBridge, VizOptions, format_cost, open_recording

    cfg = load_config(args.config, args.overrides, run_id=args.run_id)
    if cfg.run_id == "run" and args.run_id is None:
        raise ValueError("give --run-id or a run's --config")
    spawn = args.spawn or not (args.connect or args.save or args.serve is not None)
    options = VizOptions(spawn=spawn, connect=tuple(args.connect), save=args.save,
                         serve_port=args.serve, recording_id=args.recording_id,
                         spawn_port=args.spawn_port)
    connect = tuple(args.connect_zenoh or ()) or cfg.zenoh.viewer.connect or tuple(
        connectable(ep) for ep in cfg.zenoh.proxy.listen)
    mode = args.zenoh_mode or cfg.zenoh.viewer.mode
    timeout_s = args.timeout if args.timeout is not None else cfg.zenoh.startup_timeout_s

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rec = open_recording(cfg.run_id, options, runner.load_track(cfg))
    try:
        transport = open_viewer_transport(cfg, connect, mode, timeout_s)
    except TimeoutError as exc:
        rec.disconnect()
        print(exc, file=sys.stderr)
        return 1
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    bridge = RerunBridge(rec, cfg.run_id, only=tuple(args.only))
    try:
        bridge.attach(transport, watch_alive=not args.keep_running)
        bridge.start()
        if args.ready_file:
            args.ready_file.write_text(f"{os.getpid()}\n")
        print(f"viz: run {cfg.run_id} via Zenoh {mode} of {list(connect)} → "
              f"{options.cli_args()}", flush=True)
        try:
            while not stop.wait(0.1):
                if bridge.ended.is_set():
                    time.sleep(0.5)  # the last samples are still on their way
                    break
        except KeyboardInterrupt:
            pass
    finally:
        stats = bridge.close()
        transport.close()
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    stats["process_cpu_s"] = cpu
    span = stats["sim_span_s"]
    stats["process_cpu_ms_per_sim_s"] = 1e3 * cpu / span if span > 0 else None
    if args.stats:
        args.stats.write_text(json.dumps(stats, indent=2) + "\n")
    print(format_cost(stats), flush=True)
    return 0
