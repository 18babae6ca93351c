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

COMMANDS = {
    "run": "tools.cmd_run",
    "track": "tools.cmd_track",
    "vehicle": "tools.cmd_nodes",
    "operator": "tools.cmd_nodes",
    "netem": "tools.cmd_nodes",
    "station": "tools.cmd_station",
    "certs": "tools.cmd_certs",
    "keys": "tools.cmd_keys",
    "tune-q": "tools.cmd_tune",
    "bench": "tools.cmd_bench",
    "viz": "tools.cmd_viz",
    "report": "tools.cmd_report",
    "sweep": "tools.cmd_sweep",
    "sweep-report": "tools.cmd_sweep",
    "experiment": "tools.cmd_experiment",
    "experiment-report": "tools.cmd_experiment",
    "export": "tools.cmd_export",
}
"""Each sub-command and the module that registers it, in the order shown by ``--help``
(a test checks that the modules register exactly these)."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``srpt`` parser; with a known ``command``, only that command's module registers
    (a node process or ``srpt run`` starts without importing the other commands' modules;
    help and errors for that command read as with the whole parser)."""
    parser = argparse.ArgumentParser(
        prog="srpt",
        description="SRPT vehicle-teleoperation emulator: plant, track, delays, controllers.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    modules = [COMMANDS[command]] if command in COMMANDS else COMMANDS.values()
    for name in dict.fromkeys(modules):
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv[0] if argv else None)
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
