"""Estimator safety (vehicle_side.safety): the NIS window gate, the wheel-speed gate, the
speed guard alone and in the stack, and the μ = 0.1 lap of issue 13."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np
import pytest

from common.config import SafetyConfig, load_config
from common.track import Track
from vehicle_side.ekf import EkfParams
from vehicle_side.plant import S
from vehicle_side.safety import (
    GuardState,
    MonitorState,
    SafetyLimits,
    chi2_quantile,
    guard_apply,
    guard_observe,
    monitor_update,
    nis_gate,
)
from vehicle_side.sensors import noise_set
from vehicle_side.stack import TICK_US, VehicleStack
from vehicle_side.watchdog import Watchdog, run_end

V_REF = 22 / 3.6
TICK_S = TICK_US / 1e6


def limits(**changes) -> SafetyLimits:
    return SafetyLimits.from_config(SafetyConfig(**changes), V_REF, TICK_S, with_ekf=True)


@pytest.mark.parametrize("dof, p, tol", [(200, 1 - 1e-6, 1e-3), (40, 1 - 1e-6, 6e-3),
                                         (400, 0.99, 1e-4), (200, 0.5, 1e-3)])
def test_chi2_quantile_matches_scipy(dof, p, tol):
    from scipy.stats import chi2  # the tests may import scipy.stats; the nodes do not

    exact = chi2.ppf(p, dof)
    assert chi2_quantile(p, dof) == pytest.approx(exact, rel=tol)
    assert chi2_quantile(p, dof) >= exact * (1 - 1e-4)  # high, if anything: fewer alarms


def test_default_nis_gate_and_its_derivation():
    lim = limits()
    assert lim.window == 50
    assert lim.nis_gate == pytest.approx(50.0 * chi2_quantile(1 - 1e-6, 200) / 50)
    assert lim.nis_gate == pytest.approx(310.0, abs=0.5)
    assert nis_gate(50, 4, 1e-6, 1.0) == pytest.approx(6.2, abs=0.01)  # κ = 1: textbook


def innovations(rng, n: int, scale: float = 1.0, bias_sigma: float = 0.0) -> np.ndarray:
    """NIS of n innovations ν ~ N(b, scale·S) against the filter's S (a random SPD 4×4)."""
    a = rng.normal(size=(4, 4))
    s = a @ a.T + 4 * np.eye(4)
    chol = np.linalg.cholesky(s)
    nu = (rng.standard_normal((n, 4)) * math.sqrt(scale)) @ chol.T
    nu[:, 2] += bias_sigma * math.sqrt(s[2, 2])
    return np.einsum("ki,ij,kj->k", nu, np.linalg.inv(s), nu)


def trips(lim: SafetyLimits, nis: np.ndarray) -> bool:
    """Feed one window of NIS (wheel speed = estimate); whether the gate tripped."""
    m = MonitorState()
    for k, e in enumerate(nis.tolist()):
        m, event = monitor_update(m, lim, k * TICK_US, e, 6.0, 6.0)
        if event is not None:
            return True
    return False


def test_consistent_filter_passes_the_nis_gate_at_the_false_alarm_rate():
    """κ = 1, α = 0.02: windows of a consistent filter's NIS trip with rate α (binomial
    bounds, 3000 windows: 60 expected, σ = 7.7)."""
    lim = limits(nis_inflation=1.0, nis_false_alarm=0.02)
    rng = np.random.default_rng(7)
    n = 3000
    alarms = sum(trips(lim, innovations(rng, lim.window)) for _ in range(n))
    print(f"false alarms: {alarms} of {n} windows (expected {0.02 * n:.0f})")
    assert 0.02 * n - 4 * 7.7 < alarms < 0.02 * n + 4 * 7.7


def test_biased_or_overconfident_filter_trips_the_nis_gate():
    rng = np.random.default_rng(8)
    strict = limits(nis_inflation=1.0, nis_false_alarm=1e-6)
    assert sum(trips(strict, innovations(rng, 50, bias_sigma=2.0)) for _ in range(20)) == 20
    # the default gate (κ = 50): innovations 16× S (the paper's noise sets) pass, 100× trip
    default = limits()
    assert not any(trips(default, innovations(rng, 50, scale=16.0)) for _ in range(200))
    assert all(trips(default, innovations(rng, 50, scale=100.0)) for _ in range(20))


