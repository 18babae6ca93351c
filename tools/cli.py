"""The ``srpt`` command line.

Each sub-command lives in a module of its own under ``tools/`` that exposes
``register(subparsers)``; this file only collects them and dispatches. Modules
keep heavy imports (casadi, matplotlib, zenoh) inside their handlers so that
``srpt --help`` stays fast.

Exit codes (README "Exit codes"): 0 done (``srpt run``: the lap completed); 1 ``srpt run``:
the lap ran but did not complete; 2 a user's mistake — bad configuration or input file, a
port in use, nothing at an endpoint, peers that never appeared — told in one line naming
its cause, without a traceback; 3 ``srpt run``: a node failed (its own message is
printed); 130 interrupted (SIGINT or SIGTERM; ``srpt run`` writes a partial summary).
A Python traceback means a bug.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from tools.cli_common import EXIT_INTERRUPTED, EXIT_USER_ERROR, USER_ERRORS, exit_process

#: Modules that contribute sub-commands, in the order shown by ``--help``.
COMMAND_MODULES = (
    "tools.cmd_run",
    "tools.cmd_track",
    "tools.cmd_nodes",
    "tools.cmd_station",
    "tools.cmd_certs",
    "tools.cmd_keys",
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
    except BrokenPipeError:  # output piped into head & co., which stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        return 0
    except USER_ERRORS as exc:  # bad input: say so, no traceback
        print(f"srpt {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the command took signals
        print(f"srpt {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def entry() -> None:
    """The ``srpt`` program: :func:`main`, then the process's exit (in a process that
    loaded Zenoh without the interpreter's teardown: :func:`tools.cli_common.exit_process`)."""
    rc = main()
    if "zenoh" not in sys.modules:
        sys.exit(rc)
    exit_process(rc)


if __name__ == "__main__":
    entry()
