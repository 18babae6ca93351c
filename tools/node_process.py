"""Node processes of ``srpt run``, forked from a server that has their modules loaded.

``srpt run`` over Zenoh runs each node as its own process, the same ``srpt ROLE --config …
--run-dir …`` command a user starts by hand on another host (:func:`node_command`). Started
with ``exec``, each of the three would import numpy, msgspec, Zenoh, its node's modules and
(the vehicle) CasADi anew, all three at once on this machine's cores: ~0.4–0.5 s of CPU each
before the first tick, which the in-process run pays once. Instead a fork server
(:mod:`multiprocessing`'s ``forkserver``: a fresh interpreter that imports
:data:`ROLE_MODULES` once, started by :func:`start_server` while the launcher checks the
configuration) forks each node, which then runs that command's code (:func:`tools.cli.main`
with its arguments) in a process of its own: its own process group, working directory,
environment (its keys), output file, signal handlers and exit.

The server is single-threaded and never opens a Zenoh session, so forking it is safe
whatever the launcher has done (a test or notebook may have used Zenoh, threads run in it).
A node's parent is the server; the launcher sees its exit status through
:mod:`multiprocessing`, and a node watches the launcher's own process
(:meth:`tools.cli_common.StopSignals.stop_with_launcher`). A node's process name
(``/proc/PID/comm``: ``ps -o comm``, ``pgrep``) is ``srpt-ROLE``. Linux only, as the rest of
the emulator's multi-process tooling (network namespaces).
"""

from __future__ import annotations

import ctypes
import io
import multiprocessing
import os
import select
import signal
import subprocess
import sys
import time
from multiprocessing import forkserver
from pathlib import Path

ROLE_MODULES = {
    "base": ("common.auth", "common.config", "common.runtime", "common.zenoh_transport",
             "tools.cmd_nodes", "tools.preflight", "tools.runner"),
    "netem": ("netem.presets", "netem.proxy"),
    "operator": ("operator_side.node",),
    "vehicle": ("vehicle_side.node",),
}
"""What each role's command imports before its loop (``base``: every role); the fork
server imports all of them (``srpt station`` imports its web server after the fork)."""

_PR_SET_NAME = 15  # prctl(2)
_CONTEXT = multiprocessing.get_context("forkserver")


def node_args(role: str, run_dir: Path) -> list[str]:
    """The ``srpt`` arguments of node ``role`` of the run in ``run_dir`` (what a forked
    node runs: :class:`NodeProcess`)."""
    return [role, "--config", str(run_dir / "config.toml"), "--run-dir", str(run_dir)]


def node_command(role: str, run_dir: Path) -> list[str]:
    """The command that runs node ``role`` of the run in ``run_dir`` on its own."""
    return [sys.executable, "-m", "tools.cli", *node_args(role, run_dir)]


def start_server() -> None:
    """Start the fork server if it is not running (it then imports the nodes' modules
    beside whatever this process does next). It starts without the run's keys in its
    environment (``$SRPT_KEYS``), which every node would otherwise carry in its own
    initial environment (``/proc/PID/environ``): a node gets only its part, passed to it."""
    from common.auth import ENV_VAR

    _CONTEXT.set_forkserver_preload([m for mods in ROLE_MODULES.values() for m in mods])
    keys = os.environ.pop(ENV_VAR, None)
    try:
        forkserver.ensure_running()
    finally:
        if keys is not None:
            os.environ[ENV_VAR] = keys


def _node_main(args: list[str], output: str, env: dict[str, str], cwd: str) -> None:
    """A forked node: what ``srpt ARGS…`` would do, with its output to ``output``."""
    from tools.cli_common import exit_process

    rc = 1
    try:
        os.setpgid(0, 0)  # a Ctrl-C reaches the launcher alone, which then stops the nodes
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.SIG_DFL)
        # 0600: the station prints its page's URL, access token included, to its output
        fd = os.open(output, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        # streams on the file, unbuffered as an exec'd node's with PYTHONUNBUFFERED
        sys.stdout, sys.stderr = (io.TextIOWrapper(io.FileIO(n, "w", closefd=False),
                                                   errors="backslashreplace",
                                                   line_buffering=True, write_through=True)
                                  for n in (1, 2))
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(env)
        name = f"srpt-{args[0]}"[:15].encode()
        ctypes.CDLL(None).prctl(_PR_SET_NAME, ctypes.c_char_p(name), 0, 0, 0)
        from tools import cli

        rc = cli.main(args)
    except SystemExit as exc:  # as the interpreter reads it: None is 0, a message is 1
        rc = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    except BaseException:  # noqa: BLE001 (a bug: its traceback in the node's output)
        import traceback

        traceback.print_exc()
    finally:
        exit_process(rc)


class NodeProcess:
    """One node forked by the server, started at once (the part of
    :class:`subprocess.Popen` the launcher uses: ``pid``, ``returncode``, ``poll``,
    ``wait``, ``send_signal``, ``kill``).

    The node's exit status comes from the server, its parent. Should the server die first
    (killed by hand or by the OOM killer), the node runs on: it is then ``orphaned``, its
    ``returncode`` None until it ends (and 255 then: its status is lost with the server),
    and a pidfd held from its start still signals and waits for this very process.
    """

    def __init__(self, args: list[str], output: Path, env: dict[str, str]):
        self.args = args
        """The node's command-line arguments after ``srpt`` (e.g. ``["vehicle", …]``)."""
        if multiprocessing.current_process().daemon:
            raise RuntimeError(
                "srpt run over Zenoh cannot start its nodes from a daemonic process (a "
                "multiprocessing pool's worker; a Dask worker unless distributed.worker.daemon "
                "is false): run it with --transport inprocess there, or from a process that "
                "may have children")
        start_server()
        self._process = _CONTEXT.Process(target=_node_main, name=f"srpt-{args[0]}",
                                         args=(args, str(output), env, os.getcwd()))
        self._process.start()
        self.pid: int = self._process.pid
        self._pidfd: int | None = None  # readable once the node has ended
        try:
            self._pidfd = os.pidfd_open(self.pid)
        except ProcessLookupError:  # it has ended already (and been reaped by the server)
            pass
        self._orphaned = False

    def _ended(self, timeout: float | None = 0.0) -> bool:
        """The node has ended (waiting up to ``timeout`` s); the pidfd is closed then."""
        if self._pidfd is None:
            return True
        if not select.select([self._pidfd], [], [], timeout)[0]:
            return False
        os.close(self._pidfd)
        self._pidfd = None
        return True

    @property
    def orphaned(self) -> bool:
        """The fork server died while the node was running (its exit status is lost)."""
        self.poll()
        return self._orphaned

    @property
    def returncode(self) -> int | None:
        """The exit code; −N if a signal N ended it; None while it runs."""
        code = self._process.exitcode
        if code is None:
            return None
        if not self._ended():  # the server gave up on it (255) but it runs: the server died
            self._orphaned = True
            return None
        return code

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        self._process.join(timeout)  # returns early if the server dies
        if self._process.exitcode is not None:  # an orphan: its own end
            self._ended(None if deadline is None else max(deadline - time.monotonic(), 0.0))
        if self.returncode is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self._pidfd is not None and not self._ended():  # this process, never a reused pid
            signal.pidfd_send_signal(self._pidfd, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __del__(self) -> None:
        if getattr(self, "_pidfd", None) is not None:
            os.close(self._pidfd)
