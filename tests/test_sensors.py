"""Tests for vehicle_side.sensors (paper Table tab:worstCaseScenarios, SPEC §4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_side.sensors import (
    G_TILT_MPS2,
    N_MEAS,
    NOISE_SETS,
    PAPER_STD,
    SENSOR_PERIOD_S,
    SENSOR_RATE_HZ,
    Meas,
    NoiseConfig,
    R_matrix,
    SensorTruth,
    deterministic_errors,
    measure,
    noise_set,
)

# Independent reference values (tabulated trig constants, not math.radians/cos).
COS3, SIN3 = 0.99862953475457387378, 0.05233595624294383272
COS6, SIN6 = 0.99452189536827333692, 0.10452846326765347140
HALF_DEG_RAD = 0.0087266462599716478846  # 0.5 deg in rad

TRUTH = np.array([2.0, 0.3, 8.0, 0.05])  # a_y m/s^2, r rad/s, V_x m/s, delta rad
N_SAMPLES = 100_000


def test_layout_and_constants():
    assert [m.name for m in Meas] == ["AY", "YAW_RATE", "VX", "STEER"]
    assert [int(m) for m in Meas] == [0, 1, 2, 3] and N_MEAS == 4
    assert SENSOR_RATE_HZ == 100.0 and SENSOR_PERIOD_S == 0.01
    assert G_TILT_MPS2 == 9.8  # the paper's value, not 9.81
    assert PAPER_STD == (0.112, 0.005, 0.083, 0.003)


def test_R_matrix_is_paper_eq_measeurementCovariance():
    R = R_matrix(noise_set(1))
    np.testing.assert_allclose(R, np.diag([0.112**2, 0.005**2, 0.083**2, 0.003**2]), rtol=1e-15)
    assert R.shape == (4, 4) and np.count_nonzero(R - np.diag(np.diag(R))) == 0
    # R is the EKF's assumed covariance, so it is the same for noise-free "actual".
    np.testing.assert_array_equal(R_matrix(noise_set("actual")), R)


@pytest.mark.parametrize("which", [1, 5])
def test_noise_sample_covariance_matches_R(which):
    cfg = noise_set(which)
    rng = np.random.default_rng(20240601)
    truth = np.tile(TRUTH, (N_SAMPLES, 1))
    noise = measure(truth, cfg, rng) - deterministic_errors(truth, cfg)
    R = R_matrix(cfg)
    cov = np.cov(noise, rowvar=False)
    std = np.sqrt(np.diag(R))
    # Diagonal: relative std error of a variance is sqrt(2/N) = 0.45 %, so 5 % is ~11 sigma.
    np.testing.assert_allclose(np.diag(cov) / np.diag(R), 1.0, atol=0.05)
    # Off-diagonals: correlation coefficient has std 1/sqrt(N) = 0.0032; allow 0.02 (~6 sigma).
    corr = cov / np.outer(std, std)
    assert np.max(np.abs(corr - np.diag(np.diag(corr)))) < 0.02
    # Mean: within 5 standard errors std/sqrt(N) per channel.
    assert np.all(np.abs(noise.mean(axis=0)) < 5.0 * std / math.sqrt(N_SAMPLES))


@pytest.mark.parametrize(("tilt_deg", "c", "s"), [(3.0, COS3, SIN3), (6.0, COS6, SIN6)])
def test_tilt_formula_exact(tilt_deg, c, s):
    cfg = NoiseConfig(gaussian=False, imu_tilt_rad=math.radians(tilt_deg))
    z = deterministic_errors(TRUTH, cfg)
    assert z[Meas.AY] == pytest.approx(2.0 * c - 9.8 * s, abs=1e-12)
    assert z[Meas.YAW_RATE] == pytest.approx(0.3 * c, abs=1e-12)
    assert z[Meas.VX] == TRUTH[Meas.VX] and z[Meas.STEER] == TRUTH[Meas.STEER]
    # With 9.81 the a_y error would be 0.01*sin(tilt) >= 5e-4: the value really is 9.8.
    assert abs(z[Meas.AY] - (2.0 * c - 9.81 * s)) > 5e-4


def test_gain_and_bias_exact_and_paper_sets():
    z = deterministic_errors(TRUTH, NoiseConfig(speed_gain=1.05, steer_bias_rad=HALF_DEG_RAD))
    assert z[Meas.VX] == pytest.approx(8.4, abs=1e-12)
    assert z[Meas.STEER] == pytest.approx(0.05 + HALF_DEG_RAD, abs=1e-12)
    np.testing.assert_array_equal(z[[Meas.AY, Meas.YAW_RATE]], TRUTH[:2])
    for n, c, s in [(2, COS3, SIN3), (3, COS3, SIN3), (4, COS6, SIN6), (5, COS6, SIN6)]:
        expected = [2.0 * c - 9.8 * s, 0.3 * c, 8.4, 0.05 + HALF_DEG_RAD]
        np.testing.assert_allclose(
            deterministic_errors(TRUTH, noise_set(n)), expected, rtol=0, atol=1e-12
        )
    for n in (0, 1):  # no systematic error at all: bit-exact identity
        np.testing.assert_array_equal(deterministic_errors(TRUTH, noise_set(n)), TRUTH)


# SPEC §4: set -> (gaussian, speed_gain, steer_bias_deg, imu_tilt_deg, C factor)
SPEC_SETS = {
    0: (False, 1.0, 0.0, 0.0, 1.0),
    1: (True, 1.0, 0.0, 0.0, 1.0),
    2: (True, 1.05, 0.5, 3.0, 1.0),
    3: (True, 1.05, 0.5, 3.0, 1.2),
    4: (True, 1.05, 0.5, 6.0, 1.0),
    5: (True, 1.05, 0.5, 6.0, 1.2),
}


@pytest.mark.parametrize("n", sorted(SPEC_SETS))
def test_noise_set_wiring(n):
    gaussian, gain, bias_deg, tilt_deg, factor = SPEC_SETS[n]
    cfg = noise_set(n)
    assert cfg.name == ("actual" if n == 0 else f"set{n}")
    assert cfg.gaussian is gaussian
    assert cfg.speed_gain == gain and cfg.cornering_stiffness_factor == factor
    assert cfg.steer_bias_rad == pytest.approx(math.radians(bias_deg), abs=1e-15)
    assert cfg.imu_tilt_rad == pytest.approx(math.radians(tilt_deg), abs=1e-15)
    assert cfg.std == PAPER_STD
    assert NOISE_SETS[n] is cfg


def test_cornering_factor_is_ignored_by_sensors():
    for a, b in [(2, 3), (4, 5)]:
        za = measure(TRUTH, noise_set(a), np.random.default_rng(7))
        zb = measure(TRUTH, noise_set(b), np.random.default_rng(7))
        np.testing.assert_array_equal(za, zb)


@pytest.mark.parametrize(
    ("key", "n"),
    [
        (0, 0),
        ("actual", 0),
        (" ACTUAL ", 0),
        ("0", 0),
        (1, 1),
        ("1", 1),
        ("set3", 3),
        ("Set5", 5),
        (np.int64(4), 4),
        (5, 5),
    ],
)
def test_noise_set_accepts(key, n):
    assert noise_set(key) is NOISE_SETS[n]


@pytest.mark.parametrize("key", [6, -1, True, 2.0, None, "", "set6", "set0x", "foo", "6"])
def test_noise_set_rejects(key):
    with pytest.raises(ValueError, match="valid: actual, set1"):
        noise_set(key)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("std", (0.1, 0.1, 0.1)),
        ("std", (0.1, -0.1, 0.1, 0.1)),
        ("std", (0.1, np.nan, 0.1, 0.1)),
        ("speed_gain", 0.0),
        ("speed_gain", -1.05),
        ("speed_gain", np.inf),
        ("steer_bias_rad", np.nan),
        ("imu_tilt_rad", math.pi / 2),
        ("imu_tilt_rad", -2.0),
        ("cornering_stiffness_factor", 0.0),
        ("cornering_stiffness_factor", np.nan),
        ("gaussian", "yes"),
        ("speed_gain", "abc"),
        ("imu_tilt_rad", None),
        ("std", 0.1),
        ("std", ("a", 0.1, 0.1, 0.1)),
        ("name", 3),
    ],
)
def test_noise_config_validation(field, value):
    with pytest.raises(ValueError, match=field):
        NoiseConfig(**{field: value})


def test_noise_config_normalises_and_is_frozen():
    cfg = NoiseConfig(std=[0.1, 0.2, 0.3, 0.4], speed_gain=1)
    assert cfg.std == (0.1, 0.2, 0.3, 0.4) and isinstance(cfg.speed_gain, float)
    with pytest.raises(AttributeError):
        cfg.speed_gain = 2.0  # type: ignore[misc]


def test_determinism_same_seed():
    cfg = noise_set(4)
    z1 = measure(TRUTH, cfg, np.random.default_rng(123))
    z2 = measure(TRUTH, cfg, np.random.default_rng(123))
    z3 = measure(TRUTH, cfg, np.random.default_rng(124))
    np.testing.assert_array_equal(z1, z2)
    assert not np.array_equal(z1, z3)


def test_gaussian_off_does_not_consume_rng():
    rng = np.random.default_rng(99)
    state = rng.bit_generator.state
    z = measure(np.tile(TRUTH, (10, 1)), noise_set("actual"), rng)
    assert rng.bit_generator.state == state
    np.testing.assert_array_equal(z, np.tile(TRUTH, (10, 1)))
    assert rng.standard_normal() == np.random.default_rng(99).standard_normal()


def test_vectorised_matches_per_row():
    # Same draws are ensured two ways: (a) one (N,4) call with seed s consumes the stream in
    # C order, exactly like N successive (4,) calls with seed s; (b) the batch noise equals
    # std * standard_normal((N,4)) from a fresh generator with the same seed.
    cfg = noise_set(5)
    truth = np.random.default_rng(1).uniform(-3.0, 10.0, size=(257, 4))
    batch = measure(truth, cfg, np.random.default_rng(42))
    rng = np.random.default_rng(42)
    rows = np.array([measure(row, cfg, rng) for row in truth])
    np.testing.assert_array_equal(batch, rows)
    det = deterministic_errors(truth, cfg)
    np.testing.assert_array_equal(det, np.array([deterministic_errors(r, cfg) for r in truth]))
    expected_noise = np.asarray(cfg.std) * np.random.default_rng(42).standard_normal((257, 4))
    np.testing.assert_allclose(batch - det, expected_noise, rtol=0, atol=1e-14)


def test_input_not_modified_and_shapes():
    truth = TRUTH.copy()
    measure(truth, noise_set(5), np.random.default_rng(0))
    np.testing.assert_array_equal(truth, TRUTH)
    assert measure(np.zeros((2, 3, 4)), noise_set(1), np.random.default_rng(0)).shape == (2, 3, 4)
    with pytest.raises(ValueError, match="shape"):
        deterministic_errors(np.zeros(3), noise_set(1))
    with pytest.raises(ValueError, match="shape"):
        deterministic_errors(1.0, noise_set(1))
    with pytest.raises(TypeError, match="Generator"):
        measure(TRUTH, noise_set(1), np.random.RandomState(0))  # noqa: NPY002 - rejected


def test_sensor_truth():
    t = SensorTruth.from_body_motion(u_mps=8.0, v_dot_mps2=-0.4, yaw_rate_radps=0.3, steer_rad=0.05)
    assert t.ay_mps2 == pytest.approx(-0.4 + 8.0 * 0.3, abs=1e-15)
    np.testing.assert_allclose(t.to_array(), TRUTH, rtol=0, atol=1e-15)
    assert SensorTruth.from_array(t.to_array()) == t
    np.testing.assert_array_equal(deterministic_errors(t, noise_set(1)), t.to_array())


@pytest.mark.parametrize("n", range(len(NOISE_SETS)))
def test_one_sample_is_the_table_formula_plus_noise(n):
    # Table tab:worstCaseScenarios written out per channel, with the noise of a generator
    # seeded alike: std · standard_normal(4) per sample, in Meas order
    cfg = noise_set(n)
    truth = np.random.default_rng(n).uniform(-3.0, 10.0, size=(50, 4))
    rng, ref_rng = np.random.default_rng(9), np.random.default_rng(9)
    c, s = math.cos(cfg.imu_tilt_rad), math.sin(cfg.imu_tilt_rad)
    for ay, r, vx, d in truth.tolist():
        z = measure(np.array([ay, r, vx, d]), cfg, rng)
        noise = (np.asarray(cfg.std) * ref_rng.standard_normal(4) if cfg.gaussian
                 else np.zeros(4))
        want = np.array([ay * c - 9.8 * s, r * c, cfg.speed_gain * vx, d + cfg.steer_bias_rad])
        np.testing.assert_allclose(z, want + noise, rtol=0, atol=1e-12)
    assert rng.standard_normal() == ref_rng.standard_normal()
