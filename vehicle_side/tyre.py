"""Magic-Formula tyre with combined slip, written once for CasADi.

A reduced Magic Formula 5.2 ([1] §4.3.2): pure-slip curves ``D sin(C atan(Bx − E(Bx −
atan Bx)))`` for F_x(κ) and F_y(α), combined through the MF cosine weighting functions
G_xα and G_yκ. Road friction μ scales the peak D only, not the slip stiffness
(SPEC §2; as Chrono's ``ChPac02Tire`` scales its friction); B follows from stiffness /
(C·D), so a low-μ tyre saturates earlier with the same linear range.

Lateral slip stiffness is load dependent, ``K_y = p_Ky1 F_z0 sin(2 atan(F_z / (p_Ky2
F_z0)))`` [1] eq. 4.E25, and p_Ky1 is fitted per axle so that at the static wheel load the
axle stiffness equals the paper's C_σF, C_σR (Table vehicleParameters): the EKF's linear
model is then right in the linear range.

Sign conventions (ISO, as in [1]): slip ratio κ > 0 when driving; slip angle α > 0 gives
F_y > 0, with ``tan α = −v_cy / |v_cx|``, which matches the paper's eq. ``slips``.

The functions accept CasADi SX/MX symbols or floats.

References
----------
.. [1] H. B. Pacejka, *Tyre and Vehicle Dynamics*, 3rd ed., 2012, §4.3.2 (MF 5.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from vehicle_side.params import VehicleParams


@dataclass(frozen=True)
class TyreParams:
    """Coefficients of one tyre (one axle); dimensionless unless stated."""

    nominal_load_n: float
    """Nominal load F_z0, N: the static wheel load of this axle."""
    p_ky1: float
    """Peak cornering stiffness factor, K_y,max / F_z0 (fitted to the paper's C_σ)."""
    p_ky2: float = 2.0
    """Load at which K_y peaks, in units of F_z0 ([1] Table 4.A: 1.5-2.5)."""
    c_y: float = 1.3
    """Lateral shape factor C_y ([1] typical 1.2-1.4)."""
    e_y: float = -1.0
    """Lateral curvature factor E_y: peak near α ≈ 11° at μ = 1 (10.4° rear, measured;
    [1] example tyre −1)."""
    p_dy1: float = 1.0
    """Lateral peak friction at nominal load (times road μ)."""
    p_dy2: float = -0.10
    """Degressive load sensitivity of lateral friction, per unit dfz ([1]: −0.05…−0.15)."""
    k_x_per_load: float = 20.0
    """Longitudinal slip stiffness / F_z, -: passenger tyres 15-25 ([1] §4.3)."""
    c_x: float = 1.6
    """Longitudinal shape factor C_x: locked-wheel friction ≈ 0.7 of peak ([1]: 1.6-1.7)."""
    e_x: float = 0.0
    """Longitudinal curvature factor E_x."""
    p_dx1: float = 1.05
    """Longitudinal peak friction at nominal load (times road μ)."""
    p_dx2: float = -0.08
    """Load sensitivity of longitudinal friction, per unit dfz."""
    r_bx1: float = 12.0
    """Combined slip: G_xα stiffness factor ([1] example 13)."""
    r_bx2: float = 10.0
    """Combined slip: G_xα reduction with κ ([1] example 9.7)."""
    r_by1: float = 10.0
    """Combined slip: G_yκ stiffness factor ([1] example 10.6)."""
    r_by2: float = 8.0
    """Combined slip: G_yκ reduction with α ([1] example 7.8)."""


def axle_tyres(p: VehicleParams) -> tuple[TyreParams, TyreParams]:
    """Front and rear tyre parameters fitted to the paper's axle cornering stiffness.

    Each axle has two tyres, so one tyre's stiffness at its static load is C_σ / 2:
    ``p_Ky1 = (C_σ/2) / (F_z0 sin(2 atan(1/p_Ky2)))``.
    """
    tyres = []
    for c_axle, fz0 in (
        (p.cornering_stiffness_front_npr, p.static_wheel_load_n(front=True)),
        (p.cornering_stiffness_rear_npr, p.static_wheel_load_n(front=False)),
    ):
        z = 1.0 / TyreParams.p_ky2  # F_z = F_z0
        p_ky1 = 0.5 * c_axle / (fz0 * 2.0 * z / (1.0 + z * z))
        tyres.append(TyreParams(nominal_load_n=fz0, p_ky1=p_ky1))
    return tyres[0], tyres[1]


def _magic(b, c, d, e, x):
    """The Magic Formula ``D sin(C atan(Bx − E(Bx − atan Bx)))`` ([1] eq. 4.49)."""
    bx = b * x
    return d * ca.sin(c * ca.atan(bx - e * (bx - ca.atan(bx))))


def _cos_atan(x):
    """cos(atan x) written as 1/√(1 + x²): the same function without two libm calls (the
    MF weighting functions with C = 1 are cos(atan(·)), evaluated 8 times per ode call)."""
    return 1.0 / ca.sqrt(1.0 + x * x)


def cornering_stiffness(tp: TyreParams, fz):
    """Lateral slip stiffness K_y(F_z), N/rad ([1] eq. 4.E25, camber terms dropped):
    p_Ky1 F_z0 sin(2 atan z) with z = F_z / (p_Ky2 F_z0), written as 2z / (1 + z²)."""
    z = fz / (tp.p_ky2 * tp.nominal_load_n)
    return tp.p_ky1 * tp.nominal_load_n * 2.0 * z / (1.0 + z * z)


def tyre_forces(tp: TyreParams, kappa, alpha, fz, mu):
    """Combined-slip longitudinal and lateral force of one tyre in its wheel frame.

    Parameters
    ----------
    tp : TyreParams
    kappa : slip ratio κ, -
    alpha : slip angle α, rad (|α| < π/2)
    fz : vertical load, N (≥ 0)
    mu : road friction coefficient scaling the peaks, -

    Returns
    -------
    (fx, fy) : N, with fx > 0 driving and fy > 0 for α > 0.
    """
    eps = 1e-3  # N: keeps B = K/(C D) finite when the wheel is unloaded
    dfz = (fz - tp.nominal_load_n) / tp.nominal_load_n
    # pure longitudinal slip ([1] eqs. 4.E9-4.E18, reduced)
    d_x = mu * (tp.p_dx1 + tp.p_dx2 * dfz) * fz
    b_x = tp.k_x_per_load * fz / (tp.c_x * d_x + eps)
    fx0 = _magic(b_x, tp.c_x, d_x, tp.e_x, kappa)
    # pure lateral slip ([1] eqs. 4.E19-4.E30, reduced)
    d_y = mu * (tp.p_dy1 + tp.p_dy2 * dfz) * fz
    b_y = cornering_stiffness(tp, fz) / (tp.c_y * d_y + eps)
    fy0 = _magic(b_y, tp.c_y, d_y, tp.e_y, alpha)
    # combined slip weighting ([1] eqs. 4.E50-4.E67 with C = 1 and no shifts)
    g_xa = _cos_atan(tp.r_bx1 * _cos_atan(tp.r_bx2 * kappa) * alpha)
    g_yk = _cos_atan(tp.r_by1 * _cos_atan(tp.r_by2 * alpha) * kappa)
    return g_xa * fx0, g_yk * fy0
