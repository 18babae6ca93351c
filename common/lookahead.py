"""The look-ahead steering law (SPEC §8), shared by both sides.

The operator's look-ahead driver (the conventional-teleoperation baseline, mode ``lad``)
and the vehicle's lane keeper during a safe stop use this one law: steer to bring a point
ahead of the car onto the centre line, paper eqs. ``lookaheadDriverModel1`` and
``lookaheadDriverModel2``::

    δ = −k₁ · ΔY,    look-ahead distance = k₂ · V_x

ΔY is the signed cross-track error (left positive) of the look-ahead point, which lies
k₂ V_x ahead of the CG along the car's heading. k₁ = 0.213 rad/m and k₂ = 0.90 s, the
paper's values, are used unchanged with and without delay (paper §4). The function is
pure: the pose it is given may be delayed (the operator's view) or current (the vehicle's
lane keeper).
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
                    params: LookaheadParams, hint: int | None = None,
                    ) -> tuple[float, Projection]:
    """Steer command δ, rad, and the projection of the look-ahead point.

    Pass the previous call's ``Projection.index`` as ``hint``.
    """
    dist = params.k2_s * max(speed_mps, 0.0)
    px = x_m + dist * math.cos(yaw_rad)
    py = y_m + dist * math.sin(yaw_rad)
    proj = track.project(px, py, hint)
    steer = -params.k1_radpm * proj.dy_m
    steer = min(max(steer, -params.steer_max_rad), params.steer_max_rad)
    return steer, proj
