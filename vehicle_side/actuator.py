"""Low-level longitudinal control on the vehicle: hold the speed set-point.

The plant takes an acceleration demand; a driver's steer command goes to the plant's
rate-limited steer servo directly (:func:`vehicle_side.plant.target_input`). This module
closes the speed loop for modes that command steering only (the look-ahead driver and the
first path follower), keeping the demand inside the paper's acceleration limits
(eq. ``inputConstraints2``).
"""

from __future__ import annotations

from dataclasses import dataclass

from vehicle_side.params import VehicleParams


@dataclass(frozen=True)
class SpeedHold:
    """Proportional speed controller with feed-forward of the running resistance.

    gain_1ps : proportional gain, 1/s (1.5 s⁻¹ settles in ~2 s without overshoot: the
        plant's speed response to a demand is a pure integrator).
    resistance_mps2 : feed-forward for rolling resistance and drag at V_Ref, m/s²
        (f_r g + drag/m ≈ 0.098 + 0.008 with the default parameters).
    """

    gain_1ps: float = 1.5
    resistance_mps2: float = 0.106
    accel_min_mps2: float = VehicleParams.accel_min_mps2
    """a_min, m/s² (:attr:`VehicleParams.accel_min_mps2`)."""
    accel_max_mps2: float = VehicleParams.accel_max_mps2
    """a_max, m/s² (:attr:`VehicleParams.accel_max_mps2`)."""

    def __post_init__(self) -> None:
        if not self.gain_1ps > 0:
            raise ValueError("SpeedHold.gain_1ps must be positive")
        if not self.accel_min_mps2 < 0 < self.accel_max_mps2:
            raise ValueError("SpeedHold needs accel_min_mps2 < 0 < accel_max_mps2")

    def accel(self, speed_mps: float, target_mps: float) -> float:
        """Acceleration demand, m/s², clipped to [a_min, a_max]."""
        a = self.gain_1ps * (target_mps - speed_mps) + self.resistance_mps2
        return min(max(a, self.accel_min_mps2), self.accel_max_mps2)
