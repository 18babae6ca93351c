"""Run folders as data: :class:`RunData` read from a folder, names and labels, table cells.

Each run folder (``tools/runner.py``) gives its ``summary.json`` (the numbers in the tables),
``vehicle_traj.csv`` (100 Hz trajectory, for the figures) and ``config.toml`` (the track);
nothing else is needed — no Rerun, no Zenoh, no re-run. A folder without ``summary.json``
(a run that was killed) is read from its trajectory, with the region table computed by
:func:`common.metrics.region_table`.
"""

from __future__ import annotations

import csv
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.track import Track
from tools.reports.ekf import ekf_stats


@dataclass(frozen=True)
class RunData:
    """One recorded run, as read from its folder."""

    run_dir: Path
    summary: dict
    traj: dict[str, np.ndarray]
    track: Track
    from_summary: bool
    """False: ``summary.json`` was missing and the numbers come from the trajectory."""

    @property
    def run_id(self) -> str:
        return self.summary.get("run_id", self.run_dir.name)


def read_traj(path: Path) -> dict[str, np.ndarray]:
    """``vehicle_traj.csv`` as named float columns (a truncated last line is dropped)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty trajectory file")
    header, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
    try:
        arr = np.array(body, dtype=float).reshape(-1, len(header))
    except ValueError as exc:
        raise ValueError(f"{path}: not a trajectory table: {exc}") from None
    return {name: arr[:, i] for i, name in enumerate(header)}


def _summary_from_traj(run_dir: Path, config: dict, traj: dict, track: Track) -> dict:
    """The summary fields a report uses, computed from the trajectory alone."""
    from common.metrics import region_table

    dy = traj["dy_m"]
    n = dy.size
    regions = region_table(track, traj["s_m"], dy, traj["speed_mps"])
    ekf = None
    if config.get("mode") == "srpt-ekf" and "est_beta_rad" in traj and n:
        ekf = ekf_stats(track, traj)
        ekf["noise_set"] = config.get("noise_set")
    return {
        "mode": config.get("mode", "?"), "delay": config.get("delay", "?"),
        "seed": config.get("seed", "?"), "run_id": config.get("run_id", run_dir.name),
        "completed": None, "sim_time_s": float(traj["t_s"][-1]) if n else math.nan,
        "regions": regions,
        "dy_max_m": float(np.max(np.abs(dy))) if n else math.nan,
        "dy_rms_m": float(np.sqrt(np.mean(dy * dy))) if n else math.nan,
        "speed_max_mps": float(np.max(traj["speed_mps"])) if n else math.nan,
        "steer_rate_max_radps": float(np.max(np.abs(traj["steer_rate_radps"]))) if n
        else math.nan,
        "safe_stops": int(np.sum(np.diff(traj["safe_stop"]) > 0) + (traj["safe_stop"][0] > 0))
        if n else 0,
        "noise_set": config.get("noise_set") if config.get("mode") == "srpt-ekf" else None,
        "ekf": ekf,
    }


def load_run(run_dir: str | Path) -> RunData:
    """Read one run folder (FileNotFoundError / ValueError name what is missing or bad)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder not found: {run_dir}")
    traj_path = run_dir / "vehicle_traj.csv"
    if not traj_path.is_file():
        raise FileNotFoundError(f"{run_dir}: no vehicle_traj.csv")
    config = {}
    if (run_dir / "config.toml").is_file():
        config = tomllib.loads((run_dir / "config.toml").read_text())
    track = Track.from_file(config["track"]) if config.get("track") else Track.default()
    traj = read_traj(traj_path)
    path = run_dir / "summary.json"
    if path.is_file():
        try:
            summary = json.loads(path.read_text())
        except ValueError as exc:  # (json's text says where, not which file)
            raise ValueError(f"{path}: not valid JSON: {exc}") from None
        return RunData(run_dir, summary, traj, track, True)
    return RunData(run_dir, _summary_from_traj(run_dir, config, traj, track), traj, track,
                   False)


def require_one_track(runs: list[RunData]) -> None:
    """ValueError unless every run is on a track with the same regions (one map, one table:
    the reports draw and tabulate them together)."""
    regions = [r.name for r in runs[0].track.regions]
    if any([r.name for r in run.track.regions] != regions for run in runs):
        raise ValueError("the runs are on tracks with different regions: report them apart")


def noise_set_of(summary: dict) -> int | None:
    """The noise set of an srpt-ekf run (None for other modes)."""
    if summary.get("mode") != "srpt-ekf":
        return None
    ns = summary.get("noise_set")
    if ns is None and isinstance(summary.get("ekf"), dict):
        ns = summary["ekf"].get("noise_set")
    return ns


def delay_name(summary: dict) -> str:
    """The delay preset's name ("none", "paper") or a link file's stem."""
    return Path(str(summary.get("delay"))).stem


def mode_name(summary: dict) -> str:
    """The mode, with the noise set for srpt-ekf: "srpt-ekf n3"."""
    ns = noise_set_of(summary)
    return f"{summary.get('mode')}" + (f" n{ns}" if ns is not None else "")


def run_labels(runs: list[RunData]) -> list[str]:
    """Short labels "mode, delay, seed N" (srpt-ekf with its noise set: "srpt-ekf n3, …"),
    with the run id where they would repeat."""
    base = [f"{mode_name(r.summary)}, {delay_name(r.summary)}, seed {r.summary.get('seed')}"
            for r in runs]
    return [f"{b} ({r.run_id})" if base.count(b) > 1 else b
            for b, r in zip(base, runs, strict=True)]


# --- tables ---------------------------------------------------------------------------
def fmt(v, digits: int = 3) -> str:
    """A number for a table; missing or NaN as an en dash."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


CASE_COLOURS = {("lad", None): "tab:red", ("srpt-actual", None): "tab:blue",
                ("srpt-ekf", 1): "tab:orange", ("srpt-ekf", 2): "tab:green",
                ("srpt-ekf", 3): "tab:purple", ("srpt-ekf", 4): "tab:brown",
                ("srpt-ekf", 5): "tab:cyan"}
"""One colour per (mode, noise set) on every figure; delay "none" dashed, "paper" solid."""


def case_key(summary: dict) -> tuple:
    """(mode, noise set, delay, seed) of a run, comparable with :class:`ExperimentCase`."""
    return (summary.get("mode"), noise_set_of(summary), delay_name(summary),
            summary.get("seed"))
