"""Faults and user mistakes (issue 13, items 6-7): errors that name their cause, clean ends.

Every figure measured here is printed (``pytest -s`` shows them); the bounds asserted are
generous (the issue's 2 s is what the code aims at; an overloaded CI machine may be slower).
Network tests use 127.0.0.1 with ports picked free, and bounded runs.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common.config import load_config
from common.lifecycle import PeerLoss
from common.metrics import format_region_table
from common.zenoh_transport import ZenohConfig, ZenohTransport
from tools import preflight, runner

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _keys(monkeypatch):
    """Standalone nodes take their keys from $SRPT_KEYS (srpt run gives each its own)."""
    from common.auth import ENV_VAR, Keyring

    monkeypatch.setenv(ENV_VAR, Keyring.generate().dumps())
LONG = ["vehicle.off_course_m=0.0"]
"""A run that never leaves the course; with a time limit below the lap's (~72 s) it drives
on until that limit and never completes."""


def srpt(*args: str, timeout: float = 120.0, cwd: Path | None = None
         ) -> tuple[int, str, float]:
    """Run ``srpt ARGS`` in a child process: (exit code, stderr, wall seconds)."""
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True,
                       text=True, timeout=timeout, cwd=cwd or ROOT)
    return p.returncode, p.stderr, time.monotonic() - t0


def one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


def listening_socket() -> tuple[socket.socket, int]:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def traj_time_s(run_dir: Path) -> float:
    """Simulated time of the last row of a live (wall-clock) trajectory file."""
    path = run_dir / "vehicle_traj.csv"
    lines = path.read_text().splitlines() if path.exists() else []
    try:
        return float(lines[-1].split(",")[0]) if len(lines) > 1 else 0.0
    except ValueError:  # a row being written
        return 0.0


def driving(run_dir: Path, cfg, after_s: float) -> bool:
    """A wall-clock vehicle is past ``after_s``, has caught up with real time (a node that
    joins late first runs its missed ticks at once, unattended) and drives under control."""
    path = run_dir / "vehicle_traj.csv"
    lines = path.read_text().splitlines() if path.exists() else []
    if len(lines) < 2:
        return False
    head, last = lines[0].split(","), lines[-1].split(",")
    if len(last) != len(head):
        return False
    row = dict(zip(head, map(float, last), strict=True))
    return (row["t_s"] > max(after_s, _run_time_s(cfg) - 1.0) and row["safe_stop"] == 0
            and row["speed_mps"] > 3.0)


def wait_for(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def exit_time(p: subprocess.Popen, t0: float, timeout_s: float) -> tuple[int, float]:
    rc = p.wait(timeout=timeout_s)
    return rc, time.monotonic() - t0


# --- bad input: one line, before any node starts ------------------------------------------
BAD_INPUTS = {
    "missing delay file": (["--delay", "{tmp}/missing.toml"], "link config not found"),
    "negative delay": (["--delay", "{tmp}/neg.toml"], "value_s must be >= 0"),
    "missing trace": (["--delay", "{tmp}/trace.toml"], "delay trace not found"),
    "bad track": (["--track", "{tmp}/track.csv"], "unknown column"),
    "unknown preset": (["--delay", "warp"], "unknown link preset 'warp'"),
    "missing zenoh json5 file": (["--set", "zenoh.json5_file='{tmp}/gone.json5'"],
                                 "zenoh.json5_file: no such file"),
    "unknown QP solver": (["--set", "vehicle.nmpc_qp_solver='bogus'"],
                          "vehicle.nmpc_qp_solver must be one of ['daqp', 'qpoases']"),
    "summary into a folder": (["--summary", "{tmp}"], "is a folder: give a file"),
    "config is a folder": (["--config", "{tmp}"], "is a directory, not a TOML file"),
    "the page's options without a person": (["--port", "8000", "--start-in", "5"],
                                            "--port, --start-in: for --operator human only"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_ends_srpt_run_at_once_with_its_cause(tmp_path, case):
    (tmp_path / "neg.toml").write_text('[downlink.delay]\nmodel = "constant"\nvalue_s = -0.1\n')
    (tmp_path / "trace.toml").write_text('[uplink.delay]\nmodel = "trace"\npath = "gone.csv"\n')
    (tmp_path / "track.csv").write_text("x,y\n0,0\n1,0\n")
    args, cause = BAD_INPUTS[case]
    rc, err, wall_s = srpt("run", *(a.format(tmp=tmp_path) for a in args),
                           "--out-dir", str(tmp_path / "runs"))
    print(f"\n[figure] srpt run, {case}: exit {rc} after {wall_s:.2f} s")
    assert rc == 2
    line = one_line(err)
    assert line.startswith("srpt run: error: ") and cause in line
    assert not (tmp_path / "runs").exists()  # no run folder, no node started
    assert wall_s < 30  # was a 62 s hang


@pytest.mark.parametrize("transport", ["inprocess", "zenoh"])
def test_an_end_beyond_the_track_is_one_line(tmp_path, transport):
    """vehicle.s_end_m past the track's end: refused when the vehicle is built (it would
    stand at the end until the time limit), in one line, exit 2."""
    rc, err, _ = srpt("run", "--transport", transport, "--set", "vehicle.s_end_m=500.0",
                      "--out-dir", str(tmp_path / "runs"))
    assert rc == 2 and "Traceback" not in err
    assert "vehicle.s_end_m = 500 m is beyond the track's end (438.0 m)" in one_line(err)


def test_a_taken_run_id_is_one_line(tmp_path):
    """A run folder's config.toml given back as it is names its run id, already taken."""
    out = tmp_path / "runs"
    args = ("run", "--transport", "inprocess", "--out-dir", str(out), "--set",
            "vehicle.max_time_s=1.0")
    assert srpt(*args)[0] == 1  # the lap did not complete in 1 s
    (run_dir,) = out.iterdir()
    rc, err, _ = srpt(*args, "--config", str(run_dir / "config.toml"))
    assert rc == 2 and one_line(err) == (
        f"srpt run: error: run_id {run_dir.name!r}: the run folder {run_dir} exists already "
        f"(give another with --set run_id=NAME, or run_id = \"run\" for a fresh one)")


