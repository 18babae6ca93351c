"""The look-ahead steering law (SPEC §8), shared by both sides.

The operator's look-ahead driver (the conventional-teleoperation baseline, mode ``lad``)
and the vehicle's lane keeper during a safe stop use this one law: steer to bring a point
ahead of the car onto the centre line, paper eqs. ``lookaheadDriverModel1`` and
``lookaheadDriverModel2``::

    δ = −k₁ · ΔY,    look-ahead distance = k₂ · V_x

ΔY is the signed cross-track error (left positive, the normal projection onto the centre
line) of the look-ahead point, which lies k₂ V_x ahead of the CG along the direction of the
CG's *velocity*, ψ + β (the course the driver sees the car take, the focus of expansion of
the video), not along the heading ψ. k₁ = 0.213 rad/m and k₂ = 0.90 s, the paper's values,
are used unchanged with and without delay (paper §4). The function is pure: the pose it is
given may be delayed (the operator's view) or current (the vehicle's lane keeper).

Why the velocity direction (SPEC §8 leaves it open; issue 14): the paper's two facts about
its driver are that k₁ = 0.213 is the optimum of its sweep [0.17 : 0.002 : 0.30] on A–C
without delay, and that with delay the driver completes the lap with big oscillations.
Along the heading the optimum of that sweep is k₁ ≈ 0.14 and the delayed driver leaves the
road in C at k₁ = 0.213; from the front axle it is 0.10, with ΔY in the vehicle frame 0.12.
Along the velocity the optimum is 0.196-0.21 (inside the range) and the delayed lap
completes. The reason is an algebraic path through β: at low speed β ≈ (l_R/l)·δ, so
ΔY ≈ y + L(ψ + β) contains δ itself and δ = −k₁ΔY solves to δ = −k₁(y + Lψ)/(1 + k₁ L l_R/l):
with L = k₂V_Ref = 5.5 m the effective gain is k₁/1.6, the 1.5× between the two optima.
The sweeps are in the issue-14 note.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # light to import: common.config takes its defaults from here
    from common.track import Projection, Track


@dataclass(frozen=True)
class LookaheadParams:
    """Gains of the look-ahead driver."""

    k1_radpm: float = 0.213
    """Steer gain k₁, rad/m (paper §4, tuned over [0.17 : 0.002 : 0.30])."""
    k2_s: float = 0.90
    """Look-ahead time k₂, s (paper eq. lookaheadDriverModel2)."""
    steer_max_rad: float = math.radians(35.0)
    """Largest steer command sent, rad (the car's mechanical limit)."""

    def __post_init__(self) -> None:
        for name in ("k1_radpm", "k2_s", "steer_max_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"LookaheadParams.{name} must be positive and finite")


def lookahead_steer(track: Track, x_m: float, y_m: float, yaw_rad: float, speed_mps: float,
                    sideslip_rad: float, params: LookaheadParams, hint: int | None = None,
                    ) -> tuple[float, Projection]:
    """Steer command δ, rad, and the projection of the look-ahead point.

    ``speed_mps`` is the longitudinal speed V_x (eq. lookaheadDriverModel2),
    ``sideslip_rad`` the CG's sideslip β = atan(V_y/V_x): the look-ahead point lies
    k₂·V_x ahead of the CG along ψ + β. Pass the previous call's ``Projection.index``
    as ``hint``.
    """
    dist = params.k2_s * max(speed_mps, 0.0)
    course = yaw_rad + sideslip_rad
    px = x_m + dist * math.cos(course)
    py = y_m + dist * math.sin(course)
    proj = track.project(px, py, hint)
    steer = -params.k1_radpm * proj.dy_m
    steer = min(max(steer, -params.steer_max_rad), params.steer_max_rad)
    return steer, proj
