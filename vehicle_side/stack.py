"""The vehicle stack: plant, sensors, EKF, NMPC and low-level control as one pure step.

Split after do-mpc's model / estimator / controller / simulator: the *simulator* is the
14-dof plant with the road under it (:class:`~vehicle_side.environment.RoadPlant`: the
plant's step and the track's μ and wind in one compiled call), the *estimator* the sensors
and the EKF (srpt-ekf) or the actual state (srpt-actual, lad), the *controller* the NMPC (SRPT
modes, 50 Hz) or the speed hold with the operator's steer target (lad), and below both the
safe-stop lane keeper (:mod:`common.lookahead` on the car's own pose, standing for a
lane-keeping camera). :meth:`VehicleStack.step` advances all of it by one 10 ms tick from
a :class:`StackState` and returns the next one; the stack object holds only compiled code
and parameters, so the same state and inputs give the same step.

A relative reference pose is composed onto the vehicle's own estimated pose at its basis
time stamp (``Pose2.compose``), looked up in the last 2 s of estimates kept in the state.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from common.config import RunConfig, SafetyConfig
from common.lookahead import LookaheadParams, lookahead_steer
from common.messages import ReferencePose, SteerCommand
from common.pose import Pose2
from common.track import Projection, Track
from vehicle_side.actuator import SpeedHold
from vehicle_side.ekf import EkfParams, EkfState, ekf_input, step_10ms
from vehicle_side.ekf import X as EX
from vehicle_side.environment import RoadPlant
from vehicle_side.nmpc import NMPC_RATE_HZ, NS, Nmpc, NmpcParams, NmpcResult, NmpcState
from vehicle_side.params import VehicleParams
from vehicle_side.plant import N_OUTPUTS, Plant, S, Y, initial_state, rate_input, target_input
from vehicle_side.safety import (
    SafetyLimits,
    SafetyState,
    guard_apply,
    guard_observe,
    monitor_update,
)
from vehicle_side.sensors import Meas, NoiseConfig, SensorTruth, measure, noise_set

TICK_US = 10_000
"""Base tick of the vehicle, µs (100 Hz: sensors, EKF update, low-level control)."""
NMPC_PERIOD_US = int(round(1e6 / NMPC_RATE_HZ))
"""NMPC period, µs (a solve on every tick whose time is a multiple of it)."""
HISTORY_TICKS = 200
"""Estimated poses kept for placing relative references: the last 2 s at 100 Hz."""

# plain ints: list indexing at 100 Hz
_SX, _SY, _SYAW, _SU, _SV, _SR, _SSTEER = map(int, (S.X, S.Y, S.YAW, S.U, S.V, S.R, S.STEER))
_YSTEER_RATE, _YAY, _YFYF, _YFYR = map(int, (Y.STEER_RATE, Y.AY, Y.FY_FRONT, Y.FY_REAR))
_NX, _NY, _NYAW, _NVX, _NVY, _NR, _NSTEER = map(int, (NS.X, NS.Y, NS.YAW, NS.VX, NS.VY, NS.R,
                                                     NS.STEER))
_MVX, _EVX = int(Meas.VX), int(EX.VX)
_EX = [int(i) for i in (EX.X, EX.Y, EX.YAW, EX.VX, EX.BETA, EX.YAW_RATE, EX.FY_F, EX.FY_R,
                        EX.STEER)]


def side_slip_rad(u_mps: float, v_mps: float) -> float:
    """β = atan2(v, max(|u|, 0.01)), rad: the plant's definition (output ``Y.BETA``)."""
    return math.atan2(v_mps, max(abs(u_mps), 0.01))


