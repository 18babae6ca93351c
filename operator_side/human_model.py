"""SRPT human model: the reference pose the operator sends (paper §2 "Human model", SPEC §7).

Instead of steer and throttle, the SRPT operator sends reference poses placed so that they
lie about Δt_Horizon = 1 s ahead of the car when they arrive. On each delayed downlink
state the human model

1. takes C′, the delayed *actual* pose. This is a **simulation oracle** standing for the
   operator's video (``VehicleState.oracle_*``); the estimated pose cannot be used because
   the EKF's x, y, ψ drift (unobservable) and could not be compared with the track;
2. finds C, the closest centre-line point to C′ (``Track.project``);
3. finds D, the centre-line pose L_ind ahead of C along the track, eq. ``lookaheaDistance``::

       L_ind = V_x·τ + max(V_x·Δt_Horizon, l_F)

   (τ round-trip delay; the first term covers the delay, the second is the NMPC's
   terminal condition). s_D = s_C + L_ind is clipped to the track end; D's heading is
   the track heading there (unwrapped, as stored by the track);
4. forms the correction term P_{C′}^D = (P_O^{C′})⁻¹ ⊕ P_O^D, D relative to C′;
5. sends either

   * ``frame = "global"`` (the paper's choice), eq. ``humanModelPredictedStates``::

         X̂_Ref = P̂_O^{C′} ⊕ P_{C′}^D

     the correction composed onto the delayed *estimated* pose, so the reference lives in
     the vehicle's (drifting) estimate frame. With perfect estimates P̂ = P this is
     P_O^D, eq. ``humanPerfectStates``;
   * ``frame = "relative"``: P_{C′}^D itself; the vehicle composes it onto its own
     estimated pose at the basis time stamp (``Pose2.compose``, :mod:`vehicle_side.stack`),
     which gives the same X̂_Ref without sending an absolute pose.

All functions are pure: no clock, no transport, no history. Round-trip delay τ comes from
the echo fields of the downlink state (:func:`round_trip_from_echo`), optionally smoothed
by :class:`RoundTripFilter`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from common.pose import Pose2
from common.track import Projection, Track
from vehicle_side.params import VehicleParams

FRAMES = ("global", "relative")  #: reference-pose options of paper §2 "Human model"


def _positive_finite(owner: str, name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"{owner}.{name} must be positive and finite, got {value!r}")


@dataclass(frozen=True)
class HumanModelParams:
    """Parameters of the SRPT human model."""

    horizon_s: float = 1.0
    """Δt_Horizon, s: look-ahead time past the round trip (paper eq. lookaheaDistance;
    the same 1 s as the NMPC horizon, paper §2)."""
    l_front_m: float = VehicleParams.l_front_m
    """l_F, m: CG-to-front-axle distance, lower bound of the look-ahead (the car's
    :attr:`~vehicle_side.params.VehicleParams.l_front_m`, paper Table vehicleParameters)."""
    frame: str = "global"
    """What is sent: ``"global"`` X̂_Ref (the paper's choice) or ``"relative"`` P_{C′}^D."""

    def __post_init__(self) -> None:
        for name in ("horizon_s", "l_front_m"):
            _positive_finite("HumanModelParams", name, getattr(self, name))
        if self.frame not in FRAMES:
            raise ValueError(f"HumanModelParams.frame must be one of {', '.join(FRAMES)}, "
                             f"got {self.frame!r}")


def lookahead_distance(speed_mps: float, round_trip_s: float, p: HumanModelParams) -> float:
    """Look-ahead distance L_ind, m, eq. ``lookaheaDistance``.

    ``L_ind = V_x·τ + max(V_x·Δt_Horizon, l_F)`` with V_x = max(speed_mps, 0) (the car is
    not meant to reverse; a negative estimate must not put D behind C) and
    τ = max(round_trip_s, 0). Non-finite inputs raise ``ValueError`` naming the argument.
    """
    if not (math.isfinite(speed_mps) and math.isfinite(round_trip_s)):
        for name, v in (("speed_mps", speed_mps), ("round_trip_s", round_trip_s)):
            if not math.isfinite(v):
                raise ValueError(f"lookahead_distance: {name} must be finite, got {v}")
    v_x, tau = max(float(speed_mps), 0.0), max(float(round_trip_s), 0.0)
    return v_x * tau + max(v_x * p.horizon_s, p.l_front_m)


class ReferenceDecision(NamedTuple):
    """One decision of the human model, with its intermediate points for logging/plots
    (an immutable record)."""

    frame: str
    """``"global"`` or ``"relative"``: how ``pose`` is to be read (``ReferencePose.frame``)."""
    pose: Pose2
    """What to send: X̂_Ref in the track frame (global) or P_{C′}^D (relative)."""
    c_prime: Pose2
    """C′: the delayed actual pose (SIMULATION ORACLE, stands for the operator's video)."""
    c: Projection
    """C: projection of C′ on the centre line; pass ``c.index`` as the next ``hint``."""
    d: Pose2
    """D: the centre-line pose L_ind ahead of C (track frame, heading unwrapped)."""
    lookahead_m: float
    """L_ind, m, eq. lookaheaDistance (before clipping at the track end)."""
    round_trip_s: float
    """τ, s, the round-trip delay used (as given; clipped at 0 inside L_ind only)."""
    s_d_m: float
    """Arc length of D, m: min(c.s_m + lookahead_m, track length)."""


def decide_reference(track: Track, actual_delayed: Pose2, estimated_delayed: Pose2,
                     speed_mps: float, round_trip_s: float, p: HumanModelParams,
                     hint: int | None = None) -> ReferenceDecision:
    """The reference pose for one delayed downlink state (paper §2 "Human model").

    Parameters
    ----------
    track
        The track whose centre line is to be followed.
    actual_delayed
        C′ = P_O^{C′}, the delayed actual pose (``VehicleState.oracle_*``; simulation
        oracle standing for the operator's video).
    estimated_delayed
        P̂_O^{C′}, the delayed estimated pose (``VehicleState.est_*``), same time stamp.
    speed_mps
        V_x of eq. lookaheaDistance, m/s, as received in the same delayed state.
    round_trip_s
        τ, s (e.g. :func:`round_trip_from_echo`, smoothed by :class:`RoundTripFilter`).
    p
        Parameters; ``p.frame`` selects what ``ReferenceDecision.pose`` holds.
    hint
        The previous decision's ``c.index``: local projection search (``Track.project``).

    Notes
    -----
    In the global option the reference's yaw is ψ̂_{C′} + wrap(ψ_D − ψ_{C′}): it is on the
    branch of the *estimated* heading, which is the one the vehicle's NMPC compares it
    with. With estimated = actual it equals D's position (to rounding) and D's heading
    modulo 2π (exactly ψ_D when ψ_{C′} and ψ_D are on the same branch, as the vehicle's
    and the track's unwrapped headings are while the car follows the track).
    """
    c = track.project(actual_delayed.x_m, actual_delayed.y_m, hint)
    lookahead = lookahead_distance(speed_mps, round_trip_s, p)
    s_d = min(c.s_m + lookahead, track.length_m)
    x_d, y_d, heading_d, _ = track.pose_at(s_d)
    d = Pose2(float(x_d), float(y_d), float(heading_d))
    pose = reference_pose(actual_delayed, estimated_delayed, d, p.frame)
    return ReferenceDecision(p.frame, pose, actual_delayed, c, d, lookahead,
                             float(round_trip_s), s_d)


def reference_pose(actual_delayed: Pose2, estimated_delayed: Pose2, d: Pose2,
                   frame: str) -> Pose2:
    """What is sent for a look-ahead point D (track frame), steps 4-5 of the module
    docstring: the correction P_{C′}^D composed onto the delayed estimated pose
    (``frame = "global"``, eq. humanModelPredictedStates) or the correction itself
    (``"relative"``). Shared by the human model and the operator station
    (:mod:`operator_side.station`), whose D the person places."""
    correction = d.relative_to(actual_delayed)  # P_{C′}^D
    if frame == "global":
        return estimated_delayed.compose(correction)  # eq. humanModelPredictedStates
    return correction



# --- round-trip delay ---------------------------------------------------------------------


def round_trip_from_echo(t_now_us: int, echo_t_send_us: int, echo_hold_us: int,
                         fallback_s: float) -> float:
    """Round-trip delay τ, s, measured from a ``VehicleState``'s echo fields.

    The state carries ``echo_t_send_us``, the send stamp of the newest uplink message the
    vehicle had applied, and ``echo_hold_us``, how long the vehicle held that message
    (from its arrival to this state's send). Then::

        τ = ((t_now − echo_t_send) − echo_hold) · 1e-6

    = uplink delay of that message + downlink delay of this state + the wait of this state
    on the operator side until ``t_now``. ``t_now_us`` is the operator's tick time at which
    the state is processed, and both stamps are on the run's shared timeline (the
    emulator's clock), so no clock synchronisation is needed beyond that. Including the
    operator-side wait is intended: it is part of the state's age when the decision is
    made, which is what eq. lookaheaDistance's V_x·τ must cover.

    Returns ``fallback_s`` when there is no echo (``echo_t_send_us == 0``: the vehicle has
    applied no uplink message yet) or the result is negative or not finite (clock fault,
    or a corrupt message). Pass ``fallback_s = math.nan`` to feed :class:`RoundTripFilter`,
    which skips non-finite measurements.
    """
    if echo_t_send_us == 0:
        return fallback_s
    tau = ((t_now_us - echo_t_send_us) - echo_hold_us) * 1e-6  # ints: exact difference
    if not math.isfinite(tau) or tau < 0:
        return fallback_s
    return float(tau)


@dataclass(frozen=True)
class RoundTripEstimate:
    """State of :class:`RoundTripFilter`: the smoothed τ and the time of its last update."""

    round_trip_s: float
    """Smoothed round-trip delay τ, s."""
    t_us: int
    """Operator tick time of the last measurement taken in, µs (shared timeline)."""


@dataclass(frozen=True)
class RoundTripFilter:
    """First-order low-pass (exponential smoothing) of round-trip measurements.

    ``update`` is pure: (estimate, measurement, time) → new estimate. With Δt the time since
    the previous measurement, α = 1 − exp(−Δt / T) and τ̂ ← τ̂ + α·(τ_meas − τ̂): the exact
    discretisation of dτ̂/dt = (τ − τ̂)/T for a measurement held over Δt.

    Why exponential smoothing rather than a median of the last n: τ enters L_ind as a
    gain on V_x, so a smooth τ̂ keeps D (and the NMPC's reference) from jumping; a time
    constant in seconds does not depend on the state rate, and lost or bunched states are
    handled by Δt (a median over n samples would cover 0.3 s at 30 Hz but 3 s after
    losses); the state is two numbers. The price: a single delay spike leaks in with
    weight α (≈ 6 % at 30 Hz, T = 0.5 s) instead of being rejected.
    """

    time_constant_s: float = 0.5
    """T, s: smoothing time constant (a step in τ is 95 % followed after 3·T)."""

    def __post_init__(self) -> None:
        _positive_finite("RoundTripFilter", "time_constant_s", self.time_constant_s)

    def update(self, est: RoundTripEstimate | None, measured_s: float | None,
               t_now_us: int) -> RoundTripEstimate | None:
        """Take in one measurement τ_meas, s, made at ``t_now_us``.

        ``est = None`` (no measurement yet) starts from the measurement. A missing
        measurement (``None``, non-finite or negative) returns ``est`` unchanged. Time
        going backwards counts as Δt = 0 (the measurement then has no weight).
        """
        if measured_s is None or not math.isfinite(measured_s) or measured_s < 0:
            return est
        if est is None:
            return RoundTripEstimate(float(measured_s), int(t_now_us))
        dt_s = max(t_now_us - est.t_us, 0) * 1e-6
        alpha = -math.expm1(-dt_s / self.time_constant_s)  # 1 − e^(−Δt/T), accurate for small Δt
        tau = est.round_trip_s + alpha * (measured_s - est.round_trip_s)
        return RoundTripEstimate(tau, max(int(t_now_us), est.t_us))

    @staticmethod
    def value(est: RoundTripEstimate | None, fallback_s: float) -> float:
        """τ̂, s, or ``fallback_s`` before the first measurement."""
        return fallback_s if est is None else est.round_trip_s
