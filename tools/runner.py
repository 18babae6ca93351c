"""Run orchestration: the run folder, the three nodes in-process or as processes, the summary.

A run folder (``<out_dir>/<run_id>/``) holds ``config.toml`` (the resolved settings, enough
to repeat the run), each node's append-only message log (``vehicle.log``,
``operator.log``, ``netem.log``; :func:`common.runtime.read_log`), the vehicle's 100 Hz
trajectory ``vehicle_traj.csv``, each node's result JSON, ``netem_stats.json`` and
``summary.json``.

The summary's keys are stable (scripts use them). The wall-time fields are listed in
:data:`WALL_FIELDS`; everything else is identical between two runs of the same config and
seed on the virtual clock, in-process or over Zenoh.

Faults (issue 13, items 6-7): :func:`run` checks the whole configuration
(:mod:`tools.preflight`) before it creates the folder or starts a node; over Zenoh it
watches every node and, on the first that fails, stops the others and raises
:class:`NodeFailed` with that node's own message (within ~1.5 s). A ``stop`` event (SIGINT
or SIGTERM on ``srpt run``) stops every node, which writes what it has; the summary is
then partial and marked ``"interrupted": true`` (the vehicle's lap so far, scored; from its
trajectory file alone if it left no result).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from common import jsonio
from common.config import DEFAULT_RUN_ID, RunConfig, to_toml
from tools.node_process import (
    NodeProcess,
    node_args,
    node_command,  # noqa: F401 (tools.runner.node_command, as before)
    start_server,
)

if TYPE_CHECKING:
    from common.track import Track

WALL_START_S = 3.0
"""Wall clock: seconds from launch to the run's t = 0 (Zenoh sessions open in ~1.5 s)."""
WALL_FIELDS = ("wall_time_s", "realtime_factor", "loop_wall_time_s", "loop_realtime_factor",
               "nmpc", "compute_s", "clock_stats")
"""Summary fields that depend on the machine, not on the run (``nmpc`` holds solve times,
``compute_s`` the wall seconds the vehicle spent in its numerical cores: plant (its step
with the track lookups under it, one compiled call), EKF (sensors included), NMPC;
``clock_stats`` per node the wall clock's ticks that started late,
``{"overruns": n, "worst_late_ms": x}``)."""
ROLES = ("netem", "vehicle", "operator")
"""The node processes of a run over Zenoh, in their start order."""
POLL_S = 0.05
"""How often the launcher looks at its nodes, s."""
FAIL_GRACE_S = 1.0
"""After a node failed: how long the others get to end on SIGTERM before SIGKILL, s."""
STOP_GRACE_S = 10.0
"""After a stop (SIGINT/SIGTERM): how long the nodes get to write what they have, s."""
END_WAIT_S = 30.0
"""After the first node ended normally: how long the others may take to end, s."""


class NodeFailed(RuntimeError):
    """A node of a run over Zenoh failed: it exited with an error, was killed, or did not
    end. The message is the node's own (its one-line error, or the tail of its output)."""

    def __init__(self, role: str, message: str, user_error: bool = False):
        super().__init__(message)
        self.role = role
        self.user_error = user_error
        """The node stopped on a user's mistake (it exited 2 with a one-line error)."""
        self.summary: dict | None = None
        """The run's partial summary (:func:`run` sets it, also in ``summary.json``), with
        ``failed`` naming this node; None if it could not be made."""


def load_track(cfg: RunConfig) -> Track:
    from common.track import Track  # scipy: not for the proxy's process

    return Track.from_file(cfg.track) if cfg.track else Track.default()


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_run_id(cfg: RunConfig) -> str:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    delay = Path(cfg.delay).stem if cfg.delay.endswith(".toml") else cfg.delay
    return f"{cfg.mode}-{delay}-s{cfg.seed}-{stamp}"


