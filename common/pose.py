"""SE(2) pose algebra: planar poses (x, y, yaw), composition, inverse, relative pose.

A pose P_A^B = (x, y, ψ) is frame B expressed in frame A: B's origin at (x, y) in A and
B's x-axis turned by ψ (counter-clockwise) from A's. As a homogeneous matrix::

    T(P) = [[cos ψ, −sin ψ, x],
            [sin ψ,  cos ψ, y],
            [0,      0,     1]]

Composition is the matrix product, P_A^C = P_A^B ⊕ P_B^C ⇔ T_A^C = T_A^B · T_B^C, and
the relative pose of B w.r.t. A, both given in a common frame O, is
P_A^B = (P_O^A)⁻¹ ⊕ P_O^B. The paper writes ⊕ as "+" (eq. ``humanPerfectStates``:
X_Ref = P_O^{C′} + P_{C′}^D = P_O^D).

Yaw convention. Headings from the track and the vehicle are *unwrapped* (continuous, may
leave (−π, π]); they are accepted as given. Results that are a difference of two headings
— ``inverse`` and ``relative_to`` — are wrapped to (−π, π] by :func:`wrap_angle`, since a
relative heading is only meaningful modulo 2π. ``compose`` adds the child's yaw to the
parent's *without* wrapping, so a parent with an unwrapped heading keeps its branch:
composing a small relative pose onto yaw = 7.0 rad gives ≈ 7.0 rad, not ≈ 0.72 rad.
Consequently identities such as ``p.compose(p.inverse())`` hold exactly in position
(up to rounding) and modulo 2π in yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TAU = 2.0 * math.pi


def _wrap_one(a: float) -> float:
    r = math.remainder(a, TAU)  # in [−π, π], exact
    return r + TAU if r <= -math.pi else r


_wrap_each = np.frompyfunc(_wrap_one, 1, 1)


def wrap_angle(a):
    """Wrap an angle, rad, to (−π, π]; float in, float out, or an array elementwise.

    The exact IEEE remainder (``math.remainder``), so angles already in (−π, π] come
    back bit-identical; −π maps to +π.
    """
    if isinstance(a, float | int) or np.ndim(a) == 0:  # (a Python or numpy float, an int)
        return _wrap_one(float(a))
    return _wrap_each(np.asarray(a, dtype=float)).astype(float)


@dataclass(frozen=True)
class Pose2:
    """A planar pose: position ``x_m``, ``y_m`` (m) and heading ``yaw_rad`` (rad, CCW from +x).

    Immutable; all three fields must be finite (``ValueError`` names the field). ``yaw_rad``
    is stored as given (unwrapped headings are kept).
    """

    x_m: float
    y_m: float
    yaw_rad: float

    def __post_init__(self) -> None:
        x, y, yaw = self.x_m, self.y_m, self.yaw_rad
        if (type(x) is float and type(y) is float and type(yaw) is float
                and x - x + y - y + yaw - yaw == 0.0):  # all plain floats, none inf or NaN
            return
        for name in ("x_m", "y_m", "yaw_rad"):  # convert, or name what is wrong
            v = getattr(self, name)
            if type(v) is not float:  # store plain floats (not numpy scalars, not ints)
                if isinstance(v, bool) or not isinstance(
                        v, int | float | np.floating | np.integer):
                    raise ValueError(f"Pose2.{name} must be a real number, got {v!r}")
                v = float(v)
                object.__setattr__(self, name, v)
            if not math.isfinite(v):
                raise ValueError(f"Pose2.{name} must be finite, got {v}")

    @classmethod
    def identity(cls) -> Pose2:
        """The pose (0, 0, 0): neutral element of ``compose``."""
        return cls(0.0, 0.0, 0.0)

    def compose(self, other: Pose2) -> Pose2:
        """self ⊕ other: ``other`` (given in self's frame) mapped to self's parent frame.

        With self = P_A^B = (x, y, ψ) and other = P_B^C = (x', y', ψ')::

            P_A^C = (x + cos ψ·x' − sin ψ·y',  y + sin ψ·x' + cos ψ·y',  ψ + ψ')

        The yaw sum is not wrapped (keeps self's unwrapped branch, module docstring).
        """
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Pose2(self.x_m + c * other.x_m - s * other.y_m,
                     self.y_m + s * other.x_m + c * other.y_m,
                     self.yaw_rad + other.yaw_rad)

    def inverse(self) -> Pose2:
        """self⁻¹: the parent frame expressed in self's frame.

        With self = P_A^B = (x, y, ψ)::

            P_B^A = (−cos ψ·x − sin ψ·y,  sin ψ·x − cos ψ·y,  wrap(−ψ))
        """
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Pose2(-c * self.x_m - s * self.y_m,
                     s * self.x_m - c * self.y_m,
                     wrap_angle(-self.yaw_rad))

    def relative_to(self, base: Pose2) -> Pose2:
        """base⁻¹ ⊕ self: self expressed in base's frame (both given in one parent frame).

        With base = P_O^A = (x_a, y_a, ψ_a) and self = P_O^B = (x_b, y_b, ψ_b)::

            P_A^B = R(−ψ_a)·(x_b − x_a, y_b − y_a),  wrap(ψ_b − ψ_a)

        Computed from the differences directly (not via ``inverse``), so a pose relative
        to itself is exactly the identity. ``base.compose(self.relative_to(base))``
        returns self (position to rounding, yaw modulo 2π on base's branch).
        """
        c, s = math.cos(base.yaw_rad), math.sin(base.yaw_rad)
        dx, dy = self.x_m - base.x_m, self.y_m - base.y_m
        return Pose2(c * dx + s * dy, -s * dx + c * dy, wrap_angle(self.yaw_rad - base.yaw_rad))

    def to_array(self) -> np.ndarray:
        """``np.array([x_m, y_m, yaw_rad])``, shape (3,)."""
        return np.array([self.x_m, self.y_m, self.yaw_rad])

    @classmethod
    def from_array(cls, a) -> Pose2:
        """Inverse of ``to_array``: any sequence of exactly three numbers (x, y, yaw)."""
        v = np.asarray(a, dtype=float)
        if v.shape != (3,):
            raise ValueError(f"Pose2.from_array needs shape (3,), got {v.shape}")
        return cls(float(v[0]), float(v[1]), float(v[2]))
