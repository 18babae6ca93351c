"""What the vehicle records of a run: the 100 Hz trajectory, its CSV, counters, telemetry.

:class:`VehicleRecorder` takes one row per tick from the stack's state before and after the
step (:mod:`vehicle_side.stack`) and keeps the rows in numpy blocks. ``vehicle_traj.csv``
is written ``live`` (the wall clock: each block of :data:`LIVE_ROWS` rows as it fills, so
that one can watch a run and a kill loses at most a second) or when the recorder is closed
(the virtual clock: formatting the numbers costs more than a tick's Python, so it stays out
of the tick loop; written also after an exception or a SIGTERM, not after a SIGKILL —
the node's message log has every state sent). The CSV holds ``repr`` of each value as a
Python float: exact, and the same bytes whichever process or transport ran the lap. The
scores of the recorded lap come from :mod:`common.metrics` (:meth:`VehicleRecorder.summary`).
"""

from __future__ import annotations

import csv
import math
from array import array
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.config import RunConfig
from common.metrics import ekf_summary, lap_summary, nmpc_summary
from common.road import off_road_summary
from common.track import Track
from vehicle_side.ekf import X as EX
from vehicle_side.nmpc import NmpcResult
from vehicle_side.plant import S, Y
from vehicle_side.stack import (
    NMPC_PERIOD_US,
    TICK_US,
    Estimate,
    StackState,
    StepOutput,
    side_slip_rad,
)

TRAJ_COLUMNS = ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "lat_speed_mps",
                "yaw_rate_radps", "steer_rad", "steer_rate_radps", "ay_mps2", "accel_cmd_mps2",
                "steer_cmd_rad", "s_m", "dy_m", "safe_stop", "beta_rad", "fy_front_n",
                "fy_rear_n", "est_x_m", "est_y_m", "est_yaw_rad", "est_speed_mps",
                "est_beta_rad", "est_yaw_rate_radps", "est_fy_front_n", "est_fy_rear_n",
                "est_steer_rad")
"""Columns of ``vehicle_traj.csv`` (100 Hz, SI units): the actual state at each tick, the
commands, the projection on the centre line, and the vehicle's estimate (``est_*``: the
EKF in srpt-ekf, the actual state otherwise)."""
BLOCK_ROWS = 1000
"""Rows per block of the in-memory trajectory (10 s at 100 Hz)."""
LIVE_ROWS = 100
"""Rows per block written at once in a ``live`` recording (1 s at 100 Hz)."""

_SX, _SY, _SYAW, _SU, _SV, _SR, _SSTEER = map(int, (S.X, S.Y, S.YAW, S.U, S.V, S.R, S.STEER))
_YSTEER_RATE, _YAY, _YFYF, _YFYR = map(int, (Y.STEER_RATE, Y.AY, Y.FY_FRONT, Y.FY_REAR))