@pytest.mark.parametrize("args", [("bench", "auth", "--n", "0"), ("bench", "wall", "--rounds",
                                  "0"), ("bench", "startup", "--repeat", "-1"),
                                  ("tune-q", "--maxiter", "0"), ("sweep", "k1-tuning",
                                  "--dry-run", "--workers", "-1"), ("bench", "fuzz", "x")])
def test_counts_below_their_least_are_refused_by_the_parser(args):
    rc, err, _ = srpt(*args)
    assert rc == 2 and "Traceback" not in err
    assert ("must be ≥ " in err or "not an integer: 'x'" in err), err


def test_standalone_nodes_refuse_a_bad_config_in_one_line(tmp_path):
    rc, err, wall_s = srpt("netem", "--set", f"delay='{tmp_path}/missing.toml'",
                           "--run-dir", str(tmp_path / "n"))
    print(f"\n[figure] srpt netem, missing delay file: exit {rc} after {wall_s:.2f} s")
    assert rc == 2 and "link config not found" in one_line(err)
    rc, err, wall_s = srpt("vehicle", "--set", f"track='{tmp_path}/none.csv'",
                           "--run-dir", str(tmp_path / "v"))
    print(f"[figure] srpt vehicle, missing track: exit {rc} after {wall_s:.2f} s")
    assert rc == 2 and "track file not found" in one_line(err)


