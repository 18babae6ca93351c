"""The 14-dof vehicle plant: the "real car" (SPEC §2).

Degrees of freedom: the sprung body's 6 (x, y, z, roll φ, pitch θ, yaw ψ), 4 unsprung
vertical and 4 wheel spins. Further first-order states: 4 longitudinal and 4 lateral
transient tyre slips (relaxation, [1] §7.2 eq. 7.9: ``σ dκ'/dt + |v_cx| κ' = −v_sx``) and
the road-wheel steer angle δ driven by a rate-limited actuator. 33 states in all, named by
:class:`S`.

Model (written once as CasADi expressions, integrated by RK4 at 1 ms):

* horizontal plane, total mass: ``m (u̇ − v r) = ΣF_x + F_ax``, ``m (v̇ + u r) = ΣF_y + F_ay``,
  ``I_z ṙ = Σ(x_i F_yi − y_i F_xi) + M_az``;
* heave, roll and pitch of the sprung mass about a ground-level roll/pitch axis, small
  angles, d'Alembert load transfer: ``I_x ṗ = Σ y_i F_si + m_s h (a_y + g φ) − h_a F_ay``,
  ``I_y q̇ = −Σ x_i F_si − m_s h (a_x − g θ) + h_a F_ax``, ``m_s ẅ = ΣF_si − m_s g``;
* corner i: suspension spring, damper and anti-roll bar, ``m_u z̈_ui = F_zi − F_si − m_u g``,
  radial tyre spring ``F_zi = max(0, F_z0i − k_t z_ui − c_t ż_ui)`` on a flat road;
* wheel spin ``I_w ω̇ = T_drive − T_brake − R_e F_x − f_r R_e F_z`` (brake and rolling
  resistance faded by ``tanh(ω/ω_ε)`` so the wheels never spin backwards from them);
* FWD: an acceleration demand a maps to wheel torques with the effective mass
  ``m + ΣI_w/R_e²``; a ≥ 0 drives the front wheels, a < 0 brakes front/rear with the bias γ;
* Magic-Formula combined-slip tyres (:mod:`vehicle_side.tyre`), μ per wheel from the road;
* aerodynamic drag and crosswind (:mod:`vehicle_side.aero`), wind velocity from the track.

Positions z, z_ui are deviations from static equilibrium, so the zero state at rest *is* the
equilibrium. Simplifications, declared: no Ackermann (both front wheels steer δ, the
paper's "equivalent steer angle"), no suspension kinematics or compliance steer, no
aligning torque, unsprung-mass inertial load transfer neglected (~5 % of the total).

References
----------
.. [1] H. B. Pacejka, *Tyre and Vehicle Dynamics*, 3rd ed., 2012.
.. [2] D. Negrut, "A 14 DOF vehicle model", UW-Madison SBEL lecture notes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np

from common.casadi_cache import FAST_FLAGS, FastFunction, compile_cached
from vehicle_side.aero import aero_forces
from vehicle_side.params import GRAVITY_MPS2, VehicleParams
from vehicle_side.tyre import axle_tyres, tyre_forces

PLANT_DT_S = 0.001
"""Integration step of the plant, s (1 kHz, SPEC §1)."""

WHEELS = ("FL", "FR", "RL", "RR")


class S(IntEnum):
    """Plant state layout (SI units, body axes: x forward, y left, z up)."""

    X = 0  # global position of the CG, m
    Y = 1
    Z = 2  # heave of the sprung CG from static equilibrium, m
    ROLL = 3  # φ, rad (+ = right side down)
    PITCH = 4  # θ, rad (+ = nose down)
    YAW = 5  # ψ, rad (unwrapped)
    U = 6  # longitudinal body velocity, m/s
    V = 7  # lateral body velocity, m/s
    W = 8  # heave rate, m/s
    P = 9  # roll rate, rad/s
    Q = 10  # pitch rate, rad/s
    R = 11  # yaw rate, rad/s
    ZU_FL = 12  # unsprung vertical deviation, m (4)
    WU_FL = 16  # unsprung vertical velocity, m/s (4)
    OMEGA_FL = 20  # wheel spin rate, rad/s (4)
    KAPPA_FL = 24  # transient longitudinal slip κ', - (4)
    TANALPHA_FL = 28  # transient lateral slip tan α', - (4)
    STEER = 32  # road-wheel steer angle δ, rad


N_STATES = 33


class U(IntEnum):
    """Plant input layout. The steer actuator follows ``δ̇ = sat(δ̇_cmd + k (δ_target − δ))``:
    rate mode sets k = 0; target mode sets δ̇_cmd = 0 and k > 0 (see :func:`rate_input`,
    :func:`target_input`). Acceleration demand is the longitudinal set-point, m/s²."""

    STEER_RATE = 0  # rad/s
    STEER_TARGET = 1  # rad
    STEER_GAIN = 2  # 1/s
    ACCEL = 3  # m/s²


N_INPUTS = 4


class E(IntEnum):
    """Environment input layout: road friction under each wheel and the wind velocity."""

    MU_FL = 0
    MU_FR = 1
    MU_RL = 2
    MU_RR = 3
    WIND_X = 4  # global frame, m/s
    WIND_Y = 5


N_ENV = 6


class Y(IntEnum):
    """Plant outputs at the end of a step (what the sensors and the evaluation read)."""

    AX = 0  # longitudinal acceleration of the CG, body frame, m/s²
    AY = 1  # lateral acceleration of the CG, body frame (v̇ + u r), m/s²
    BETA = 2  # side-slip angle atan(v/u), rad
    FY_FRONT = 3  # front-axle lateral force, wheel frame (the EKF's F_yF), N
    FY_REAR = 4  # rear-axle lateral force (F_yR), N
    FX_FRONT = 5  # front-axle longitudinal force, wheel frame, N
    FX_REAR = 6
    FZ_FL = 7  # vertical tyre loads, N (4)
    STEER_RATE = 11  # actual actuator rate δ̇, rad/s
    FY_AERO = 12  # aerodynamic side force, body frame, N
    MZ_AERO = 13  # aerodynamic yaw moment, N m


N_OUTPUTS = 14

_DEFAULT_PARAMS = VehicleParams()


def rate_input(steer_rate_radps: float, accel_mps2: float) -> np.ndarray:
    """Input vector for the steer-rate mode (the NMPC's δ̇ and a)."""
    return np.array((steer_rate_radps, 0.0, 0.0, accel_mps2), dtype=float)  # layout U


def target_input(
    steer_target_rad: float, accel_mps2: float, gain_1ps: float | None = None,
    p: VehicleParams | None = None,
) -> np.ndarray:
    """Input vector for the steer-target mode (a driver's steer command, rate-limited)."""
    if gain_1ps is None:
        gain_1ps = (p or _DEFAULT_PARAMS).steer_servo_gain_1ps
    return np.array((0.0, steer_target_rad, gain_1ps, accel_mps2), dtype=float)  # layout U


def uniform_env(mu: float = 1.0, wind_x_mps: float = 0.0, wind_y_mps: float = 0.0) -> np.ndarray:
    """Environment vector with the same μ under all wheels."""
    e = np.full(N_ENV, float(mu))
    e[E.WIND_X] = wind_x_mps
    e[E.WIND_Y] = wind_y_mps
    return e


@dataclass(frozen=True)
class Geometry:
    """Wheel positions relative to the CG in body axes, m (order FL, FR, RL, RR)."""

    x: tuple[float, float, float, float]
    y: tuple[float, float, float, float]

    @staticmethod
    def of(p: VehicleParams) -> Geometry:
        tf, tr = 0.5 * p.track_front_m, 0.5 * p.track_rear_m
        return Geometry(
            x=(p.l_front_m, p.l_front_m, -p.l_rear_m, -p.l_rear_m), y=(tf, -tf, tr, -tr)
        )


def dynamics(p: VehicleParams, x, u, env):
    """Continuous-time dynamics ``ẋ = f(x, u, env)`` and the outputs, as CasADi expressions.

    Works on SX symbols (for code generation) and is the single definition of the plant.
    """
    g = GRAVITY_MPS2
    geo = Geometry.of(p)
    tyre_f, tyre_r = axle_tyres(p)
    m, ms = p.mass_kg, p.sprung_mass_kg
    h = p.cg_height_m
    re = p.wheel_radius_m
    mu_unsprung = (p.unsprung_mass_front_kg,) * 2 + (p.unsprung_mass_rear_kg,) * 2
    inertia_w = (p.wheel_inertia_front_kgm2,) * 2 + (p.wheel_inertia_rear_kgm2,) * 2
    k_s = (p.spring_front_npm,) * 2 + (p.spring_rear_npm,) * 2
    c_s = (p.damper_front_nspm,) * 2 + (p.damper_rear_nspm,) * 2
    # anti-roll bar as a differential corner spring: K_φ = k_b t²  (per axle)
    k_b = (p.antiroll_front_nm_per_rad / p.track_front_m**2,
           p.antiroll_rear_nm_per_rad / p.track_rear_m**2)
    # static sprung load per corner (pitch-balanced about the CG)
    fs0 = (p.static_sprung_load_n(True),) * 2 + (p.static_sprung_load_n(False),) * 2

    yaw, roll, pitch = x[S.YAW], x[S.ROLL], x[S.PITCH]
    vx, vy, r = x[S.U], x[S.V], x[S.R]
    delta = x[S.STEER]

    # --- steering actuator: rate limit, then the mechanical end stops ------------------
    rate = u[U.STEER_RATE] + u[U.STEER_GAIN] * (u[U.STEER_TARGET] - delta)
    rate = ca.fmin(ca.fmax(rate, -p.steer_rate_max_radps), p.steer_rate_max_radps)
    rate = ca.if_else(delta >= p.steer_max_rad, ca.fmin(rate, 0.0), rate)
    rate = ca.if_else(delta <= -p.steer_max_rad, ca.fmax(rate, 0.0), rate)

    # --- powertrain and brakes (eq. Fxf's split; torques at the wheels) ----------------
    m_eff = m + sum(inertia_w) / re**2
    accel = u[U.ACCEL]
    drive_force = m_eff * ca.fmax(accel, 0.0)
    brake_force = -m_eff * ca.fmin(accel, 0.0)
    gamma = p.brake_bias_front
    t_drive = (0.5 * drive_force * re,) * 2 + (0.0, 0.0)
    t_brake = (0.5 * gamma * brake_force * re,) * 2 + (0.5 * (1 - gamma) * brake_force * re,) * 2

    # --- suspension ----------------------------------------------------------------------
    z, w, pr, qr = x[S.Z], x[S.W], x[S.P], x[S.Q]
    defl, defl_rate = [], []
    for i in range(4):
        zs_i = z - geo.x[i] * pitch + geo.y[i] * roll
        ws_i = w - geo.x[i] * qr + geo.y[i] * pr
        defl.append(zs_i - x[S.ZU_FL + i])
        defl_rate.append(ws_i - x[S.WU_FL + i])
    f_susp = []
    for i in range(4):
        other = i ^ 1  # the other wheel of the same axle
        f = fs0[i] - k_s[i] * defl[i] - c_s[i] * defl_rate[i]
        f = f - k_b[i // 2] * (defl[i] - defl[other])
        f_susp.append(f)

    # --- tyres -----------------------------------------------------------------------------
    fz, fx_w, fy_w, fx_b, fy_b = [], [], [], [], []
    dx = [None] * N_STATES
    fade = []
    for i in range(4):
        fz0 = fs0[i] + mu_unsprung[i] * g
        fz_i = ca.fmax(0.0, fz0 - p.tyre_vertical_stiffness_npm * x[S.ZU_FL + i]
                       - p.tyre_vertical_damping_nspm * x[S.WU_FL + i])
        d_i = delta if i < 2 else 0.0
        cd, sd = ca.cos(d_i), ca.sin(d_i)
        vcx_b = vx - r * geo.y[i]
        vcy_b = vy + r * geo.x[i]
        vcx = cd * vcx_b + sd * vcy_b  # contact-point velocity in the wheel frame
        vcy = -sd * vcx_b + cd * vcy_b
        omega = x[S.OMEGA_FL + i]
        vsx = vcx - omega * re
        abs_vcx = ca.sqrt(vcx * vcx + 1e-6)
        kappa = x[S.KAPPA_FL + i]
        tan_a = x[S.TANALPHA_FL + i]
        # transient slip, [1] eq. 7.9 (lateral σ = λ of Table vehicleParameters)
        dx[S.KAPPA_FL + i] = (-vsx - abs_vcx * kappa) / p.long_relaxation_length_m
        dx[S.TANALPHA_FL + i] = (-vcy - abs_vcx * tan_a) / p.relaxation_length_m
        tp = tyre_f if i < 2 else tyre_r
        mu_i = env[E.MU_FL + i]
        fx_i, fy_i = tyre_forces(tp, kappa, ca.atan(tan_a), fz_i, mu_i)
        # low-speed damping on the slip velocities, faded out above low_speed_mps ([1] §8.6)
        c_low = p.low_speed_damping_nspm * ca.exp(-((vcx / p.low_speed_mps) ** 2))
        fx_i = fx_i - c_low * vsx
        fy_i = fy_i - c_low * vcy
        fz.append(fz_i)
        fx_w.append(fx_i)
        fy_w.append(fy_i)
        fx_b.append(cd * fx_i - sd * fy_i)
        fy_b.append(sd * fx_i + cd * fy_i)
        fade.append(ca.tanh(omega / 0.5))  # ω_ε = 0.5 rad/s
        dx[S.OMEGA_FL + i] = (
            t_drive[i] - t_brake[i] * fade[i] - re * fx_i
            - p.rolling_resistance * re * fz_i * fade[i]
        ) / inertia_w[i]

    # --- aerodynamics --------------------------------------------------------------------
    fax, fay, maz = aero_forces(p, vx, vy, yaw, env[E.WIND_X], env[E.WIND_Y])

    # --- body ----------------------------------------------------------------------------
    ax = (sum(fx_b) + fax) / m
    ay = (sum(fy_b) + fay) / m
    mz = sum(geo.x[i] * fy_b[i] - geo.y[i] * fx_b[i] for i in range(4)) + maz
    h_a = p.aero_height_m
    dx[S.X] = vx * ca.cos(yaw) - vy * ca.sin(yaw)
    dx[S.Y] = vx * ca.sin(yaw) + vy * ca.cos(yaw)
    dx[S.Z] = w
    dx[S.ROLL] = pr
    dx[S.PITCH] = qr
    dx[S.YAW] = r
    dx[S.U] = ax + vy * r
    dx[S.V] = ay - vx * r
    dx[S.W] = (sum(f_susp) - ms * g) / ms
    dx[S.P] = (sum(geo.y[i] * f_susp[i] for i in range(4)) + ms * h * (ay + g * ca.sin(roll))
               - h_a * fay) / p.roll_inertia_kgm2
    dx[S.Q] = (-sum(geo.x[i] * f_susp[i] for i in range(4)) - ms * h * (ax - g * ca.sin(pitch))
               + h_a * fax) / p.pitch_inertia_kgm2
    dx[S.R] = mz / p.yaw_inertia_kgm2
    for i in range(4):
        dx[S.ZU_FL + i] = x[S.WU_FL + i]
        dx[S.WU_FL + i] = (fz[i] - f_susp[i] - mu_unsprung[i] * g) / mu_unsprung[i]
    dx[S.STEER] = rate

    y = [None] * N_OUTPUTS
    y[Y.AX] = ax
    y[Y.AY] = ay
    y[Y.BETA] = ca.atan2(vy, ca.fmax(ca.fabs(vx), 0.01))
    y[Y.FY_FRONT] = fy_w[0] + fy_w[1]
    y[Y.FY_REAR] = fy_w[2] + fy_w[3]
    y[Y.FX_FRONT] = fx_w[0] + fx_w[1]
    y[Y.FX_REAR] = fx_w[2] + fx_w[3]
    for i in range(4):
        y[Y.FZ_FL + i] = fz[i]
    y[Y.STEER_RATE] = rate
    y[Y.FY_AERO] = fay
    y[Y.MZ_AERO] = maz
    return ca.vertcat(*dx), ca.vertcat(*y)


def plant_functions(p: VehicleParams, n_substeps: int = 10, dt_s: float = PLANT_DT_S):
    """CasADi Functions of the plant.

    Returns
    -------
    ode : Function ``(x, u, env) -> (xdot, y)``
    step : Function ``(x, u, env) -> (x_next, y)``: ``n_substeps`` RK4 steps of ``dt_s``
        with inputs held, outputs evaluated at the end state.
    """
    if n_substeps < 1:
        raise ValueError("n_substeps must be ≥ 1")
    xs = ca.SX.sym("x", N_STATES)
    us = ca.SX.sym("u", N_INPUTS)
    es = ca.SX.sym("env", N_ENV)
    xdot, y = dynamics(p, xs, us, es)
    ode = ca.Function("plant_ode", [xs, us, es], [xdot, y], ["x", "u", "env"], ["xdot", "y"])
    # The step is an MX graph calling the SX ``ode`` 4·n + 1 times, not its SX expansion:
    # the same floating-point operations in the same order, but the generated C holds
    # ``ode`` once instead of 4·n + 1 inlined copies, so it stays in the instruction cache
    # between calls (sizes and times in PERFORMANCE.md).
    xm, um, em = ca.MX.sym("x", N_STATES), ca.MX.sym("u", N_INPUTS), ca.MX.sym("env", N_ENV)
    xk = xm
    for _ in range(n_substeps):  # classic 4th-order Runge-Kutta, inputs held
        k1 = ode(xk, um, em)[0]
        k2 = ode(xk + 0.5 * dt_s * k1, um, em)[0]
        k3 = ode(xk + 0.5 * dt_s * k2, um, em)[0]
        k4 = ode(xk + dt_s * k3, um, em)[0]
        xk = xk + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    y_end = ode(xk, um, em)[1]
    name = f"plant_step{n_substeps}"
    step = ca.Function(name, [xm, um, em], [xk, y_end], ["x", "u", "env"], ["x_next", "y"])
    return ode, step


class Plant:
    """Compiled plant stepper: ``step(x, u, env) -> (x_next, y)`` over ``n_substeps`` ms.

    Pure with respect to the state: it is passed in and returned; the object holds only the
    compiled code and scratch buffers. Compiled C is cached on disk
    (:func:`common.casadi_cache.compile_cached`) and loaded at the first :meth:`step` (a
    vehicle steps :class:`~vehicle_side.environment.RoadPlant` instead, which compiles
    ``step_function`` with the road); without a C compiler CasADi's interpreter is used,
    with identical results to rounding.
    """

    def __init__(self, params: VehicleParams | None = None, n_substeps: int = 10,
                 compile: bool = True):
        self.params = params or VehicleParams()
        self.n_substeps = n_substeps
        self.dt_s = n_substeps * PLANT_DT_S
        _, step = plant_functions(self.params, n_substeps)
        self.step_function: ca.Function = step
        """The step as a CasADi Function, before compiling (to compose it with other code)."""
        self._compile = compile
        self._fast: FastFunction | None = None

    @property
    def compiled(self) -> bool:
        """The step runs as compiled C (False: through CasADi's interpreter); asking
        compiles or loads it, as the first :meth:`step` does."""
        return self._stepper().fun is not self.step_function

    def _stepper(self) -> FastFunction:
        if self._fast is None:
            step = self.step_function
            self._fast = FastFunction(
                compile_cached(step, key=self.params.digest(), flags=FAST_FLAGS)
                if self._compile else step)
        return self._fast

    def step(self, x: np.ndarray, u: np.ndarray, env: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance the state by ``n_substeps`` ms; returns copies (x_next, y)."""
        x_next, y = (self._fast or self._stepper())(x, u, env)
        return x_next.copy(), y.copy()


def initial_state(speed_mps: float = 0.0, x_m: float = 0.0, y_m: float = 0.0,
                  yaw_rad: float = 0.0, p: VehicleParams | None = None) -> np.ndarray:
    """Straight-line state at a constant speed: wheels rolling, no slip, static loads.

    At speed the free-rolling wheels carry rolling resistance and drag, so the car coasts
    down slightly unless an acceleration demand holds it.
    """
    p = p or VehicleParams()
    if not math.isfinite(speed_mps):
        raise ValueError("speed must be finite")
    x = np.zeros(N_STATES)
    x[S.X], x[S.Y], x[S.YAW] = x_m, y_m, yaw_rad
    x[S.U] = speed_mps
    x[S.OMEGA_FL:S.OMEGA_FL + 4] = speed_mps / p.wheel_radius_m
    return x