class VehicleRecorder:
    """Trajectory rows, the CSV file (``path``, or none) and the run's counters."""

    def __init__(self, path: Path | None, live: bool = False):
        self._rows = array("d")  # the pending rows' values, row after row
        self._blocks: list[np.ndarray] = []
        self._block_values = (LIVE_ROWS if live else BLOCK_ROWS) * len(TRAJ_COLUMNS)
        self._live = live
        self._file = None
        if path is not None:
            self._file = open(path, "w", newline="")  # noqa: SIM115 (closed in close())
            csv.writer(self._file).writerow(TRAJ_COLUMNS)
            self._file.flush()
        self._line = ",".join(["%r"] * len(TRAJ_COLUMNS)) + "\r\n"  # the floats' repr
        self.nmpc_times: list[float] = []
        self.nmpc_fallbacks = self.nmpc_stops = self.bad_refs = self.ekf_resets = 0
        self.compute_s = {"plant": 0.0, "ekf": 0.0}
        """Wall time spent in the numerical cores during the run, s (NMPC: ``nmpc_times``;
        ``plant``: its step with the road lookups, one compiled call)."""

    def record(self, t_us: int, before: StackState, after: StackState, est: Estimate,
               out: StepOutput, safe_stop: bool) -> tuple:
        """Append the tick's row (the state before the step, the commands, the outputs
        after it) and count what the step did; returns the row."""
        xp, yp, yl = before.xl, before.yl, after.yl
        # β of the actual state: the estimate's when it is the actual state
        beta = est.beta_rad if before.ekf is None else side_slip_rad(xp[_SU], xp[_SV])
        row = (t_us / 1e6, xp[_SX], xp[_SY], xp[_SYAW], xp[_SU], xp[_SV], xp[_SR],
               xp[_SSTEER], yl[_YSTEER_RATE], yl[_YAY], out.accel, out.steer_cmd,
               out.proj.s_m, out.proj.dy_m, safe_stop, beta, yp[_YFYF], yp[_YFYR], *est)
        rows = self._rows
        rows.extend(row)  # as C doubles: no Python float kept alive per value and tick
        if len(rows) == self._block_values:
            self._flush()
        cost = self.compute_s
        cost["plant"] += out.plant_s
        cost["ekf"] += out.ekf_s
        res = out.nmpc
        if res is not None:
            self.nmpc_times.append(res.solve_time_s)
            if res.status != "ok":
                self.nmpc_fallbacks += 1
        self.nmpc_stops += out.nmpc_stopped
        self.bad_refs += out.unplaceable
        self.ekf_resets += out.ekf_reset
        return row

    def _flush(self) -> None:
        """The pending rows become a block (written at once when ``live``)."""
        if self._rows:  # the block is a view of the values' buffer; new rows go to a new one
            self._blocks.append(np.frombuffer(self._rows).reshape(-1, len(TRAJ_COLUMNS)))
            self._rows = array("d")
            if self._live:
                self._write(self._blocks[-1:])

    def _write(self, blocks: list[np.ndarray]) -> None:
        if self._file is not None:
            for block in blocks:  # one format per block
                self._file.write((self._line * len(block)) % tuple(block.ravel().tolist()))
            self._file.flush()

    def trajectory(self) -> dict[str, np.ndarray]:
        """The recorded 100 Hz trajectory as named columns."""
        self._flush()
        arr = (np.concatenate(self._blocks) if self._blocks
               else np.zeros((0, len(TRAJ_COLUMNS))))
        return {name: arr[:, i] for i, name in enumerate(TRAJ_COLUMNS)}

    def summary(self, track: Track, cfg: RunConfig) -> dict:
        """Scores of the recorded lap (:mod:`common.metrics`): the lap's, the NMPC's, the
        EKF's (srpt-ekf) and the wall time of the cores."""
        tr = self.trajectory()
        ekf = None
        if cfg.mode == "srpt-ekf":
            ekf = ekf_summary(track, tr, int(round(0.3e6 / TICK_US)))  # the 0.3 s window
            if ekf is not None:
                ekf.update(resets=self.ekf_resets, noise_set=cfg.noise_set)
        return {**lap_summary(track, tr),
                "off_road": off_road_summary(track, tr["s_m"], tr["dy_m"], TICK_US / 1e6),
                "nmpc": nmpc_summary(self.nmpc_times, NMPC_PERIOD_US / 1e3,
                                     self.nmpc_fallbacks, self.nmpc_stops, self.bad_refs),
                "ekf": ekf, "compute_s": dict(self.compute_s, nmpc=float(np.sum(self.nmpc_times)))}

    def close(self) -> None:
        """Write what is not written yet and close the CSV (csv dialect excel: ``\\r\\n``
        line ends); also after an exception."""
        if self._file is None:
            return
        self._flush()
        if not self._live:
            self._write(self._blocks)
        self._file.close()
        self._file = None


class VehicleTelemetry:
    """The vehicle's telemetry channels at ``rate_hz`` each (0: none), sent through
    ``publish(t_us, channel, values)`` (:meth:`common.runtime.Node.telemetry`, which builds
    the values only if someone listens): ``nmpc`` on ticks that solved, ``vehicle`` (the
    tick's trajectory row) and, in srpt-ekf, ``ekf``."""

    def __init__(self, publish: Callable, rate_hz: float):
        self._publish = publish
        self._period_us = 1e6 / rate_hz if rate_hz > 0 else math.inf
        self._next_us = self._nmpc_next_us = 0.0

    def tick(self, t_us: int, row: tuple, out: StepOutput, state: StackState) -> None:
        """After the tick's step: ``row`` as recorded, ``state`` the stack's new state."""
        if out.nmpc is not None and t_us >= self._nmpc_next_us:
            self._nmpc_next_us += self._period_us
            self._publish(t_us, "nmpc", lambda: nmpc_values(out.nmpc, out.ref))
        if t_us >= self._next_us:
            self._next_us += self._period_us
            self._publish(t_us, "vehicle", lambda: vehicle_values(row))
            if state.ekf is not None:
                self._publish(t_us, "ekf", lambda: ekf_values(state))


def vehicle_values(row: tuple) -> dict[str, float]:
    """Telemetry channel ``vehicle``: the row's values by column name."""
    return {name: float(v) for name, v in zip(TRAJ_COLUMNS[1:], row[1:], strict=True)}


def ekf_values(state: StackState) -> dict[str, float]:
    """Telemetry channel ``ekf``: standard deviations of the estimated pose."""
    sd = np.sqrt(np.maximum(np.diag(state.ekf.P), 0.0))
    return {"sigma_x_m": sd[EX.X], "sigma_y_m": sd[EX.Y], "sigma_yaw_rad": sd[EX.YAW]}


def nmpc_values(res: NmpcResult, ref: tuple[float, float, float, float]) -> dict[str, float]:
    """Telemetry channel ``nmpc``: the predicted path, solve time, status, the reference."""
    v = {f"px{k}": float(v) for k, v in enumerate(res.predicted[0])}
    v.update({f"py{k}": float(v) for k, v in enumerate(res.predicted[1])})
    v.update(solve_ms=1e3 * res.solve_time_s,
             status=float(("ok", "fallback", "stop").index(res.status)),
             ref_x_m=float(ref[0]), ref_y_m=float(ref[1]), ref_yaw_rad=float(ref[2]))
    return v
