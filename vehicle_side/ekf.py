"""The paper's 9-state extended Kalman filter (SPEC §5), a pure core.

State X (eq. ``eq states``, :class:`X`), inputs u = [δ̇, a] (the NMPC's commanded steer
rate and acceleration, :class:`Inp`), measurements Z = [a_y, ψ̇, V_x, δ]
(:class:`vehicle_side.sensors.Meas`). The single-track model eq. ``eq statesDot`` with
eqs. ``eq Fxf`` and ``eq slips`` is written once in CasADi SX (:func:`model`). Prediction
is explicit Euler with dt = 1 ms (eq. ``predictStateEstimate``), F = I + dt ∂f/∂X from
CasADi (eq. ``predictCovarianceEstimate``); the update uses h(X) of eq.
``eq measeurementModel`` and its CasADi Jacobian, every 10 ms.

The functions are pure: ``predict``, ``predict_n``, ``update`` and ``step_10ms`` take an
:class:`EkfState` and :class:`EkfParams` and return a new state. Their numerics run in C
compiled once per vehicle parameter set (:func:`common.casadi_cache.compile_cached`); Q,
R and the stiffness factor are run-time inputs, so tuning Q (SPEC §5) never recompiles.

Declared choices where the paper is silent:

* max(0.01, V_x) replaces V_x in denominators only (paper, below eq. ``eq statesDot``);
  the relaxation rows' V_x/λ and the kinematic rows use V_x itself.
* No residual wraps: Z holds no heading-like angle (δ and ψ̇ are small and unbounded
  plain numbers), so ν = z − h(X) for all four channels (STYLE §10 asks for wrapping
  only where an angle can wrap).
* A measurement with a non-finite entry is not used (predict-only, ``info.rejected``).
* After each update the estimate is checked (:func:`diverged`); a non-finite or
  implausible estimate is replaced by :func:`fallback_state` with ``p_reset_diag`` and
  counted in ``EkfState.resets``. The pose x, y, ψ is unobservable and its variance grows
  without bound by design (Q_ψψ = 0.1 per step), so only its finiteness is checked; β's
  variance, unbounded at standstill, is capped rather than reset (``beta_var_cap_rad2``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from functools import cached_property, lru_cache

import casadi as ca
import numpy as np

from common.casadi_cache import FAST_FLAGS, FastFunction, compile_cached
from common.config import Q_PAPER_DIAG, Q_PAPER_STD  # noqa: F401 (re-exported)
from vehicle_side.params import VehicleParams
from vehicle_side.sensors import N_MEAS, PAPER_STD, Meas, NoiseConfig, R_matrix

EKF_DT_S = 0.001
"""Prediction step, s (paper: dt = 0.001 s)."""
STEPS_PER_UPDATE = 10
"""Predictions between two updates (update period 0.010 s, SPEC §1)."""
VX_FLOOR_MPS = 0.01
"""Floor of V_x in denominators, m/s (paper, below eq. ``eq statesDot``)."""


class X(IntEnum):
    """EKF state layout, eq. ``eq states`` (SI units)."""

    BETA = 0  #: side-slip angle β, rad
    YAW_RATE = 1  #: ψ̇, rad/s
    YAW = 2  #: heading ψ, rad (unwrapped)
    FY_F = 3  #: front-axle lateral force F_yF (wheel frame), N
    FY_R = 4  #: rear-axle lateral force F_yR, N
    VX = 5  #: longitudinal speed V_x, m/s
    X = 6  #: CG position x, m
    Y = 7  #: CG position y, m
    STEER = 8  #: equivalent front steer angle δ, rad


class Inp(IntEnum):
    """EKF input layout: the NMPC's outputs (paper eqs. ``inputConstraints1/2``)."""

    STEER_RATE = 0  #: commanded δ̇, rad/s
    ACCEL = 1  #: commanded a = V̇_x, m/s²


