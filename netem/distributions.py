"""The delay distributions of :mod:`netem.models` in closed form: support, CDF, inverse CDF.

One class per delay model, each with ``support()`` → (low, high), ``cdf(x)`` and ``ppf(q)``
on Python floats (one draw per message, so no array machinery). Parameterised as scipy's
``genextreme`` (c = −ξ), ``uniform``, ``norm`` and ``pareto``, which the tests use as the
reference implementation; nothing here imports scipy, so a proxy process starts without it.

References
----------
S. Coles, *An Introduction to Statistical Modeling of Extreme Values*, Springer (2001),
eq. 3.2 (GEV CDF) and eq. 3.4 (its quantile). The normal quantile is Python's
:meth:`statistics.NormalDist.inv_cdf` (Wichura, AS241, Appl. Statist. 37 (1988)).
"""

from __future__ import annotations

import math
import sys
from statistics import NormalDist

_LOG_MAX = math.log(sys.float_info.max)  # exp(x) overflows above it (≈ 709.78)


class Gev:
    """Generalised extreme value: shape ξ, location μ (s), scale σ (s)."""

    def __init__(self, shape: float, loc_s: float, scale_s: float) -> None:
        self.xi, self.loc, self.scale = shape, loc_s, scale_s

    def support(self) -> tuple[float, float]:
        end = self.loc - self.scale / self.xi if self.xi != 0.0 else 0.0
        if self.xi > 0.0:
            return end, math.inf
        return (-math.inf, end) if self.xi < 0.0 else (-math.inf, math.inf)

    def cdf(self, x: float) -> float:
        """exp(−(1 + ξz)^(−1/ξ)), z = (x − μ)/σ; exp(−e^(−z)) at ξ = 0 (Coles eq. 3.2)."""
        lo, hi = self.support()
        if x <= lo:
            return 0.0
        if x >= hi:
            return 1.0
        z = (x - self.loc) / self.scale
        a = -z if self.xi == 0.0 else -math.log1p(self.xi * z) / self.xi
        return 0.0 if a > _LOG_MAX else math.exp(-math.exp(a))  # far below μ: 0, no overflow

    def ppf(self, q: float) -> float:
        """μ + σ((−ln q)^(−ξ) − 1)/ξ; μ − σ ln(−ln q) at ξ = 0 (Coles eq. 3.4)."""
        if q <= 0.0:
            return self.support()[0]
        if q >= 1.0:
            return self.support()[1]
        t = -math.log(q)
        if self.xi == 0.0:
            return self.loc - self.scale * math.log(t)
        return self.loc + self.scale * math.expm1(-self.xi * math.log(t)) / self.xi


class Uniform:
    """Uniform on [low, high] (s)."""

    def __init__(self, low_s: float, high_s: float) -> None:
        self.low, self.width = low_s, high_s - low_s

    def support(self) -> tuple[float, float]:
        return self.low, self.low + self.width

    def cdf(self, x: float) -> float:
        return min(max((x - self.low) / self.width, 0.0), 1.0)

    def ppf(self, q: float) -> float:
        return self.low + self.width * q


class Normal:
    """Normal with mean (s) and standard deviation (s)."""

    def __init__(self, mean_s: float, std_s: float) -> None:
        self._dist = NormalDist(mean_s, std_s)

    def support(self) -> tuple[float, float]:
        return -math.inf, math.inf

    def cdf(self, x: float) -> float:
        return self._dist.cdf(x) if math.isfinite(x) else float(x > 0)

    def ppf(self, q: float) -> float:
        if not 0.0 < q < 1.0:
            return -math.inf if q <= 0.0 else math.inf
        return self._dist.inv_cdf(q)


class Pareto:
    """Pareto with shape b, scale (s) and location (s): x ≥ loc + scale,
    CDF 1 − ((x − loc)/scale)^(−b)."""

    def __init__(self, shape: float, scale_s: float, loc_s: float) -> None:
        self.b, self.scale, self.loc = shape, scale_s, loc_s

    def support(self) -> tuple[float, float]:
        return self.loc + self.scale, math.inf

    def cdf(self, x: float) -> float:
        y = (x - self.loc) / self.scale
        return 0.0 if y <= 1.0 else -math.expm1(-self.b * math.log(y))

    def ppf(self, q: float) -> float:
        e = -math.log1p(-q) / self.b if q < 1.0 else math.inf
        return math.inf if e > _LOG_MAX else self.loc + self.scale * math.exp(e)