def test_wheel_speed_against_the_estimate_trips_with_its_reason():
    lim = limits(monitor=True)  # gate 0.5 m/s + 5 % of 6 m/s = 0.8 m/s
    for gap, tripped in ((0.7, False), (0.9, True)):
        m, events = MonitorState(), []
        for k in range(2 * lim.window):
            m, event = monitor_update(m, lim, k * TICK_US, 4.0, 6.0 + gap, 6.0)
            events += [event] if event else []
        assert bool(m.fault) is tripped
        if tripped:  # one event, at the first full window; the fault latches
            assert len(events) == 1 and m.fault_t_us == (lim.window - 1) * TICK_US
            assert events[0][0] == "fallback"
            assert m.fault.startswith("ekf_diverged: wheel speed vs estimate +0.90 m/s")
    assert m.gap_max_mps == pytest.approx(0.9)


def test_monitor_is_off_without_an_ekf():
    lim = SafetyLimits.from_config(SafetyConfig(), V_REF, TICK_S, with_ekf=False)
    m, event = monitor_update(MonitorState(), lim, 0, 1e9, 6.0, 0.0)
    assert not lim.monitor and event is None and m == MonitorState()


def test_guard_caps_the_demand_near_its_limit_and_releases():
    lim = limits()
    assert lim.guard_limit_mps == pytest.approx(1.045 * V_REF)
    g = GuardState()
    for _ in range(lim.guard_window - 1):  # no cap until the window is full
        assert guard_apply(g, lim, 1.0)[0] == 1.0
        g = guard_observe(g, lim, 2 * V_REF)
    assert guard_apply(g, lim, 1.0)[0] == 1.0 and g.reading_mean_max_mps == 0.0
    for _ in range(lim.guard_window):
        g = guard_observe(g, lim, V_REF)
    a, g2, event = guard_apply(g, lim, 1.0)  # 0.045 V_Ref below: cap 8 × 0.275 = 2.2
    assert a == 1.0 and event is None and not g2.engaged
    assert g2.headroom_min_mps2 == pytest.approx(8 * 0.045 * V_REF - 1.0)
    g = guard_observe(guard_observe(g, lim, math.nan), lim, math.inf)  # not readings
    assert g.readings == (V_REF,) * lim.guard_window
    for _ in range(lim.guard_window):
        g = guard_observe(g, lim, 1.06 * V_REF)
    a, g, event = guard_apply(g, lim, 1.0)
    assert a == pytest.approx(8.0 * (1.045 - 1.06) * V_REF) and event[0] == "fallback"
    assert g.engaged and g.engagements == 1
    a, g, event = guard_apply(g, lim, 1.0)  # engaged: it holds 1.02 V_Ref
    assert a == pytest.approx(8.0 * (1.02 - 1.06) * V_REF)
    assert event is None and g.capped_ticks == 2 and g.engagements == 1
    for k in range(lim.release_ticks):  # the demand below the cap for 0.5 s: released
        _, g, event = guard_apply(g, lim, -3.0)
        assert (event is not None) is (k == lim.release_ticks - 1)
    assert not g.engaged and event[1].startswith("speed guard released")
    for _ in range(lim.guard_window):  # far over (a bad sensor, a fast start): a_min at most
        g = guard_observe(g, lim, 2.0 * V_REF)
    assert guard_apply(g, lim, 1.0)[0] == -3.0 == lim.accel_min_mps2


def test_watchdog_holds_a_fault_for_the_rest_of_the_run():
    w = Watchdog(0.5)
    stop, event = w.check(False, 1_000_000, 990_000, False, "ekf_diverged: x")
    assert stop and event == ("safe_stop", "ekf_diverged: x: stopping in lane for the rest "
                                           "of the run")
    assert w.check(True, 2_000_000, 1_990_000, False, "ekf_diverged: x") == (True, None)
    assert w.check(True, 2_000_000, 1_990_000, False) == (False, ("resume", "uplink messages "
                                                                  "are back: resuming"))


def test_run_end_completes_at_the_end_and_not_off_course():
    assert run_end(100.0, 0.3, 437.5, 3.0, False, False) is None  # driving on
    assert run_end(437.6, 0.3, 437.5, 3.0, False, False) == (True, False, None)
    assert run_end(437.6, -3.2, 437.5, 3.0, False, False) == (
        False, True, "off course: |dY| = 3.2 m at s = 437.6 m; run ended")
    assert run_end(100.0, 5.0, 437.5, 0.0, False, False) is None  # off_course_m = 0: never
    assert run_end(100.0, 0.3, 437.5, 3.0, True, False) == (False, False, None)  # time limit
    assert run_end(100.0, 0.3, 437.5, 3.0, False, True) == (
        False, False, "stopped after an estimator fault at s = 100.0 m; run ended")