# --- endpoints: one line naming the endpoint ----------------------------------------------
def test_port_in_use_is_one_line_naming_the_endpoint(tmp_path):
    sock, port = listening_socket()
    ep = f"tcp/127.0.0.1:{port}"
    try:
        sets = [f'zenoh.proxy.listen=["{ep}"]', f'zenoh.vehicle.connect=["{ep}"]',
                f'zenoh.operator.connect=["{ep}"]']
        rc, err, wall_s = srpt("run", *(a for s in sets for a in ("--set", s)),
                               "--out-dir", str(tmp_path / "runs"))
        print(f"\n[figure] srpt run, port in use: exit {rc} after {wall_s:.2f} s")
        assert rc == 2
        line = one_line(err)
        assert ep in line and "in use" in line
        rc, err, wall_s = srpt("netem", "--listen", ep, "--run-dir", str(tmp_path / "n"))
        print(f"[figure] srpt netem --listen, port in use: exit {rc} after {wall_s:.2f} s")
        assert rc == 2
        line = one_line(err)
        assert ep in line and "in use" in line
    finally:
        sock.close()


def test_srpt_run_refuses_a_connect_endpoint_nobody_will_listen_on(tmp_path):
    listen, wrong = (f"tcp/127.0.0.1:{runner.free_port()}" for _ in range(2))
    sets = [f'zenoh.proxy.listen=["{listen}"]', f'zenoh.vehicle.connect=["{wrong}"]',
            f'zenoh.operator.connect=["{listen}"]']
    rc, err, wall_s = srpt("run", *(a for s in sets for a in ("--set", s)),
                           "--out-dir", str(tmp_path / "runs"))
    print(f"\n[figure] srpt run, vehicle connects where nothing listens: exit {rc} after "
          f"{wall_s:.2f} s")
    assert rc == 2
    line = one_line(err)
    assert "zenoh.vehicle.connect" in line and f"nothing listens at {wrong}" in line