class Estimate(NamedTuple):
    """What the vehicle believes at a tick (SI units): the EKF's state in srpt-ekf, the
    actual state (and the plant's axle forces) otherwise."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    beta_rad: float
    yaw_rate_radps: float
    fy_front_n: float
    fy_rear_n: float
    steer_rad: float

    @classmethod
    def of_ekf(cls, ekf: EkfState) -> Estimate:
        e = ekf.x.tolist()
        return cls._make([e[i] for i in _EX])

    def message(self) -> dict[str, float]:
        """The ``est_*`` fields of a :class:`~common.messages.VehicleState`."""
        return dict(zip(_MESSAGE_FIELDS, self, strict=True))

    @classmethod
    def of_plant(cls, x: list[float], y: list[float]) -> Estimate:
        """From the plant state ``x`` and outputs ``y`` (lists of floats)."""
        u = x[_SU]
        return _new_tuple(cls, (x[_SX], x[_SY], x[_SYAW], u,
                                math.atan2(x[_SV], max(abs(u), 0.01)),  # β as side_slip_rad
                                x[_SR], y[_YFYF], y[_YFYR], x[_SSTEER]))


_MESSAGE_FIELDS = tuple("est_" + name for name in Estimate._fields)
_new_tuple = tuple.__new__  # a NamedTuple from its fields in order, without its __new__'s frame


def nmpc_start(est: Estimate, lat_speed_mps: float | None = None) -> np.ndarray:
    """The NMPC's start state (layout :class:`~vehicle_side.nmpc.NS`) from an estimate.

    The lateral speed is ``lat_speed_mps`` where the actual state is known (srpt-actual),
    else V_x tan β from the EKF's side slip (its kinematics, eq. ``eq statesDot``).
    """
    z = np.empty(len(NS))
    z[_NX], z[_NY], z[_NYAW], z[_NVX] = est.x_m, est.y_m, est.yaw_rad, est.speed_mps
    z[_NVY] = (est.speed_mps * math.tan(est.beta_rad) if lat_speed_mps is None
               else lat_speed_mps)
    z[_NR], z[_NSTEER] = est.yaw_rate_radps, est.steer_rad
    return z


class StackState(NamedTuple):
    """Everything that changes from tick to tick, passed in and returned (immutable)."""

    x: np.ndarray
    """Plant state (layout :class:`~vehicle_side.plant.S`)."""
    xl: list[float]
    """The same, as floats."""
    yl: list[float]
    """Plant outputs of the last step (layout :class:`~vehicle_side.plant.Y`), floats."""
    ekf: EkfState | None
    nmpc: NmpcState
    u_nmpc: tuple[float, float] = (0.0, 0.0)
    """The NMPC's last (δ̇, a), applied until the next solve."""
    nmpc_stop: bool = False
    """The NMPC failed repeatedly (the node's watchdog stops the car)."""
    last_solve_us: int | None = None
    hint: int | None = None
    """Index of the CG's last projection on the centre line."""
    lk_hint: int | None = None
    """The same for the lane keeper's look-ahead point."""
    history: tuple[tuple[int, float, float, float], ...] = ()
    """SRPT: (t_us, x, y, ψ) of the estimate at each tick, the last :data:`HISTORY_TICKS`."""
    safety: SafetyState = SafetyState()
    """The divergence monitor and the speed guard (:mod:`vehicle_side.safety`)."""


class StepOutput(NamedTuple):
    """What one tick did, for recording and the node's events."""

    proj: Projection
    """The CG's projection at the tick's start (ΔY, arc length)."""
    steer_cmd: float
    """Steer target (lad, safe stop) or the NMPC's steer rate, rad or rad/s."""
    accel: float
    """Acceleration demand, m/s²."""
    nmpc: NmpcResult | None
    """The NMPC's result when it ran this tick."""
    ref: tuple[float, float, float, float] | None
    """(x, y, ψ, speed cap) the NMPC tracked this tick."""
    events: tuple[tuple[str, str], ...]
    """(kind, text) for the node's event log."""
    unplaceable: bool
    """A relative reference older than the history: no solve this tick."""
    ekf_reset: bool
    nmpc_stopped: bool
    """The NMPC asked for a stop this tick (a new streak of failures)."""
    plant_s: float
    ekf_s: float
    """Wall time in the cores this tick, s (measurements only; they change nothing): the
    plant with the road lookups (:class:`~vehicle_side.environment.RoadPlant`), the sensors
    and the EKF."""


