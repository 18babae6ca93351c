"""The vehicle node: plant at 1 kHz, sensors and low-level control at 100 Hz, state at 30 Hz.

Schedule (one base tick every 10 ms, DESIGN.md principle 2: the node owns the schedule,
the cores own the physics):

1. take the uplink deliveries due; keep the newest by send time, count the others stale;
2. watchdog: no valid uplink message for ``watchdog_timeout_s`` → safe stop (decelerate at
   ``safe_stop_decel_mps2`` ≤ 3 m/s² while a lane keeper holds the lane); resume when
   messages return;
3. publish the state if due (30 Hz: the first tick at or after each 1/30 s);
4. apply the command and advance the plant by 10 ms (ten 1 ms RK4 steps, μ and wind from
   the track). Mode ``lad``: the steer target goes through the 20 °/s actuator and the speed
   hold keeps V_Ref. SRPT modes: every second tick (50 Hz) the NMPC plans from the state
   estimate (the actual state in ``srpt-actual``) to the newest reference pose, and its
   first steer rate and acceleration are applied for 20 ms. A relative reference is first
   composed onto the vehicle's own estimated pose at the reference's basis time stamp
   (kept for 2 s). NMPC fallbacks are logged; repeated failures stop the car safely.

The lane keeper of a safe stop is the look-ahead law on the vehicle's own map-matched pose:
it stands for the car's lane-keeping camera (the vehicle's actual pose is used as that
sensor's output; the operator's commands are not).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import deque
from pathlib import Path

import numpy as np

from common import keys
from common.config import RunConfig
from common.messages import ReferencePose, SteerCommand, VehicleState
from common.metrics import region_table, window_errors
from common.pose import Pose2
from common.runtime import Delivered, Node
from common.track import Track
from common.transport import Transport
from operator_side.human_model import vehicle_reference_from_relative
from operator_side.lookahead_driver import LookaheadParams, lookahead_steer
from vehicle_side.actuator import SpeedHold
from vehicle_side.ekf import EkfParams, EkfState, ekf_input, step_10ms
from vehicle_side.ekf import X as EX
from vehicle_side.environment import RoadEnvironment
from vehicle_side.nmpc import NMPC_RATE_HZ, Nmpc, NmpcParams, NmpcState
from vehicle_side.params import VehicleParams
from vehicle_side.plant import N_OUTPUTS, Plant, S, Y, initial_state, rate_input, target_input
from vehicle_side.sensors import measure, noise_set

TICK_US = 10_000
"""Base tick of the vehicle node, µs (100 Hz: sensors, EKF update, low-level control)."""

TRAJ_COLUMNS = ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "lat_speed_mps",
                "yaw_rate_radps", "steer_rad", "steer_rate_radps", "ay_mps2", "accel_cmd_mps2",
                "steer_cmd_rad", "s_m", "dy_m", "safe_stop", "beta_rad", "fy_front_n",
                "fy_rear_n", "est_x_m", "est_y_m", "est_yaw_rad", "est_speed_mps",
                "est_beta_rad", "est_yaw_rate_radps", "est_fy_front_n", "est_fy_rear_n",
                "est_steer_rad")
"""Columns of ``vehicle_traj.csv`` (100 Hz, SI units): the actual state at each tick, the
commands, the projection on the centre line, and the vehicle's estimate (``est_*``: the
EKF in srpt-ekf, the actual state otherwise)."""


def warm_up(cfg: RunConfig) -> None:
    """Compile (or load from the cache) the vehicle's CasADi code for ``cfg.mode``.

    Called by the launcher before it starts the node processes, so that a first start on a
    fresh machine does not spend its peers' start-up timeout compiling.
    """
    params = VehicleParams()
    Plant(params)
    if cfg.mode.startswith("srpt"):
        Nmpc(params, NmpcParams(qp_solver=cfg.vehicle.nmpc_qp_solver))
    if cfg.mode == "srpt-ekf":
        ep = EkfParams.from_noise(noise_set(cfg.noise_set), vehicle=params)
        x0 = np.zeros(len(EX))
        x0[EX.VX] = 1.0
        step_10ms(EkfState.initial(x0, ep), ekf_input(0.0, 0.0), np.array([0, 0, 1.0, 0]), ep)


_SX, _SY, _SYAW, _SU, _SV, _SR, _SSTEER = (int(i) for i in (S.X, S.Y, S.YAW, S.U, S.V, S.R,
                                                          S.STEER))
_YSTEER_RATE, _YAY, _YFYF, _YFYR = (int(i) for i in (Y.STEER_RATE, Y.AY, Y.FY_FRONT,
                                                      Y.FY_REAR))
_EST = [int(i) for i in (EX.X, EX.Y, EX.YAW, EX.VX, EX.BETA, EX.YAW_RATE, EX.FY_F, EX.FY_R,
                         EX.STEER)]
"""The EKF state's entries in the order of :meth:`VehicleNode._estimate`."""