def test_zenoh_errors_are_one_line_naming_the_endpoint():
    """The transport's own messages (when a port is taken between the check and the
    session, or on an address that is not this host's), without Rust source locations."""
    sock, port = listening_socket()
    try:
        with pytest.raises(ConnectionError) as exc:
            ZenohTransport(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
        text = str(exc.value)
        assert text == f"cannot listen on tcp/127.0.0.1:{port}: it is in use (another " \
                       "process listens there)"
    finally:
        sock.close()
    with pytest.raises(ConnectionError, match="192.0.2.1.*not an address of this host"):
        ZenohTransport(ZenohConfig(listen=(f"tcp/192.0.2.1:{port}",)))
    with pytest.raises(ValueError, match="not an address of this host"):
        preflight.check_listen((f"tcp/192.0.2.1:{port}",), "zenoh.proxy.listen")


@pytest.mark.parametrize("role", ["vehicle", "operator", "netem"])
def test_a_node_started_alone_needs_a_run_id_of_its_own(tmp_path, role):
    """The run's keys derive from its id: with the default one, every separate-host run
    with the same key file would accept what was recorded of another (srpt run makes a
    fresh id for its nodes)."""
    rc, err, _ = srpt(role, "--run-dir", str(tmp_path / role))
    assert rc == 2 and one_line(err).startswith(
        f"srpt {role}: error: run_id: give this run an id of its own")


def test_nothing_listening_at_connect_is_one_line_naming_it(tmp_path):
    ep = f"tcp/127.0.0.1:{runner.free_port()}"
    rc, err, wall_s = srpt("vehicle", "--connect", ep, "--set", "zenoh.startup_timeout_s=2.0",
                           "--set", "run_id='alone'",
                           "--run-dir", str(tmp_path / "v"))
    print(f"\n[figure] srpt vehicle --connect, nothing listening, 2 s timeout: exit {rc} "
          f"after {wall_s:.2f} s")
    assert rc == 2
    line = one_line(err)
    assert line == f"srpt vehicle: error: nothing answered at {ep} in 2 s (is the proxy " \
                   "running and listening there?)"


def test_a_peer_that_never_appears_is_one_line(tmp_path):
    """The proxy is there, the operator never comes: the vehicle gives up, naming it."""
    ep = f"tcp/127.0.0.1:{runner.free_port()}"
    sets = ("--set", "zenoh.startup_timeout_s=3.0", "--set", "run_id='lonely'")
    proxy = subprocess.Popen([sys.executable, "-m", "tools.cli", "netem", "--listen", ep,
                              *sets, "--run-dir", str(tmp_path / "n")], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        rc, err, wall_s = srpt("vehicle", "--connect", ep, *sets, "--run-dir",
                               str(tmp_path / "v"))
    finally:
        proxy.send_signal(signal.SIGTERM)
        _, proxy_err = proxy.communicate(timeout=30)
    print(f"\n[figure] srpt vehicle, no operator, 3 s timeout: exit {rc} after {wall_s:.2f} s")
    assert rc == 2
    assert one_line(err) == ("srpt vehicle: error: vehicle: peers ['operator'] did not "
                             "appear in 3 s")
    assert proxy.returncode in (0, 130) and "Traceback" not in proxy_err


# --- srpt run watches its nodes -----------------------------------------------------------
def test_first_node_error_ends_the_run_with_that_nodes_message(tmp_path):
    """A node that fails (here the proxy on a link file the check would have refused)
    stops the run: the launcher names it and its own message, the others are stopped."""
    bad = tmp_path / "neg.toml"
    bad.write_text('[uplink.delay]\nmodel = "constant"\nvalue_s = -1.0\n')
    cfg, run_dir = runner.prepare_run(load_config(None, [], mode="lad", delay=str(bad),
                                                  out_dir=str(tmp_path)))
    with pytest.raises(runner.NodeFailed) as exc:
        runner.run_processes(cfg, run_dir)
    after_s = time.time() - (run_dir / "netem.stderr").stat().st_mtime
    print(f"\n[figure] srpt run, proxy failed: the launcher returned {after_s:.2f} s after "
          "the proxy's last output")
    e = exc.value
    assert e.role == "netem" and e.user_error
    assert str(e).startswith("netem exited with 2: srpt netem: error: ")
    assert "value_s must be >= 0" in str(e) and "\n" not in str(e)
    assert after_s < 10


def _stat(pid) -> tuple[str, str, int]:
    """(name, state, parent pid) of process ``pid`` from /proc (OSError if it is gone)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    state, ppid = stat[stat.rindex(")") + 2:].split()[:2]
    return stat[stat.index("(") + 1:stat.rindex(")")], state, int(ppid)


def _node_pids(launcher: int) -> dict[str, int]:
    """The running node processes of ``srpt run`` (process ``launcher``), by role: a node's
    name is ``srpt-ROLE``, its parent the launcher's fork server (tools/node_process.py)."""
    out = {}
    for d in Path("/proc").iterdir():
        try:
            name, state, ppid = _stat(d.name)
            if name.startswith("srpt-") and state != "Z" and _stat(ppid)[2] == launcher:
                out[name.removeprefix("srpt-")] = int(d.name)
        except (OSError, ValueError):
            continue
    return out


def _running(pid: int) -> bool:
    """Process ``pid`` exists and is not a zombie."""
    try:
        return _stat(pid)[1] != "Z"
    except OSError:
        return False


def _kill_once_driving(run_dir: Path, pick) -> list[float]:
    """Start a thread that SIGKILLs process ``pick(nodes)`` (``nodes``: this launcher's
    node pids by role) once the vehicle of ``run_dir`` has driven 1 s; the returned list
    gets the kill's time."""
    killed: list[float] = []

    def kill():
        try:
            wait_for(lambda: traj_time_s(run_dir) > 1.0, 60, "the vehicle did not start")
        except AssertionError:
            return
        os.kill(pick(_node_pids(os.getpid())), signal.SIGKILL)
        killed.append(time.monotonic())

    threading.Thread(target=kill, daemon=True).start()
    return killed


@pytest.mark.slow
def test_a_killed_node_ends_srpt_run_at_once(tmp_path):
    """The proxy SIGKILLed mid-run: srpt run stops the others at once and still leaves a
    partial summary (the lap so far, ``failed`` naming the proxy)."""
    cfg = load_config(None, [*LONG, "vehicle.max_time_s=60.0", 'run_id="killed"'],
                      mode="lad", clock="wall", delay="paper", transport="zenoh",
                      out_dir=str(tmp_path))
    run_dir = tmp_path / "killed"
    killed = _kill_once_driving(run_dir, lambda nodes: nodes["netem"])
    with pytest.raises(runner.NodeFailed, match="netem was killed by SIGKILL") as exc:
        runner.run(cfg)
    after_s = time.monotonic() - killed[0]
    print(f"\n[figure] srpt run, proxy SIGKILLed: launcher done (others stopped) after "
          f"{after_s:.2f} s")
    assert not exc.value.user_error
    assert after_s < 10
    assert _node_pids(os.getpid()) == {}  # the others were stopped, not left behind
    part = exc.value.summary
    assert part == json.loads((run_dir / "summary.json").read_text())
    assert part["failed"] == {"node": "netem", "message": str(exc.value)}
    assert not part["completed"] and part["sim_time_s"] > 1.0
    assert part["regions"]["A"]["dy_max_m"] is not None  # the lap so far, scored


@pytest.mark.slow
def test_a_killed_fork_server_ends_srpt_run_and_its_nodes(tmp_path):
    """The fork server SIGKILLed mid-run (tools/node_process.py): the nodes, now orphans,
    are seen, the run fails naming the cause, and the nodes are stopped (before, the
    launcher read a node's "exit 255" and left it running until the launcher's own end)."""
    cfg = load_config(None, [*LONG, "vehicle.max_time_s=60.0", 'run_id="orphans"'],
                      mode="lad", clock="wall", delay="paper", transport="zenoh",
                      out_dir=str(tmp_path))
    run_dir = tmp_path / "orphans"
    nodes: dict[str, int] = {}

    def server(found: dict[str, int]) -> int:
        nodes.update(found)
        return _stat(found["vehicle"])[2]  # the nodes' parent

    killed = _kill_once_driving(run_dir, server)
    try:
        with pytest.raises(runner.NodeFailed, match="fork server that started the nodes died"):
            runner.run(cfg)
        after_s = time.monotonic() - killed[0]
        wait_for(lambda: not any(map(_running, nodes.values())), 10, "nodes left running")
    finally:
        for pid in nodes.values():
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
    print(f"\n[figure] srpt run, fork server SIGKILLed: launcher done (nodes stopped) after "
          f"{after_s:.2f} s")
    assert set(nodes) == {"netem", "vehicle", "operator"} and after_s < 10
    assert json.loads((run_dir / "summary.json").read_text())["failed"]["node"] in nodes


# --- clean ends -----------------------------------------------------------------------------
def _start_nodes(tmp_path, max_time_s: float):
    cfg = load_config(None, [*LONG, f"vehicle.max_time_s={max_time_s}"], mode="lad",
                      clock="wall", delay="paper", out_dir=str(tmp_path))
    cfg, run_dir = runner.prepare_run(cfg)
    procs = {r: subprocess.Popen(runner.node_command(r, run_dir), stdout=subprocess.DEVNULL,
                                 stderr=open(run_dir / f"{r}.stderr", "w"))  # noqa: SIM115
             for r in runner.ROLES}
    return cfg, run_dir, procs


def _run_time_s(cfg) -> float:
    """Now on the run's wall-clock timeline, s."""
    return time.time() - cfg.wall_origin_unix_us / 1e6


def _kill_left(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.kill()


@pytest.mark.slow
@pytest.mark.parametrize("how", ["ends", "is killed"])
def test_operator_and_proxy_end_with_the_vehicle(tmp_path, how):
    """Wall clock, three processes: the vehicle's lap ends at its time limit, or the
    vehicle is SIGKILLed mid-run; either way the operator and the proxy end."""
    cfg, run_dir, procs = _start_nodes(tmp_path, 3.0 if how == "ends" else 40.0)
    try:
        if how == "ends":
            assert procs["vehicle"].wait(timeout=90) == 0
        else:
            wait_for(lambda: driving(run_dir, cfg, 2.0), 60, "the vehicle did not start")
            procs["vehicle"].send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        rc_op, t_op = exit_time(procs["operator"], t0, 30)
        rc_net, t_net = exit_time(procs["netem"], t0, 30)
    finally:
        _kill_left(procs)
    print(f"\n[figure] the vehicle {how} (wall clock): operator exit {rc_op} after "
          f"{t_op:.2f} s, proxy exit {rc_net} after {t_net:.2f} s")
    assert rc_op == 0 and rc_net == 0
    assert t_op < 10 and t_net < 10
    if how == "ends":
        s = runner.summarize(cfg, run_dir, 1.0)
        assert not s["interrupted"] and s["sim_time_s"] == pytest.approx(3.0, abs=0.02)
        return
    events = json.loads((run_dir / "operator_result.json").read_text())["events"]
    assert any("the vehicle disappeared" in e[2] for e in events)
    assert "the vehicle disappeared" in (run_dir / "netem.stderr").read_text()
    assert json.loads((run_dir / "netem_stats.json").read_text())["uplink"]["sent"] > 0


@pytest.mark.slow
def test_killed_proxy_stops_the_car_and_ends_the_operator(tmp_path):
    """The proxy dies: the vehicle stops safely (the watchdog) and waits; the operator,
    which can no longer see the vehicle, ends. SIGTERM then ends the vehicle cleanly."""
    cfg, run_dir, procs = _start_nodes(tmp_path, 60.0)
    try:
        wait_for(lambda: driving(run_dir, cfg, 3.0), 60, "the vehicle did not start")
        procs["netem"].send_signal(signal.SIGKILL)
        t_kill = _run_time_s(cfg)
        t0 = time.monotonic()
        rc_op, t_op = exit_time(procs["operator"], t0, 30)
        wait_for(lambda: traj_time_s(run_dir) > t_kill + 5.0, 30, "the vehicle stalled")
        procs["vehicle"].send_signal(signal.SIGTERM)
        t1 = time.monotonic()
        rc_veh, t_veh = exit_time(procs["vehicle"], t1, 30)
    finally:
        _kill_left(procs)
    result = json.loads((run_dir / "vehicle_result.json").read_text())
    stop = next(e for e in result["events"] if e[1] == "safe_stop" and e[0] / 1e6 > t_kill)
    latency_s = stop[0] / 1e6 - t_kill
    d = np.genfromtxt(run_dir / "vehicle_traj.csv", delimiter=",", names=True)
    print(f"\n[figure] proxy SIGKILLed: vehicle safe stop {latency_s:.3f} s after the kill "
          f"({stop[2]}); operator exit {rc_op} after {t_op:.2f} s; vehicle SIGTERM → exit "
          f"{rc_veh} after {t_veh:.2f} s")
    assert rc_op == 0 and t_op < 10
    assert rc_veh == 130 and t_veh < 10 and result["interrupted"]
    assert 0.4 < latency_s < 3.0
    assert d["speed_mps"][-1] < 0.2  # standing still when stopped
    assert "Traceback" not in (run_dir / "vehicle.stderr").read_text()


SIGNAL_CASES = {
    "zenoh virtual SIGINT": ("zenoh", "virtual", signal.SIGINT),
    "inprocess virtual SIGINT": ("inprocess", "virtual", signal.SIGINT),
    "zenoh wall SIGTERM": ("zenoh", "wall", signal.SIGTERM),
    "inprocess wall SIGTERM": ("inprocess", "wall", signal.SIGTERM),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", SIGNAL_CASES)
def test_signal_on_srpt_run_writes_a_partial_summary_and_exits_130(tmp_path, case):
    transport, clock, sig = SIGNAL_CASES[case]
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "tools.cli", "run", "--mode", "lad", "--delay", "paper",
           "--transport", transport, "--clock", clock, "--out-dir", str(out),
           "--mcap", str(tmp_path / "run.mcap"),
           *(a for s in [*LONG, "vehicle.max_time_s=600.0"] for a in ("--set", s))]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        def running() -> bool:
            logs = list(out.glob("*/vehicle.log"))
            return bool(logs) and logs[0].stat().st_size > 20_000  # some seconds in
        wait_for(running, 90, "the run did not start")
        p.send_signal(sig)
        t0 = time.monotonic()
        _, err = p.communicate(timeout=60)
        wall_s = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
    (run_dir,) = out.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"\n[figure] srpt run ({case}): exit {p.returncode} {wall_s:.2f} s after the "
          f"signal, {summary['sim_time_s']:.1f} s simulated")
    assert p.returncode == 130, err
    assert "Traceback" not in err and "interrupted by" in err
    for f in run_dir.glob("*.stderr"):
        assert "Traceback" not in f.read_text(), f
    assert summary["interrupted"] and not summary["completed"]
    assert 0 < summary["sim_time_s"] < 600 and summary["messages"]["sent"] > 0
    assert math.isfinite(summary["dy_max_m"])
    traj = np.genfromtxt(run_dir / "vehicle_traj.csv", delimiter=",", names=True)
    assert abs(traj["t_s"][-1] + 0.01 - summary["sim_time_s"]) < 0.05  # the lap so far
    assert wall_s < 15
    with open(tmp_path / "run.mcap", "rb") as f:  # --mcap: the lap so far too
        poses = [m.log_time for _, ch, m in make_reader(f).iter_messages()
                 if ch.topic == "/vehicle/pose"]
    assert len(poses) > 50 and abs(poses[-1] / 1e9 - summary["sim_time_s"]) < 0.2


def test_a_vehicle_without_a_result_is_scored_from_its_trajectory(tmp_path):
    """The launcher's fallback when the vehicle left no result (killed during a stop)."""
    full = runner.run(load_config(None, ["vehicle.s_end_m=40.0", "vehicle.max_time_s=9.0"],
                                  mode="lad", transport="inprocess", delay="paper",
                                  out_dir=str(tmp_path)))
    run_dir = Path(full["run_dir"])
    (run_dir / "vehicle_result.json").unlink()
    cfg = load_config(run_dir / "config.toml")
    part = runner.summarize(cfg, run_dir, 1.0, interrupted=True)
    assert part["interrupted"] and not part["completed"]
    for key in ("sim_time_s", "dy_max_m", "dy_rms_m", "speed_max_mps", "regions",
                "safe_stops", "off_road"):
        assert part[key] == full[key], key  # the CSV holds each float's repr: exact
    assert json.loads((run_dir / "summary.json").read_text())["interrupted"] is True
    assert "-" in format_region_table(part["regions"])  # regions not reached: null, shown "-"


def test_peer_loss_ends_only_after_the_grace():
    now = [0.0]
    loss = PeerLoss("vehicle", grace_s=0.5, clock=lambda: now[0])
    loss.on_change("operator", False)
    assert not loss.lost and not loss.expired()  # another peer
    loss.on_change("vehicle", False)
    now[0] = 0.4
    assert loss.lost and not loss.expired()
    loss.on_change("vehicle", True)  # back within the grace
    now[0] = 1.0
    assert not loss.expired()
    loss.on_change("vehicle", False)
    now[0] = 1.6
    assert loss.expired() and loss.losses == 2


@pytest.mark.slow
def test_nodes_stop_when_srpt_run_is_killed(tmp_path):
    """SIGKILL leaves the launcher no chance to stop its nodes: they stop by themselves."""
    out = tmp_path / "runs"
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--mode", "lad",
                          "--out-dir", str(out), "--set", "vehicle.max_time_s=600.0",
                          *(a for s in LONG for a in ("--set", s))], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    nodes: dict[str, int] = {}
    try:
        wait_for(lambda: any(f.stat().st_size > 20_000 for f in out.glob("*/vehicle.log")),
                 90, "the run did not start")
        (run_dir,) = out.iterdir()
        nodes = _node_pids(p.pid)
        assert set(nodes) == {"netem", "vehicle", "operator"}
        p.kill()
        p.wait()
        t0 = time.monotonic()
        wait_for(lambda: not any(map(_running, nodes.values())), 30, "nodes left running")
        gone_s = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
        for pid in nodes.values():
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
    print(f"\n[figure] srpt run SIGKILLed: its nodes gone {gone_s:.2f} s later")
    assert json.loads((run_dir / "vehicle_result.json").read_text())["interrupted"]
    assert "stopped by SIGTERM" in (run_dir / "vehicle.stderr").read_text()
