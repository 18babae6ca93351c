"""Vehicle sensor model: virtual IMU, speed encoder and steer encoder at 100 Hz.

Measurement vector Z = [a_y, psi_dot, V_x, delta] (paper §2 "Measurement model", eq.
``measeurementVector``), SI units (m/s^2, rad/s, m/s, rad). Error sources: paper Table
``tab:worstCaseScenarios``; noise sets: paper §4 (SPEC §4). Pure numpy: no clock, no global
RNG; every random draw comes from a ``numpy.random.Generator`` passed in by the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike

SENSOR_RATE_HZ = 100.0
"""Measurement rate, Hz (paper §2: sampling time-step 0.010 s)."""
SENSOR_PERIOD_S = 0.01
"""Measurement period, s (= 1 / SENSOR_RATE_HZ)."""
G_TILT_MPS2 = 9.8
"""Gravity used in the tilted-IMU formula, m/s^2: exactly 9.8 as the paper writes it
(Table ``tab:worstCaseScenarios``), deliberately not 9.81."""


class Meas(IntEnum):
    """Index layout of the measurement vector Z (eq. ``measeurementVector``)."""

    AY = 0  #: lateral acceleration of the CG in the body frame, m/s^2
    YAW_RATE = 1  #: yaw rate psi_dot, rad/s
    VX = 2  #: longitudinal speed V_x, m/s
    STEER = 3  #: front steer angle delta, rad


N_MEAS = len(Meas)
PAPER_STD = (0.112, 0.005, 0.083, 0.003)
"""Per-channel noise std devs in Meas order, SI units (eq. ``measeurementCovariance``)."""


@dataclass(frozen=True)
class SensorTruth:
    """True signals the plant provides to the sensors (SI units)."""

    ay_mps2: float
    """Lateral acceleration of the CG in the body (yaw) frame, v_dot + u*r, m/s^2."""
    yaw_rate_radps: float
    """Yaw rate r = psi_dot, rad/s."""
    vx_mps: float
    """Longitudinal speed u = V_x, m/s."""
    steer_rad: float
    """Front steer angle delta, rad."""

    @classmethod
    def from_body_motion(
        cls, u_mps: float, v_dot_mps2: float, yaw_rate_radps: float, steer_rad: float
    ) -> SensorTruth:
        """Build from body-frame motion: a_y = v_dot + u * r (kinematics in a yawing frame)."""
        return cls(v_dot_mps2 + u_mps * yaw_rate_radps, yaw_rate_radps, u_mps, steer_rad)

    def to_array(self) -> np.ndarray:
        """Return the (4,) array in ``Meas`` order."""
        return np.array([self.ay_mps2, self.yaw_rate_radps, self.vx_mps, self.steer_rad])

    @classmethod
    def from_array(cls, z: ArrayLike) -> SensorTruth:
        """Inverse of ``to_array``."""
        a = np.asarray(z, dtype=float).reshape(N_MEAS)
        return cls(*(float(a[m]) for m in Meas))


@dataclass(frozen=True)
class NoiseConfig:
    """Which measurement error sources are active (paper Table ``tab:worstCaseScenarios``).

    Angles are in radians; the paper's values are 0.5 deg (bias) and 3 or 6 deg (tilt).
    """

    name: str = "custom"
    """Label for logs and plots, e.g. ``"set3"``."""
    gaussian: bool = True
    """Add zero-mean white Gaussian noise with std ``std`` (Table row "Gaussian noise")."""
    std: tuple[float, ...] = field(default=PAPER_STD)
    """Per-channel std devs in ``Meas`` order, SI units; R = diag(std^2)
    (eq. ``measeurementCovariance``; SPEC §4). Any length-4 sequence is accepted."""
    speed_gain: float = 1.0
    """Speed-encoder gain, dimensionless: 1.0, or 1.05 for "gainV" (rolling-radius error)."""
    steer_bias_rad: float = 0.0
    """Steer-encoder offset, rad: 0, or 0.5 deg for "bias delta" (mounting offset)."""
    imu_tilt_rad: float = 0.0
    """IMU roll tilt (clockwise), rad: 0, 3 deg or 6 deg ("tiltedImu")."""
    cornering_stiffness_factor: float = 1.0
    """EKF-side flag, dimensionless: 1.0, or 1.2 for "C_F,over / C_R,over". The sensors
    ignore it; the EKF multiplies its cornering stiffnesses C_sigmaF, C_sigmaR by it."""

    def __post_init__(self) -> None:
        def bad(fname: str, why: str) -> ValueError:
            return ValueError(f"{fname} {why}, got {getattr(self, fname)!r}")

        if not isinstance(self.name, str):
            raise bad("name", "must be a str")
        if not isinstance(self.gaussian, bool | np.bool_):
            raise bad("gaussian", "must be a bool")
        object.__setattr__(self, "gaussian", bool(self.gaussian))
        try:
            std = tuple(float(s) for s in self.std)
        except (TypeError, ValueError):
            std = ()
        if len(std) != N_MEAS or not all(math.isfinite(s) and s >= 0.0 for s in std):
            raise bad("std", f"must be {N_MEAS} finite values >= 0")
        object.__setattr__(self, "std", std)
        for fname in ("speed_gain", "steer_bias_rad", "imu_tilt_rad", "cornering_stiffness_factor"):
            try:
                value = float(getattr(self, fname))
            except (TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value):
                raise bad(fname, "must be a finite number")
            object.__setattr__(self, fname, value)
        if self.speed_gain <= 0.0:
            raise bad("speed_gain", "must be > 0")
        if abs(self.imu_tilt_rad) >= math.pi / 2:
            raise bad("imu_tilt_rad", "must satisfy |tilt| < pi/2")
        if self.cornering_stiffness_factor <= 0.0:
            raise bad("cornering_stiffness_factor", "must be > 0")
        # deterministic_errors as z·scale + offset (Meas order), and the noise std devs
        c, s = math.cos(self.imu_tilt_rad), math.sin(self.imu_tilt_rad)
        object.__setattr__(self, "_scale", np.array([c, c, self.speed_gain, 1.0]))
        object.__setattr__(self, "_offset", np.array([-G_TILT_MPS2 * s, 0.0, 0.0,
                                                      self.steer_bias_rad]))
        object.__setattr__(self, "_std", np.array(std))


# Table tab:worstCaseScenarios: gainV = 1.05, bias delta = 0.5 deg, 3/6 deg tilt, C_over = 1.2.
_SET2 = dict(speed_gain=1.05, steer_bias_rad=math.radians(0.5), imu_tilt_rad=math.radians(3.0))
_SET4 = {**_SET2, "imu_tilt_rad": math.radians(6.0)}
NOISE_SETS: tuple[NoiseConfig, ...] = (
    NoiseConfig("actual", gaussian=False),  # mode (i): actual states, no EKF
    NoiseConfig("set1"),  # (ii) EKF + Gaussian
    NoiseConfig("set2", **_SET2),  # (iii) set 1 + gainV + bias delta + 3 deg tilt
    NoiseConfig("set3", **_SET2, cornering_stiffness_factor=1.2),  # (iv) set 2 + C_over
    NoiseConfig("set4", **_SET4),  # (v) set 1 + gainV + bias delta + 6 deg tilt
    NoiseConfig("set5", **_SET4, cornering_stiffness_factor=1.2),  # (vi) set 4 + C_over
)
"""Paper §4 noise sets, indexed by set number (0 = "actual"). Immutable."""


def noise_set(n: int | str) -> NoiseConfig:
    """Return a paper noise set (§4) by number or name.

    Accepts ``0``/``"0"``/``"actual"`` and ``1..5``, ``"1".."5"``, ``"set1".."set5"``
    (case and surrounding spaces ignored). Raises ValueError otherwise.
    """
    names = {c.name: i for i, c in enumerate(NOISE_SETS)}
    idx: int | None = None
    if isinstance(n, int | np.integer) and not isinstance(n, bool | np.bool_):
        idx = int(n) if 0 <= n < len(NOISE_SETS) else None
    elif isinstance(n, str):
        key = n.strip().lower()
        idx = names.get(key, names.get(f"set{key}", 0 if key == "0" else None))
    if idx is None:
        valid = ", ".join([*names, *map(str, range(len(NOISE_SETS)))])
        raise ValueError(f"unknown noise set {n!r}; valid: {valid}")
    return NOISE_SETS[idx]


def _as_meas_array(truth: SensorTruth | ArrayLike) -> np.ndarray:
    z = truth.to_array() if isinstance(truth, SensorTruth) else np.asarray(truth, dtype=float)
    if z.ndim == 0 or z.shape[-1] != N_MEAS:
        raise ValueError(f"truth must have shape (..., {N_MEAS}), got {z.shape}")
    return z


def deterministic_errors(truth: SensorTruth | ArrayLike, cfg: NoiseConfig) -> np.ndarray:
    """Apply the systematic sensor errors of Table ``tab:worstCaseScenarios``.

    V_x,meas = gain * V_x;  delta_meas = delta + bias;
    a_y,noisy = a_y cos(tilt) - 9.8 sin(tilt);  psi_dot_noisy = psi_dot cos(tilt).
    Clockwise roll tilt puts -g sin(tilt) into a_y; g = 9.8 exactly (``G_TILT_MPS2``). The
    paper's 3-degree row says "5 deg" in its prose; its formula, implemented here, uses 3 deg.
    ``cornering_stiffness_factor`` is ignored here (EKF-side).

    Parameters
    ----------
    truth : SensorTruth or array_like, shape (..., 4)
        True signals in ``Meas`` order, SI units. Any leading batch shape, e.g. (N, 4).
    cfg : NoiseConfig

    Returns
    -------
    numpy.ndarray, same shape as ``truth`` (a new array; the input is not modified).
    """
    # per channel z·scale + offset: a_y·cos − 9.8·sin, ψ̇·cos, gain·V_x, δ + bias
    return _as_meas_array(truth) * cfg._scale + cfg._offset


def measure(
    truth: SensorTruth | ArrayLike, cfg: NoiseConfig, rng: np.random.Generator
) -> np.ndarray:
    """Simulate sensor readings: ``deterministic_errors`` + white Gaussian noise.

    Works on one sample (4,) or a whole recording (N, 4) at once. Noise is drawn as
    ``rng.normal(0, std, size=z.shape)``, filled in C order, so one (N, 4) call consumes
    the stream exactly like N successive (4,) calls. With ``cfg.gaussian`` False the
    generator is not touched (its state is unchanged).

    Parameters
    ----------
    truth, cfg : as for ``deterministic_errors``.
    rng : numpy.random.Generator
        Seeded by the caller (``numpy.random.default_rng(seed)``); always required.

    Returns
    -------
    numpy.ndarray, same shape as ``truth``: Z in ``Meas`` order (eq. ``measeurementVector``).
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    z = deterministic_errors(truth, cfg)
    if cfg.gaussian:  # the numbers of rng.normal(0, std, z.shape), in one pass
        z += cfg._std * rng.standard_normal(z.shape)
    return z


def R_matrix(cfg: NoiseConfig) -> np.ndarray:  # textbook symbol R
    """Measurement covariance R = diag(std^2), 4x4, SI units^2 (eq. ``measeurementCovariance``).

    This is the covariance the EKF assumes; it is returned whatever ``cfg.gaussian`` is,
    so a filter run on noise-free data still has a non-singular R.
    """
    return np.diag(np.square(np.asarray(cfg.std, dtype=float)))
