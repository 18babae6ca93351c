"""Vehicle parameters of the 14-dof plant.

The single-track values are the paper's Table ``tab:vehicleParameters`` (SPEC §2) and are
used unchanged. Everything else a 14-dof model needs and the paper does not give was chosen
for a typical front-wheel-drive C/D-segment passenger car of ~1.7 t; each field names its
unit and where the value comes from. Tyre coefficients live in :mod:`vehicle_side.tyre`.

References
----------
.. [1] H. B. Pacejka, *Tyre and Vehicle Dynamics*, 3rd ed., Butterworth-Heinemann, 2012.
.. [2] W.-H. Hucho (ed.), *Aerodynamics of Road Vehicles*, 4th ed., SAE, 1998.
.. [3] T. D. Gillespie, *Fundamentals of Vehicle Dynamics*, SAE, 1992.
.. [4] CommonRoad vehicle models, ``parameters_vehicle2.py`` (BMW 320i), TUM, 2020.
.. [5] D. Negrut, "A 14 DOF vehicle model", UW-Madison SBEL lecture notes (ME751).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass

GRAVITY_MPS2 = 9.81
"""Gravitational acceleration used by the plant, m/s²."""


@dataclass(frozen=True)
class VehicleParams:
    """Parameters of the plant; frozen, validated on construction.

    Mass split and axle distances satisfy ``m_F·l_F = m_R·l_R`` (static equilibrium), which
    the paper's values do to 0.1 %.
    """

    # --- paper, Table tab:vehicleParameters (SPEC §2) -----------------------------------
    mass_kg: float = 1681.0
    """Total mass m, kg. Paper Table vehicleParameters."""
    yaw_inertia_kgm2: float = 2600.0
    """Yaw moment of inertia I_z of the whole car, kg m². Paper Table vehicleParameters."""
    mass_front_kg: float = 871.6
    """Static front-axle mass m_F, kg. Paper Table vehicleParameters."""
    mass_rear_kg: float = 809.4
    """Static rear-axle mass m_R, kg. Paper Table vehicleParameters."""
    l_front_m: float = 1.3
    """CG to front axle l_F, m. Paper Table vehicleParameters."""
    l_rear_m: float = 1.4
    """CG to rear axle l_R, m. Paper Table vehicleParameters."""
    cornering_stiffness_front_npr: float = 1.057e5
    """Front-axle cornering stiffness C_σF at static load, N/rad. Paper Table
    vehicleParameters; the plant's tyres are fitted to it (see :mod:`vehicle_side.tyre`)."""
    cornering_stiffness_rear_npr: float = 1.050e5
    """Rear-axle cornering stiffness C_σR at static load, N/rad. Paper Table
    vehicleParameters."""
    relaxation_length_m: float = 0.3
    """Lateral tyre relaxation length λ, m. Paper Table vehicleParameters."""
    brake_bias_front: float = 0.6
    """Braking bias γ (front share of the brake force), -. Paper Table vehicleParameters."""

    # --- chosen for a typical FWD passenger car ---------------------------------------
    cg_height_m: float = 0.55
    """CG height above ground, m. Typical sedan 0.50-0.60 [3] Table 5.1; [4] uses 0.54."""
    track_front_m: float = 1.55
    """Front track width, m. Typical C/D segment 1.50-1.60 [4] (1.50)."""
    track_rear_m: float = 1.53
    """Rear track width, m. As front, slightly narrower as on most FWD cars."""
    unsprung_mass_front_kg: float = 40.0
    """Unsprung mass per front corner (wheel, hub, brake, knuckle, half-shaft), kg. [4] 44."""
    unsprung_mass_rear_kg: float = 35.0
    """Unsprung mass per rear corner, kg. Lighter than front: no driveline, [4] 44."""
    roll_inertia_kgm2: float = 550.0
    """Roll inertia of the sprung mass about its CG, kg m². [4] 540 (BMW 320i)."""
    pitch_inertia_kgm2: float = 2300.0
    """Pitch inertia of the sprung mass about its CG, kg m². [4] ~2400 scaled by mass."""
    spring_front_npm: float = 30_000.0
    """Front suspension wheel rate, N/m: ride frequency ≈ 1.35 Hz, typical 1.2-1.5 Hz [3] ch. 5."""
    spring_rear_npm: float = 28_000.0
    """Rear suspension wheel rate, N/m: ride frequency ≈ 1.4 Hz (rear slightly higher, [3])."""
    damper_front_nspm: float = 2_600.0
    """Front damper rate at the wheel, N s/m: damping ratio ≈ 0.3 of the sprung corner [3]."""
    damper_rear_nspm: float = 2_400.0
    """Rear damper rate at the wheel, N s/m: damping ratio ≈ 0.3."""
    antiroll_front_nm_per_rad: float = 30_000.0
    """Front anti-roll bar roll stiffness, N m/rad. With the springs, total roll gradient
    ≈ 4.5 °/g from the suspension alone, ≈ 5.8 °/g in the plant's steady turn (the tyres'
    vertical compliance in series; 1.13° at 0.195 g, measured); typical 4-6 °/g for a
    sedan [3] ch. 8."""
    antiroll_rear_nm_per_rad: float = 10_000.0
    """Rear anti-roll bar roll stiffness, N m/rad (FWD cars carry most roll stiffness front)."""
    tyre_vertical_stiffness_npm: float = 230_000.0
    """Radial tyre stiffness, N/m: 205/55 R16 at 2.3 bar ≈ 200-250 kN/m [1] §9.2."""
    tyre_vertical_damping_nspm: float = 150.0
    """Radial tyre damping, N s/m: small, [1] §9.2."""
    wheel_radius_m: float = 0.31
    """Effective rolling radius R_e, m: 205/55 R16 (unloaded 0.316 m)."""
    wheel_inertia_front_kgm2: float = 1.2
    """Spin inertia of a front wheel incl. its share of driveline, kg m² ([4] 1.7 with
    engine; 1.0-1.2 typical for wheel + tyre + rotor + half-shaft)."""
    wheel_inertia_rear_kgm2: float = 0.9
    """Spin inertia of a rear wheel, kg m²: wheel, tyre and rotor."""
    rolling_resistance: float = 0.010
    """Rolling-resistance coefficient f_r, -: passenger tyre on asphalt 0.008-0.015 [3] ch. 4."""
    long_relaxation_length_m: float = 0.10
    """Longitudinal tyre relaxation length, m: about a third of the lateral one [1] §7.2."""
    low_speed_damping_nspm: float = 8_000.0
    """Tyre low-speed damping per wheel, N s/m, faded out above ``low_speed_mps``; the
    transient slip model is undamped at standstill without it [1] §8.6."""
    low_speed_mps: float = 1.0
    """Speed scale of the low-speed damping fade, m/s."""
    air_density_kgpm3: float = 1.204
    """Air density ρ at 20 °C, sea level, kg/m³."""
    frontal_area_m2: float = 2.2
    """Frontal area A_f, m²: C/D-segment sedan 2.1-2.3 m² [2] ch. 4."""
    drag_coefficient: float = 0.30
    """Drag coefficient C_d, -: modern sedan 0.27-0.32 [2] ch. 4."""
    side_force_slope_per_rad: float = 1.7
    """Side-force slope dC_Y/dβ_w at small aerodynamic yaw angle (A_f based), 1/rad:
    ≈ 0.03 /deg for sedans [2] ch. 4, Fig. 4.112."""
    side_force_coefficient_90: float = 2.3
    """Side-force coefficient at 90° yaw (A_f based), -: ≈ 0.9 cross-flow drag on a side
    area of ~5.6 m² [2] ch. 4 (cross-flow estimate)."""
    yaw_moment_slope_per_rad: float = 0.25
    """Yaw-moment slope dC_N/dβ_w (A_f and wheelbase based, + turns the nose downwind),
    1/rad: 0.003-0.005 /deg for sedans [2] ch. 4."""
    aero_height_m: float = 0.55
    """Height of the aerodynamic centre of pressure above ground, m (taken at the CG)."""
    steer_rate_max_radps: float = math.radians(20.0)
    """Steering actuator rate limit |δ̇|, rad/s. SPEC §2/§6, paper eq. inputConstraints1."""
    accel_min_mps2: float = -3.0
    """Lower limit a_min of the acceleration demand, m/s² (braking). Paper eq.
    inputConstraints2; the NMPC and the speed hold keep inside it."""
    accel_max_mps2: float = 1.0
    """Upper limit a_max of the acceleration demand, m/s². Paper eq. inputConstraints2."""
    steer_max_rad: float = math.radians(35.0)
    """Mechanical limit of the road-wheel steer angle |δ|, rad: typical 30-40°."""
    steer_servo_gain_1ps: float = 100.0
    """Proportional gain of the steer-target servo, 1/s: a 10 ms time constant, so that a
    steer command is followed essentially at the rate limit (SPEC §8: the vehicle applies
    steer commands "through the same 20 °/s steer-rate limit")."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"VehicleParams.{f.name} must be a finite number, got {value!r}")
            if f.name not in ("brake_bias_front", "accel_min_mps2") and value <= 0.0:
                raise ValueError(f"VehicleParams.{f.name} must be positive, got {value!r}")
        if not self.accel_min_mps2 < 0.0:
            raise ValueError("VehicleParams.accel_min_mps2 must be negative")
        if not 0.0 <= self.brake_bias_front <= 1.0:
            raise ValueError("VehicleParams.brake_bias_front must be in [0, 1]")
        if abs(self.mass_front_kg + self.mass_rear_kg - self.mass_kg) > 1e-6 * self.mass_kg:
            raise ValueError("VehicleParams: mass_front_kg + mass_rear_kg must equal mass_kg")
        if self.sprung_mass_kg <= 0.0:
            raise ValueError("VehicleParams: unsprung masses exceed the total mass")

    # --- derived quantities -------------------------------------------------------------
    @property
    def wheelbase_m(self) -> float:
        """Wheelbase L = l_F + l_R, m."""
        return self.l_front_m + self.l_rear_m

    @property
    def sprung_mass_kg(self) -> float:
        """Sprung mass m_s = m − Σ unsprung, kg."""
        return self.mass_kg - 2.0 * (self.unsprung_mass_front_kg + self.unsprung_mass_rear_kg)

    def static_sprung_load_n(self, front: bool) -> float:
        """Static suspension force at one corner, N.

        The sprung mass is taken to have its CG at the car's CG, so its weight splits by
        l_R/L and l_F/L and the body is in pitch equilibrium with zero deflections. Axle
        loads then differ from m_F g, m_R g by the unsprung-mass split (< 0.5 %).
        """
        share = (self.l_rear_m if front else self.l_front_m) / self.wheelbase_m
        return 0.5 * self.sprung_mass_kg * GRAVITY_MPS2 * share

    def static_wheel_load_n(self, front: bool) -> float:
        """Static vertical load of one tyre, N: sprung corner load plus its unsprung weight."""
        m_u = self.unsprung_mass_front_kg if front else self.unsprung_mass_rear_kg
        return self.static_sprung_load_n(front) + m_u * GRAVITY_MPS2

    @property
    def understeer_gradient_s2pm(self) -> float:
        """Linear single-track understeer factor K in ψ̇/δ = V/(L + K V²), s²/m.

        ``K = m (l_R C_R − l_F C_F) / (L C_F C_R)`` (Gillespie eq. 6-16 in this form).
        """
        cf, cr = self.cornering_stiffness_front_npr, self.cornering_stiffness_rear_npr
        return self.mass_kg * (self.l_rear_m * cr - self.l_front_m * cf) / (
            self.wheelbase_m * cf * cr
        )

    def replace(self, **changes: float) -> VehicleParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def digest(self) -> str:
        """Short stable hash of all values (used as a compiled-code cache key)."""
        text = repr(dataclasses.astuple(self))
        return hashlib.sha256(text.encode()).hexdigest()[:16]
