"""``srpt station``: the operator node with a person at a web page instead of a model.

The station is the run's operator (Zenoh role ``operator``: same keys, same certificates),
on the wall clock, and serves one page: open the URL it prints in a browser. Bound to
127.0.0.1 by default; ``--host 0.0.0.0`` (or an address) exposes the page to a browser on
another machine, and then only with the per-run access token in the printed URL.

On one machine, ``srpt run --operator human`` starts the proxy, the vehicle and the station
together. On several: start the proxy where both sides reach it (``srpt netem --listen
tcp/0.0.0.0:7447``), the vehicle (``srpt vehicle --connect tcp/PROXY:7447``) and the station
(``srpt station --connect tcp/PROXY:7447``), all with the same ``--config`` (clock =
"wall", the same run_id and wall_origin_unix_us, clocks synchronised by NTP) and the run's
keys (``--keys FILE``, as ``srpt operator``: the station signs as the operator).

Drive with a gamepad or a wheel (the Gamepad API; mapping in ``--station-config``), or the
keyboard: ↑/W throttle — hold it, it is the dead-man pedal —, ↓/S brake, ←/→ or A/D steer
(the axis stays where it is left; space centres it). Mode lad: you steer the car; SRPT
modes: you move the look-ahead point D (yellow), the station sends it as the reference pose.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.cmd_nodes import add_node_args


def add_station_args(p: argparse.ArgumentParser) -> None:
    """The options of the web page, shared with ``srpt run --operator human``."""
    g = p.add_argument_group("operator station (web page)")
    g.add_argument("--station-config", type=Path, default=None, metavar="FILE",
                   help="station settings (TOML: host, port, token, [pilot], [gamepad], "
                        "[keyboard]; see operator_side/station/config.py)")
    g.add_argument("--host", default=None,
                   help="address the page is served on (default 127.0.0.1; anything else "
                        "requires the access token printed in the URL)")
    g.add_argument("--port", type=int, default=None,
                   help="TCP port of the page (default 8765; 0: any free port)")
    g.add_argument("--token", default=None,
                   help="access token of an exposed page (default: a fresh random one; "
                        "a token given here is visible to local users in ps: prefer "
                        "token in --station-config, a file of mode 0600)")


def station_config(args: argparse.Namespace):
    from operator_side.station.config import load_station_config

    return load_station_config(args.station_config, host=args.host, port=args.port,
                               token=args.token).resolved()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("station", help="start the operator station: a person drives from "
                       "a web page", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_args(p)
    p.add_argument("--clock", choices=("wall", "virtual"), default=None,
                   help="wall (default; virtual is refused: a person drives in real time)")
    add_station_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from common.config import merge_override, parse_override, read_toml
    from operator_side.station.config import require_wall_clock
    from tools import cmd_nodes

    raw = read_toml(args.config, "config file") if args.config else {}
    for text in args.overrides:
        merge_override(raw, *parse_override(text))
    require_wall_clock(args.clock or raw.get("clock"))
    station = station_config(args)

    def make(cfg, transport, run_dir, *node_args, **node_kwargs):
        from tools.runner import make_operator

        node = make_operator(cfg, transport, run_dir, *node_args, station=station,
                             **node_kwargs)
        print(f"srpt station: open {node.url}", file=sys.stderr, flush=True)
        if station.host in ("0.0.0.0", "::"):  # noqa: S104 (every interface: say a name)
            import socket

            print(f"srpt station: from another machine: "
                  f"{node.url.replace('127.0.0.1', socket.gethostname(), 1)}",
                  file=sys.stderr, flush=True)
        if run_dir is not None:
            (run_dir / "station_url.txt").touch(mode=0o600)
            (run_dir / "station_url.txt").write_text(node.url + "\n")
        return node

    args.role, args.make_node = "operator", make
    args.overrides = [*args.overrides, 'clock="wall"']  # the default, and the only clock
    return cmd_nodes.run_role(args)
