"""The node processes of ``srpt run``: forked by a fork server (tools/node_process.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from multiprocessing import forkserver
from pathlib import Path

import pytest

from common.auth import ENV_VAR, Keyring
from common.config import load_config, to_toml
from common.zenoh_transport import ZenohConfig, ZenohTransport
from tools import runner
from tools.node_process import NodeProcess, node_args


def _wait(cond, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, what
        time.sleep(0.02)


def test_a_forked_node_is_a_process_of_its_own(tmp_path, monkeypatch):
    """The vehicle's command, forked: its name, process group, working directory and output
    are its own; SIGTERM stops it as it stops an exec'd node (exit 130, said in its
    output). It waits for a proxy that is not there (its connect endpoint is closed)."""
    port = runner.free_port()
    cfg = load_config(None, ['run_id="forked"', "zenoh.startup_timeout_s=60.0"])
    (tmp_path / "config.toml").write_text(to_toml(cfg))
    monkeypatch.chdir(tmp_path)
    env = {**os.environ, ENV_VAR: Keyring.generate().dumps()}
    args = [*node_args("vehicle", tmp_path), "--connect", f"tcp/127.0.0.1:{port}"]
    out = tmp_path / "vehicle.stderr"
    p = NodeProcess(args, out, env)
    try:
        proc = Path(f"/proc/{p.pid}")
        _wait(lambda: (proc / "comm").read_text() == "srpt-vehicle\n", 20, "no name")
        assert os.getpgid(p.pid) == p.pid != os.getpgid(0)
        assert (proc / "cwd").resolve() == tmp_path.resolve()
        assert p.poll() is None
        assert out.stat().st_mode & 0o777 == 0o600  # (a station prints its token there)
        time.sleep(0.5)  # inside its wait for the proxy
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 130
    finally:
        p.kill()
    assert "srpt vehicle: stopped by SIGTERM" in out.read_text()


def test_a_node_killed_by_a_signal_reports_it(tmp_path):
    """As ``Popen``: −N for a node that signal N ended."""
    cfg = load_config(None, ['run_id="killed"'])
    (tmp_path / "config.toml").write_text(to_toml(cfg))
    port = runner.free_port()
    env = {**os.environ, ENV_VAR: Keyring.generate().dumps()}
    args = [*node_args("operator", tmp_path), "--connect", f"tcp/127.0.0.1:{port}"]
    p = NodeProcess(args, tmp_path / "operator.stderr", env)
    p.kill()
    assert p.wait(timeout=20) == -signal.SIGKILL
    p.send_signal(signal.SIGTERM)  # an ended node: nothing is sent to a pid reused since


@pytest.mark.slow
def test_nodes_fork_safely_from_a_process_that_uses_zenoh(tmp_path):
    """The launcher may have Zenoh sessions and their threads (a test, a notebook): the
    nodes are forked by the server, not by it, and the lap is the in-process one."""
    port = runner.free_port()
    own = ZenohTransport(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        own.publish("srpt-test/busy", b"x")
        sets = ["vehicle.s_end_m=30", f"out_dir={str(tmp_path)!r}"]
        over = runner.run(load_config(None, sets, transport="zenoh"))
        local = runner.run(load_config(None, sets, transport="inprocess"))
    finally:
        own.close()
    assert over["completed"] and over["dy_max_m"] == local["dy_max_m"]
    assert over["messages"] == local["messages"]


def test_the_fork_server_does_not_carry_the_run_keys(tmp_path):
    """A launcher started with ``$SRPT_KEYS`` (every key of the run) starts its fork server
    without them: the nodes, the proxy among them, are forked from it and would carry them
    in their initial environment; each gets only its own part."""
    code = ("import os, sys\n"
            f"os.environ[{ENV_VAR!r}] = 'secret-keys'\n"
            "from multiprocessing import forkserver\n"
            "from tools.node_process import start_server\n"
            "start_server()\n"
            "pid = forkserver._forkserver._forkserver_pid\n"
            "env = open(f'/proc/{pid}/environ', 'rb').read()\n"
            f"print(b'secret-keys' in env, os.environ[{ENV_VAR!r}])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1]).stdout
    assert out.split() == ["False", "secret-keys"]


def test_a_daemonic_process_is_told_why_it_cannot_start_nodes(tmp_path):
    """A multiprocessing pool's worker (daemonic) may have no children: one line saying so
    and what to do, not multiprocessing's bare assertion."""
    code = ("import multiprocessing as mp\n"
            "from tools.node_process import NodeProcess\n"
            "def child(q):\n"
            "    try:\n"
            f"        NodeProcess(['netem', '--help'], {str(tmp_path / 'out')!r}, {{}})\n"
            "    except RuntimeError as exc:\n"
            "        q.put(str(exc))\n"
            "ctx = mp.get_context('fork')\n"
            "q = ctx.Queue()\n"
            "p = ctx.Process(target=child, args=(q,), daemon=True)\n"
            "p.start(); print(q.get(timeout=30)); p.join()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1]).stdout
    assert "cannot start its nodes from a daemonic process" in out
    assert "--transport inprocess" in out


def _parent(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat[stat.rindex(")") + 2:].split()[1])


def test_an_orphaned_node_outliving_its_fork_server_is_still_watched_and_stopped(tmp_path):
    """The fork server killed under a running node (by hand, by the OOM killer): the node
    runs on, ``orphaned`` says so, it is still this node that SIGTERM reaches and ``wait``
    waits for (its pidfd), and the next node comes from a new server."""
    cfg = load_config(None, ['run_id="orphan"', "zenoh.startup_timeout_s=60.0"])
    (tmp_path / "config.toml").write_text(to_toml(cfg))
    env = {**os.environ, ENV_VAR: Keyring.generate().dumps()}
    port = runner.free_port()
    args = [*node_args("vehicle", tmp_path), "--connect", f"tcp/127.0.0.1:{port}"]
    out = tmp_path / "vehicle.stderr"
    p = NodeProcess(args, out, env)
    try:
        server = _parent(p.pid)
        assert not p.orphaned
        os.kill(server, signal.SIGKILL)
        _wait(lambda: p.orphaned, 20, "the node was not seen orphaned")
        assert p.poll() is None and p.returncode is None  # it runs on
        with pytest.raises(subprocess.TimeoutExpired):
            p.wait(timeout=0.2)
        time.sleep(0.5)  # inside its wait for the proxy
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 255  # ended; its status went with the server
        assert not Path(f"/proc/{p.pid}").exists() or _parent(p.pid) != server
        p.send_signal(signal.SIGTERM)  # ended: nothing is sent (its pidfd is closed)
    finally:
        p.kill()
    assert "srpt vehicle: stopped by SIGTERM" in out.read_text()
    q = NodeProcess(["--help"], tmp_path / "help.out", env)
    assert forkserver._forkserver._forkserver_pid != server
    assert q.wait(timeout=30) == 0 and "usage: srpt" in (tmp_path / "help.out").read_text()