@pytest.mark.parametrize("key, value, match", [
    ("nis_inflation", 0.5, "nis_inflation must be ≥ 1"),
    ("nis_false_alarm", 0.7, "nis_false_alarm must be < 0.5"),
    ("speed_limit_ratio", 1.0, "speed_limit_ratio − speed_guard_margin must be > 1"),
    ("nis_window_s", 0.001, "nis_window_s must be ≥ 0.01 s"),
    ("wheel_speed_gain_min", 2.0, r"wheel_speed_gain_min must be in \[0.5, 1.5\]"),
    ("speed_guard_hold_ratio", 1.046, "speed_guard_hold_ratio must be ≤"),
    ("speed_guard_gain_1ps", -1.0, "speed_guard_gain_1ps must be positive"),
])
def test_safety_config_is_validated(key, value, match):
    with pytest.raises(ValueError, match=f"vehicle.safety: {match}"):
        load_config(None, [f"vehicle.safety.{key}={value}"])


# --- the guard in the stack, the estimate forced wrong --------------------------------------
def forced_wrong(plant, nmpc, mode: str, noise: int, guard: bool, ticks: int = 600) -> float:
    """Max actual speed / V_Ref over ``ticks`` on the paper's track when the NMPC is given
    half the estimated speed (it accelerates at a_max): the monitor off, the guard alone."""
    ns = noise_set(noise) if mode == "srpt-ekf" else None
    stack = VehicleStack(mode, Track.default(), V_REF, 2.0, plant, nmpc, ns,
                         EkfParams.from_noise(ns, vehicle=plant.params) if ns else None,
                         safety=SafetyConfig(speed_guard=guard, monitor=False))
    state, rng, vmax = stack.initial(), np.random.default_rng(1), 0.0
    for k in range(ticks):
        est = stack.estimate(state)
        est = est._replace(speed_mps=0.5 * est.speed_mps)
        state, _ = stack.step(state, k * TICK_US, est, None, False, rng)
        vmax = max(vmax, state.xl[int(S.U)])
    assert (state.safety.guard.engagements == 1) is guard
    return vmax / V_REF


@pytest.mark.parametrize("mode, noise, bound", [
    ("srpt-actual", 0, 1.05),  # the actual speed as the reading: measured 1.034
    ("srpt-ekf", 1, 1.05),  # the encoder's noise (σ 0.083 m/s), gain 1: measured 1.033
    ("srpt-ekf", 2, 1.05),  # gain 1.05, reads high: held lower (measured 1.016)
])
def test_speed_guard_alone_holds_the_bound_whatever_the_estimate(plant, nmpc, mode, noise,
                                                                 bound):
    with_guard = forced_wrong(plant, nmpc, mode, noise, True)
    print(f"{mode} {noise}: max speed {with_guard:.4f} V_Ref with the guard")
    assert with_guard <= bound


@pytest.mark.slow
def test_without_the_guard_the_forced_estimate_runs_away(plant, nmpc):
    assert forced_wrong(plant, nmpc, "srpt-actual", 0, False, ticks=300) > 1.3


def test_monitor_quiet_through_a_safe_stop_to_standstill(plant, nmpc):
    """A watchdog stop to standstill (β undefined at rest) does not trip the monitor."""
    cfg = load_config(None, [], mode="srpt-ekf", noise_set=5)
    stack = VehicleStack.from_config(cfg, Track.default(), plant, nmpc)
    state, rng = stack.initial(), np.random.default_rng(2)
    for k in range(700):
        state, out = stack.step(state, k * TICK_US, stack.estimate(state), None, True, rng)
    assert abs(state.xl[int(S.U)]) < 0.05
    m = state.safety.monitor
    print(f"NIS window mean max {m.nis_mean_max:.1f} (gate {stack.safety.nis_gate:.0f})")
    assert not m.fault and m.nis_mean_max < stack.safety.nis_gate / 3


# --- the μ = 0.1 lap (issue 13) -------------------------------------------------------------
@pytest.fixture(scope="module")
def mu01_track(tmp_path_factory) -> Path:
    """The paper's course with μ = 0.1 in every region."""
    text = (Path(__file__).parents[1] / "common" / "data" / "paper_track.toml").read_text()
    text, n = re.subn(r"(?m)^mu = [0-9.]+$", "mu = 0.1", text)
    assert n == 8
    path = tmp_path_factory.mktemp("mu01") / "mu01.toml"
    path.write_text(text)
    return path


