"""Parameter sweeps: many runs of the emulator, on Dask distributed, resumable.

A sweep (spec format: :mod:`tools.sweep_spec`) expands into points; each point is one run
(:func:`tools.runner.run`) with its own run folder ``<out>/runs/<point id>/``. Link
parameters of a point are written as a link file ``<out>/links/<point id>.toml`` and
passed as the run's ``delay``.

Execution
---------
``run_sweep(spec, out)`` starts a Dask ``LocalCluster`` with one single-threaded worker
process per core (``workers=N`` for another count), or connects to a running scheduler
(``scheduler="tcp://host:8786"``; its workers need this package installed and the output
folder on a shared file system). ``workers=0`` runs the points one after another in the
calling process, without Dask. Points run in-process on the virtual clock by default;
``transport="zenoh"`` runs each point as three processes talking over Zenoh on loopback
(the transport is how a point runs, not what it computes: it is not part of the point id).

Each worker process keeps one plant and one NMPC (per QP solver) and hands them to every
point it runs (:func:`_solvers`): the compiled CasADi code is cached on disk anyway
(:mod:`common.casadi_cache`), so no point compiles, but building the objects from that
cache still costs time. Measured here (2 cores, noisy): 0.08 s per build with the condensed
DAQP NMPC (0.27 s with the earlier HPIPM one); an SRPT point over 100 m took 0.69 s with the
kept objects against 0.78 s building them afresh (median of 6, interleaved), ~2 % of a whole
lap. Cheap to keep, and they hold no state between runs (a test checks that a reused pair
gives the same run as a fresh one).

Results and safety
------------------
As a point finishes, its row is appended to ``<out>/results.jsonl`` (one JSON line,
flushed and fsync'd), and ``results.parquet`` and ``results.csv`` are rewritten from all
rows (atomically: a temporary file, then a rename; at most every 2 s and at the end). A
rerun of the same sweep into the same folder skips points whose latest row is ``ok``;
failed points run again. A point that raises is recorded as ``failed`` with the error
(the traceback in ``<out>/errors/<point id>.txt``) and the sweep goes on. A worker that
dies while running a point (killed, out of memory) gets the point retried once, on
another or a restarted worker; a second death marks it failed. (The local cluster's
scheduler is told ``allowed-failures = 0`` so that this client does the one retry; an
external scheduler applies its own ``distributed.scheduler.allowed-failures`` first.)
Ctrl-C cancels what is still queued, writes the tables and raises ``KeyboardInterrupt``;
everything finished is kept, and a point cut short leaves only a run folder, which the
rerun replaces.

Rows
----
``point_id``, ``status`` ("ok" or "failed"), ``error``, ``run_dir``, every setting of the
point (dotted keys: ``mode``, ``seed``, ``operator.k1_radpm``, ``downlink.delay.loc_s``, ...),
then the summary flattened: ``completed``, ``dy_max_m``, ``dy_rms_m``, per region
``A_dy_max_m``, ``A_dy_rms_m``, ``A_v_mean_mps``, ..., ``msg_*``, ``nmpc_*`` counts, ``ekf_*``
(EKF runs; None otherwise), and the machine-dependent columns (:func:`is_wall_column`),
among them ``code_version`` (:func:`code_version`): a resumed sweep keeps finished points
computed by other code, and says so on stderr.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from common import jsonio
from common.config import toml_dumps
from tools.sweep_spec import (
    Point,
    SweepSpec,
    load_spec,
    point_config,
    preset_names,
)

__all__ = ["SweepSpec", "load_spec", "preset_names", "run_sweep", "run_point", "WALL_COLUMNS",
           "is_wall_column", "read_rows", "make_local_cluster"]

WALL_COLUMNS = ("wall_time_s", "realtime_factor", "loop_wall_time_s", "loop_realtime_factor",
                "nmpc_solve_ms_p50", "nmpc_solve_ms_p99", "nmpc_solve_ms_max",
                "nmpc_deadline_misses", "point_wall_s",
                "worker", "finished_unix_s", "attempt", "code_version")
"""Row columns that depend on the machine and the moment, not on the point's settings."""


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """The emulator's version: the package version, plus the git commit (``+dirty`` with
    uncommitted changes) when it runs from a checkout. Recorded in every row, so that
    results computed by other code are recognised when a sweep is resumed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("srpt-teleop")
    except PackageNotFoundError:
        v = "unknown"
    root = Path(__file__).resolve().parent.parent
    if (root / ".git").exists():
        try:
            def git(*args):
                return subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                      text=True, timeout=5).stdout.strip()
            commit = git("rev-parse", "--short=12", "HEAD")
            if commit:
                v += f"+{commit}" + ("+dirty" if git("status", "--porcelain", "-uno") else "")
        except (OSError, subprocess.SubprocessError):
            pass
    return v


def is_wall_column(name: str) -> bool:
    """True for a column that depends on the machine (any NMPC solve-time figure too)."""
    return name in WALL_COLUMNS or name.startswith("nmpc_solve_ms")
TABLE_EVERY_S = 2.0
WORKER_ENVIRON = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}
"""Environment of local worker processes (see :func:`make_local_cluster`)."""
_FIRST_COLUMNS = ("point_id", "status", "error", "run_dir")


# --- one point ---------------------------------------------------------------------------
_SOLVER_CACHE: dict[str, Any] = {}


def _solvers(qp_solver: str, srpt: bool):
    """(plant, nmpc or None) kept by this worker process for all its points."""
    from vehicle_side.plant import Plant

    if "plant" not in _SOLVER_CACHE:
        _SOLVER_CACHE["plant"] = Plant()
    plant = _SOLVER_CACHE["plant"]
    if not srpt:
        return plant, None
    key = f"nmpc:{qp_solver}"
    if key not in _SOLVER_CACHE:
        from vehicle_side.nmpc import Nmpc, NmpcParams

        _SOLVER_CACHE[key] = Nmpc(plant.params, NmpcParams(qp_solver=qp_solver))
    return plant, _SOLVER_CACHE[key]


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def flatten_summary(summary: dict) -> dict[str, Any]:
    """The summary's figures as flat columns (see the module docstring)."""
    row: dict[str, Any] = {}
    for k in ("completed", "off_course", "sim_time_s", "dy_max_m", "dy_rms_m",
              "speed_max_mps", "steer_rate_max_radps", "accel_min_mps2", "accel_max_mps2",
              "safe_stops", "transport", "clock"):
        row[k] = summary.get(k)
    for name, reg in (summary.get("regions") or {}).items():
        for f in ("dy_max_m", "dy_rms_m", "v_mean_mps"):
            row[f"{name}_{f}"] = reg.get(f)
    for k, v in (summary.get("messages") or {}).items():
        row[f"msg_{k}"] = v
    ekf = summary.get("ekf")
    if ekf:
        def walk(d, prefix):
            for k, v in d.items():
                if isinstance(v, dict):
                    walk(v, f"{prefix}{k}_")
                elif k != "noise_set":
                    row[f"{prefix}{k}"] = v
        lap = {k: v for k, v in ekf.items() if k != "regions"}
        walk(lap, "ekf_")
        for name, reg in (ekf.get("regions") or {}).items():
            walk(reg, f"ekf_{name}_")
    for k in ("wall_time_s", "realtime_factor", "loop_wall_time_s", "loop_realtime_factor"):
        row[k] = summary.get(k)
    for k, v in (summary.get("nmpc") or {}).items():  # counts; solve times are wall
        if not isinstance(v, dict | list):
            row[f"nmpc_{k}"] = v
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in row.items()}