def prepare_run(cfg: RunConfig) -> tuple[RunConfig, Path]:
    """Resolve the run id, endpoints and paths; create the folder; write config.toml."""
    changes = {}
    if cfg.run_id == DEFAULT_RUN_ID:
        changes["run_id"] = unique_run_id(cfg)
    if cfg.delay.endswith(".toml"):
        changes["delay"] = str(Path(cfg.delay).expanduser().resolve())
    if cfg.track:
        changes["track"] = str(Path(cfg.track).expanduser().resolve())
    if cfg.clock == "wall" and cfg.wall_origin_unix_us == 0:
        # one timeline for all nodes, starting once they have had time to connect
        changes["wall_origin_unix_us"] = time.time_ns() // 1000 + int(WALL_START_S * 1e6)
    if cfg.transport == "zenoh":
        cfg.zenoh.check_files()  # every node's TLS files, before any node starts
        if cfg.zenoh.default_endpoints():  # loopback only, a fresh port per run
            changes["zenoh"] = cfg.zenoh.on_loopback(free_port())
    cfg = dataclasses.replace(cfg, **changes)
    run_dir = Path(cfg.out_dir).expanduser().resolve() / cfg.run_id
    try:
        run_dir.mkdir(parents=True, exist_ok=False)
    except FileExistsError:  # e.g. a run folder's config.toml given back as it is
        raise ValueError(f"run_id {cfg.run_id!r}: the run folder {run_dir} exists already "
                         f"(give another with --set run_id=NAME, or run_id = "
                         f"\"{DEFAULT_RUN_ID}\" for a fresh one)") from None
    (run_dir / "config.toml").write_text(to_toml(cfg))
    return cfg, run_dir


def run_keyring(cfg: RunConfig):
    """The run's keys (:mod:`common.auth`): ``auth.key_file``, else ``$SRPT_KEYS``, else a
    fresh secret for this run only (never written anywhere)."""
    from common.auth import Keyring, find_keyring

    return find_keyring(cfg.auth.key_file) or Keyring.generate()


def node_auth(cfg: RunConfig, keyring, role: str):
    """``role``'s part of ``keyring`` for this run, with the run's freshness policy."""
    from common.auth import Auth

    return Auth(keyring.for_role(role), cfg.run_id, cfg.auth.policy())


def node_env(keyring, role: str, base: dict | None = None) -> dict[str, str]:
    """The environment of ``role``'s process: ``base`` (default ours) with ``role``'s part of
    ``keyring`` in ``$SRPT_KEYS`` (no key goes on a command line or into the run folder)."""
    from common.auth import ENV_VAR

    env = dict(os.environ if base is None else base, PYTHONUNBUFFERED="1")
    env[ENV_VAR] = keyring.for_role(role).dumps()
    return env


def make_proxy(cfg: RunConfig, transport, run_dir: Path | None, keyring):
    from common.clock import make_clock
    from netem.presets import link_pair_config
    from netem.proxy import ProxyNode

    down, up = link_pair_config(cfg.delay)
    return ProxyNode(transport, cfg.run_id, make_clock(cfg.clock, cfg.wall_origin_unix_us),
                     down, up, cfg.seed, run_dir / "netem.log" if run_dir else None,
                     auth=node_auth(cfg, keyring, "netem"))


def make_vehicle(cfg: RunConfig, transport, run_dir: Path | None, keyring, plant=None,
                 nmpc=None, track: Track | None = None):
    from vehicle_side.node import VehicleNode

    return VehicleNode(cfg, transport, run_dir, track or load_track(cfg), plant, nmpc,
                       auth=node_auth(cfg, keyring, "vehicle"))


