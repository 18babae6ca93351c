"""``srpt vehicle``, ``srpt operator``, ``srpt netem``: one node per process, over Zenoh.

For separate hosts: start the proxy where both sides can reach it, e.g.
``srpt netem --listen tcp/192.0.2.10:7447``, then ``srpt vehicle --connect
tcp/192.0.2.10:7447`` on the car's host and ``srpt operator --connect …`` on the
operator's, all with the same ``--config`` (run id, mode, delay, seed). Each node writes
its log into ``--run-dir`` (default ``<out_dir>/<run_id>``).

Keys: ``srpt keys init keys.json`` once; give the vehicle and the operator that file and
the proxy only its part (``srpt keys export keys.json --role netem netem-keys.json``),
with ``--keys FILE`` (or ``auth.key_file``, or the file's text in ``$SRPT_KEYS``).

Before it opens its session a node checks its part of the configuration
(:func:`tools.preflight.check_node`); a node with ``--connect`` endpoints waits for one of
them up to ``zenoh.startup_timeout_s``, then names them. A mistake is one line and exit 2.
The operator and the proxy end 0.5 s after the vehicle ends or disappears
(:mod:`common.lifecycle`); the vehicle never ends for a lost peer (it stops safely and
waits). SIGINT, SIGTERM or SIGHUP stop a node cleanly, exit 130: log flushed, trajectory
written, its result so far in ``ROLE_result.json`` marked ``"interrupted": true``.
"""

from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import json
import os
import sys
import threading
from pathlib import Path

from tools.cli_common import EXIT_INTERRUPTED, LAUNCHER_ENV, StopSignals, add_config_args

ROLES = {"vehicle": "the vehicle node (plant, sensors, control)",
         "operator": "the operator node (look-ahead driver / human model)",
         "netem": "the delay proxy between vehicle and operator"}


def register(sub: argparse._SubParsersAction) -> None:
    for role, text in ROLES.items():
        p = sub.add_parser(role, help=f"start {text} alone", description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_node_args(p)
        p.set_defaults(func=run_role, role=role)


def add_node_args(p: argparse.ArgumentParser) -> None:
    """What every node's command takes: the run's configuration, endpoints, logs, keys."""
    add_config_args(p)
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 "
                        "(tls/... with zenoh.tls_dir)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (the proxy's, for the vehicle and "
                        "the operator)")
    p.add_argument("--run-dir", type=Path, default=None, help="folder for this node's logs")
    p.add_argument("--keys", type=Path, default=None, metavar="FILE",
                   help="key file (srpt keys init; mode 0600) with this role's part; default "
                        "auth.key_file, else $SRPT_KEYS")


def run_role(args: argparse.Namespace) -> int:
    """One node until its end; SIGINT/SIGTERM stop it cleanly (exit 130): logs flushed,
    the trajectory written, the node's result so far marked ``"interrupted": true``."""
    faulthandler.enable()  # a native crash leaves its threads' stacks in the node's stderr
    with StopSignals() as signals:
        launcher = os.environ.get(LAUNCHER_ENV)
        if launcher:  # started by srpt run: stop with it
            signals.stop_with_launcher(int(launcher))
        return _run_role(args, signals)


def _run_role(args: argparse.Namespace, signals: StopSignals) -> int:
    from common.auth import ENV_VAR, find_keyring
    from common.config import DEFAULT_RUN_ID, EndpointConfig, load_config, to_toml
    from tools import preflight

    cfg = load_config(args.config, args.overrides)
    role = "proxy" if args.role == "netem" else args.role
    ep: EndpointConfig = getattr(cfg.zenoh, role)
    ep = dataclasses.replace(ep, listen=tuple(args.listen) if args.listen else ep.listen,
                             connect=tuple(args.connect) if args.connect else ep.connect)
    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, **{role: ep}))
    track = preflight.check_node(cfg, args.role)  # before any session or run folder
    if cfg.run_id == DEFAULT_RUN_ID:  # srpt run gives its nodes a fresh one
        raise ValueError(f"run_id: give this run an id of its own, the same for its nodes "
                         f"(run_id in the config file, or --set run_id=NAME): the run's keys "
                         f"derive from it, and with the default {DEFAULT_RUN_ID!r} every "
                         f"run would accept what was recorded of another")
    keyring = find_keyring(args.keys or cfg.auth.key_file)
    os.environ.pop(ENV_VAR, None)  # read: not in what this node starts (the C compiler…)
    if keyring is None:
        raise ValueError(f"no keys: give --keys FILE (make one with 'srpt keys init FILE'), "
                         f"auth.key_file, or ${ENV_VAR}")
    keyring.for_role(args.role)  # names what a partial key file lacks, before any session
    run_dir = args.run_dir or Path(cfg.out_dir) / cfg.run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (run_dir / "config.toml").exists():
        (run_dir / "config.toml").write_text(to_toml(cfg))
    from common.zenoh_transport import ZenohConfig, ZenohTransport

    timeout_s = cfg.zenoh.startup_timeout_s  # to reach the proxy, then for the peers
    transport = ZenohTransport(ZenohConfig.for_role(cfg.zenoh, role, cfg.run_id))
    try:
        if args.role == "netem":
            if not transport.wait_connected(timeout_s, signals.event):
                return _interrupted(args.role, signals, run_dir)
            return _run_proxy(cfg, transport, run_dir, signals, keyring)
        return _run_node(args.role, cfg, transport, run_dir, timeout_s, signals, keyring,
                         track, getattr(args, "make_node", None))  # srpt station's own
    finally:
        transport.close()