def run_point(point: dict[str, Any]) -> dict[str, Any]:
    """Run one point and return its row; never raises for a failing run (status failed).

    ``point``: ``point_id``, ``settings``, ``base_dir``, ``out_dir``, ``transport``,
    ``attempt``. Runs in a worker process (or in the caller with ``workers=0``).
    """
    from tools import runner

    pid, settings, out = point["point_id"], point["settings"], Path(point["out_dir"])
    t0 = time.perf_counter()
    row: dict[str, Any] = {"point_id": pid, "status": "failed", "error": None,
                           "run_dir": str(out / "runs" / pid)}
    row.update(settings)
    try:
        cfg, link = point_config(settings, point["base_dir"], run_id=pid,
                                 out_dir=str(out / "runs"), transport=point["transport"])
        # the table's columns, given or not (the noise set only where srpt-ekf uses it)
        row.setdefault("mode", cfg.mode)
        row.setdefault("delay", cfg.delay)
        row.setdefault("noise_set", cfg.noise_set if cfg.mode == "srpt-ekf" else None)
        if link is not None:
            (out / "links").mkdir(parents=True, exist_ok=True)
            link_path = out / "links" / f"{pid}.toml"
            head = [f"# link of sweep point {pid} (base {cfg.delay})"]
            _write_atomic(link_path, "\n".join(head) + "\n" + toml_dumps(link))
            import dataclasses

            cfg = dataclasses.replace(cfg, delay=str(link_path))
        run_dir = out / "runs" / pid
        if run_dir.exists():  # left by an attempt that was cut short: start afresh
            shutil.rmtree(run_dir)
        if cfg.transport == "inprocess":
            plant, nmpc = _solvers(cfg.vehicle.nmpc_qp_solver, cfg.mode.startswith("srpt"))
            summary = runner.run(cfg, plant=plant, nmpc=nmpc)
        else:
            summary = runner.run(cfg)
        row.update(flatten_summary(summary))
        row["status"] = "ok"
    except Exception as exc:  # recorded as the point's failure; the sweep goes on
        row["error"] = f"{type(exc).__name__}: {exc}"[:2000]
        errors = out / "errors"
        errors.mkdir(parents=True, exist_ok=True)
        _write_atomic(errors / f"{pid}.txt", traceback.format_exc())
    row["point_wall_s"] = time.perf_counter() - t0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    row["finished_unix_s"] = time.time()
    row["attempt"] = point.get("attempt", 0)
    row["code_version"] = code_version()
    return row


