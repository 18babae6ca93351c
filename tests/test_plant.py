"""The 14-dof plant against analytic cases and physical properties (issue 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_side.params import GRAVITY_MPS2, VehicleParams
from vehicle_side.plant import (
    N_INPUTS,
    N_STATES,
    Plant,
    S,
    U,
    Y,
    initial_state,
    plant_functions,
    rate_input,
    target_input,
    uniform_env,
)

V_REF = 22 / 3.6


def test_input_vectors_follow_the_layout():
    u = rate_input(0.1, -2.0)
    assert u.shape == (N_INPUTS,) and u[U.STEER_RATE] == 0.1 and u[U.ACCEL] == -2.0
    assert u[U.STEER_TARGET] == 0.0 and u[U.STEER_GAIN] == 0.0
    u = target_input(0.2, 0.5, gain_1ps=7.0)
    assert u[U.STEER_TARGET] == 0.2 and u[U.STEER_GAIN] == 7.0 and u[U.ACCEL] == 0.5
    assert u[U.STEER_RATE] == 0.0
    assert target_input(0.2, 0.5)[U.STEER_GAIN] == VehicleParams().steer_servo_gain_1ps


@pytest.fixture(scope="module")
def params():
    return VehicleParams()


@pytest.fixture(scope="module")
def plant(params):
    return Plant(params)


def hold_speed(v, v_ref):
    """Proportional speed hold inside the paper's acceleration limits."""
    return float(np.clip(2.0 * (v_ref - v), -3.0, 1.0))


def drive(plant, x, n, inp, env):
    ys = []
    for _ in range(n):
        x, y = plant.step(x, inp(x), env)
        ys.append(y)
    return x, np.array(ys)


@pytest.mark.parametrize("speed", [5.0, 10.0, 20.0])
def test_linear_yaw_rate_gain_matches_bicycle_model(plant, params, speed):
    # δ = 0.01 rad keeps |α| < 0.5°, deep in the linear range; 8 s to settle.
    x, _ = drive(plant, initial_state(speed), 800,
                 lambda x: target_input(0.01, hold_speed(x[S.U], speed)), uniform_env(1.0))
    u = x[S.U]
    model = u / (params.wheelbase_m + params.understeer_gradient_s2pm * u**2)
    gain = x[S.R] / x[S.STEER]
    # Tolerance 3 %: load transfer and the degressive K_y(F_z) are the only differences.
    assert gain == pytest.approx(model, rel=0.03)


@pytest.mark.parametrize("mu", [1.0, 0.7, 0.5, 0.33])
def test_peak_lateral_acceleration_scales_with_mu(plant, mu):
    # Slow ramp steer (ISO 4138 style) at constant speed until the car stops gaining a_y.
    speed = 12.0 if mu > 0.4 else 9.0
    x = initial_state(speed)
    ay_max = 0.0
    env = uniform_env(mu)
    for k in range(3000):
        steer = min(0.6, 0.0002 * k)  # 0.02 rad/s: quasi-steady
        x, y = plant.step(x, target_input(steer, hold_speed(x[S.U], speed)), env)
        ay_max = max(ay_max, y[Y.AY])
    assert np.all(np.isfinite(x))
    assert ay_max == pytest.approx(mu * GRAVITY_MPS2, rel=0.15)


def test_car_at_rest_stays_at_rest(plant):
    x, _ = drive(plant, initial_state(0.0), 1000, lambda x: rate_input(0.0, 0.0),
                 uniform_env(1.0))
    assert math.hypot(x[S.X], x[S.Y]) < 1e-3
    assert abs(x[S.Z]) < 1e-6 and abs(x[S.YAW]) < 1e-9


def test_static_loads_sum_to_weight(params):
    ode, _ = plant_functions(params, n_substeps=1)
    _, y = ode(initial_state(0.0), rate_input(0.0, 0.0), uniform_env(1.0))
    fz = np.array(y).ravel()[Y.FZ_FL:Y.FZ_FL + 4]
    assert fz.sum() == pytest.approx(params.mass_kg * GRAVITY_MPS2, rel=1e-9)
    front = fz[:2].sum() / GRAVITY_MPS2
    assert front == pytest.approx(params.mass_front_kg, rel=0.005)


def test_straight_braking_distance(plant):
    v0 = V_REF
    x = initial_state(v0)
    x0 = x[S.X]
    for _ in range(1000):
        x, _ = plant.step(x, rate_input(0.0, -3.0), uniform_env(1.0))
        if x[S.U] < 0.01:
            break
    assert x[S.U] < 0.01
    assert x[S.X] - x0 == pytest.approx(v0**2 / 6.0, rel=0.10)
    assert abs(x[S.Y]) < 1e-6  # symmetric car brakes straight