def mu01_run(plant, nmpc, track: Path, out: Path, *sets: str) -> tuple[dict, dict]:
    from tools import runner

    cfg = load_config(None, list(sets), mode="srpt-ekf", noise_set=1, delay="paper", seed=1,
                      transport="inprocess", out_dir=str(out), track=str(track))
    s = runner.run(cfg, plant=plant, nmpc=nmpc)
    run_dir = Path(s["run_dir"])
    with open(run_dir / "vehicle_traj.csv") as f:
        rows = list(csv.reader(f))
    tr = {h: np.array([float(r[i]) for r in rows[1:]]) for i, h in enumerate(rows[0])}
    import json

    s["events"] = json.loads((run_dir / "vehicle_result.json").read_text())["events"]
    return s, tr


def test_mu01_divergence_is_detected_and_the_car_stops(plant, nmpc, mu01_track, tmp_path):
    # (no off-course end: the lane keeper cannot hold a corner on μ = 0.1 at V_Ref)
    s, tr = mu01_run(plant, nmpc, mu01_track, tmp_path, "vehicle.off_course_m=0")
    kinds = [(t, k, text) for t, k, text in s["events"] if k in ("fallback", "safe_stop")]
    (t_fault, _, fault), (t_stop, kind, stop) = kinds[:2]
    assert fault.startswith("estimator fault: ekf_diverged: mean NIS")
    assert kind == "safe_stop" and stop.startswith(fault.removeprefix("estimator fault: "))
    assert t_stop - t_fault == TICK_US  # the watchdog acts on the next tick
    assert s["safety"]["estimator_faults"] == 1 and s["safe_stops"] == 1
    assert s["safety"]["monitor"]["fault_t_s"] == t_fault / 1e6
    # detected before the V_x estimate is 0.5 m/s off (it was 6 m/s off without)
    k = int(round(t_fault / TICK_US))
    err = np.abs(tr["est_speed_mps"] - tr["speed_mps"])
    assert err[k] < 0.5 and tr["safe_stop"][k + 2] == 1
    vmax = float(tr["speed_mps"].max())
    print(f"fault at {t_fault / 1e6:.2f} s, V_x error {err[k]:.3f} m/s then; "
          f"max speed {vmax:.3f} m/s = {vmax / V_REF:.4f} V_Ref")
    assert vmax <= 1.05 * V_REF and s["speed_max_mps"] == pytest.approx(vmax)
    # stopped for good: the run ends once the car stands, not completed
    assert s["events"][-1][2].startswith("stopped after an estimator fault")
    assert not s["completed"] and abs(tr["speed_mps"][-1]) < 0.2
    assert "resume" not in [k for _, k, _ in s["events"]]


@pytest.mark.slow
def test_mu01_without_the_monitor_overspeeds_and_the_guard_limits_it(plant, nmpc, mu01_track,
                                                                     tmp_path):
    """The issue's finding (monitor and guard off: the estimate collapses, the car passes
    V_Ref; measured 1.079 V_Ref), and the guard alone (measured 1.033 V_Ref)."""
    off, tr = mu01_run(plant, nmpc, mu01_track, tmp_path, "vehicle.safety.monitor=false",
                       "vehicle.safety.speed_guard=false")
    assert off["safety"]["estimator_faults"] == 0 and off["safe_stops"] == 0
    assert tr["est_speed_mps"].min() < 1.0 and tr["speed_mps"].max() > 1.07 * V_REF
    guard, _ = mu01_run(plant, nmpc, mu01_track, tmp_path, "vehicle.safety.monitor=false")
    print(f"max speed: {off['speed_max_mps'] / V_REF:.4f} V_Ref without monitor or guard, "
          f"{guard['speed_max_mps'] / V_REF:.4f} with the guard alone")
    assert guard["safety"]["speed_guard"]["engagements"] >= 1
    assert guard["speed_max_mps"] <= 1.05 * V_REF


def test_safety_table_from_the_toml_config_reaches_the_stack(plant, nmpc, tmp_path):
    from common.config import to_toml

    path = tmp_path / "run.toml"
    path.write_text('mode = "srpt-ekf"\n[vehicle.safety]\nnis_inflation = 20.0\n'
                    "speed_guard = false\n")
    cfg = load_config(path)
    assert load_config(_write(tmp_path / "again.toml", to_toml(cfg))) == cfg  # round trip
    lim = VehicleStack.from_config(cfg, Track.default(), plant, nmpc).safety
    assert lim.monitor and not lim.guard
    assert lim.nis_gate == pytest.approx(20.0 * chi2_quantile(1 - 1e-6, 200) / 50)
    lad = VehicleStack.from_config(load_config(path, ["mode=lad"]), Track.default(), plant)
    assert not lad.safety.monitor  # no EKF: no monitor


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
