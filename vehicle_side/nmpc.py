"""NMPC of the SRPT vehicle: drive through the newest reference pose (SPEC §6).

Prediction model: a dynamic single-track model with Magic-Formula axle forces at the
*nominal* road friction μ = 1 — the controller does not know about low-μ patches, which is
why region G is harder for it (paper Observation III). States ``[x, y, ψ, v_x, v_y, r,
δ]`` (:class:`NS`), inputs ``[δ̇, a]`` (paper eqs. ``inputConstraints1/2``). The axle
force curves use the paper's cornering stiffness (Table ``vehicleParameters``) as slope and
μ m_axle g as peak and the plant's shape factor C_y (:mod:`vehicle_side.tyre`) but no
curvature factor (E_y = 0): the same slope, a later peak (α ≈ 15° against the plant's ≈ 11°
at μ = 1; measured), which matters only near saturation. The front longitudinal force in
the lateral and yaw rows is m·a, the front's share of a drive force; under braking
(rare here, at small δ) eq. ``eq Fxf`` would give it γ·m·a, as the EKF's model does.

Optimal control problem, horizon ``horizon_s`` = 1 s in ``n_steps`` = 20 intervals, RK4 with
``substeps`` per interval, the inputs move-blocked [3] (``input_blocks``: one input pair for
each of the first two 100 ms, then per 200 ms; 12 unknowns instead of 40)::

    min  Σ_k (v_k − V_ref)²/σ_v² + δ̇_k²/σ_δ̇² + a_k²/σ_a² + e_lat,k²/σ_path²   (each / N)
         + e_lon,N²/σ_lon² + e_lat,N²/σ_lat² + e_ψ,N²/σ_ψ²
    s.t. x_{k+1} = F(x_k, u_k),  x_0 = x̂,  |δ̇| ≤ 20 °/s,  −3 ≤ a ≤ 1 m/s²,
         v_k ≤ max(V_ref, v̂_x + a_min t_k / 2),  |δ_k| ≤ δ_max,  u_k = u_b(k) (block b(k))

where (e_lon, e_lat, e_ψ) is the predicted pose expressed in the reference pose's frame and
the speed bound is relaxed along a braking envelope when the car starts above V_ref (an
EKF estimate a few % high, a lowered cap): a bound the model cannot reach in the first
interval makes the QP infeasible (measured: five failed solves at the start of every
srpt-ekf lap with noise sets 2–5, whose wheel speed reads 5 % high).
The terminal terms put the car at the reference pose at the end of the horizon; e_lon is
weighted loosely, so the car may arrive a little late rather than miss laterally. The stage
term on e_lat, the distance from the reference pose's heading line, is what makes the
controller slow down when the steer-rate limit does not let it turn in time: the lateral
error a heading error builds up grows with speed, so a slower plan pays less (this is the
speed modulation the paper reports in the slalom, region H).

Solver: one real-time iteration (Gauss–Newton SQP step, [1]) per call from the previous
solution shifted by the call period (warm start). The QP is condensed onto the 2N inputs
(:func:`condensed_linearisation`: single shooting, the state sensitivities propagated
stage by stage) and solved by a dense active-set solver, DAQP [2] by default (qpOASES
selectable), through CasADi's ``conic``; bounds, linearisation and QP form one CasADi
Function of (U, P) called through ``Function.buffer()`` (no DM conversions), the
linearisation compiled to C and cached (:mod:`common.casadi_cache`). Measured on this
machine (3600 solves replayed from a lap, side by side): 76 µs per solve with these
blocks, 90 µs with ten blocks of 100 ms, 160 µs without blocking (the QP alone: 38 µs
with 40 unknowns, 14 with 20), 0.24 ms for the unblocked solve with its earlier Python
path; 1.0 ms for the multiple-shooting formulation with HPIPM that came before, whose PyPI
build runs BLASFEO's generic target (~50 µs per interior-point iteration). What remains
is mostly the 20 interval Jacobians (~36 µs). Blocked, the lap is tracked a little
better, not worse: max |ΔY| 0.357 m against 0.368 m unblocked (paper delay; the ten
100 ms blocks give 0.358 m and the same regions to 3 decimals). The first block decides
it: a first block of one interval behaves like no blocking (0.368 m); a guess at why is
that a first input held over 100 ms makes the plan less eager. Every solve is checked by its KKT
conditions (the solver's status is not available through a buffer call,
:meth:`Nmpc._accept`): on a failure (or a non-finite result) the controller returns the
previous plan, shifted — the fallback — and after ``max_failures`` consecutive failures it
reports ``"stop"`` so the vehicle stops safely.

References
----------
.. [1] M. Diehl, H. G. Bock, J. P. Schlöder, "A real-time iteration scheme for nonlinear
   optimization in optimal feedback control", SIAM J. Control Optim. 43(5), 2005.
.. [2] D. Arnström, A. Bemporad, D. Axehill, "A dual active-set solver for embedded
   quadratic programming using recursive LDLᵀ updates", IEEE TAC 67(8), 2022.
.. [3] R. Cagienard, P. Grieder, E. C. Kerrigan, M. Morari, "Move blocking strategies in
   receding horizon control", J. Process Control 17(6), 2007.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import IntEnum

import casadi as ca
import numpy as np

from common.casadi_cache import FAST_FLAGS, FastFunction, compile_cached
from common.config import NmpcWeights
from vehicle_side.params import GRAVITY_MPS2, VehicleParams
from vehicle_side.tyre import TyreParams

NMPC_RATE_HZ = 50.0
"""Rate of the NMPC, Hz (SPEC §1)."""


class NS(IntEnum):
    """NMPC model state layout."""

    X = 0
    Y = 1
    YAW = 2
    VX = 3
    VY = 4
    R = 5
    STEER = 6


NX, NU = 7, 2

QP_OPTIONS = {
    "daqp": {},
    "qpoases": {"printLevel": "none"},
}
"""CasADi ``conic`` plugins for the condensed QP (dense, NU·N variables) and their options."""


@dataclass(frozen=True)
class NmpcParams:
    """Horizon, weights and model of the NMPC (weights as 1/σ²: σ is the tolerated size).

    The input and steer limits are the car's (:class:`~vehicle_side.params.VehicleParams`:
    ``steer_rate_max_radps``, ``accel_min_mps2``, ``accel_max_mps2``, ``steer_max_rad``).
    """

    horizon_s: float = 1.0
    """Δt_Horizon, s (paper §2: the reference poses are ~1 s ahead)."""
    n_steps: int = 20
    """Shooting intervals over the horizon."""
    substeps: int = 2
    """RK4 steps per interval. Two (h = 25 ms) are stable down to the model's speed floor,
    where the fastest lateral mode is −99 1/s (RK4 gain 0.63 per step, |·| < 1), and
    change a whole lap by < 2 µm of ΔY against four (measured), at 30 % less cost."""
    weights: NmpcWeights = NmpcWeights()
    """The cost's weights as tolerated sizes σ (``[vehicle.nmpc]`` in the run config)."""
    mu_nominal: float = 1.0
    """Road friction the model assumes (SPEC §6: unaware of low-μ regions)."""
    v_model_min_mps: float = 1.5
    """Speed floor in the model's slip angles (the single-track model is singular at 0)."""
    input_blocks: tuple[int, ...] = (2, 2, 4, 4, 4, 4)
    """Move blocking: how many consecutive intervals share one input (δ̇, a), first block
    first; the blocks cover the horizon (sum = ``n_steps``). The states, the stage costs
    and the state constraints stay on all ``n_steps`` nodes; only the QP's unknowns are
    fewer (2 per block). ``()`` is one block per interval."""
    regularization: float = 1e-4
    """Levenberg–Marquardt term added to the Gauss–Newton Hessian (the input weights
    already make it positive definite; this keeps it well conditioned when σ's grow)."""
    qp_solver: str = "daqp"
    """CasADi conic plugin for the condensed QP (:data:`QP_OPTIONS`): daqp (default)
    or qpoases."""
    max_failures: int = 5
    """Consecutive failed solves after which the controller asks for a safe stop."""

    def __post_init__(self):
        for name in ("horizon_s", "mu_nominal", "v_model_min_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"NmpcParams.{name} must be positive and finite, got {v!r}")
        if self.n_steps < 2 or self.substeps < 1 or self.max_failures < 1:
            raise ValueError("NmpcParams: n_steps ≥ 2, substeps ≥ 1, max_failures ≥ 1")
        blocks = self.blocks
        if any(int(b) != b or b < 1 for b in blocks) or sum(blocks) != self.n_steps:
            raise ValueError(f"NmpcParams.input_blocks {self.input_blocks!r}: positive "
                             f"integers summing to n_steps = {self.n_steps}")
        if self.qp_solver not in QP_OPTIONS:
            raise ValueError(f"NmpcParams.qp_solver {self.qp_solver!r}: one of "
                             f"{list(QP_OPTIONS)}")

    @property
    def dt_s(self) -> float:
        return self.horizon_s / self.n_steps

    @property
    def blocks(self) -> tuple[int, ...]:
        """Intervals per input block (:attr:`input_blocks`; one each if empty)."""
        return tuple(self.input_blocks) or (1,) * self.n_steps

    def block_of_interval(self) -> np.ndarray:
        """Index of the input block each of the ``n_steps`` intervals belongs to."""
        return np.repeat(np.arange(len(self.blocks)), self.blocks)


def single_track(vp: VehicleParams, p: NmpcParams, z, w):
    """Continuous dynamics of the NMPC model (CasADi expressions)."""
    c_y = TyreParams.c_y
    m = vp.mass_kg
    vx = z[NS.VX]
    vxs = ca.fmax(vx, p.v_model_min_mps)
    d = z[NS.STEER]
    r = z[NS.R]
    vy = z[NS.VY]
    alpha_f = d - ca.atan((vy + vp.l_front_m * r) / vxs)
    alpha_r = -ca.atan((vy - vp.l_rear_m * r) / vxs)
    peak_f = p.mu_nominal * vp.mass_front_kg * GRAVITY_MPS2
    peak_r = p.mu_nominal * vp.mass_rear_kg * GRAVITY_MPS2
    fy_f = peak_f * ca.sin(c_y * ca.atan(vp.cornering_stiffness_front_npr / (c_y * peak_f)
                                         * alpha_f))
    fy_r = peak_r * ca.sin(c_y * ca.atan(vp.cornering_stiffness_rear_npr / (c_y * peak_r)
                                         * alpha_r))
    fx_f = m * w[1]  # eq. Fxf for a ≥ 0; braking splits, but the sum is m·a either way
    psi = z[NS.YAW]
    return ca.vertcat(
        vx * ca.cos(psi) - vy * ca.sin(psi),
        vx * ca.sin(psi) + vy * ca.cos(psi),
        r,
        w[1] + vy * r - fy_f * ca.sin(d) / m,
        (fy_f * ca.cos(d) + fx_f * ca.sin(d) + fy_r) / m - vx * r,
        (vp.l_front_m * (fy_f * ca.cos(d) + fx_f * ca.sin(d)) - vp.l_rear_m * fy_r)
        / vp.yaw_inertia_kgm2,
        w[0],
    )


def discrete_model(vp: VehicleParams, p: NmpcParams) -> ca.Function:
    """``F(z, w)``: one shooting interval, ``substeps`` RK4 steps."""
    z = ca.SX.sym("z", NX)
    w = ca.SX.sym("w", NU)
    h = p.dt_s / p.substeps
    zk = z
    for _ in range(p.substeps):
        k1 = single_track(vp, p, zk, w)
        k2 = single_track(vp, p, zk + 0.5 * h * k1, w)
        k3 = single_track(vp, p, zk + 0.5 * h * k2, w)
        k4 = single_track(vp, p, zk + h * k3, w)
        zk = zk + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("nmpc_F", [z, w], [zk])


def condensed_linearisation(vp: VehicleParams, p: NmpcParams) -> ca.Function:
    """``lin(U, P) -> (H, g, C, c, cost, Z, S)``: the Gauss–Newton QP of one RTI, condensed.

    ``U`` = [δ̇_0, a_0, …, δ̇_{B−1}, a_{B−1}], one pair per input block
    (:attr:`NmpcParams.input_blocks`), ``P`` = [x̂ (NX), x_ref, y_ref, ψ_ref, V_ref].
    The states are simulated from x̂ (single shooting); their sensitivities S_k = ∂x_k/∂U
    are propagated stage by stage, S_{k+1} = A_k S_k + B_k E_b(k) with the interval's
    Jacobians A_k, B_k and E_b(k) selecting the block interval k belongs to, so that the QP
    in ΔU alone is formed without expanding the whole horizon symbolically (that would be
    one forward sweep per unknown through all the RK4 steps). Outputs: the dense
    Gauss–Newton Hessian ``H`` = JᵀJ + diag(w_u²) + λI and gradient ``g`` = JᵀR + w_u²⊙U of
    the least-squares cost (the input-effort residuals w_u⊙U are linear; a block of n
    intervals weighs n/N, as n separate intervals would), the state constraint rows
    ``C`` = ∂c/∂U and values ``c`` = [δ_1, v_x,1, …, δ_N, v_x,N], the cost RᵀR, the
    simulated states ``Z`` (NX × N+1, x̂ first) and ``S`` (NX·N × 2B: S_1 … S_N stacked)
    for the linear prediction of the plan after the step.
    """
    N = p.n_steps
    owner = p.block_of_interval()
    nu = NU * len(p.blocks)
    F = discrete_model(vp, p)
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    x1 = F(xs, us)
    interval = ca.Function("nmpc_interval", [xs, us],
                           [x1, ca.jacobian(x1, xs), ca.jacobian(x1, us)])
    ps = ca.SX.sym("P", NX + 4)
    xr, yr, pr, vref = ps[NX], ps[NX + 1], ps[NX + 2], ps[NX + 3]
    cr, sr = ca.cos(pr), ca.sin(pr)
    wt = p.weights
    scale = 1.0 / math.sqrt(N)  # stage terms averaged over the horizon
    e_lon = cr * (xs[NS.X] - xr) + sr * (xs[NS.Y] - yr)
    e_lat = -sr * (xs[NS.X] - xr) + cr * (xs[NS.Y] - yr)
    r_stage = ca.vertcat(scale * (xs[NS.VX] - vref) / wt.sigma_speed_mps,
                         scale * e_lat / wt.sigma_path_m)
    r_term = ca.vertcat(e_lon / wt.sigma_lon_m, e_lat / wt.sigma_lat_m,
                        (xs[NS.YAW] - pr) / wt.sigma_yaw_rad)
    stage_res = ca.Function("nmpc_r_stage", [xs, ps], [r_stage, ca.jacobian(r_stage, xs)])
    term_res = ca.Function("nmpc_r_term", [xs, ps], [r_term, ca.jacobian(r_term, xs)])
    # input effort residuals are linear: w_u ⊙ U, a block weighted by its share of N
    w_u = np.concatenate([math.sqrt(n / N) * np.array([1.0 / wt.sigma_steer_rate_radps,
                                                      1.0 / wt.sigma_accel_mps2])
                          for n in p.blocks])

    U, P = ca.MX.sym("U", nu), ca.MX.sym("P", NX + 4)
    x, S = P[:NX], ca.MX(NX, nu)
    res, jac, cons, cons_jac, states, sens = [], [], [], [], [x], []
    for k in range(N):
        b = int(owner[k])
        x, A, B = interval(x, U[b * NU:(b + 1) * NU])
        S = ca.mtimes(A, S)
        S = ca.horzcat(S[:, :b * NU], S[:, b * NU:(b + 1) * NU] + B, S[:, (b + 1) * NU:])
        r, Jx = stage_res(x, P)
        res.append(r)
        jac.append(ca.mtimes(Jx, S))
        cons.append(ca.vertcat(x[NS.STEER], x[NS.VX]))
        cons_jac.append(S[[NS.STEER, NS.VX], :])
        states.append(x)
        sens.append(S)
    r, Jx = term_res(x, P)
    res.append(r)
    jac.append(ca.mtimes(Jx, S))
    R, J = ca.vertcat(*res), ca.vertcat(*jac)
    H = ca.mtimes(J.T, J) + ca.diag(w_u ** 2 + p.regularization)
    g = ca.mtimes(J.T, R) + w_u ** 2 * U
    cost = ca.dot(R, R) + ca.dot(w_u * U, w_u * U)
    return ca.Function("nmpc_lin", [U, P],
                       [ca.densify(H), ca.densify(g), ca.densify(ca.vertcat(*cons_jac)),
                        ca.vertcat(*cons), cost, ca.horzcat(*states),
                        ca.densify(ca.vertcat(*sens))],
                       ["U", "P"], ["H", "g", "C", "c", "cost", "Z", "S"])


KKT_TOL = 1e-6
"""Tolerance of the QP status check (:func:`kkt_check`)."""


def kkt_check(du, lam_x, lam_c, H, g, C, lbx, ubx, lbc, ubc, tol: float = KKT_TOL):
    """KKT residuals of a QP solution (CasADi expressions; MX inside the solver, DM in tests).

    The QP: min ½ΔuᵀHΔu + gᵀΔu s.t. lbx ≤ Δu ≤ ubx, lbc ≤ CΔu ≤ ubc, with CasADi's sign
    convention for the multipliers (λ > 0 at an upper bound, λ < 0 at a lower one). Returns
    ``[probe, primal, stationarity, complementarity]``: ``probe`` is the sum of all entries
    (not finite if any is not), ``primal`` the largest bound or constraint violation,
    ``stationarity`` ‖HΔu + g + λ_x + Cᵀλ_c‖∞ / (1 + ‖g‖∞), and ``complementarity`` > 0 if a
    multiplier larger than ``tol``·(1 + ‖g‖∞) sits more than 10³·``tol`` off its bound.
    Accepted (:meth:`Nmpc._accept`): probe finite, primal and stationarity ≤ ``tol``,
    complementarity ≤ 0.
    """
    cdu = ca.mtimes(C, du)
    probe = ca.sum1(du) + ca.sum1(lam_x) + ca.sum1(lam_c)
    primal = ca.fmax(ca.fmax(ca.mmax(lbx - du), ca.mmax(du - ubx)),
                     ca.fmax(ca.mmax(lbc - cdu), ca.mmax(cdu - ubc)))
    g_scale = 1.0 + ca.norm_inf(g)
    stationarity = ca.norm_inf(ca.mtimes(H, du) + g + lam_x + ca.mtimes(C.T, lam_c)) / g_scale
    d, gap = tol * g_scale, 1e3 * tol
    comp = ca.fmax(
        ca.fmax(ca.mmax(ca.fmin(lam_x - d, ubx - du - gap)),
                ca.mmax(ca.fmin(-lam_x - d, du - lbx - gap))),
        ca.fmax(ca.mmax(ca.fmin(lam_c - d, ubc - cdu - gap)),
                ca.mmax(ca.fmin(-lam_c - d, cdu - lbc - gap))))
    return ca.vertcat(probe, primal, stationarity, comp)


def _shift_columns(m: np.ndarray, steps: float) -> np.ndarray:
    """Rows of ``m`` sampled on a uniform grid, read ``steps`` samples later (linear
    interpolation, the last column held)."""
    n = m.shape[1]
    q = np.minimum(np.arange(n) + steps, n - 1)
    i = np.minimum(np.floor(q).astype(int), n - 2)
    f = q - i
    return m[:, i] * (1.0 - f) + m[:, i + 1] * f


@dataclass(frozen=True)
class NmpcState:
    """Warm start and failure count, passed in and returned (the controller is pure)."""

    z: np.ndarray | None = None  # (NX, N+1) state trajectory of the last plan
    w: np.ndarray | None = None  # (NU, N) input trajectory
    failures: int = 0


@dataclass(frozen=True)
class NmpcResult:
    """Outcome of one call."""

    steer_rate_radps: float
    accel_mps2: float
    status: str  # "ok", "fallback" or "stop"
    solve_time_s: float
    cost: float
    predicted: np.ndarray = field(repr=False)  # (NX, N+1)


class Nmpc:
    """The SRPT NMPC: ``solve(state, x0, ref, v_ref) -> (state, result)``."""

    def __init__(self, vp: VehicleParams | None = None, p: NmpcParams | None = None):
        self.vp = vp or VehicleParams()
        self.p = p or NmpcParams()
        self.N = self.p.n_steps
        self._build()

    # -- construction ----------------------------------------------------------------------
    def _build(self) -> None:
        p, N, vp = self.p, self.N, self.vp
        nb = len(p.blocks)
        nu, nc = NU * nb, 2 * N
        lin = compile_cached(condensed_linearisation(self.vp, p),
                             key=self.vp.digest() + repr(replace(p, qp_solver="daqp")),
                             flags=FAST_FLAGS)
        qp = ca.conic("nmpc_qp", p.qp_solver,
                      {"h": ca.Sparsity.dense(nu, nu), "a": ca.Sparsity.dense(nc, nu)},
                      dict(QP_OPTIONS[p.qp_solver], error_on_fail=False))
        # one Function for bounds, linearisation and QP, called through its buffer: two
        # input arrays, no DM conversions
        U, P = ca.MX.sym("U", nu), ca.MX.sym("P", NX + 4)
        lbu = np.tile([-vp.steer_rate_max_radps, vp.accel_min_mps2], nb)
        ubu = np.tile([vp.steer_rate_max_radps, vp.accel_max_mps2], nb)
        lbc = np.tile([-vp.steer_max_rad, -np.inf], N)
        # V_x ≤ V_ref; from above V_ref (an estimate a few % high, a lowered cap) relaxed to
        # a braking envelope at half of a_min, which the QP can always meet
        t_nodes = p.dt_s * np.arange(1, N + 1)  # time of x_1 … x_N
        v_cap = ca.fmax(P[NX + 3], P[NS.VX] + 0.5 * vp.accel_min_mps2 * t_nodes)
        ubc = ca.vec(ca.vertcat(ca.DM.ones(1, N) * vp.steer_max_rad, v_cap.T))
        H, g, C, c, cost, Z, S = lin(U, P)
        bounds = (lbu - U, ubu - U, lbc - c, ubc - c)
        sol = qp(h=H, g=g, a=C, lbx=bounds[0], ubx=bounds[1], lba=bounds[2], uba=bounds[3])
        du = sol["x"]
        Zp = Z + ca.horzcat(ca.MX(NX, 1), ca.reshape(ca.mtimes(S, du), NX, N))
        kkt = kkt_check(du, sol["lam_x"], sol["lam_a"], H, g, C, *bounds)
        rti = ca.Function("nmpc_rti", [U, P], [du, kkt, cost, Zp],
                          ["U", "P"], ["du", "kkt", "cost", "Z"])
        self._rti = FastFunction(rti)
        self._params = np.zeros(NX + 4)
        # block values ↔ the interval grid: expand (NU × B → NU × N) and average back
        owner = p.block_of_interval()
        self._expand = (owner[None, :] == np.arange(nb)[:, None]).astype(float)  # B × N
        self._average = self._expand.T / np.asarray(p.blocks, dtype=float)  # N × B
        self._warm_maps: dict[float, np.ndarray] = {}

    # -- helpers ---------------------------------------------------------------------------
    def shifted(self, state: NmpcState, dt_s: float) -> NmpcState:
        """The plan moved on by ``dt_s`` (linear interpolation, last values held)."""
        if state.w is None:
            return state
        both = np.vstack([state.z, np.hstack([state.w, state.w[:, -1:]])])
        both = _shift_columns(both, max(dt_s, 0.0) / self.p.dt_s)
        return replace(state, z=both[:NX], w=both[NX:, :-1])

    def _warm_start(self, w: np.ndarray, dt_s: float) -> np.ndarray:
        """The QP's unknowns from the previous plan's inputs ``w`` (NU × N) moved on by
        ``dt_s``: interpolated as :meth:`shifted` does, then averaged over each block —
        one product with a matrix cached per shift (the call period is nearly always the
        same)."""
        steps = max(dt_s, 0.0) / self.p.dt_s
        m = self._warm_maps.get(steps)
        if m is None:
            if len(self._warm_maps) > 64:
                self._warm_maps.clear()
            shift = _shift_columns(np.eye(self.N), steps)  # row i: interval i, shifted
            m = self._warm_maps[steps] = shift @ self._average
        return (w @ m).T.ravel()

    def _accept(self, kkt: np.ndarray) -> bool:
        """Status check of a QP solution from its KKT residuals (:func:`kkt_check`; the
        solver's own status is not available through a buffer call)."""
        probe, primal, stationarity, comp = kkt.tolist()
        return (math.isfinite(probe) and primal <= KKT_TOL and stationarity <= KKT_TOL
                and comp <= 0.0)

    # -- the call ----------------------------------------------------------------------------
    def solve(self, state: NmpcState, x0: np.ndarray, ref_xyyaw: tuple[float, float, float],
              v_ref_mps: float, dt_since_last_s: float = 1.0 / NMPC_RATE_HZ
              ) -> tuple[NmpcState, NmpcResult]:
        """One real-time iteration towards ``ref_xyyaw`` from the measured state ``x0``."""
        t0 = time.perf_counter()
        N = self.N
        params = self._params
        params[:NX] = x0
        xr, yr, yaw_r = ref_xyyaw
        params[NX] = xr
        params[NX + 1] = yr
        params[NX + 2] = params[NS.YAW] + math.remainder(yaw_r - params[NS.YAW], 2 * math.pi)
        params[NX + 3] = max(float(v_ref_mps), 0.0)
        cold = state.w is None
        u = np.zeros(NU * len(self.p.blocks)) if cold else self._warm_start(state.w,
                                                                            dt_since_last_s)
        ok = True
        cost = math.nan
        done = 0
        z = None
        for _ in range(3 if cold else 1):  # a cold start gets a few more iterations
            du, kkt, cst, zp = self._rti(u, params)
            cost = float(cst[0])
            ok = self._accept(kkt)
            if not ok:
                ok = done > 0  # a later cold-start iteration failing keeps the earlier ones
                break
            u = u + du
            z = zp.reshape(N + 1, NX).T.copy()
            done += 1
        elapsed = time.perf_counter() - t0
        if ok:
            w = u.reshape(-1, NU).T @ self._expand
            return (NmpcState(z=z, w=w, failures=0),
                    NmpcResult(float(w[0, 0]), float(w[1, 0]), "ok", elapsed, cost, z))
        # fallback: the previous plan, shifted; after repeated failures, ask for a stop
        warm = self.shifted(state, dt_since_last_s)
        failures = state.failures + 1
        status = "stop" if failures >= self.p.max_failures else "fallback"
        if warm.w is not None:
            steer_rate, accel = float(warm.w[0, 0]), float(warm.w[1, 0])
            pred = warm.z
        else:
            x0 = np.array(params[:NX])
            steer_rate, accel, pred = 0.0, self.vp.accel_min_mps2, np.repeat(x0[:, None],
                                                                             N + 1, axis=1)
        return (replace(warm, failures=failures),
                NmpcResult(steer_rate, accel, status, elapsed, cost, pred))