def _cell(v):
    """A trajectory value whose ``repr`` is what the CSV holds: a float as a Python float
    (so numpy's become plain), an int as is, anything else as the csv module wrote it."""
    if isinstance(v, float):
        return float(v)
    return v if type(v) is int else _Other(v)


class _Other:
    """A trajectory value of another type: numeric as itself, written as ``str(v)``."""

    __slots__ = ("v",)

    def __init__(self, v):
        self.v = v

    def __repr__(self) -> str:
        return str(self.v)

    def __float__(self) -> float:
        return float(self.v)


class VehicleNode(Node):
    """The car: plant, low-level control, watchdog and the downlink."""

    name = "vehicle"
    peers = ("netem", "operator")

    def __init__(self, cfg: RunConfig, transport: Transport, out_dir: Path | None,
                 track: Track, plant: Plant | None = None, nmpc: Nmpc | None = None):
        super().__init__(transport, cfg.run_id, cfg.clock,
                         out_dir / "vehicle.log" if out_dir else None,
                         wall_origin_unix_us=cfg.wall_origin_unix_us)
        self.cfg = cfg
        self.vc = cfg.vehicle
        self.out_dir = out_dir
        self.track = track
        self.params = plant.params if plant else VehicleParams()
        self.plant = plant or Plant(self.params)
        self.env_of = RoadEnvironment(track, self.params)
        self.hold = SpeedHold()
        self.lane_keeper = LookaheadParams()
        self.v_ref = self.vc.speed_kph / 3.6
        self.mode = cfg.mode
        self.srpt = cfg.mode.startswith("srpt")
        self.nmpc = None
        if self.srpt:
            self.nmpc = nmpc or Nmpc(self.params, NmpcParams(qp_solver=self.vc.nmpc_qp_solver))
        self.nmpc_state = NmpcState()
        self.nmpc_period_us = int(round(1e6 / NMPC_RATE_HZ))
        self._u_nmpc = (0.0, 0.0)
        self._nmpc_stop = False
        self._last_solve_us: int | None = None
        self.nmpc_times: list[float] = []
        self.compute_s = {"plant": 0.0, "track": 0.0, "ekf": 0.0}
        """Wall time spent in the numerical cores during the run, s (NMPC: ``nmpc_times``)."""
        self.nmpc_fallbacks = 0
        self.nmpc_stops = 0
        self.bad_refs = 0
        self._est_history: deque[tuple[int, float, float, float]] = deque(maxlen=200)
        """(t_us, x, y, ψ) of the estimate at each tick, the last 2 s at 100 Hz."""
        self.use_ekf = cfg.mode == "srpt-ekf"
        self.ekf = None
        self.ekf_resets = 0
        if self.use_ekf:
            self.noise = noise_set(cfg.noise_set)
            self.ekf_params = EkfParams.from_noise(self.noise, vehicle=self.params)
            self.sensor_rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(3)[2])
        self.inbox = self.add_inbox(keys.UP, (SteerCommand, ReferencePose))
        self.down = self.add_outbox(keys.DOWN)
        x0, y0, yaw0, _ = track.pose_at(0.0)
        self.x = initial_state(self.v_ref, float(x0), float(y0), float(yaw0), self.params)
        if self.use_ekf:  # the car starts knowing where it is and how fast it goes
            xe = np.zeros(len(EX))
            xe[EX.VX], xe[EX.X], xe[EX.Y], xe[EX.YAW] = self.v_ref, x0, y0, yaw0
            self.ekf = EkfState.initial(xe, self.ekf_params)
        self.s_end = self.vc.s_end_m or track.length_m - 0.5
        self.max_time_us = int(1e6 * (self.vc.max_time_s or
                                      3.0 * track.length_m / self.v_ref + 10.0))
        self.state_period_us = 1e6 / self.vc.state_rate_hz
        self._pub_k = 0
        self._telemetry_period_us = (1e6 / self.vc.telemetry_rate_hz
                                     if self.vc.telemetry_rate_hz > 0 else math.inf)
        self._telemetry_next = 0.0
        self._nmpc_telemetry_next = 0.0
        self._tick_us = 0
        self._hint = self._lk_hint = None
        self.done = False
        self.completed = False
        self.off_course = False
        self.newest: Delivered | None = None
        self._newest_taken_us = 0
        self.last_valid_us = 0  # the run's start counts as "heard"
        self.safe_stop = False
        self.safe_stops = 0
        self.stale = 0
        self.processed = 0
        self._rows: list[tuple] = []
        self._y_last = np.zeros(N_OUTPUTS)
        self._xl, self._yl = self.x.tolist(), self._y_last.tolist()  # the same, as floats
        self._pub_due_us = self._next_pub_us()
        self._traj_file = None
        self._traj_lines: list[str] = []
        if out_dir:
            self._traj_file = open(out_dir / "vehicle_traj.csv", "w", newline="")  # noqa: SIM115
            csv.writer(self._traj_file).writerow(TRAJ_COLUMNS)

    # -- schedule --------------------------------------------------------------------------
    def next_tick_us(self) -> int | None:
        return None if self.done else self._tick_us

    def _next_pub_us(self) -> int:
        """First base tick at or after the next 1/rate instant."""
        due = math.ceil(self._pub_k * self.state_period_us - 1e-6)
        return -(-due // TICK_US) * TICK_US

    def next_send_us(self, direction: str) -> int:
        return self._pub_due_us  # _next_pub_us(), kept up to date when _pub_k moves on

    # -- one tick --------------------------------------------------------------------------
    def tick(self, t_us: int, delivered: dict[str, list[Delivered]]) -> None:
        ups = delivered.get(keys.UP)
        if ups:
            self._take_uplink(t_us, ups)
        self._watchdog(t_us)
        t0 = time.perf_counter()
        env, proj = self.env_of(self._xl, self._hint)
        t1 = time.perf_counter()
        self._hint = proj.index
        est = self._estimate()  # the state at t_us as the vehicle believes it, once per tick
        if t_us >= self._pub_due_us:
            self._publish_state(t_us, est)
            self._pub_k += 1
            self._pub_due_us = self._next_pub_us()
        ex, ey, eyaw = est[0], est[1], est[2]
        if not (math.isfinite(ex) and math.isfinite(ey) and math.isfinite(eyaw)):
            Pose2(ex, ey, eyaw)  # raises the ValueError naming the field, as it always did
        self._est_history.append((t_us, ex, ey, eyaw))  # a Pose2 only when one is looked up
        if self.srpt and t_us % self.nmpc_period_us == 0:
            self._run_nmpc(t_us, est)
        steer_cmd, accel, u = self._control()
        xp, yp = self._xl, self._yl  # the state before the step, its outputs (floats)
        t2 = time.perf_counter()
        self.x, y = self.plant.step(self.x, u, env)
        t3 = time.perf_counter()
        self._y_last = y
        self._xl, self._yl = xl, yl = self.x.tolist(), y.tolist()
        if not math.isfinite(sum(xl)):  # a NaN or an inf anywhere makes the sum one
            raise FloatingPointError(f"vehicle: plant state not finite at t = {t_us} µs")
        cost = self.compute_s
        cost["track"] += t1 - t0
        cost["plant"] += t3 - t2
        if self.use_ekf:
            self._sense_and_estimate(accel)
            cost["ekf"] += time.perf_counter() - t3
        # the row as Python floats (and the int safe_stop): the same values, and repr() of
        # each is what the csv module wrote of repr(float(v)) (or of the value itself)
        beta = math.atan2(xp[_SV], max(abs(xp[_SU]), 0.01))
        row = (t_us / 1e6, xp[_SX], xp[_SY], xp[_SYAW], xp[_SU], xp[_SV], xp[_SR],
               xp[_SSTEER], yl[_YSTEER_RATE], yl[_YAY],
               accel if type(accel) is float else _cell(accel),
               steer_cmd if type(steer_cmd) is float else _cell(steer_cmd),
               _cell(proj.s_m), _cell(proj.dy_m), int(self.safe_stop), beta,
               yp[_YFYF], yp[_YFYR], *est)
        self._rows.append(row)
        if self._traj_file is not None:
            self._traj_lines.append(",".join(map(repr, row)))
            if len(self._traj_lines) == 100:  # as before: on disk every 100 rows (1 s)
                self._write_traj()
        if t_us >= self._telemetry_next:
            self._telemetry(t_us, row)
            self._telemetry_next += self._telemetry_period_us
        self._tick_us = t_us + TICK_US
        off = self.vc.off_course_m > 0 and abs(proj.dy_m) > self.vc.off_course_m
        if proj.s_m >= self.s_end or self._tick_us > self.max_time_us or off:
            self.completed = proj.s_m >= self.s_end and not off
            self.done = True
            if off:
                self.off_course = True
                self.event("info", f"off course: |dY| = {abs(proj.dy_m):.1f} m at s = "
                           f"{proj.s_m:.1f} m; run ended")

    def _take_uplink(self, t_us: int, delivered: list[Delivered]) -> None:
        for d in delivered:
            self.processed += 1
            if self.newest is None or d.msg.t_send_us > self.newest.msg.t_send_us:
                self.newest = d
                self._newest_taken_us = t_us
                self.last_valid_us = t_us
            else:
                self.stale += 1

    def _watchdog(self, t_us: int) -> None:
        silent = t_us - self.last_valid_us > self.vc.watchdog_timeout_s * 1e6
        want = silent or self._nmpc_stop
        if want and not self.safe_stop:
            self.safe_stop = True
            self.safe_stops += 1
            why = (f"no valid uplink message for {(t_us - self.last_valid_us) / 1e3:.0f} ms"
                   if silent else "the NMPC failed repeatedly")
            self.event("safe_stop", f"{why}: stopping in lane")
        elif not want and self.safe_stop:
            self.safe_stop = False
            self.event("resume", "uplink messages are back: resuming" if not self._nmpc_stop
                       else "resuming")

    def _control(self) -> tuple[float, float, np.ndarray]:
        """(steer command, acceleration demand, plant input) for this tick.

        The steer command is a target angle (lad, safe stop) or the NMPC's steer rate.
        """
        x = self._xl
        if self.safe_stop:
            steer, la = lookahead_steer(self.track, x[_SX], x[_SY], x[_SYAW], x[_SU],
                                        math.atan2(x[_SV], max(abs(x[_SU]), 0.01)),
                                        self.lane_keeper, self._lk_hint)
            self._lk_hint = la.index
            accel = max(-self.vc.safe_stop_decel_mps2, min(0.0, -self.hold.gain_1ps * x[_SU]))
            return steer, accel, target_input(steer, accel, p=self.params)
        if self.srpt:
            steer_rate, accel = self._u_nmpc
            # the low-level longitudinal controller adds the running resistance, so that the
            # car accelerates as commanded (the NMPC's and the EKF's models have none)
            ff = self.hold.resistance_mps2 * min(max(x[_SU], 0.0), 1.0)
            return steer_rate, accel, rate_input(steer_rate, accel + ff)
        cmd = self.newest.msg if self.newest is not None else None
        if isinstance(cmd, SteerCommand):
            target = min(cmd.speed_mps, self.v_ref)
            steer, accel = cmd.steer_rad, self.hold.accel(x[_SU], target)
        else:
            steer, accel = 0.0, self.hold.accel(x[_SU], self.v_ref)
        return steer, accel, target_input(steer, accel, p=self.params)

    # -- SRPT --------------------------------------------------------------------------------
    def _estimate(self) -> tuple[float, ...]:
        """What the vehicle believes: (x, y, ψ, V_x, β, ψ̇, F_yF, F_yR, δ).

        The EKF's state in srpt-ekf; the actual state (and plant forces) otherwise.
        """
        if self.ekf is not None:
            e = self.ekf.x.tolist()
            return tuple([e[i] for i in _EST])
        x, y = self._xl, self._yl
        return (x[_SX], x[_SY], x[_SYAW], x[_SU], math.atan2(x[_SV], max(abs(x[_SU]), 0.01)),
                x[_SR], y[_YFYF], y[_YFYR], x[_SSTEER])

    def _sense_and_estimate(self, accel_cmd: float) -> None:
        """Sensors at 100 Hz (SPEC §4) and the EKF: 10 predictions at 1 kHz, one update.

        The EKF's inputs are the commanded acceleration and the steer rate the actuator
        applied (the NMPC's command, or the servo's rate in a safe stop).
        """
        x, yl = self._xl, self._yl
        truth = np.array([yl[_YAY], x[_SR], x[_SU], x[_SSTEER]])
        z = measure(truth, self.noise, self.sensor_rng)
        self.ekf, info = step_10ms(self.ekf, ekf_input(yl[_YSTEER_RATE], accel_cmd), z,
                                   self.ekf_params)
        if info.reset:
            self.ekf_resets += 1
            self.event("info", f"EKF reset: {info.reset}")

    def _reference(self, est: tuple) -> tuple[float, float, float, float] | None:
        """(x, y, ψ, speed cap) to track: the newest reference pose, in the global frame."""
        cmd = self.newest.msg if self.newest is not None else None
        if not isinstance(cmd, ReferencePose):  # none yet: straight ahead, V_Ref for 1 s
            x, y, yaw = (float(v) for v in est[:3])
            d = self.v_ref * self.nmpc.p.horizon_s
            return x + d * math.cos(yaw), y + d * math.sin(yaw), yaw, self.v_ref
        if cmd.frame == "global":
            return cmd.x_m, cmd.y_m, cmd.yaw_rad, min(cmd.speed_mps, self.v_ref)
        basis = next((Pose2(x, y, yaw) for t, x, y, yaw in reversed(self._est_history)
                      if t == cmd.basis_t_us), None)
        if basis is None:  # older than the history: cannot be placed
            return None
        ref = vehicle_reference_from_relative(Pose2(cmd.x_m, cmd.y_m, cmd.yaw_rad), basis)
        return ref.x_m, ref.y_m, ref.yaw_rad, min(cmd.speed_mps, self.v_ref)

    def _run_nmpc(self, t_us: int, e: tuple) -> None:
        """One NMPC solve from the estimate ``e`` = (x, y, ψ, V_x, β, ψ̇, F_yF, F_yR, δ)."""
        ref = self._reference(e)
        if ref is None:
            self.bad_refs += 1
            return
        x0 = np.array([e[0], e[1], e[2], e[3], e[3] * math.tan(e[4]), e[5], e[8]])
        since = (t_us - self._last_solve_us) / 1e6 if self._last_solve_us is not None else 0.0
        self._last_solve_us = t_us
        self.nmpc_state, res = self.nmpc.solve(self.nmpc_state, x0, ref[:3], ref[3], since)
        self.nmpc_times.append(res.solve_time_s)
        self._u_nmpc = (res.steer_rate_radps, res.accel_mps2)
        if t_us >= self._nmpc_telemetry_next:  # decimated to the telemetry rate
            self._nmpc_telemetry_next += self._telemetry_period_us

            def values():  # built only if someone listens
                v = {f"px{k}": float(v) for k, v in enumerate(res.predicted[0])}
                v.update({f"py{k}": float(v) for k, v in enumerate(res.predicted[1])})
                v.update(solve_ms=1e3 * res.solve_time_s,
                         status=float(("ok", "fallback", "stop").index(res.status)),
                         ref_x_m=float(ref[0]), ref_y_m=float(ref[1]),
                         ref_yaw_rad=float(ref[2]))
                return v

            self.telemetry(t_us, "nmpc", values)
        if res.status == "ok":
            if self._nmpc_stop:
                self.event("info", "NMPC solves again")
            self._nmpc_stop = False
            return
        self.nmpc_fallbacks += 1
        if self.nmpc_state.failures == 1:  # one event per streak, not one per solve
            self.event("fallback", "NMPC solve failed: using the shifted previous plan")
        if res.status == "stop" and not self._nmpc_stop:
            self._nmpc_stop = True
            self.nmpc_stops += 1
            self.event("fallback", f"NMPC failed {self.nmpc_state.failures} times in a row")

    def _publish_state(self, t_us: int, est: tuple) -> None:
        """Downlink state: the estimate and the actual pose (oracle)."""
        x = self._xl
        newest = self.newest
        ex, ey, eyaw, ev, ebeta, er, efyf, efyr, esteer = est
        msg = VehicleState(
            sender=self.name, seq=self.down.next_seq(), t_send_us=t_us,
            est_x_m=ex, est_y_m=ey, est_yaw_rad=eyaw, est_speed_mps=ev, est_beta_rad=ebeta,
            est_yaw_rate_radps=er, est_fy_front_n=efyf, est_fy_rear_n=efyr,
            est_steer_rad=esteer,
            oracle_x_m=x[_SX], oracle_y_m=x[_SY], oracle_yaw_rad=x[_SYAW],
            oracle_speed_mps=x[_SU],
            echo_seq=newest.msg.seq if newest else -1,
            echo_t_send_us=newest.msg.t_send_us if newest else 0,
            echo_hold_us=t_us - self._newest_taken_us if newest else 0,
            safe_stop=self.safe_stop)
        self.down.send(msg)

    def _telemetry(self, t_us: int, row: tuple) -> None:
        # the values are gathered only if someone listens
        self.telemetry(t_us, "vehicle", lambda: {
            name: float(v) for name, v in zip(TRAJ_COLUMNS[1:], row[1:], strict=True)})
        if self.ekf is not None:
            ekf = self.ekf

            def sigmas():
                sd = np.sqrt(np.maximum(np.diag(ekf.P), 0.0))
                return {"sigma_x_m": sd[EX.X], "sigma_y_m": sd[EX.Y],
                        "sigma_yaw_rad": sd[EX.YAW]}

            self.telemetry(t_us, "ekf", sigmas)

    # -- the end ---------------------------------------------------------------------------
    def trajectory(self) -> dict[str, np.ndarray]:
        """The recorded 100 Hz trajectory as named columns."""
        arr = np.array(self._rows, dtype=float).reshape(-1, len(TRAJ_COLUMNS))
        return {name: arr[:, i] for i, name in enumerate(TRAJ_COLUMNS)}

    def result(self) -> dict:
        """The vehicle's part of the run summary (the machine-dependent fields are those in
        ``tools.runner.WALL_FIELDS``: loop time, NMPC solve times, ``compute_s``)."""
        tr = self.trajectory()
        n = len(tr["t_s"])
        dy = tr["dy_m"]
        return {
            "completed": self.completed,
            "off_course": self.off_course,
            "sim_time_s": float(self._tick_us / 1e6),
            "regions": {k: {m: v[m] for m in ("dy_max_m", "dy_rms_m", "v_mean_mps")}
                        for k, v in region_table(self.track, tr["s_m"], dy,
                                                 tr["speed_mps"]).items()},
            "dy_max_m": float(np.max(np.abs(dy))) if n else math.nan,
            "dy_rms_m": float(np.sqrt(np.mean(dy * dy))) if n else math.nan,
            "speed_max_mps": float(np.max(tr["speed_mps"])) if n else math.nan,
            "steer_rate_max_radps": float(np.max(np.abs(tr["steer_rate_radps"]))) if n
            else math.nan,
            "accel_min_mps2": float(np.min(tr["accel_cmd_mps2"])) if n else math.nan,
            "accel_max_mps2": float(np.max(tr["accel_cmd_mps2"])) if n else math.nan,
            "safe_stops": self.safe_stops,
            "vehicle_messages": {"sent": self.down.sent, "processed": self.processed,
                                 "stale": self.stale, "rejected": self.inbox.rejected},
            "events": [list(e) for e in self.events],
            "loop_wall_time_s": self.loop_wall_time_s,
            "nmpc": self._nmpc_summary(),
            "ekf": self._ekf_summary(tr),
            "compute_s": dict(self.compute_s, nmpc=float(np.sum(self.nmpc_times))),
        }

    def _ekf_summary(self, tr: dict[str, np.ndarray]) -> dict | None:
        """Estimation errors (paper Figs. 14-16): β and ψ̇ errors, 0.3 s window errors of
        the relative pose, resets; for the lap and per region. None without an EKF."""
        if not self.use_ekf or not len(tr["t_s"]):
            return None
        lag = int(round(0.3e6 / TICK_US))
        dx, dy, dpsi = window_errors(tr["x_m"], tr["y_m"], tr["yaw_rad"], tr["est_x_m"],
                                     tr["est_y_m"], tr["est_yaw_rad"], lag)
        beta_err = np.abs(tr["est_beta_rad"] - tr["beta_rad"])
        r_err = np.abs(tr["est_yaw_rate_radps"] - tr["yaw_rate_radps"])
        win_region = self.track.region_index(tr["s_m"][lag:])
        reg = self.track.region_index(tr["s_m"])

        def stats(sel, wsel):
            def mx(a, m):
                return float(np.max(a[m])) if np.any(m) else math.nan
            return {"beta_err_max_deg": math.degrees(mx(beta_err, sel)),
                    "yawrate_err_max_radps": mx(r_err, sel),
                    "window_0p3s": {"dx_max_m": mx(np.abs(dx), wsel),
                                    "dy_max_m": mx(np.abs(dy), wsel),
                                    "dpsi_max_deg": math.degrees(mx(np.abs(dpsi), wsel))}}

        out = stats(np.ones_like(reg, bool), np.ones_like(win_region, bool))
        out["resets"] = self.ekf_resets
        out["noise_set"] = self.cfg.noise_set
        out["regions"] = {r.name: stats(reg == k, win_region == k)
                          for k, r in enumerate(self.track.regions)}
        return out

    def _nmpc_summary(self) -> dict:
        """Solve-time statistics (wall clock) and failure counts of the NMPC."""
        t = np.array(self.nmpc_times) * 1e3
        period_ms = self.nmpc_period_us / 1e3
        return {
            "solves": int(t.size),
            "solve_ms_p50": float(np.percentile(t, 50)) if t.size else None,
            "solve_ms_p99": float(np.percentile(t, 99)) if t.size else None,
            "solve_ms_max": float(t.max()) if t.size else None,
            "failures": self.nmpc_fallbacks,
            "stops": self.nmpc_stops,
            "deadline_misses": int(np.sum(t > period_ms)),
            "unplaceable_references": self.bad_refs,
        }

    def _write_traj(self) -> None:
        """Write the pending trajectory rows (csv dialect excel: ``\\r\\n`` line ends)."""
        if self._traj_lines:
            self._traj_file.write("\r\n".join(self._traj_lines) + "\r\n")
            self._traj_lines.clear()
        self._traj_file.flush()

    def _close_traj(self) -> None:
        if self._traj_file is not None:
            self._write_traj()
            self._traj_file.close()
            self._traj_file = None

    def close(self) -> None:
        """Also after an exception: the trajectory rows so far reach the file."""
        self._close_traj()
        super().close()

    def finish(self) -> None:
        super().finish()
        self._close_traj()
        if self.out_dir:
            (self.out_dir / "vehicle_result.json").write_text(
                json.dumps(self.result(), indent=2) + "\n")
