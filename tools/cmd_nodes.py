"""``srpt vehicle``, ``srpt operator``, ``srpt netem``: one node per process, over Zenoh.

For separate hosts: start the proxy where both sides can reach it, e.g.
``srpt netem --listen tcp/192.0.2.10:7447``, then ``srpt vehicle --connect
tcp/192.0.2.10:7447`` on the car's host and ``srpt operator --connect …`` on the
operator's, all with the same ``--config`` (run id, mode, delay, seed). Each node writes
its log into ``--run-dir`` (default ``<out_dir>/<run_id>``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import threading
from pathlib import Path

from tools.cli_common import add_config_args

ROLES = {"vehicle": "the vehicle node (plant, sensors, control)",
         "operator": "the operator node (look-ahead driver / human model)",
         "netem": "the delay proxy between vehicle and operator"}


def register(sub: argparse._SubParsersAction) -> None:
    for role, text in ROLES.items():
        p = sub.add_parser(role, help=f"start {text} alone", description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_config_args(p)
        p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 "
                            "(tls/... with zenoh.tls_dir)")
        p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh endpoint to connect to")
        p.add_argument("--run-dir", type=Path, default=None, help="folder for this node's logs")
        p.set_defaults(func=run_role, role=role)


def run_role(args: argparse.Namespace) -> int:
    from common.config import EndpointConfig, load_config, to_toml
    from common.runtime import run_node
    from common.zenoh_transport import ZenohConfig, ZenohTransport
    from tools import runner

    cfg = load_config(args.config, args.overrides)
    role = "proxy" if args.role == "netem" else args.role
    ep: EndpointConfig = getattr(cfg.zenoh, role)
    ep = dataclasses.replace(ep, listen=tuple(args.listen) if args.listen else ep.listen,
                             connect=tuple(args.connect) if args.connect else ep.connect)
    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, **{role: ep}))
    run_dir = args.run_dir or Path(cfg.out_dir) / cfg.run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (run_dir / "config.toml").exists():
        (run_dir / "config.toml").write_text(to_toml(cfg))
    transport = ZenohTransport(ZenohConfig.for_role(cfg.zenoh, role, cfg.run_id))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        if args.role == "netem":
            from netem.proxy import run_proxy

            proxy = runner.make_proxy(cfg, transport, run_dir)
            try:
                stats = run_proxy(proxy, stop)
            finally:
                runner.write_json(run_dir / "netem_stats.json", proxy.stats())
                proxy.close()
            print(json.dumps(stats))
        else:
            make = getattr(args, "make_node", None) or (  # srpt station brings its own
                runner.make_vehicle if args.role == "vehicle" else runner.make_operator)
            node = make(cfg, transport, run_dir)
            try:
                run_node(node, cfg.zenoh.startup_timeout_s, stop)
                print(json.dumps({"node": node.name, "loop_wall_time_s": node.loop_wall_time_s,
                                  "wait_s": node.wait_s, "waits": node.waits}))
            finally:
                node.close()
    except KeyboardInterrupt:
        return 130
    finally:
        transport.close()
    return 0