def test_locked_wheels_on_low_mu_stay_finite(plant):
    # Far more brake torque than μ = 0.33 can take, while steering: front wheels lock.
    x = initial_state(V_REF)
    locked = False
    for _ in range(600):
        x, y = plant.step(x, target_input(0.3, -10.0), uniform_env(0.33))
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
        if x[S.U] > 1.0 and abs(x[S.OMEGA_FL]) * 0.31 < 0.05 * x[S.U]:
            locked = True
    assert locked
    assert x[S.U] < 0.1


def test_crosswind_from_the_right_pushes_left_and_yaws_downwind(plant, params):
    wind = 80 / 3.6  # blowing towards +y: from the right of a car heading +x
    x = initial_state(V_REF)
    env = uniform_env(1.0, 0.0, wind)
    x, ys = drive(plant, x, 100, lambda x: rate_input(0.0, hold_speed(x[S.U], V_REF)), env)
    assert x[S.Y] > 0.03 and x[S.YAW] > 0.0
    # Side force against the closed form at the first sample (car still straight).
    _, y0 = plant.step(initial_state(V_REF), rate_input(0.0, 0.0), env)
    q_af = 0.5 * params.air_density_kgpm3 * params.frontal_area_m2
    expected = q_af * (params.side_force_slope_per_rad * wind * V_REF
                       + params.side_force_coefficient_90 * wind**2)
    assert y0[Y.FY_AERO] == pytest.approx(expected, rel=0.02)


def test_steer_rate_limit_and_target_mode(plant, params):
    x = initial_state(V_REF)
    x, ys = drive(plant, x, 50, lambda x: rate_input(1.0, 0.0), uniform_env(1.0))
    assert np.max(np.abs(ys[:, Y.STEER_RATE])) <= params.steer_rate_max_radps + 1e-12
    assert x[S.STEER] == pytest.approx(0.5 * params.steer_rate_max_radps, rel=1e-6)
    x, _ = drive(plant, x, 200, lambda x: target_input(0.05, 0.0), uniform_env(1.0))
    assert x[S.STEER] == pytest.approx(0.05, abs=1e-4)


def test_steer_end_stop(plant, params):
    x, _ = drive(plant, initial_state(2.0), 400, lambda x: rate_input(1.0, 0.0),
                 uniform_env(1.0))
    assert x[S.STEER] <= params.steer_max_rad + params.steer_rate_max_radps * 1e-3


def cornering_start_and_random_inputs(seed: int, n: int = 5):
    """A state in a turn at V_Ref and ``n`` random (input, environment) pairs."""
    rng = np.random.default_rng(seed)
    x = initial_state(V_REF)
    x[S.V], x[S.R], x[S.STEER] = 0.2, 0.3, 0.05
    return x, [(target_input(rng.uniform(-0.2, 0.2), rng.uniform(-3, 1)),
                uniform_env(rng.uniform(0.3, 1.0), rng.uniform(-10, 10), rng.uniform(-10, 10)))
               for _ in range(n)]


def test_compiled_matches_casadi_virtual_machine(plant, params):
    _, step = plant_functions(params, n_substeps=10)
    x, inputs = cornering_start_and_random_inputs(3)
    for u, env in inputs:
        fast, _ = plant.step(x, u, env)
        ref = np.array(step(x, u, env)[0]).ravel()
        np.testing.assert_allclose(fast, ref, rtol=1e-10, atol=1e-12)
        x = fast
    assert fast.shape == (N_STATES,)


def test_params_validation():
    with pytest.raises(ValueError, match="mass_kg"):
        VehicleParams(mass_kg=-1.0)
    with pytest.raises(ValueError, match="brake_bias_front"):
        VehicleParams(brake_bias_front=1.5)
    with pytest.raises(ValueError, match="finite"):
        VehicleParams(cg_height_m=float("nan"))


def test_step_equals_its_sx_expansion_exactly(params):
    # The step is an MX graph calling the SX ode (compact C); expanded to one SX graph it
    # must give the very same numbers: the same operations in the same order.
    _, step = plant_functions(params, n_substeps=3)
    expanded = step.expand()
    x, inputs = cornering_start_and_random_inputs(5)
    for u, env in inputs:
        a = [np.array(v).ravel() for v in step(x, u, env)]
        b = [np.array(v).ravel() for v in expanded(x, u, env)]
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        x = a[0]