# --- results -----------------------------------------------------------------------------
def read_rows(path: str | Path) -> dict[str, dict]:
    """Latest row per point id from a ``results.jsonl`` (a torn last line is skipped)."""
    rows: dict[str, dict] = {}
    p = Path(path)
    if not p.exists():
        return rows
    with p.open() as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a crash mid-write
                continue
            rows[row["point_id"]] = row
    return rows


class ResultStore:
    """``results.jsonl`` (append-only, fsync'd) and the tables rewritten from it."""

    def __init__(self, out_dir: Path, setting_keys: tuple[str, ...]):
        self.out = out_dir
        self.jsonl = out_dir / "results.jsonl"
        self.setting_keys = setting_keys
        self._last_tables = 0.0

    def append(self, row: dict) -> None:
        line = jsonio.dumps(row, default=str) + "\n"
        fd = os.open(self.jsonl, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def columns(self, rows: list[dict]) -> list[str]:
        cols = list(_FIRST_COLUMNS) + [k for k in self.setting_keys if k not in _FIRST_COLUMNS]
        tail = []
        for r in rows:
            for k in r:
                if k not in cols and k not in tail:
                    (tail if is_wall_column(k) else cols).append(k)
        return cols + tail

    def write_tables(self, rows: list[dict], force: bool = True) -> None:
        """``results.parquet`` and ``results.csv`` (atomic), throttled unless ``force``."""
        now = time.monotonic()
        if not force and now - self._last_tables < TABLE_EVERY_S:
            return
        self._last_tables = now
        import csv

        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = self.columns(rows)
        data = {}
        for c in cols:
            vals = [r.get(c) for r in rows]
            try:
                data[c] = pa.array(vals)
            except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed types: keep as text
                data[c] = pa.array([None if v is None else str(v) for v in vals])
        tmp = self.out / "results.parquet.tmp"
        pq.write_table(pa.table(data), tmp)
        os.replace(tmp, self.out / "results.parquet")
        tmp = self.out / "results.csv.tmp"
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
        os.replace(tmp, self.out / "results.csv")


# --- progress ----------------------------------------------------------------------------
def _fmt_duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Done, failed, rate and time left: one updating line on a terminal, else a line per
    finished point."""

    def __init__(self, total: int, skipped: int, enabled: bool = True, stream=None):
        self.total, self.skipped = total, skipped
        self.done = self.failed = 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.monotonic()
        if enabled and skipped:
            print(f"sweep: {skipped} of {total + skipped} points already finished, skipped",
                  file=self.stream)
        self._draw()

    def line(self) -> str:
        n = self.done + self.failed
        el = time.monotonic() - self.t0
        rate = n / el * 60 if el > 0 and n else 0.0
        left = (self.total - n) / (rate / 60) if rate > 0 else float("inf")
        width = 24
        fill = int(width * n / self.total) if self.total else width
        return (f"[{'#' * fill}{'.' * (width - fill)}] {n}/{self.total} "
                f"({self.done} ok, {self.failed} failed)  {rate:.1f} points/min  "
                f"elapsed {_fmt_duration(el)}  left ~{_fmt_duration(left)}")

    def _draw(self, note: str = "") -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r\033[K" + self.line())
        elif note:
            self.stream.write(self.line() + "  " + note + "\n")
        self.stream.flush()

    def update(self, row: dict) -> None:
        if row["status"] == "ok":
            self.done += 1
        else:
            self.failed += 1
        note = f"{row['point_id']} {row['status']}"
        if row["status"] != "ok":
            note += f": {str(row.get('error'))[:200]}"
        if self.tty and row["status"] != "ok":
            self.stream.write("\r\033[K" + note + "\n")
        self._draw(note)

    def close(self, message: str = "") -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\n")
        if message:
            self.stream.write(message + "\n")
        self.stream.flush()


# --- execution ---------------------------------------------------------------------------
def make_local_cluster(workers: int | None = None):
    """A LocalCluster of ``workers`` (default: cores) single-threaded worker processes.

    The workers get Dask's usual one-thread BLAS settings but not its
    ``MALLOC_TRIM_THRESHOLD_=65536``: with it a lap ran ~20 % slower here (3.5 s against
    2.9 s, the many small numpy allocations of a run being trimmed back to the OS).
    Its scheduler has ``allowed-failures = 0``: a worker death fails the task at once and
    :func:`run_sweep` retries it once itself; and ``worker-saturation = 1``: a worker holds
    only the point it runs (a death then fails that point alone, not one queued behind it;
    points last seconds, so there is nothing to gain from queueing on the worker). Its
    workers are not daemonic processes, so that a point over Zenoh can start its nodes
    (:mod:`tools.node_process`; a daemonic process may have no children).
    """
    import logging

    import dask
    from distributed import LocalCluster

    n = workers or os.cpu_count() or 1
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0,
                          "distributed.nanny.pre-spawn-environ": WORKER_ENVIRON,
                          "distributed.worker.daemon": False}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            dashboard_address=":0",  # any free port: no clash with another sweep
                            silence_logs=logging.ERROR)


def _ignore_sigint_plugin():
    """A worker plugin: a local worker ignores SIGINT, so that Ctrl-C (sent to the whole
    process group) reaches only the client, which cancels the points and closes the
    cluster in order (instead of every worker printing a KeyboardInterrupt traceback)."""
    from distributed import WorkerPlugin

    class IgnoreSigint(WorkerPlugin):
        name = "srpt-ignore-sigint"

        def setup(self, worker) -> None:
            import signal
            import threading

            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreSigint()


def _killed_row(point: dict, exc: BaseException) -> dict:
    row = {"point_id": point["point_id"], "status": "failed",
           "error": f"{type(exc).__name__}: {exc}"[:2000],
           "run_dir": str(Path(point["out_dir"]) / "runs" / point["point_id"]),
           "attempt": point["attempt"], "finished_unix_s": time.time()}
    row.update(point["settings"])
    return row


def _run_dask(todo: list[dict], on_row, workers, scheduler) -> None:
    from distributed import Client, KilledWorker, as_completed

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = make_local_cluster(workers)
        client = Client(cluster)
        client.register_plugin(_ignore_sigint_plugin())
    futures = {}
    try:
        for p in todo:
            f = client.submit(run_point, p, key=f"point-{p['point_id']}-a0", pure=False)
            futures[f.key] = (f, p)
        ac = as_completed([f for f, _ in futures.values()])
        for fut in ac:
            _, p = futures.pop(fut.key)
            if fut.status == "finished":
                on_row(fut.result())
                continue
            exc = fut.exception()
            if isinstance(exc, KilledWorker) and p["attempt"] == 0:
                p = dict(p, attempt=1)
                nf = client.submit(run_point, p, key=f"point-{p['point_id']}-a1", pure=False)
                futures[nf.key] = (nf, p)
                ac.add(nf)
                continue
            what = ("a worker died while running it, twice"
                    if isinstance(exc, KilledWorker) else "the task failed")
            on_row(_killed_row(p, RuntimeError(f"{what}: {type(exc).__name__}: {exc}")))
    finally:
        with contextlib.suppress(Exception):
            client.cancel([f for f, _ in futures.values()], force=True)
        with contextlib.suppress(Exception):
            client.close(timeout=10)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)


def run_sweep(spec: SweepSpec | str | Path, out_dir: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, transport: str = "inprocess",
              progress: bool = True) -> list[dict]:
    """Run every point of ``spec`` not finished yet in ``out_dir``; one row per point.

    Parameters
    ----------
    spec : a :class:`SweepSpec`, or a spec file / preset name for :func:`load_spec`.
    out_dir : the sweep's folder (results, run folders, link files); reusing it resumes.
    workers : local worker processes (default: one per core); 0 = serial, in this process.
    scheduler : address of a running Dask scheduler to use instead of a local cluster.
    transport : ``inprocess`` (default) or ``zenoh`` (three processes per point).
    progress : draw the progress line on stderr.

    Returns
    -------
    The latest row of every point of the spec that has one, in expansion order (points
    not run because of an interruption are absent: KeyboardInterrupt propagates).
    """
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    if transport not in ("inprocess", "zenoh"):
        raise ValueError(f"transport must be inprocess or zenoh, not {transport!r}")
    if workers is not None and (isinstance(workers, bool) or workers < 0):
        raise ValueError(f"workers must be >= 0, got {workers!r}")
    if scheduler and workers:
        raise ValueError("give either workers (a local cluster) or scheduler, not both")
    out = Path(out_dir).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    points = spec.points()
    order = {p.point_id: i for i, p in enumerate(points)}
    write_manifest(spec, points, out)
    store = ResultStore(out, spec.setting_keys)
    rows = {pid: r for pid, r in read_rows(store.jsonl).items() if pid in order}
    todo = [_task(p, spec, out, transport) for p in points
            if rows.get(p.point_id, {}).get("status") != "ok"]
    other = sorted({r.get("code_version") or "unrecorded" for r in rows.values()
                    if r.get("status") == "ok"} - {code_version()})
    if other:
        n_other = sum(r.get("status") == "ok" and r.get("code_version") != code_version()
                      for r in rows.values())
        print(f"srpt sweep: {n_other} finished point(s) in {out} were computed by other code "
              f"({', '.join(other)}; now {code_version()}); they are kept, not rerun — use a "
              f"new folder to recompute them", file=sys.stderr)

    def ordered() -> list[dict]:
        return sorted(rows.values(), key=lambda r: order[r["point_id"]])

    bar = Progress(len(todo), len(points) - len(todo), progress)

    def on_row(row: dict) -> None:
        store.append(row)
        rows[row["point_id"]] = row
        bar.update(row)
        store.write_tables(ordered(), force=False)

    interrupted = False
    try:
        if not todo:
            pass
        elif workers == 0 and not scheduler:
            for p in todo:
                on_row(run_point(p))
        else:
            _run_dask(todo, on_row, workers, scheduler)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        result = ordered()
        store.write_tables(result)
        ok = sum(r["status"] == "ok" for r in result)
        bar.close(f"sweep {spec.name}: {ok} ok, {len(result) - ok} failed, "
                  f"{len(points) - len(result)} not run of {len(points)} points"
                  + (" (interrupted; rerun to continue)" if interrupted else "")
                  + f"; results in {out / 'results.parquet'}")
    return result


def _task(p: Point, spec: SweepSpec, out: Path, transport: str) -> dict:
    return {"point_id": p.point_id, "settings": p.settings, "base_dir": spec.base_dir,
            "out_dir": str(out), "transport": transport, "attempt": 0}


def write_manifest(spec: SweepSpec, points: list[Point], out: Path) -> None:
    """``sweep.json``: the spec's name, swept keys, selection and points (for reports)."""
    doc = {"name": spec.name, "description": spec.description, "source": spec.source,
           "swept_keys": list(spec.swept_keys), "setting_keys": list(spec.setting_keys),
           "axes": [list(a) for a in spec.axes],
           "select": ({"by": spec.select.by, "minimise": list(spec.select.minimise)}
                      if spec.select else None),
           "points": [{"point_id": p.point_id, "settings": p.settings} for p in points]}
    _write_atomic(out / "sweep.json", json.dumps(doc, indent=1, default=str) + "\n")
