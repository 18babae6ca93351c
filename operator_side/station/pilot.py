"""The person at the station: input samples, the dead-man, and what they make the station send.

Pure functions over small frozen dataclasses; the station node (:mod:`.node`) wires them to
the clock, the transport and the web page.

* An **input sample** (:class:`PilotInput`) comes from the page at its frame rate: a steering
  axis in [−1, 1] (+ right, as a gamepad's stick or wheel), throttle and brake in [0, 1],
  whether any control is held or moved (``active``) and whether the page is visible.
* **Dead-man** (:func:`engaged`): the station sends only while an *active* sample from a
  *visible* page arrived within ``deadman_s``; otherwise it falls silent and the vehicle's
  watchdog stops the car (``vehicle.watchdog_timeout_s`` later). Holding the throttle is
  holding the dead-man pedal.
* Mode ``lad`` (:func:`steer_command`): δ = −axis · δ_max, speed demand
  V_Ref · max(throttle − brake, 0) — the conventional operator's steer and speed.
* SRPT modes (:func:`person_look_ahead`): the person moves the look-ahead point D. The car's
  pose now is predicted across τ from the delayed pose C′ by its delayed speed and yaw rate
  (constant turn rate over V_x·τ, the first term of eq. lookaheaDistance); D lies
  max(V_x·Δt_Horizon, l_F) further on (the second term) along an arc whose curvature the
  person steers, κ = −axis · κ_max. The station then sends D exactly as the human model does
  (:func:`operator_side.human_model.reference_pose`): the same message at the same 30 Hz.
  Holding the axis still holds D's bend; the scripted driver of the tests puts D on the
  centre line, which is what the human model does by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.lookahead import LookaheadParams
from common.pose import Pose2
from operator_side.human_model import HumanModelParams

SOURCES = ("keyboard", "gamepad", "none")
"""Where an input sample's controls came from."""


@dataclass(frozen=True)
class PilotInput:
    """One input sample from the page (validated by :func:`parse_input`)."""

    seq: int
    """The page's sample counter (restarts when the page reloads)."""
    steer: float
    """Steering axis, −1 (full left) … +1 (full right)."""
    throttle: float
    """0 … 1; also the dead-man pedal."""
    brake: float
    """0 … 1."""
    active: bool
    """A control is held or away from rest (a key down, an axis beyond the dead zone)."""
    visible: bool
    """The page is visible (``document.visibilityState``) and has focus."""
    source: str
    """One of :data:`SOURCES`."""
    page_t_ms: float
    """The page's ``performance.now()`` when it sampled, ms."""
    key_epoch_ms: float
    """Unix time of the newest key or button event on the page, ms (0: none yet)."""
    fps: float
    """The page's frame rate over its last second, Hz."""


def _num(d: dict, key: str, lo: float, hi: float) -> float:
    v = d.get(key)
    try:  # (an integer too large for a float: not finite either)
        f = math.nan if isinstance(v, bool) or not isinstance(v, int | float) else float(v)
    except OverflowError:
        f = math.inf
    if not math.isfinite(f):
        raise ValueError(f"input.{key} must be a finite number, got {v!r:.40}")
    if not lo <= f <= hi:
        raise ValueError(f"input.{key} must be in [{lo:g}, {hi:g}], got {v!r:.40}")
    return f


def parse_input(d: object) -> PilotInput:
    """A :class:`PilotInput` from the page's JSON object; ``ValueError`` naming the field."""
    if not isinstance(d, dict):
        raise ValueError(f"input must be a JSON object, got {type(d).__name__}")
    seq = d.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**53:
        raise ValueError(f"input.seq must be an integer ≥ 0, got {seq!r}")
    for key in ("active", "visible"):
        if not isinstance(d.get(key), bool):
            raise ValueError(f"input.{key} must be true or false, got {d.get(key)!r}")
    if d.get("source") not in SOURCES:
        raise ValueError(f"input.source must be one of {', '.join(SOURCES)}, "
                         f"got {d.get('source')!r}")
    return PilotInput(seq, _num(d, "steer", -1, 1), _num(d, "throttle", 0, 1),
                      _num(d, "brake", 0, 1), d["active"], d["visible"], d["source"],
                      _num(d, "page_t_ms", 0, 1e12), _num(d, "key_epoch_ms", 0, 1e14),
                      _num(d, "fps", 0, 1000))