class VehicleStack:
    """The vehicle's numerical cores for one run; holds code and parameters, no state.

    ``mode``: lad, srpt-actual or srpt-ekf; ``noise`` and ``ekf_params``: srpt-ekf only.
    """

    def __init__(self, mode: str, track: Track, v_ref_mps: float,
                 safe_stop_decel_mps2: float, plant: Plant | None = None,
                 nmpc: Nmpc | None = None, noise: NoiseConfig | None = None,
                 ekf_params: EkfParams | None = None,
                 lane_keeper: LookaheadParams | None = None,
                 safety: SafetyConfig | None = None):
        self.mode = mode
        self.srpt = mode.startswith("srpt")
        self.track = track
        self.plant = plant or Plant()
        self.params: VehicleParams = self.plant.params
        self.road = RoadPlant(track, self.plant)
        self.nmpc = nmpc if self.srpt else None
        if self.srpt and nmpc is None:
            raise ValueError("VehicleStack: the SRPT modes need an Nmpc")
        self.noise, self.ekf_params = noise, ekf_params
        if mode == "srpt-ekf" and (noise is None or ekf_params is None):
            raise ValueError("VehicleStack: srpt-ekf needs noise and ekf_params")
        self.hold = SpeedHold(accel_min_mps2=self.params.accel_min_mps2,
                              accel_max_mps2=self.params.accel_max_mps2)
        self.lane_keeper = lane_keeper or LookaheadParams()
        self.v_ref = v_ref_mps
        self.safe_stop_decel = safe_stop_decel_mps2
        self.safety = SafetyLimits.from_config(
            safety or SafetyConfig(), v_ref_mps, TICK_US / 1e6, with_ekf=mode == "srpt-ekf",
            accel_min_mps2=self.params.accel_min_mps2)

    @classmethod
    def from_config(cls, cfg: RunConfig, track: Track, plant: Plant | None = None,
                    nmpc: Nmpc | None = None) -> VehicleStack:
        """The stack of a run (``plant``, ``nmpc``: compiled objects to reuse; an ``nmpc``
        built for other weights, solver or vehicle than ``cfg``'s is not used)."""
        plant = plant or Plant()
        vc, srpt = cfg.vehicle, cfg.mode.startswith("srpt")
        wanted = NmpcParams(weights=vc.nmpc, qp_solver=vc.nmpc_qp_solver)
        if srpt and (nmpc is None or nmpc.p != wanted or nmpc.vp != plant.params):
            nmpc = Nmpc(plant.params, wanted)
        noise = ekf_params = None
        if cfg.mode == "srpt-ekf":
            noise = noise_set(cfg.noise_set)
            ekf_params = EkfParams.from_noise(noise, vehicle=plant.params,
                                              q_diag=vc.ekf.q_diag)
        return cls(cfg.mode, track, vc.speed_kph / 3.6, vc.safe_stop_decel_mps2, plant,
                   nmpc if srpt else None, noise, ekf_params, safety=vc.safety)

    def initial(self) -> StackState:
        """At the track's start, at V_Ref; an EKF that knows where it is and how fast."""
        x0, y0, yaw0, _ = self.track.pose_at(0.0)
        x = initial_state(self.v_ref, float(x0), float(y0), float(yaw0), self.params)
        ekf = None
        if self.mode == "srpt-ekf":
            xe = np.zeros(len(EX))
            xe[EX.VX], xe[EX.X], xe[EX.Y], xe[EX.YAW] = self.v_ref, x0, y0, yaw0
            ekf = EkfState.initial(xe, self.ekf_params)
        return StackState(x=x, xl=x.tolist(), yl=[0.0] * N_OUTPUTS, ekf=ekf,
                          nmpc=NmpcState())

    @staticmethod
    def oracle(state: StackState) -> dict[str, float]:
        """The ``oracle_*`` fields of a :class:`~common.messages.VehicleState`: the actual
        pose and speed (a simulation oracle standing for the operator's video)."""
        x = state.xl
        return {"oracle_x_m": x[_SX], "oracle_y_m": x[_SY], "oracle_yaw_rad": x[_SYAW],
                "oracle_speed_mps": x[_SU]}

    @staticmethod
    def estimate(state: StackState) -> Estimate:
        """What the vehicle believes now (before this tick's step)."""
        if state.ekf is not None:
            return Estimate.of_ekf(state.ekf)
        return Estimate.of_plant(state.xl, state.yl)

    # -- one tick ----------------------------------------------------------------------------
    def step(self, state: StackState, t_us: int, est: Estimate,
             command: SteerCommand | ReferencePose | None, safe_stop: bool,
             rng: np.random.Generator | None = None) -> tuple[StackState, StepOutput]:
        """Advance by one tick of 10 ms from ``state`` at ``t_us``.

        ``est``: :meth:`estimate` of ``state``; ``command``: the newest uplink message;
        ``safe_stop``: the watchdog's decision; ``rng``: the sensors' generator (srpt-ekf).
        """
        if not math.isfinite(est.x_m + est.y_m + est.yaw_rad):  # one of them is not finite
            Pose2(est.x_m, est.y_m, est.yaw_rad)  # (or the sum overflowed): raises naming it
        history = state.history  # only the SRPT modes place references
        if self.srpt:
            history = history[1 - HISTORY_TICKS:] + ((t_us, est.x_m, est.y_m, est.yaw_rad),)
        events: list[tuple[str, str]] = []
        nmpc_state, u_nmpc, nmpc_stop = state.nmpc, state.u_nmpc, state.nmpc_stop
        last_solve, res, ref, unplaceable, stopped = state.last_solve_us, None, None, False, False
        if self.srpt and t_us % NMPC_PERIOD_US == 0:
            ref = self.reference(est, command, history)
            if ref is None:
                unplaceable = True
            else:
                since = (t_us - last_solve) / 1e6 if last_solve is not None else 0.0
                last_solve = t_us
                v = None if state.ekf is not None else state.xl[_SV]  # the actual v: no round trip
                nmpc_state, res = self.nmpc.solve(nmpc_state, nmpc_start(est, v), ref[:3],
                                                  ref[3], since)
                u_nmpc = (res.steer_rate_radps, res.accel_mps2)
                if res.status == "ok":
                    if nmpc_stop:
                        events.append(("info", "NMPC solves again"))
                    nmpc_stop = False
                else:
                    if nmpc_state.failures == 1:  # one event per streak, not one per solve
                        events.append(("fallback", "NMPC solve failed: using the shifted "
                                                   "previous plan"))
                    if res.status == "stop" and not nmpc_stop:
                        nmpc_stop = stopped = True
                        events.append(("fallback", f"NMPC failed {nmpc_state.failures} "
                                                   "times in a row"))
        xl = state.xl
        lk_hint = state.lk_hint
        ff = None  # the running-resistance feed-forward: SRPT's rate input only
        if safe_stop:
            steer, la = lookahead_steer(self.track, xl[_SX], xl[_SY], xl[_SYAW], xl[_SU],
                                        side_slip_rad(xl[_SU], xl[_SV]), self.lane_keeper,
                                        lk_hint)
            lk_hint = la.index
            accel = max(-self.safe_stop_decel, min(0.0, -self.hold.gain_1ps * xl[_SU]))
        elif self.srpt:
            steer, accel = u_nmpc
            # the low-level longitudinal controller adds the running resistance, so that
            # the car accelerates as commanded (the NMPC's and the EKF's models have none)
            ff = self.hold.resistance_mps2 * min(max(xl[_SU], 0.0), 1.0)
        else:
            if isinstance(command, SteerCommand):
                steer = command.steer_rad
                accel = self.hold.accel(xl[_SU], min(command.speed_mps, self.v_ref))
            else:
                steer, accel = 0.0, self.hold.accel(xl[_SU], self.v_ref)
        # -- estimator safety (vehicle_side.safety): the speed guard caps the demand,
        # whatever computed it, from the raw wheel-speed readings
        monitor, guard = state.safety
        accel, guard, event = guard_apply(guard, self.safety, accel)
        if event is not None:
            events.append(event)
        u = (target_input(steer, accel, p=self.params) if ff is None
             else rate_input(steer, accel + ff))
        t2 = time.perf_counter()
        x, y, proj = self.road.step(state.x, u, state.hint)
        t3 = time.perf_counter()
        xl, yl = x.tolist(), y.tolist()
        if not math.isfinite(sum(xl)):  # a NaN or an inf anywhere makes the sum one
            raise FloatingPointError(f"vehicle: plant state not finite at t = {t_us} µs")
        ekf, reset, reading = state.ekf, False, xl[_SU]  # ideal wheel speed without sensors
        if ekf is not None:  # sensors at 100 Hz (SPEC §4), then the EKF
            truth = SensorTruth(yl[_YAY], xl[_SR], xl[_SU], xl[_SSTEER])
            z = measure(truth.to_array(), self.noise, rng)
            reading = float(z[_MVX])
            # inputs: the commanded acceleration and the steer rate the actuator applied
            ekf, info = step_10ms(ekf, ekf_input(yl[_YSTEER_RATE], accel), z,
                                  self.ekf_params)
            if info.reset:
                reset = True
                events.append(("info", f"EKF reset: {info.reset}"))
            if info.updated:  # estimator safety: the divergence monitor
                monitor, event = monitor_update(monitor, self.safety, t_us, info.nis, reading,
                                                float(ekf.x[_EVX]))
                if event is not None:
                    events.append(event)
        guard = guard_observe(guard, self.safety, reading)
        t4 = time.perf_counter()
        new = _new_tuple(StackState, (x, xl, yl, ekf, nmpc_state, u_nmpc, nmpc_stop, last_solve,
                                      proj.index, lk_hint, history,
                                      _new_tuple(SafetyState, (monitor, guard))))
        return new, _new_tuple(StepOutput, (proj, steer, accel, res, ref, tuple(events),
                                            unplaceable, reset, stopped, t3 - t2,
                                            t4 - t3 if ekf is not None else 0.0))

    def reference(self, est: Estimate, command, history) -> tuple[float, float, float,
                                                                   float] | None:
        """(x, y, ψ, speed cap) to track: the newest reference pose in the global frame;
        before the first, straight ahead at V_Ref; None when a relative reference's basis
        is older than the history."""
        if not isinstance(command, ReferencePose):
            d = self.v_ref * self.nmpc.p.horizon_s
            return (est.x_m + d * math.cos(est.yaw_rad), est.y_m + d * math.sin(est.yaw_rad),
                    est.yaw_rad, self.v_ref)
        cap = min(command.speed_mps, self.v_ref)
        if command.frame == "global":
            return command.x_m, command.y_m, command.yaw_rad, cap
        basis = next((Pose2(x, y, yaw) for t, x, y, yaw in reversed(history)
                      if t == command.basis_t_us), None)
        if basis is None:
            return None
        ref = basis.compose(Pose2(command.x_m, command.y_m, command.yaw_rad))
        return ref.x_m, ref.y_m, ref.yaw_rad, cap