def _interrupted(role: str, signals: StopSignals, run_dir: Path, t_s: float | None = None
                 ) -> int:
    at = f" at t = {t_s:.2f} s" if t_s is not None else ""
    print(f"srpt {role}: stopped by {signals.name}{at}; logs in {run_dir}", file=sys.stderr)
    return EXIT_INTERRUPTED


def _run_proxy(cfg, transport, run_dir: Path, signals: StopSignals, keyring) -> int:
    """The proxy until both directions end, a signal, or the vehicle's disappearance
    (:mod:`common.lifecycle`): at once if its stream had not ended, else when the
    operator's has ended or the operator has gone too (what is in flight goes out)."""
    from common import keys
    from common.lifecycle import PeerLoss
    from netem.proxy import run_proxy
    from tools import runner

    stop = signals.event
    losses = {node: PeerLoss(node) for node in ("vehicle", "operator")}
    own = {keys.alive(cfg.run_id, node): node for node in losses}  # theirs, not our relays
    token = dict.fromkeys(losses, False)
    was = dict.fromkeys(losses, False)

    def on_alive(key: str, alive: bool) -> None:
        node = own.get(key)
        if node is not None:
            token[node] = alive

    proxy = runner.make_proxy(cfg, transport, run_dir, keyring)

    def vehicle_gone() -> bool:
        for node, loss in losses.items():  # alive: its token and its heartbeats (a token
            now = token[node] and proxy.beats.fresh(node)  # anyone may declare)
            if now != was[node]:
                was[node] = now
                loss.on_change(node, now)
        down_ended = proxy.dirs[keys.DOWN].final
        return losses["vehicle"].expired() and (not down_ended
                                                or losses["operator"].expired())

    def watch_vehicle() -> None:
        while not stop.wait(0.05):
            if vehicle_gone():
                stop.set()

    watch = transport.watch_alive(keys.alive(cfg.run_id), on_alive)
    threading.Thread(target=watch_vehicle, daemon=True, name="vehicle-watch").start()
    try:
        stats = run_proxy(proxy, stop)
        orphaned = not proxy.done.is_set() and losses["vehicle"].expired()
    finally:
        watch.close()
        runner.write_json(run_dir / "netem_stats.json", proxy.stats())
        proxy.close()
    if signals.signum is not None:
        return _interrupted("netem", signals, run_dir)
    if orphaned:
        print("srpt netem: the vehicle disappeared; the proxy ends", file=sys.stderr)
    print(json.dumps(stats))
    return 0


def _run_node(role: str, cfg, transport, run_dir: Path, timeout_s: float,
              signals: StopSignals, keyring, track=None, make=None) -> int:
    """The vehicle or the operator (on ``track``, None: the run's) until its end or a
    signal; ``make``: the node's factory instead of the role's (``srpt station``). The
    node is built while its session's link comes up (it sends nothing before
    :func:`common.runtime.run_node` starts it)."""
    from common.runtime import run_node
    from tools import runner

    make = make or (runner.make_vehicle if role == "vehicle" else runner.make_operator)
    node = make(cfg, transport, run_dir, keyring, track=track)
    try:
        if not transport.wait_connected(timeout_s, signals.event):
            return _interrupted(role, signals, run_dir)
        run_node(node, timeout_s, signals.event)  # (a stop mid-run still calls finish())
        interrupted = signals.signum is not None and node.next_tick_us() is not None
        if interrupted:  # the result so far, for srpt run's partial summary
            result = getattr(node, "summary", None) or node.result()
            runner.write_json(run_dir / f"{role}_result.json", {**result, "interrupted": True})
    finally:
        node.close()  # flushes the log and writes the trajectory
    if interrupted:
        return _interrupted(role, signals, run_dir, node.t_us / 1e6)
    print(json.dumps({"node": node.name, "loop_wall_time_s": node.loop_wall_time_s,
                      "wait_s": node.wait_s, "waits": node.waits}))
    return 0