N_X, N_U = len(X), len(Inp)
OBSERVABLE = (X.BETA, X.YAW_RATE, X.FY_F, X.FY_R, X.VX, X.STEER)
"""States observable through eq. ``eq measeurementModel`` (paper §2 "Prediction noise")."""
POSE = (X.X, X.Y, X.YAW)
_BETA, _VX, _STEER = int(X.BETA), int(X.VX), int(X.STEER)  # plain ints: faster indexing
# Q_PAPER_STD, Q_PAPER_DIAG: the paper's process noise (eq. ``eq processCovariance``), X
# order; defined with the run configuration's EKF key (common.config.EkfConfig)


def _frozen_array(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.setflags(write=False)
    return a


_sum = np.add.reduce  # = ndarray.sum without its Python wrapper (the 100 Hz path is hot)


def _finite(a) -> bool:
    """All entries finite (NaN and inf propagate through the sum)."""
    return math.isfinite(_sum(a, axis=None))


def ekf_input(steer_rate_radps: float, accel_mps2: float) -> np.ndarray:
    """Input vector u in :class:`Inp` order."""
    return np.array([steer_rate_radps, accel_mps2], dtype=float)


@dataclass(frozen=True)
class EkfParams:
    """Everything the filter needs; frozen and validated. Variances are SI units²."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    """Single-track parameters m, I_z, l_F, l_R, C_σF, C_σR, λ, γ (Table vehicleParameters)."""
    q_diag: tuple[float, ...] = Q_PAPER_DIAG
    """Process-noise variances per prediction step, X order (eq. ``eq processCovariance``)."""
    r_diag: tuple[float, ...] = tuple(s * s for s in PAPER_STD)
    """Measurement variances, Meas order (eq. ``measeurementCovariance``)."""
    c_factor: float = 1.0
    """Factor on C_σF and C_σR: 1.2 for "C_over" (noise sets 3 and 5), -."""
    dt_s: float = EKF_DT_S
    """Prediction step, s."""
    steps_per_update: int = STEPS_PER_UPDATE
    """Predictions per ``step_10ms`` call."""
    beta_max_rad: float = 1.0
    """|β| above this is divergence, rad (≈ 57°: no car on a road gets there)."""
    vx_range_mps: tuple[float, float] = (-1.0, 100.0)
    """Plausible V_x, m/s; outside it the estimate has diverged."""
    steer_abs_max_rad: float = 1.0
    """|δ| above this is divergence, rad (the road wheels stop at ~0.6 rad; tan δ → ∞)."""
    p_diag_max: tuple[float, ...] = (math.inf, 4.0, math.inf, 1e9, 1e9, 100.0, math.inf,
                                     math.inf, 0.25)
    """Variance ceilings per state above which the filter resets, SI units² (std 2 rad/s,
    3e4 N, 10 m/s, 0.5 rad). None for the pose (see the module docstring) nor for β,
    which is capped instead (``beta_var_cap_rad2``)."""
    beta_var_cap_rad2: float = 0.1
    """Cap on Var(β), rad² (std 0.32 rad). At standstill β is undefined: with V_x at its
    0.01 m/s floor β̇ ∝ (F_yF + F_yR)/(m · 0.01) and Var(β) grows without bound (measured:
    past 0.25 rad² within 0.2 s on noise-free data). Scaling β's row and column of P by
    √(cap/Var β) keeps P positive semi-definite; moving off makes β observable again."""
    p_reset_diag: tuple[float, ...] = (0.05**2, 0.01**2, 0.01**2, 2000.0**2, 2000.0**2,
                                       0.1**2, 0.1**2, 0.1**2, 0.005**2)
    """Covariance after a reset (and a sensible initial one), SI units²."""
    yaw_rate_max_radps: float = 2.0
    """Clip of the measured ψ̇ used by :func:`fallback_state`, rad/s."""

    def __post_init__(self) -> None:
        for name, n in (("q_diag", N_X), ("r_diag", N_MEAS), ("p_diag_max", N_X),
                        ("p_reset_diag", N_X), ("vx_range_mps", 2)):
            v = tuple(float(a) for a in getattr(self, name))
            if len(v) != n or any(math.isnan(a) for a in v):
                raise ValueError(f"EkfParams.{name} must be {n} numbers, got {v!r}")
            object.__setattr__(self, name, v)
        if min(self.q_diag + self.p_diag_max + self.p_reset_diag) < 0.0:
            raise ValueError("EkfParams: variances must be >= 0")
        if not all(math.isfinite(a) for a in self.q_diag + self.r_diag + self.p_reset_diag):
            raise ValueError("EkfParams: q_diag, r_diag and p_reset_diag must be finite")
        if min(self.r_diag) <= 0.0:
            raise ValueError("EkfParams.r_diag must be > 0 (S must be invertible)")
        for name in ("c_factor", "dt_s", "beta_max_rad", "steer_abs_max_rad",
                     "yaw_rate_max_radps", "beta_var_cap_rad2"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"EkfParams.{name} must be positive and finite, got {v!r}")
        if self.steps_per_update < 1 or not self.vx_range_mps[0] < self.vx_range_mps[1]:
            raise ValueError("EkfParams: steps_per_update >= 1 and vx_range_mps increasing")

    @classmethod
    def from_noise(cls, cfg: NoiseConfig, **changes) -> EkfParams:
        """Parameters for a noise set (SPEC §4): R from ``R_matrix``, C_over factor."""
        return cls(r_diag=tuple(np.diag(R_matrix(cfg))),
                   c_factor=cfg.cornering_stiffness_factor, **changes)

    @cached_property
    def theta(self) -> np.ndarray:
        """Run-time parameter vector of the compiled prediction: [c_factor, Q diag]."""
        return _frozen_array((self.c_factor, *self.q_diag))

    def __getstate__(self) -> dict:  # pickle the fields, not the compiled caches
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @cached_property
    def _functions(self) -> dict:
        """Compiled functions used with these parameters (filled by ``_compiled``)."""
        return {}

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(R diag, variance ceilings) as arrays, made once (the 100 Hz path is hot)."""
        return _frozen_array(self.r_diag), _frozen_array(self.p_diag_max)


@dataclass(frozen=True)
class EkfState:
    """Estimate and covariance, passed in and returned; ``resets`` counts resets so far."""

    x: np.ndarray  # (9,) in X order
    P: np.ndarray  # (9, 9)
    resets: int = 0

    @staticmethod
    def initial(x0: np.ndarray, params: EkfParams) -> EkfState:
        """State ``x0`` with the reset covariance ``diag(params.p_reset_diag)``."""
        return EkfState(np.array(x0, dtype=float).reshape(N_X), np.diag(params.p_reset_diag))


@dataclass(frozen=True)
class UpdateInfo:
    """What one update saw (``updated`` False: predict-only, other fields NaN)."""

    innovation: np.ndarray  # ν = z − h(X_k|k−1), (4,) Meas order
    S: np.ndarray  # innovation covariance, (4, 4)
    nis: float  # ν' S⁻¹ ν, χ²(4) for a consistent filter
    updated: bool
    rejected: bool = False  # z had a non-finite entry and was not used
    reset: str = ""  # "" or why the estimate was reset (see :func:`diverged`)


# --- the model, once, in CasADi -------------------------------------------------------------
def model(vp: VehicleParams, x, u, c_factor):
    """Continuous dynamics X' = f(X, u) (eq. ``eq statesDot``) and h(X) (eq.
    ``eq measeurementModel``), as CasADi expressions.

    ``x`` (9) in :class:`X` order, ``u`` (2) in :class:`Inp` order, ``c_factor`` the
    multiplier on C_σF, C_σR (a symbol or a number).
    """
    m, iz, lf, lr = vp.mass_kg, vp.yaw_inertia_kgm2, vp.l_front_m, vp.l_rear_m
    beta, r, psi, fyf, fyr = x[X.BETA], x[X.YAW_RATE], x[X.YAW], x[X.FY_F], x[X.FY_R]
    vx, delta = x[X.VX], x[X.STEER]
    a = u[Inp.ACCEL]
    vs = ca.fmax(VX_FLOOR_MPS, vx)  # only in denominators
    fxf = m * (ca.fmax(a, 0.0) + vp.brake_bias_front * ca.fmin(a, 0.0))  # eq. Fxf
    sigma_f = ca.tan(delta) - beta - r * lf / vs  # eq. slips
    sigma_r = -beta + r * lr / vs
    cf = c_factor * vp.cornering_stiffness_front_npr
    cr = c_factor * vp.cornering_stiffness_rear_npr
    lat_f = fyf * ca.cos(delta) + fxf * ca.sin(delta)
    relax = vx / vp.relaxation_length_m
    xdot = ca.vertcat(  # eq. statesDot
        (lat_f + fyr) / (m * vs) - beta * a / vs - r,
        (lat_f * lf - fyr * lr) / iz,
        r,
        relax * (cf * sigma_f - fyf),
        relax * (cr * sigma_r - fyr),
        a,
        vx * (ca.cos(psi) - ca.sin(psi) * ca.tan(beta)),
        vx * (ca.sin(psi) + ca.cos(psi) * ca.tan(beta)),
        u[Inp.STEER_RATE],
    )
    h = ca.vertcat((fyf * ca.cos(delta) + fyr) / m, r, vx, delta)  # eq. measeurementModel
    return xdot, h


def _sym(M):
    """Exactly symmetric copy of a square SX matrix (upper triangle mirrored)."""
    return ca.triu(M) + ca.triu(M, False).T


def ekf_functions(vp: VehicleParams, dt_s: float, n: int) -> dict[str, ca.Function]:
    """CasADi Functions of the filter (not compiled).

    ``predict(x, P, u, theta) -> (x, P)``: one Euler step (eqs. ``predictStateEstimate``,
    ``predictCovarianceEstimate``), theta = [c_factor, Q diag].
    ``update(x, P, z, r) -> (x, P, nu, S, nis)``, r = R diag.
    ``predict_n`` and ``step`` (n predictions, then one update, plus the predicted x):
    MX wrappers that call the SX functions n times (compact C, no unrolled algebra).
    """
    x, u = ca.SX.sym("x", N_X), ca.SX.sym("u", N_U)
    P, theta = ca.SX.sym("P", N_X, N_X), ca.SX.sym("theta", 1 + N_X)
    z, r = ca.SX.sym("z", N_MEAS), ca.SX.sym("r", N_MEAS)
    xdot, h = model(vp, x, u, theta[0])
    F = ca.SX.eye(N_X) + dt_s * ca.jacobian(xdot, x)
    predict = ca.Function("ekf_predict", [x, P, u, theta],
                          [x + dt_s * xdot, _sym(F @ P @ F.T + ca.diag(theta[1:]))])
    H = ca.jacobian(h, x)
    nu = z - h  # no wrapping: see the module docstring
    S = _sym(H @ P @ H.T + ca.diag(r))
    K = ca.solve(S, H @ P).T  # K = P H' S⁻¹ (P and S symmetric)
    A = ca.SX.eye(N_X) - K @ H
    # Joseph form: stays symmetric positive semi-definite under rounding and for any K
    P_upd = _sym(A @ P @ A.T + K @ ca.diag(r) @ K.T)
    update = ca.Function("ekf_update", [x, P, z, r],
                         [x + K @ nu, P_upd, nu, S, ca.dot(nu, ca.solve(S, nu))])
    xm, Pm, um = ca.MX.sym("x", N_X), ca.MX.sym("P", N_X, N_X), ca.MX.sym("u", N_U)
    tm, zm, rm = ca.MX.sym("theta", 1 + N_X), ca.MX.sym("z", N_MEAS), ca.MX.sym("r", N_MEAS)
    xk, Pk = xm, Pm
    for _ in range(n):
        xk, Pk = predict(xk, Pk, um, tm)
    predict_n = ca.Function(f"ekf_predict{n}", [xm, Pm, um, tm], [xk, Pk])
    step = ca.Function(f"ekf_step{n}", [xm, Pm, um, tm, zm, rm],
                       [*update(xk, Pk, zm, rm), xk])
    return {"predict": predict, "update": update, "predict_n": predict_n, "step": step}


@lru_cache(maxsize=32)
def _build(vp: VehicleParams, dt_s: float, n: int, which: str) -> FastFunction:
    fun = ekf_functions(vp, dt_s, n)[which]
    return FastFunction(compile_cached(fun, key=vp.digest(), flags=FAST_FLAGS))


def _compiled(params: EkfParams, n: int, which: str) -> FastFunction:
    """Compiled, cached Function, memoised per process and, to skip hashing the vehicle
    parameters at 100 Hz, per ``params`` object. FastFunction is not thread-safe."""
    cache = params._functions
    key = (n, which)
    if key not in cache:
        cache[key] = _build(params.vehicle, params.dt_s, n, which)
    return cache[key]


# --- pure steps -------------------------------------------------------------------------------
def predict(state: EkfState, u: np.ndarray, params: EkfParams) -> EkfState:
    """One 1 ms prediction (eqs. ``predictStateEstimate``, ``predictCovarianceEstimate``).

    ``u`` in :class:`Inp` order. No divergence check here: :func:`update` does it.
    """
    x, P = _compiled(params, 1, "predict")(
        state.x, state.P, u, params.theta)
    return replace(state, x=x.copy(), P=P.reshape(N_X, N_X).copy())


def predict_n(state: EkfState, u: np.ndarray, n: int, params: EkfParams) -> EkfState:
    """``n`` predictions with u held, as one compiled call (compiled once per n)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    x, P = _compiled(params, int(n), "predict_n")(
        state.x, state.P, u, params.theta)
    return replace(state, x=x.copy(), P=P.reshape(N_X, N_X).copy())


def _no_update(rejected: bool) -> UpdateInfo:
    return UpdateInfo(np.full(N_MEAS, np.nan), np.full((N_MEAS, N_MEAS), np.nan), math.nan,
                      False, rejected)


def _checked(prior: EkfState, x, P, z, params: EkfParams, info: UpdateInfo, x_pred=None,
             ) -> tuple[EkfState, UpdateInfo]:
    """Return the new state (Var β capped), or the fallback if it has diverged."""
    why = diverged(x, P, params)
    if not why:
        if P[_BETA, _BETA] > params.beta_var_cap_rad2:
            P = P.copy()
            scale = math.sqrt(params.beta_var_cap_rad2 / P[_BETA, _BETA])
            P[_BETA, :] *= scale
            P[:, _BETA] *= scale
        return EkfState(x, P, prior.resets), info
    base = x_pred if x_pred is not None and _finite(x_pred) else x
    x_fb = fallback_state(base, prior.x, z, params)
    return (EkfState(x_fb, np.diag(params.p_reset_diag), prior.resets + 1),
            replace(info, reset=why))


def update(state: EkfState, z: np.ndarray | None, params: EkfParams,
           ) -> tuple[EkfState, UpdateInfo]:
    """Measurement update with Z (eq. ``eq measeurementModel``), Joseph form for P.

    Parameters
    ----------
    state : the predicted estimate X_k|k−1, P_k|k−1.
    z : (4,) in :class:`~vehicle_side.sensors.Meas` order, SI units; None (no measurement)
        or one with a non-finite entry makes this predict-only (STYLE §10).
    params : EkfParams

    Returns
    -------
    (EkfState, UpdateInfo): the estimate, checked by :func:`diverged` and replaced by
    :func:`fallback_state` (``resets`` + 1, ``info.reset`` says why) if it has diverged;
    the innovation, its covariance S and the NIS.
    """
    z = None if z is None else np.asarray(z, dtype=float)
    usable = z is not None and _finite(z)
    if not usable:
        return _checked(state, state.x, state.P, z, params, _no_update(z is not None))
    x, P, nu, S, nis = _compiled(params, 1, "update")(
        state.x, state.P, z, params._arrays[0])
    info = UpdateInfo(nu.copy(), S.reshape(N_MEAS, N_MEAS).copy(), float(nis[0]), True)
    return _checked(state, x.copy(), P.reshape(N_X, N_X).copy(), z, params, info)


def step_10ms(state: EkfState, u: np.ndarray, z: np.ndarray | None, params: EkfParams,
              ) -> tuple[EkfState, UpdateInfo]:
    """``steps_per_update`` predictions with u held, then :func:`update`: one compiled call.

    The vehicle's 100 Hz call, equal to ``update(predict_n(state, u, n, params), z,
    params)``; ``u`` is the NMPC's command held over the 10 ms, ``z`` as for ``update``.
    """
    n = params.steps_per_update
    z = None if z is None else np.asarray(z, dtype=float)
    if z is None or not _finite(z):
        return update(predict_n(state, u, n, params), z, params)
    x, P, nu, S, nis, x_pred = _compiled(params, n, "step")(
        state.x, state.P, u, params.theta, z, params._arrays[0])
    info = UpdateInfo(nu.copy(), S.reshape(N_MEAS, N_MEAS).copy(), float(nis[0]), True)
    # x_pred is only read inside _checked (for a fallback), before the buffer is reused
    return _checked(state, x.copy(), P.reshape(N_X, N_X).copy(), z, params, info, x_pred)


# --- divergence -------------------------------------------------------------------------------
def diverged(x: np.ndarray, P: np.ndarray, params: EkfParams) -> str:
    """Why the estimate is unusable, or "" if it is fine.

    "non-finite" (NaN/inf in x or P), "beta" (|β| > ``beta_max_rad``), "vx" (outside
    ``vx_range_mps``), "steer" (|δ| > ``steer_abs_max_rad``), "covariance" (a variance
    negative or above ``p_diag_max``).
    """
    if not math.isfinite(_sum(x, axis=None) + _sum(P, axis=None)):  # NaN, inf propagate
        return "non-finite"
    if abs(x[_BETA]) > params.beta_max_rad:
        return "beta"
    if not params.vx_range_mps[0] <= x[_VX] <= params.vx_range_mps[1]:
        return "vx"
    if abs(x[_STEER]) > params.steer_abs_max_rad:
        return "steer"
    d = P.diagonal().tolist()  # all finite here: plain-float comparisons are exact
    if min(d) < 0.0:
        return "covariance"
    for v, top in zip(d, params.p_diag_max, strict=True):
        if v > top:
            return "covariance"
    return ""


def fallback_state(x: np.ndarray, x_prior: np.ndarray, z: np.ndarray | None,
                   params: EkfParams) -> np.ndarray:
    """A plausible state to restart from after a divergence.

    V_x, ψ̇ and δ: the first of (measurement, ``x``, ``x_prior``) that is finite and in a
    plausible range, else the first finite one clipped to it, else 0; β = 0 (the
    reset covariance lets it converge in a few updates); F_yF, F_yR from the measured
    a_y split by the steady-state
    yaw-moment balance F_yF l_F = F_yR l_R (the linear single-track model in steady state;
    unlike the slip law it stays bounded at low speed). Pose from ``x``, else from
    ``x_prior``, else 0.
    """
    vp = params.vehicle
    zz = np.full(N_MEAS, np.nan) if z is None else np.asarray(z, dtype=float)

    def pick(meas: int, state: int, lo: float, hi: float) -> float:
        for v in (zz[meas], x[state], x_prior[state]):
            if math.isfinite(v) and lo <= v <= hi:
                return float(v)
        for v in (zz[meas], x[state], x_prior[state]):  # out of range: clip
            if math.isfinite(v):
                return float(np.clip(v, lo, hi))
        return 0.0

    out = np.zeros(N_X)
    out[X.VX] = pick(Meas.VX, X.VX, 0.0, params.vx_range_mps[1])
    out[X.STEER] = pick(Meas.STEER, X.STEER, -vp.steer_max_rad, vp.steer_max_rad)
    out[X.YAW_RATE] = pick(Meas.YAW_RATE, X.YAW_RATE, -params.yaw_rate_max_radps,
                           params.yaw_rate_max_radps)
    ay = zz[Meas.AY] if math.isfinite(zz[Meas.AY]) else 0.0
    fy = vp.mass_kg * float(np.clip(ay, -15.0, 15.0))  # |a_y| < 1.5 g on any road
    out[X.FY_F] = fy * vp.l_rear_m / vp.wheelbase_m
    out[X.FY_R] = fy * vp.l_front_m / vp.wheelbase_m
    for i in POSE:
        out[i] = next((float(v) for v in (x[i], x_prior[i]) if math.isfinite(v)), 0.0)
    return out
