"""Argument helpers shared by the ``srpt`` sub-commands (STYLE 7: one config helper).

Kept apart from the command modules so that they import it, not each other.
"""

from __future__ import annotations

import argparse
import atexit
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, PermissionError,
               IsADirectoryError, NotADirectoryError, ConnectionError, TimeoutError)
"""What a user's mistake raises (its message names the cause): one line, exit 2."""
EXIT_LAP_INCOMPLETE = 1
EXIT_USER_ERROR = 2
EXIT_NODE_FAILED = 3
EXIT_INTERRUPTED = 130
"""Exit codes of ``srpt`` (README "Exit codes"; ``tools/cli.py``)."""
LAUNCHER_ENV = "SRPT_LAUNCHER_PID"
"""Set by ``srpt run`` (:mod:`tools.runner`) for its nodes to its pid: a node stops (as by
SIGTERM) if its launcher goes."""


def exit_process(rc: int) -> None:
    """Leave a process that loaded Zenoh (:func:`tools.cli.entry`, a forked node of ``srpt
    run``): its exit hooks and finalizers run, its output is flushed, then ``os._exit``.

    Not the interpreter's teardown: Zenoh's Rust threads may still call into Python while
    it finalizes; such a thread is then unwound by ``pthread_exit`` through Rust frames and
    glibc aborts the whole process ("FATAL: exception not rethrown", exit −6), seen about
    once in ten proxy exits after the vehicle's loss under load. Sessions are closed
    explicitly before (the nodes' ``finally``), so nothing is lost."""
    atexit._run_exitfuncs()  # atexit hooks and weakref finalizers, as sys.exit would
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or a broken pipe: nothing more to say
            pass
    os._exit(rc)


def at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ≥ ``minimum`` (argparse's error names the option)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be ≥ {minimum}, got {value}")
        return value

    return parse


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set key=value``, shared by every command."""
    p.add_argument("--config", type=Path, default=None, help="run configuration (TOML)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a setting, e.g. vehicle.speed_kph=18 "
                   "(repeatable; the value is read as TOML)")


class StopSignals:
    """While active (``with``): SIGINT, SIGTERM and SIGHUP set :attr:`event` instead of
    killing the command, so that it can stop its nodes, flush its logs and write what it
    has; a second signal raises KeyboardInterrupt (``srpt`` then exits 130 at once).

    Only the main thread can take signals: elsewhere this does nothing but hold the event.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, event: threading.Event | None = None):
        self.event = event or threading.Event()
        self.signum: int | None = None
        """The first signal received, None if none."""
        self._old: dict[int, object] = {}

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    def _handler(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.stop(signum)

    def stop(self, signum: int = signal.SIGTERM) -> None:
        """Stop as if ``signum`` had arrived (any thread)."""
        if self.signum is None:
            self.signum = signum
        self.event.set()

    def stop_with_launcher(self, pid: int, period_s: float = 0.2) -> None:
        """Stop (as by SIGTERM) when process ``pid``, the ``srpt run`` that started this
        node, has ended (killed too): a node whose launcher has gone does not run on alone.
        (The launcher is not the node's parent: :mod:`tools.node_process`.)"""
        try:
            gone = os.pidfd_open(pid)  # readable once the process has ended
        except ProcessLookupError:
            self.stop(signal.SIGTERM)
            return

        def watch():
            while not self.event.is_set():
                if select.select([gone], [], [], period_s)[0]:
                    self.stop(signal.SIGTERM)

        threading.Thread(target=watch, daemon=True, name="launcher-watch").start()

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()


def best_per_call_s(fn, calls: int, repeat: int = 5) -> float:
    """Wall time of one call of ``fn``, s: the best of ``repeat`` loops of ``calls``
    (benchmarks print ratios of these measured side by side, not absolute times)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / calls