@dataclass(frozen=True)
class PilotParams:
    """How the person's input becomes a command."""

    deadman_s: float = 0.5
    """Stop sending when no active input from a visible page arrived for this long, s."""
    steer_max_rad: float = LookaheadParams.steer_max_rad
    """lad: steer command at full axis, rad (the look-ahead driver's limit)."""
    curvature_max_1pm: float = 0.2
    """SRPT: curvature of D's arc at full axis, 1/m (R = 5 m; the course's tightest is 8 m)."""

    def __post_init__(self) -> None:
        for name in ("deadman_s", "steer_max_rad", "curvature_max_1pm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"station.{name} must be positive and finite, got {v!r}")


def usable(inp: PilotInput) -> bool:
    """Whether a sample holds the dead-man: a control is active on a visible page."""
    return inp.active and inp.visible


def engaged(now_s: float, last_usable_s: float, p: PilotParams) -> bool:
    """Dead-man: the newest usable sample (:func:`usable`) arrived at most
    ``deadman_s`` before ``now_s`` (one monotonic clock, s; −inf: never)."""
    return now_s - last_usable_s <= p.deadman_s


def steer_command(inp: PilotInput, v_ref_mps: float, p: PilotParams) -> tuple[float, float]:
    """lad: (steer δ, rad, + left; speed demand, m/s, in [0, V_Ref])."""
    axis = min(max(inp.steer, -1.0), 1.0)
    return -axis * p.steer_max_rad, v_ref_mps * max(min(inp.throttle - inp.brake, 1.0), 0.0)


def speed_cap(inp: PilotInput, v_ref_mps: float) -> float:
    """SRPT: the reference pose's speed cap, m/s: V_Ref at full throttle (as the human
    model sends), less with less, 0 on the brake."""
    return v_ref_mps * max(min(inp.throttle - inp.brake, 1.0), 0.0)


def arc(base: Pose2, length_m: float, curvature_1pm: float) -> Pose2:
    """The pose ``length_m`` along a circular arc of curvature κ from ``base`` (κ = 0: a
    straight line); the heading turns by κ·length."""
    turn = curvature_1pm * length_m
    if abs(turn) < 1e-9:
        dx, dy = length_m, 0.5 * turn * length_m
    else:
        dx, dy = math.sin(turn) / curvature_1pm, (1.0 - math.cos(turn)) / curvature_1pm
    return base.compose(Pose2(dx, dy, turn))


def arc_points(base: Pose2, length_m: float, curvature_1pm: float, n: int = 8
               ) -> list[tuple[float, float]]:
    """``n + 1`` points of that arc, base included (for the display)."""
    out = []
    for i in range(n + 1):
        q = arc(base, length_m * i / n, curvature_1pm)
        out.append((q.x_m, q.y_m))
    return out


@dataclass(frozen=True)
class LookAhead:
    """The person's D and the predicted pose it is placed from (track frame)."""

    predicted: Pose2
    """The car now, predicted across τ from C′ (constant speed and yaw rate)."""
    d: Pose2
    """D, the look-ahead point the person steers."""
    lookahead_m: float
    """Distance from the predicted pose to D along the arc, max(V_x·Δt_Horizon, l_F), m."""
    curvature_1pm: float
    """κ of D's arc, 1/m (+ left)."""


def person_look_ahead(actual_delayed: Pose2, speed_mps: float, yaw_rate_radps: float,
                      round_trip_s: float, axis: float, human: HumanModelParams,
                      p: PilotParams) -> LookAhead:
    """D from the person's steering axis (module docstring). ``speed_mps`` and
    ``yaw_rate_radps`` are the delayed state's; V_x = max(speed, 0), τ = max(τ, 0)."""
    v_x, tau = max(float(speed_mps), 0.0), max(float(round_trip_s), 0.0)
    k_car = yaw_rate_radps / v_x if v_x > 0.5 else 0.0  # the path the car was on
    k_car = min(max(k_car, -1.0), 1.0)
    predicted = arc(actual_delayed, v_x * tau, k_car)
    ahead = max(v_x * human.horizon_s, human.l_front_m)
    kappa = -min(max(axis, -1.0), 1.0) * p.curvature_max_1pm
    return LookAhead(predicted, arc(predicted, ahead, kappa), ahead, kappa)
