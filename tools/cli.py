"""The ``srpt`` command line.

Each sub-command lives in a module of its own under ``tools/`` that exposes
``register(subparsers)``; this file only collects them and dispatches. Modules
keep heavy imports (casadi, matplotlib, zenoh) inside their handlers so that
``srpt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: Modules that contribute sub-commands, in the order shown by ``--help``.
COMMAND_MODULES = (
    "tools.cmd_run",
    "tools.cmd_track",
    "tools.cmd_nodes",
    "tools.cmd_station",
    "tools.cmd_certs",
    "tools.cmd_tune",
    "tools.cmd_bench",
    "tools.cmd_viz",
    "tools.cmd_report",
    "tools.cmd_sweep",
    "tools.cmd_experiment",
    "tools.cmd_export",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="srpt",
        description="SRPT vehicle-teleoperation emulator: plant, track, delays, controllers.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:  # bad input: say so, no traceback
        print(f"srpt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head & co., which stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        return 0


if __name__ == "__main__":
    sys.exit(main())