def make_operator(cfg: RunConfig, transport, run_dir: Path | None, keyring,
                  track: Track | None = None, station=None):
    """The operator node: the model's, or the person's (``station``: a
    :class:`operator_side.station.config.StationConfig`)."""
    if station is not None:
        from operator_side.station.node import StationNode

        return StationNode(cfg, transport, run_dir, track or load_track(cfg), station,
                           auth=node_auth(cfg, keyring, "operator"))
    from operator_side.node import OperatorNode

    return OperatorNode(cfg, transport, run_dir, track or load_track(cfg),
                        auth=node_auth(cfg, keyring, "operator"))


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(jsonio.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def run_inprocess(cfg: RunConfig, run_dir: Path, plant=None, viz=None, nmpc=None,
                  telemetry_log: bool = False, stop: threading.Event | None = None,
                  track: Track | None = None, keyring=None, bus=None, station=None) -> dict:
    """All three nodes in this process on an in-memory bus (``viz``: a Rerun bridge too;
    ``telemetry_log``: record the telemetry, :mod:`tools.telemetry_log`; ``track``: the
    run's track if loaded already; ``keyring``: the run's keys, default
    :func:`run_keyring`; ``bus``: an :class:`InMemoryBus` to use, on which a test may
    listen and attack).

    Returns the nodes' results as :func:`summarize` takes them: ``{"vehicle": ...,
    "operator": ..., "netem": ...}``; if ``stop`` was set before the vehicle's end, the
    results so far, the vehicle's marked ``"interrupted": true``.
    """
    from common.runtime import run_node, run_virtual_inprocess
    from common.transport import InMemoryBus

    bus = bus or InMemoryBus()
    bridge = None
    recorder = _telemetry_recorder(cfg, run_dir, bus.transport()) if telemetry_log else None
    track = track or load_track(cfg)  # immutable: one for all in this process
    if viz is not None:  # subscribed before any node publishes; logs from its own thread
        from tools.viz import start_bridge

        bridge = start_bridge(viz, cfg.run_id, track, bus.transport())
    keyring = keyring or run_keyring(cfg)
    proxy = make_proxy(cfg, bus.transport(), run_dir, keyring)
    vehicle = make_vehicle(cfg, bus.transport(), run_dir, keyring, plant, nmpc, track)
    operator = make_operator(cfg, bus.transport(), run_dir, keyring, track, station)
    proxy.start()
    results: dict = {}
    try:
        if cfg.clock == "virtual":
            run_virtual_inprocess([vehicle, operator], stop)
        else:
            errors: list[BaseException] = []

            def target(node):
                try:
                    run_node(node, cfg.zenoh.startup_timeout_s, stop)
                except BaseException as exc:  # reported below, in the caller's thread
                    errors.append(exc)

            threads = [threading.Thread(target=target, args=(n,), name=n.name)
                       for n in (vehicle, operator)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            if errors:
                raise errors[0]
        veh = vehicle.summary
        if stop is not None and stop.is_set() and (veh is None
                                                   or vehicle.next_tick_us() is not None):
            # what it has so far (also at its last tick, before it finished)
            veh = {**(veh or vehicle.result()), "interrupted": True}
        results = {"vehicle": veh, "operator": operator.result()}
    finally:
        results["netem"] = proxy.stats()
        write_json(run_dir / "netem_stats.json", results["netem"])
        for n in (vehicle, operator):
            n.close()
        proxy.close()
        if bridge is not None:
            write_json(run_dir / "viz_stats.json", bridge.close())
        if recorder is not None:
            recorder.close()
    return results


def _telemetry_recorder(cfg: RunConfig, run_dir: Path, transport):
    from tools.telemetry_log import TelemetryRecorder

    return TelemetryRecorder(run_dir, cfg.run_id, transport)


def run_processes(cfg: RunConfig, run_dir: Path, timeout_s: float | None = None,
                  viz=None, telemetry_log: bool = False,
                  stop: threading.Event | None = None, keyring=None, station=None) -> bool:
    """The three nodes as separate processes talking over Zenoh on loopback.

    The three are forked by a server that has imported their modules
    (:mod:`tools.node_process`), started in :data:`ROLES` order; none waits for another to
    be built: each opens its session and waits for its peers (``zenoh.startup_timeout_s``).
    The vehicle loads its compiled CasADi code from the cache, or compiles it on a first
    start on a fresh machine (seconds; it is then inside the peers' start-up timeout).

    Every node is watched (each in a process group of its own, so that a Ctrl-C reaches
    the launcher alone, which then stops them; a node stops by itself if the launcher
    dies, :data:`tools.cli_common.LAUNCHER_ENV`): the first that exits with an error or is
    killed stops the run — the others get SIGTERM, then SIGKILL after
    :data:`FAIL_GRACE_S` — and :class:`NodeFailed` carries that node's own message. Once
    one node has ended, the others have :data:`END_WAIT_S` to end too. ``stop`` set: every
    node gets SIGTERM and :data:`STOP_GRACE_S` to write what it has; returns True (False
    after the vehicle's normal end).

    ``viz``: also an ``srpt viz`` process (a Zenoh client of the proxy), started before the
    vehicle and the operator so that it sees their first samples; ``telemetry_log``: a
    telemetry recorder in this process, a Zenoh client of the proxy too. ``keyring``: the
    run's keys (default :func:`run_keyring`); each node gets its part in its environment.
    ``station``: the operator is ``srpt station`` with these settings (``station.toml`` in
    the folder).
    """
    from common.auth import ENV_VAR
    from tools.cli_common import LAUNCHER_ENV

    timeout_s = timeout_s or 600.0
    keyring = keyring or run_keyring(cfg)
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}  # the viewer gets no key
    env.update(PYTHONUNBUFFERED="1", **{LAUNCHER_ENV: str(os.getpid())})
    commands = {role: node_args(role, run_dir) for role in ROLES}
    if station is not None:
        station.write(run_dir / "station.toml")
        commands["operator"] = [*node_args("station", run_dir), "--station-config",
                                str(run_dir / "station.toml")]
    procs: dict[str, NodeProcess] = {}
    viz_proc = recorder = rec_transport = None
    grace_s = FAIL_GRACE_S  # how the nodes left running are stopped at the end
    try:
        for role, args in commands.items():
            procs[role] = NodeProcess(args, run_dir / f"{role}.stderr",
                                      node_env(keyring, role, env))
            if role == "netem" and telemetry_log:
                from tools.viz_process import connectable, open_viewer_transport

                rec_transport = open_viewer_transport(
                    cfg, tuple(connectable(ep) for ep in cfg.zenoh.proxy.listen), "client",
                    cfg.zenoh.startup_timeout_s)
                recorder = _telemetry_recorder(cfg, run_dir, rec_transport)
            if role == "netem" and viz is not None:
                from tools.viz_process import start_viz_process

                viz_proc = start_viz_process(run_dir, viz, cfg.zenoh.startup_timeout_s, env)
        interrupted = watch_nodes(procs, run_dir, timeout_s, stop)
        if interrupted:
            grace_s = STOP_GRACE_S
        return interrupted
    finally:
        stop_nodes(procs, grace_s)
        if viz_proc is not None:
            from tools.viz_process import stop_viz_process

            stop_viz_process(viz_proc, 15.0 if all(p.returncode == 0 for p in procs.values())
                             else 0.0)
        if recorder is not None:
            recorder.close()
            rec_transport.close()


def watch_nodes(procs: dict[str, NodeProcess], run_dir: Path, timeout_s: float,
                stop: threading.Event | None = None) -> bool:
    """Wait until every node has ended (False) or ``stop`` is set (True); NodeFailed on
    the first node that fails, that does not end within :data:`END_WAIT_S` of another's
    end, that the fork server left orphaned, or on a vehicle still running after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    first_end: tuple[str, float] | None = None
    while True:
        if stop is not None and stop.is_set():
            return True
        for role, p in procs.items():
            if p.orphaned:
                raise NodeFailed(role, f"the fork server that started the nodes died while "
                                 f"the {role} ran (pid {p.pid}): the run is stopped")
            rc = p.poll()
            if rc is not None and rc != 0:
                raise NodeFailed(role, f"{role} {exit_text(rc)}: "
                                 f"{child_message(run_dir / f'{role}.stderr')}",
                                 user_error=rc == 2)
        running = [r for r, p in procs.items() if p.returncode is None]
        if not running:
            return False
        now = time.monotonic()
        if first_end is None and len(running) < len(procs):
            first_end = (next(r for r in procs if r not in running), now)
        if first_end is not None and now - first_end[1] > END_WAIT_S:
            raise NodeFailed(running[0], f"{', '.join(running)} did not end within "
                             f"{END_WAIT_S:g} s after the {first_end[0]} ended; see "
                             f"{run_dir / (running[0] + '.stderr')}")
        if now > deadline:
            raise NodeFailed("vehicle", f"the run did not end within {timeout_s:g} s; see "
                             f"{run_dir / 'vehicle.stderr'}")
        time.sleep(POLL_S)


def stop_nodes(procs: dict[str, NodeProcess], grace_s: float) -> None:
    """SIGTERM to every node still running, SIGKILL to those left after ``grace_s``."""
    running = [p for p in procs.values() if p.poll() is None]
    for p in running:
        p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in running:
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 0.01))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def exit_text(rc: int) -> str:
    """How a process ended, from its return code."""
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return "was interrupted" if rc == 130 else f"exited with {rc}"


def child_message(path: Path) -> str:
    """A node's own account of how it ended, from its output file: its one-line error
    (``srpt ROLE: error: …``), else the tail of what it wrote (a traceback: a bug)."""
    text = path.read_text(errors="replace") if path.exists() else ""
    lines = [line for line in text.splitlines() if line.strip()]
    for line in reversed(lines):
        if line.startswith("srpt ") and ": error: " in line:
            return line
    tail = "\n".join(lines[-20:])
    return f"{path}:\n{tail}" if tail else f"no output (see {path})"


def _read_json(path: Path, default=None):
    return json.loads(path.read_text()) if path.exists() else default


def vehicle_result_from_trajectory(cfg: RunConfig, run_dir: Path) -> dict:
    """What is known of a vehicle that left no result (killed before it wrote one): the
    lap in its ``vehicle_traj.csv`` so far, scored as the vehicle scores it; message
    counts, solve times and the EKF's scores unknown (empty or None)."""
    from common.metrics import lap_summary
    from common.road import off_road_summary
    from vehicle_side.recorder import TRAJ_COLUMNS
    from vehicle_side.stack import TICK_US

    path = run_dir / "vehicle_traj.csv"
    rows = []
    if path.exists():
        for line in path.read_text().splitlines()[1:]:
            values = line.split(",")
            if len(values) == len(TRAJ_COLUMNS):  # a row cut by the kill is left out
                try:
                    rows.append([float(v) for v in values])
                except ValueError:
                    continue
    arr = np.array(rows, dtype=float).reshape(-1, len(TRAJ_COLUMNS))
    tr = {name: arr[:, i] for i, name in enumerate(TRAJ_COLUMNS)}
    track = load_track(cfg)
    stops = np.diff(np.concatenate(([0.0], tr["safe_stop"]))) > 0
    return {"completed": False, "off_course": False,
            "sim_time_s": float(tr["t_s"][-1] + TICK_US / 1e6) if len(arr) else 0.0,
            **lap_summary(track, tr),
            "off_road": off_road_summary(track, tr["s_m"], tr["dy_m"], TICK_US / 1e6),
            "nmpc": None, "ekf": None, "compute_s": None, "safe_stops": int(stops.sum()),
            "vehicle_messages": {}, "events": [], "loop_wall_time_s": 0.0,
            "clock_stats": None, "interrupted": True, "from_trajectory": True}


def summarize(cfg: RunConfig, run_dir: Path, wall_time_s: float,
              results: dict | None = None, interrupted: bool = False,
              failed: NodeFailed | None = None) -> dict:
    """summary.json from the nodes' results (issue-3 schema; keys only ever added).

    ``results``: ``{"vehicle", "operator", "netem"}`` as :func:`run_inprocess` returns
    them; without (the nodes ran as processes), the result files in ``run_dir``.
    ``interrupted``: the run was stopped before its end (the vehicle's result may then
    be missing: its trajectory file is scored instead); the summary says so, as it does
    when the vehicle's result is marked interrupted. ``failed``: a node failed and the
    others were stopped (a partial summary as for ``interrupted``; ``failed`` names the
    node and its message, else it is null).

    ``messages.rejected`` counts every message rejected (by a node or the proxy), its
    reasons in ``rejections.by_reason``; ``rejections.duplicates`` the copies of a message
    the link model duplicated that the receivers' replay windows kept from being applied
    again (not rejections: they are not counted in ``messages.delivered`` either).
    """
    if results is None:
        results = {"vehicle": _read_json(run_dir / "vehicle_result.json"),
                   "operator": _read_json(run_dir / "operator_result.json"),
                   "netem": _read_json(run_dir / "netem_stats.json")}
    veh = results["vehicle"]
    if veh is None and (interrupted or failed is not None):
        veh = vehicle_result_from_trajectory(cfg, run_dir)
    interrupted = bool(interrupted or veh.get("interrupted", False))
    op = results.get("operator") or {"operator_messages": {}}
    net = results.get("netem") or {}
    vm, om = veh["vehicle_messages"], op.get("operator_messages", {})
    dropped = sum(net.get(d, {}).get("dropped_loss", 0) + net.get(d, {}).get("dropped_queue", 0)
                  for d in ("downlink", "uplink"))
    rejected = (vm.get("rejected", 0) + om.get("rejected", 0)
                + sum(net.get(d, {}).get("rejected", 0) for d in ("downlink", "uplink")))
    by_reason: dict[str, int] = {}
    for counts in (vm.get("rejections", {}), om.get("rejections", {}),
                   *(net.get(d, {}).get("rejected_by_reason", {}) for d in ("downlink", "uplink"))):
        for reason, n in counts.items():
            by_reason[reason] = by_reason.get(reason, 0) + n
    duplicates = by_reason.pop("duplicate", 0)
    summary = {
        "mode": cfg.mode,
        "delay": cfg.delay,
        "seed": cfg.seed,
        "transport": cfg.transport,
        "clock": cfg.clock,
        "completed": veh["completed"] and not interrupted and failed is None,
        "interrupted": interrupted,
        "failed": None if failed is None else {"node": failed.role, "message": str(failed)},
        "off_course": veh["off_course"],
        "sim_time_s": veh["sim_time_s"],
        "wall_time_s": wall_time_s,
        "realtime_factor": veh["sim_time_s"] / wall_time_s if wall_time_s > 0 else None,
        "loop_wall_time_s": veh["loop_wall_time_s"],
        "loop_realtime_factor": (veh["sim_time_s"] / veh["loop_wall_time_s"]
                                 if veh["loop_wall_time_s"] > 0 else None),
        "regions": veh["regions"],
        "dy_max_m": veh["dy_max_m"],
        "dy_rms_m": veh["dy_rms_m"],
        "speed_max_mps": veh["speed_max_mps"],
        "steer_rate_max_radps": veh["steer_rate_max_radps"],
        "accel_min_mps2": veh["accel_min_mps2"],
        "accel_max_mps2": veh["accel_max_mps2"],
        "messages": {
            "sent": vm.get("sent", 0) + om.get("sent", 0),
            "delivered": vm.get("processed", 0) + om.get("processed", 0),
            "dropped": dropped,
            "rejected": rejected,
            "stale": vm.get("stale", 0) + om.get("stale", 0),
        },
        "rejections": {"by_reason": dict(sorted(by_reason.items())),
                       "duplicates": duplicates},
        "safe_stops": veh["safe_stops"],
        "safety": veh.get("safety"),  # estimator safety (vehicle_side.safety)
        "off_road": veh.get("off_road"),  # None without a road width (common.road)
        "nmpc": veh["nmpc"],
        "compute_s": veh["compute_s"],
        "ekf": veh["ekf"],
        "clock_stats": {"vehicle": veh.get("clock_stats"), "operator": op.get("clock_stats")},
        "noise_set": cfg.noise_set if cfg.mode == "srpt-ekf" else None,
        "run_id": cfg.run_id,
        "run_dir": str(run_dir),
    }
    summary = jsonio.finite_or_none(summary)  # the same dict in-process and from files
    write_json(run_dir / "summary.json", summary)
    return summary


def run(cfg: RunConfig, plant=None, viz=None, nmpc=None, telemetry_log: bool = False,
        stop: threading.Event | None = None, station=None) -> dict:
    """Prepare, execute and summarise one run; returns the summary.

    ``plant``, ``nmpc``: objects to reuse in-process (a sweep worker keeps one of each);
    they hold no state between runs.

    ``viz`` (:class:`tools.viz.VizOptions`): log the run to Rerun alongside (a bridge
    thread in-process, an ``srpt viz`` process over Zenoh); its cost goes to
    ``viz_stats.json`` in the run folder. ``telemetry_log``: record the telemetry side
    channel to ``telemetry.log`` in the run folder (``srpt run --mcap``). ``station``
    (:class:`operator_side.station.config.StationConfig`): a person drives, from the
    station's web page (wall clock).

    The configuration is checked first (:func:`tools.preflight.check_run`: ValueError or
    FileNotFoundError naming the cause, before any folder or node). ``stop`` (an event a
    signal handler sets): end the run early; the summary is then partial and marked
    ``"interrupted": true``. Over Zenoh, :class:`NodeFailed` if a node fails.
    """
    from tools.preflight import check_run

    if cfg.transport == "zenoh":  # the nodes' fork server imports beside the checks below
        start_server()
    track = check_run(cfg)
    keyring = run_keyring(cfg)  # a bad key file is an error before any folder or node
    cfg, run_dir = prepare_run(cfg)
    t0 = time.perf_counter()
    results = None
    interrupted = False
    if cfg.transport == "inprocess":
        results = run_inprocess(cfg, run_dir, plant, viz, nmpc, telemetry_log, stop, track,
                                keyring, station=station)
    else:
        try:
            interrupted = run_processes(cfg, run_dir, viz=viz, telemetry_log=telemetry_log,
                                        stop=stop, keyring=keyring, station=station)
        except NodeFailed as exc:  # what the others left, scored (the failure stays the error)
            try:
                exc.summary = summarize(cfg, run_dir, time.perf_counter() - t0, None,
                                        failed=exc)
            except (OSError, ValueError, KeyError, TypeError, IndexError) as why:
                exc.add_note(f"no partial summary: {type(why).__name__}: {why}")
            raise
    return summarize(cfg, run_dir, time.perf_counter() - t0, results, interrupted)
