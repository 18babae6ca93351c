"""SRPT on actual states: the NMPC in closed loop, alone and in the full loop (SPEC §6–§9).

Standalone tests drive the plant (10 ms steps) with the NMPC at 50 Hz (a solve every second
plant step, its first steer rate and acceleration held for 20 ms), as the vehicle node does.
Lap tests run all three nodes in-process on the virtual clock (deterministic). Every
tolerance below was set after measuring; the measured value is given next to it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from common.config import load_config
from common.messages import ReferencePose, decode
from common.runtime import read_log
from common.track import Track
from tools import runner
from vehicle_side.nmpc import KKT_TOL, NMPC_RATE_HZ, Nmpc, NmpcParams, NmpcState, kkt_check
from vehicle_side.plant import S, Y, initial_state, rate_input, uniform_env
from vehicle_side.recorder import TRAJ_COLUMNS

V_REF = 22 / 3.6
STEER_RATE_MAX = math.radians(20.0)
A_MIN, A_MAX = -3.0, 1.0
EPS = 1e-9
SPEED_MARGIN_MPS = 0.08
"""Plant speed above V_Ref tolerated in closed loop (1.3 %). The NMPC bounds its *model's*
v_x; the plant differs (wheel slip, load transfer, 20 ms input hold between solves), most of
all in region G where the car slides on μ = 0.33, which the NMPC's μ = 1 model does not
know: measured 0.047 m/s there with the low-level resistance feed-forward and the
unblocked NMPC (0.006 m/s before the feed-forward, when drag and rolling resistance held
the car back); 0.002 m/s in G and 0.006 m/s over the lap with the move-blocked NMPC."""
NMPC_EVERY = 2  # plant steps of 10 ms per NMPC solve (50 Hz)
DT_NMPC = 1.0 / NMPC_RATE_HZ


# --- fixtures ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("srpt"))


def lap(out_dir, plant, mode="srpt-actual", delay="paper", overrides=(), seed=1,
        noise_set=None):
    """Run in-process on the virtual clock; (summary, trajectory as a structured array)."""
    cfg = load_config(None, list(overrides), mode=mode, delay=delay, transport="inprocess",
                      seed=seed, out_dir=out_dir, noise_set=noise_set)
    s = runner.run(cfg, plant)
    traj = np.genfromtxt(Path(s["run_dir"]) / "vehicle_traj.csv", delimiter=",", names=True)
    return s, traj


@pytest.fixture(scope="module")
def srpt_lap(out_dir, plant):
    """The whole lap, srpt-actual, paper delay, seed 1, global reference (shared, ~7 s)."""
    return lap(out_dir, plant, overrides=["operator.reference_frame=global"])


@pytest.fixture(scope="module")
def track():
    return Track.default()


def region_mask(track, traj, name):
    names = [r.name for r in track.regions]
    return track.region_index(traj["s_m"]) == names.index(name)


def nmpc_x0(x):
    """The NMPC's state from the plant's (as ``vehicle_side.stack.nmpc_start`` builds it
    from the actual state)."""
    return np.array([x[S.X], x[S.Y], x[S.YAW], x[S.U], x[S.V], x[S.R], x[S.STEER]])


def closed_loop(plant, nmpc, reference, duration_s):
    """Plant + NMPC from V_Ref heading +x at the origin, μ = 1, no wind.

    ``reference(x)`` gives the reference pose (x, y, ψ) for the plant state ``x``. Returns
    columns t_s (end of step), x, y, yaw, speed, actual steer rate, commanded steer rate,
    commanded acceleration; and the NMPC statuses.
    """
    x = initial_state(V_REF, p=plant.params)
    env = uniform_env(1.0)
    state = NmpcState()
    u = (0.0, 0.0)
    rows, statuses = [], []
    for k in range(int(round(duration_s / plant.dt_s))):
        if k % NMPC_EVERY == 0:
            state, res = nmpc.solve(state, nmpc_x0(x), reference(x), V_REF, DT_NMPC)
            statuses.append(res.status)
            u = (res.steer_rate_radps, res.accel_mps2)
        x, y = plant.step(x, rate_input(*u), env)
        rows.append(((k + 1) * plant.dt_s, x[S.X], x[S.Y], x[S.YAW], x[S.U],
                     y[Y.STEER_RATE], u[0], u[1]))
    names = ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "steer_rate_radps",
             "steer_rate_cmd_radps", "accel_cmd_mps2")
    arr = np.array(rows)
    return {n: arr[:, i] for i, n in enumerate(names)}, statuses


def assert_limits(steer_rate, steer_rate_cmd, accel_cmd, speed):
    """Paper eqs. inputConstraints1/2 and the speed cap, sample-wise."""
    assert np.max(np.abs(steer_rate)) <= STEER_RATE_MAX + EPS
    assert np.max(np.abs(steer_rate_cmd)) <= STEER_RATE_MAX + EPS
    assert np.min(accel_cmd) >= A_MIN - EPS
    assert np.max(accel_cmd) <= A_MAX + EPS
    assert np.max(speed) <= V_REF + SPEED_MARGIN_MPS


# --- 1. the lap: limits, Observation II, Observation III -----------------------------------
@pytest.mark.slow
def test_lap_limits_hold(srpt_lap):
    s, traj = srpt_lap
    assert s["completed"] and not s["off_course"]
    assert s["nmpc"]["failures"] == 0 and s["nmpc"]["stops"] == 0 and s["safe_stops"] == 0
    assert s["nmpc"]["solves"] == pytest.approx(NMPC_RATE_HZ * s["sim_time_s"], abs=2)
    # measured: 20.000 °/s (at the limit), −1.059 / +0.446 m/s², 6.1176 m/s
    assert s["steer_rate_max_radps"] <= STEER_RATE_MAX + EPS
    assert s["accel_min_mps2"] >= A_MIN - EPS
    assert s["accel_max_mps2"] <= A_MAX + EPS
    assert s["speed_max_mps"] <= V_REF + SPEED_MARGIN_MPS
    assert traj.dtype.names == TRAJ_COLUMNS
    assert not np.any(traj["safe_stop"])
    # sample-wise: the plant's actuator rate, and the NMPC's own command (in SRPT modes the
    # steer command column is the commanded steer rate; the actuator would clip it anyway)
    assert_limits(traj["steer_rate_radps"], traj["steer_cmd_rad"], traj["accel_cmd_mps2"],
                  traj["speed_mps"])
    assert s["steer_rate_max_radps"] == np.max(np.abs(traj["steer_rate_radps"]))
    assert s["speed_max_mps"] == np.max(traj["speed_mps"])


@pytest.fixture(scope="module")
def lad_laps(out_dir, plant):
    """The look-ahead driver, whole lap, paper delay, k₁ = 0.213, seeds 1–3."""
    return {seed: lap(out_dir, plant, mode="lad", seed=seed) for seed in (1, 2, 3)}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_lad_completes_the_delayed_lap_oscillating_where_srpt_does_not(srpt_lap, lad_laps,
                                                                        track, seed):
    """Observation II and Fig. 11 (issue 14): with the paper's delay and k₁ = 0.213 the
    look-ahead driver completes the lap with big oscillations in C and H, where it holds
    V_Ref against the steer-rate limit; SRPT's max |ΔY| there is at most half the driver's.

    Measured (seeds 1, 2, 3): driver max |ΔY| in C 0.403 / 0.384 / 0.422 m, in H
    0.611 / 0.861 / 0.583 m; srpt-actual (seed 1) 0.188 m in C, 0.247 m in H (ratios
    2.04–3.5); the driver's steer rate at its limit 67–74 % of the time in H (SRPT 56 %).
    """
    lad, traj = lad_laps[seed]
    s, _ = srpt_lap
    assert lad["completed"] and set(lad["regions"]) == set("ABCDEFGH")
    for name in ("C", "H"):
        assert lad["regions"][name]["dy_max_m"] >= 2.0 * s["regions"][name]["dy_max_m"], name
    h = region_mask(track, traj, "H")
    assert np.mean(np.abs(traj["steer_rate_radps"][h]) > STEER_RATE_MAX - 1e-3) > 0.5
    assert lad["regions"]["B"]["dy_max_m"] < 0.3  # before C the driver tracks (0.19–0.22 m)


@pytest.mark.slow
def test_srpt_is_slightly_worse_than_lad_in_g_with_delay(srpt_lap, lad_laps):
    """Observation III, first half, under delay: in G (μ = 0.33, which the NMPC's μ = 1
    model does not know) SRPT's max |ΔY| exceeds the driver's. Measured: srpt-actual
    0.230 m, the driver 0.142–0.145 m (seeds 1–3)."""
    s, _ = srpt_lap
    for lad, _ in lad_laps.values():
        assert s["regions"]["G"]["dy_max_m"] > lad["regions"]["G"]["dy_max_m"]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "Observation III without delay: in G our driver's max |dY| is 0.272 m without delay, "
    "0.144 m with it, SRPT 0.230 m. Not chatter of the delta-beta-dY loop (k1*L*dbeta/ddelta "
    "= 0.48 up to 2 Hz, 0.02 at the 30 Hz operator's 15 Hz Nyquist; steer ripple 0.04 deg "
    "rms in G, rate limit hit 1 % of G) but the look-ahead's early, slow turn-in: with the "
    "30-40 ms state-to-wheel latency of --delay none the loop is overdamped (phase margin "
    "82 deg, dominant mode 0.24 Hz, zeta 0.77), the steer starts 1 m before the U-turn and "
    "takes 1.56 s (10-90 %) against 1.13 s with the ~0.3 s delay (35 deg, 0.97 Hz, zeta "
    "0.24), and the car cuts in at the entry (both peak at s = 294.5 m; steady offset "
    "0.106 m in both). max |dY| in G falls with a constant downlink delay 0/0.1/0.2/0.25 s: "
    "0.272/0.228/0.178/0.159 m (lap lost at 0.30 s); see README, Observation III"))
def test_srpt_is_slightly_worse_than_lad_in_g_without_delay(out_dir, plant):
    prompt, _ = lap(out_dir, plant, delay="none")
    lad, _ = lap(out_dir, plant, mode="lad", delay="none")
    assert prompt["regions"]["G"]["dy_max_m"] > lad["regions"]["G"]["dy_max_m"]


@pytest.mark.slow
def test_delay_hardly_changes_srpt(srpt_lap, out_dir, plant):
    """Observation III, second half: SRPT with delay ≈ SRPT without, in every region.

    Measured |Δ max|ΔY|| ≤ 0.021 m and |Δ RMS ΔY| ≤ 0.009 m (both in the slalom H, where
    the NMPC slows down; 0.0102 and 0.0029 m in D on the former track); tolerance 0.05 m,
    the issue-14 bound.
    """
    delayed, _ = srpt_lap
    prompt, _ = lap(out_dir, plant, delay="none")
    assert prompt["completed"] and prompt["nmpc"]["failures"] == 0
    assert set(prompt["regions"]) == set("ABCDEFGH")
    for name, row in delayed["regions"].items():
        other = prompt["regions"][name]
        assert row["dy_max_m"] == pytest.approx(other["dy_max_m"], abs=0.05), name
        assert row["dy_rms_m"] == pytest.approx(other["dy_rms_m"], abs=0.05), name


@pytest.fixture(scope="module")
def ekf_laps(out_dir, plant):
    """srpt-ekf, seed 1: noise set 1 without and with the paper's delay, set 4 with it."""
    return {(ns, d): lap(out_dir, plant, mode="srpt-ekf", delay=d, noise_set=ns)
            for ns, d in ((1, "none"), (1, "paper"), (4, "paper"))}


SAME_TOL_M = 0.05
"""The "hardly changes" tolerance on a region's max |ΔY| (tools/reports/paper.py
SAME_TOL_M, the issue-14 bound; above twice the seed-to-seed range, ≤ 0.015 m, seeds 1–5)."""


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "Observation I with the paper's delay: max |dY| in B is 0.353 (srpt-actual), 0.402 "
    "(set 1), 0.251 m (set 4), spread 0.151 m (0.079 m without delay); seeds 1-5 move one "
    "mode by <= 0.015 m, so it is systematic. Decomposition (seed 1, B, delay; diagnostic "
    "laps with one source on, and with the reference placed by the true relative motion "
    "since its basis, 'perfect window'): set 1's +0.049 m is the EKF's window error (perfect "
    "window: 0.345 m); in set 4 the window error gives -0.030 m (0.251 against 0.281 m), "
    "gainV -0.030 m and the 0.5 deg steer bias -0.033 m (perfect window, each alone on set "
    "1: 0.315 and 0.312 m), the 6 deg tilt 0.000 m. The gain acts through the estimate, not "
    "the lower speed: srpt-actual at V_Ref/1.038 (5.82 m/s in B, as set 4) gives 0.350 m. "
    "Not removable by a choice the paper admits: its EKF has no bias states (eq. states), "
    "its Fig. 16 text keeps the speed bias in the estimate, and giving the true speed to "
    "the human model's L_ind or to the NMPC moves B the other way (0.266 / 0.396 m "
    "without delay, set 1 + gain)"))
def test_noise_sets_hardly_change_srpt_with_delay(srpt_lap, ekf_laps):
    """Observation I: with the paper's delay, srpt-actual, noise set 1 and noise set 4 give
    the same region-wise max |ΔY| to within SAME_TOL_M."""
    runs = [srpt_lap[0], ekf_laps[(1, "paper")][0], ekf_laps[(4, "paper")][0]]
    for name in "ABCDEFGH":
        v = [s["regions"][name]["dy_max_m"] for s in runs]
        assert max(v) - min(v) <= SAME_TOL_M, name


@pytest.mark.slow
def test_the_speed_gain_acts_through_the_estimate_not_the_speed(out_dir, plant, srpt_lap,
                                                                  ekf_laps, track):
    """Part of Observation I's miss (issue 14): the 1.05 wheel-speed gain of set 4 makes the
    EKF over-estimate V_x, the NMPC holds the estimate at V_Ref and the car is slower in the
    R8 corner B, where max |ΔY| is lower. The lower speed is not why: srpt-actual driven at
    V_Ref / 1.038, as slow in B, keeps its max |ΔY| there. Measured (seed 1, paper delay):
    EKF V_x / V_x 1.038 in B (set 1: 1.001); mean speed in B 5.83 (set 4), 5.82 (srpt-actual
    at 21.19 km/h) and 6.03 m/s (srpt-actual at 22 km/h); max |ΔY| in B 0.251, 0.350 and
    0.353 m. What lowers set 4's B is the estimate the loop runs on: the gain alone on set 1
    takes 0.04 m off (0.315 against 0.345 m with the reference placed by the true motion)."""
    s_act, _ = srpt_lap
    s4, traj4 = ekf_laps[(4, "paper")]
    s1, traj1 = ekf_laps[(1, "paper")]
    b4, b1 = region_mask(track, traj4, "B"), region_mask(track, traj1, "B")
    assert 1.03 <= np.mean(traj4["est_speed_mps"][b4] / traj4["speed_mps"][b4]) <= 1.05
    assert abs(np.mean(traj1["est_speed_mps"][b1] / traj1["speed_mps"][b1]) - 1.0) < 0.005
    assert s4["regions"]["B"]["v_mean_mps"] < 0.975 * s_act["regions"]["B"]["v_mean_mps"]
    assert s4["regions"]["B"]["dy_max_m"] < s_act["regions"]["B"]["dy_max_m"] - 0.05
    slow, _ = lap(out_dir, plant, overrides=["operator.reference_frame=global",
                                             f"vehicle.speed_kph={22 / 1.038!r}"])
    assert slow["regions"]["B"]["v_mean_mps"] <= s4["regions"]["B"]["v_mean_mps"] + 0.02
    assert slow["regions"]["B"]["dy_max_m"] == pytest.approx(
        s_act["regions"]["B"]["dy_max_m"], abs=0.01)


def reference_shift_m(traj, lag: int, lead: int) -> tuple[np.ndarray, np.ndarray]:
    """(tick k, lateral error in m at k) of a reference placed through the vehicle's estimate
    (paper §5A, eq. humanModelPredictedStates): a point fixed to the pose of tick k − lag
    (the basis), here the car's own position ``lead`` ticks after the basis (where the
    reference leads it), seen from the estimated pose at k against the actual pose at k.
    The EKF's relative-pose error over ``lag`` ticks, with its heading error acting on the
    ~8 m lever; positive = to the car's left."""
    n = len(traj["t_s"])
    k = np.arange(lag, n - lead + lag)
    b = k - lag

    def seen_from_k(x, y, psi):
        c, s = np.cos(psi[k]), np.sin(psi[k])
        bx, by = x[b] - x[k], y[b] - y[k]  # the basis in the frame of k
        bx, by = c * bx + s * by, -s * bx + c * by
        cb, sb = np.cos(psi[b] - psi[k]), np.sin(psi[b] - psi[k])
        ca, sa = np.cos(psi_a[b]), np.sin(psi_a[b])  # the point, fixed to the actual basis
        px, py = x_a[b + lead] - x_a[b], y_a[b + lead] - y_a[b]
        px, py = ca * px + sa * py, -sa * px + ca * py
        return by + sb * px + cb * py

    x_a, y_a, psi_a = traj["x_m"], traj["y_m"], traj["yaw_rad"]
    est = seen_from_k(traj["est_x_m"], traj["est_y_m"], traj["est_yaw_rad"])
    return k, est - seen_from_k(x_a, y_a, psi_a)


@pytest.mark.slow
def test_the_ekf_window_error_moves_the_delayed_reference_outward_in_b_and_d(ekf_laps, track):
    """The mechanism of the delay xfail below: the vehicle places each reference through its
    estimate's motion since the basis state (paper §5A). In the low-μ corners B (R8, μ 0.7)
    and D (R10, μ 0.5) the tyres run at 0.65–0.78 of their linear stiffness at the peak, the
    EKF's linear model does not know it (mean β error at the peak −0.9° in B, +0.7° in D,
    set 1), and over the ~0.27 s round trip the reference moves outward, the way the car
    already runs wide. Measured, set 1, seed 1, paper delay, 27-tick window: mean shift B
    +0.023, D −0.021 m (max 0.083, 0.057 m); A, C, E, F, H within ±0.003 m; with a 3-tick
    window (the ~30 ms of --delay none) B +0.002, D −0.002 m."""
    _, traj = ekf_laps[(1, "paper")]
    idx = track.region_index(traj["s_m"])
    names = [r.name for r in track.regions]
    lead = int(round(1.27 * 100))  # L_ind / V_x = τ + Δt_Horizon ≈ 1.27 s at 100 Hz
    for lag, tol_corner, tol_rest in ((27, None, 0.005), (3, 0.004, 0.004)):
        k, e = reference_shift_m(traj, lag, lead)
        mean = {n: float(np.mean(e[idx[k] == i])) for i, n in enumerate(names)}
        for n in "ACEFH":
            assert abs(mean[n]) < tol_rest, (lag, n, mean[n])
        for n in "BD":
            m = idx == names.index(n)
            peak = traj["dy_m"][m][np.argmax(np.abs(traj["dy_m"][m]))]  # the car runs wide
            if tol_corner is None:
                assert np.sign(mean[n]) == np.sign(peak) and abs(mean[n]) > 0.015, (n, mean)
            else:
                assert abs(mean[n]) < tol_corner, (lag, n, mean[n])


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "Observation III, second half, on the EKF: set 1, seed 1, max |dY| with the paper's "
    "delay - without: B +0.051, D +0.059 m; seeds 1-5 +0.049..+0.059 m in D (sets 2-5 up "
    "to +0.088); srpt-actual <= 0.023 m anywhere. Cause shown: the EKF's relative-pose "
    "error over the round trip moves the reference outward in the low-mu corners (test "
    "above). It scales with the round trip (constant 0.10/0.20/0.27 s: D +0.025/+0.048/"
    "+0.064 m; srpt-actual at 0.27 s +0.007) and goes with the reference placed by the true "
    "motion since its basis (seeds 1-5: B +0.002..+0.010, D -0.003..+0.010 m; set 5 D "
    "+0.010). Not removable by a choice the paper admits: re-tuning Q by the paper's own "
    "procedure (srpt tune-q) removes it (B +0.005, D +0.019 after 80 iterations) but its "
    "converged optimum (J 0.0207 -> 0.0056) leaves beta errors of 12-24 deg, so which Q "
    "would be arbitrary; with mu 1 in B and D it shrinks to B +0.036, D +0.033 m"))
def test_delay_hardly_changes_srpt_on_the_ekf(ekf_laps):
    """Observation III, second half, srpt-ekf noise set 1: with the paper's delay ≈ without
    (region-wise max |ΔY| within SAME_TOL_M)."""
    delayed, prompt = ekf_laps[(1, "paper")][0], ekf_laps[(1, "none")][0]
    for name in "ABCDEFGH":
        assert delayed["regions"][name]["dy_max_m"] == pytest.approx(
            prompt["regions"][name]["dy_max_m"], abs=SAME_TOL_M), name


# --- 2. a reachable pose is reached --------------------------------------------------------
@pytest.mark.parametrize("ref", [(6.1, 0.5, 0.15), (6.1, 1.0, 0.3)])
def test_nmpc_reaches_a_reachable_pose(plant, nmpc, ref):
    """A fixed pose ~1 s ahead at V_Ref: the car passes through it about 1 s later.

    Measured at the closest approach: (6.1, 0.5, 0.15): 0.028 m, −1.2°, t = 1.07 s;
    (6.1, 1.0, 0.3): 0.072 m, −2.1°, t = 1.09 s (this one uses the full 20 °/s for
    ~40 % of the first second). Tolerances 0.2 m, 3.5°, t in [0.95, 1.25] s. The car
    slows as the fixed pose comes closer than a horizon (to 4.8 m/s by 1.5 s): the NMPC
    wants to be there at the end of its horizon, which a fixed pose makes ever nearer.
    """
    tr, statuses = closed_loop(plant, nmpc, lambda x: ref, 1.5)
    assert set(statuses) == {"ok"}
    dist = np.hypot(tr["x_m"] - ref[0], tr["y_m"] - ref[1])
    i = int(np.argmin(dist))
    assert dist[i] < 0.2
    assert abs(math.degrees(tr["yaw_rad"][i] - ref[2])) < 3.5
    assert 0.95 <= tr["t_s"][i] <= 1.25
    assert_limits(tr["steer_rate_radps"], tr["steer_rate_cmd_radps"], tr["accel_cmd_mps2"],
                  tr["speed_mps"])


# --- 3. it slows down where the steer-rate limit makes the path unreachable ----------------
class WavyPath:
    """y = A (1 − cos 2πx/λ): a slalom around y = A starting tangent to the car's heading.

    The reference is the path point one horizon at V_Ref of arc length ahead of the point
    nearest to the car, as the human model places D without delay (SPEC §7)."""

    def __init__(self, amplitude_m, wavelength_m, lookahead_m, length_m=120.0):
        self.a, self.k = amplitude_m, 2 * math.pi / wavelength_m
        self.x = np.linspace(0.0, length_m, 24001)
        self.y = amplitude_m * (1 - np.cos(self.k * self.x))
        self.yaw = np.arctan(amplitude_m * self.k * np.sin(self.k * self.x))
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(self.x),
                                                           np.diff(self.y)))])
        self.lookahead = lookahead_m

    def needed_steer_rate(self, wheelbase_m, speed_mps):
        """Kinematic peak steer rate to follow the path at ``speed``: l δ̇ = l κ' v, κ' ≈ A k³."""
        return wheelbase_m * self.a * self.k**3 * speed_mps

    def __call__(self, x):
        i = int(np.argmin(np.hypot(self.x - x[S.X], self.y - x[S.Y])))
        j = int(np.searchsorted(self.s, self.s[i] + self.lookahead))
        return float(self.x[j]), float(self.y[j]), float(self.yaw[j])


def test_nmpc_slows_down_when_the_steer_rate_limit_binds(plant, nmpc):
    """1 m slalom, sides 9 m apart (~1.5 s): 40 °/s needed at V_Ref; 18 m apart: 5 °/s.

    Measured over t ≥ 2 s: unreachable — min speed 4.74 m/s (1.37 below V_Ref; tolerance
    0.5), commanded steer rate at its limit 96 % of the time (tolerance 50 %); reachable —
    min speed V_Ref − 0.037 m/s (tolerance 0.1; the
    NMPC's model has no drag: a steady deficit of 0.028 m/s on a straight), the command
    at most 0.089 rad/s (0.25 of the limit; tolerance 0.5).
    """
    horizon_m = V_REF * nmpc.p.horizon_s
    wheelbase = plant.params.wheelbase_m
    tight = WavyPath(1.0, 18.0, horizon_m)
    loose = WavyPath(1.0, 36.0, horizon_m)
    assert tight.needed_steer_rate(wheelbase, V_REF) > 1.5 * STEER_RATE_MAX
    assert loose.needed_steer_rate(wheelbase, V_REF) < 0.5 * STEER_RATE_MAX

    tr, statuses = closed_loop(plant, nmpc, tight, 7.0)
    assert set(statuses) == {"ok"}
    late = tr["t_s"] >= 2.0
    assert np.min(tr["speed_mps"][late]) < V_REF - 0.5
    at_limit = np.abs(tr["steer_rate_cmd_radps"][late]) > STEER_RATE_MAX - 1e-4
    assert np.mean(at_limit) > 0.5
    assert_limits(tr["steer_rate_radps"], tr["steer_rate_cmd_radps"], tr["accel_cmd_mps2"],
                  tr["speed_mps"])

    tr, statuses = closed_loop(plant, nmpc, loose, 7.0)
    assert set(statuses) == {"ok"}
    late = tr["t_s"] >= 2.0
    assert np.min(tr["speed_mps"][late]) > V_REF - 0.1
    assert np.max(np.abs(tr["steer_rate_cmd_radps"][late])) < 0.5 * STEER_RATE_MAX
    assert_limits(tr["steer_rate_radps"], tr["steer_rate_cmd_radps"], tr["accel_cmd_mps2"],
                  tr["speed_mps"])


@pytest.mark.slow
def test_lap_speed_modulation(srpt_lap, track):
    """On the lap: V_Ref on the straight E; slower where the rate limit binds (B).

    B (R = 8 m with 3 m transitions) needs 39 °/s kinematically at V_Ref: measured min
    speed 0.957 V_Ref, the steer rate at its limit 29 % of the time (0.937 and 32 % with
    the unblocked NMPC), against 0.4 % below V_Ref on the straight E (mean 6.084 m/s; the
    NMPC's model has no drag); tolerances 3 % below V_Ref in B, 2 % in E.
    """
    _, traj = srpt_lap
    e = region_mask(track, traj, "E")
    assert np.mean(traj["speed_mps"][e]) == pytest.approx(V_REF, rel=0.02)
    b = region_mask(track, traj, "B")
    assert np.min(traj["speed_mps"][b]) < 0.97 * V_REF
    assert np.max(np.abs(traj["steer_cmd_rad"][b])) > STEER_RATE_MAX - 1e-6


@pytest.mark.slow
def test_lap_slows_down_in_the_slalom(srpt_lap, track):
    """SPEC §6 / paper Fig. 13: speed modulation "especially in region H", on the slalom
    itself (the last 10 m are left out: there the reference stops at the end of the track
    and the car brakes). The slalom's 14.25 m weaves need 45 °/s at V_Ref (issue 14).
    Measured: min speed 0.894 V_Ref, the steer rate at its limit 56 % of the time; the
    issue's bound 0.9 V_Ref."""
    _, traj = srpt_lap
    h = region_mask(track, traj, "H") & (traj["s_m"] < track.length_m - 10.0)
    assert np.min(traj["speed_mps"][h]) <= 0.9 * V_REF
    assert np.mean(np.abs(traj["steer_rate_radps"][h]) > STEER_RATE_MAX - 1e-3) > 0.3


# --- 4. global and relative reference poses ------------------------------------------------
def reference_frames(run_dir):
    """Frames of the reference poses the operator sent."""
    frames = []
    for rec in read_log(Path(run_dir) / "operator.log"):
        if rec[1] == "tx":
            msg = decode(rec[3])
            if isinstance(msg, ReferencePose):
                frames.append(msg.frame)
    return frames


@pytest.mark.slow
def test_global_and_relative_references_drive_alike(srpt_lap, out_dir, plant):
    """In srpt-actual the estimate is the actual pose, so the vehicle composes the relative
    reference onto the very pose the operator composed the global one onto: measured
    identical to the last bit in every region. Tolerance 1e-6 m (rounding only)."""
    glob, _ = srpt_lap
    rel, _ = lap(out_dir, plant, overrides=["operator.reference_frame=relative"])
    frames_g, frames_r = reference_frames(glob["run_dir"]), reference_frames(rel["run_dir"])
    assert len(frames_g) > 1500 and set(frames_g) == {"global"}  # measured 1629
    assert len(frames_r) == len(frames_g) and set(frames_r) == {"relative"}
    for s in (glob, rel):
        assert s["completed"]
        assert s["nmpc"]["unplaceable_references"] == 0 and s["nmpc"]["failures"] == 0
    for name, row in glob["regions"].items():
        for key in ("dy_max_m", "dy_rms_m"):
            assert rel["regions"][name][key] == pytest.approx(row[key], abs=1e-6), (name, key)


# --- 5. solver failures: fallback, then the safe stop ---------------------------------------
def test_solve_falls_back_then_asks_to_stop(nmpc, monkeypatch):
    fail = {"on": False}
    accept = Nmpc._accept

    def patched(self, *args, **kwargs):
        return False if fail["on"] else accept(self, *args, **kwargs)

    monkeypatch.setattr(Nmpc, "_accept", patched)
    x0 = nmpc_x0(initial_state(V_REF))
    ref = (6.1, 0.5, 0.15)
    state = NmpcState()
    for _ in range(3):
        state, res = nmpc.solve(state, x0, ref, V_REF, DT_NMPC)
        assert res.status == "ok" and state.failures == 0
    fail["on"] = True
    prev = state
    state, res = nmpc.solve(state, x0, ref, V_REF, DT_NMPC)
    assert res.status == "fallback" and state.failures == 1
    # the previous plan's input 20 ms on: linear between its first two 50 ms intervals
    frac = DT_NMPC / nmpc.p.dt_s
    expect = prev.w[:, 0] + frac * (prev.w[:, 1] - prev.w[:, 0])
    assert res.steer_rate_radps == pytest.approx(expect[0], abs=1e-12)
    assert res.accel_mps2 == pytest.approx(expect[1], abs=1e-12)
    assert np.all(np.isfinite(res.predicted))
    for n in range(2, nmpc.p.max_failures + 2):
        state, res = nmpc.solve(state, x0, ref, V_REF, DT_NMPC)
        assert state.failures == n
        assert res.status == ("stop" if n >= nmpc.p.max_failures else "fallback"), n
    fail["on"] = False
    state, res = nmpc.solve(state, x0, ref, V_REF, DT_NMPC)
    assert res.status == "ok" and state.failures == 0

    # a failure with no plan to fall back on: straight ahead, full braking
    fail["on"] = True
    state, res = nmpc.solve(NmpcState(), x0, ref, V_REF, DT_NMPC)
    assert res.status == "fallback" and state.failures == 1
    assert (res.steer_rate_radps, res.accel_mps2) == (0.0, nmpc.vp.accel_min_mps2)


def test_nmpc_from_above_the_speed_cap_brakes_without_failing(nmpc):
    """An estimate 5 % above V_Ref with a small side slip, as the EKF gives at the start
    with noise sets 2-5 (wheel speed read 5 % high): the speed bound follows a braking
    envelope, so every solve succeeds and the car slows down. With a bound of
    v̂_x - 3 m/s² × 50 ms at every node, the model could not meet it at the first node
    (v_y r adds to v̇_x) and all these solves failed."""
    # [x, y, ψ, v_x, v_y, r, δ]: the estimate at t = 20 ms of an srpt-ekf noise-set-5 lap
    x0 = np.array([0.1284, 0.0027, -1e-4, 1.05 * V_REF, 0.1337, -0.0082, 0.0104])
    state = NmpcState()
    for k in range(10):
        state, res = nmpc.solve(state, x0, (6.24, 0.002, 0.0), V_REF, DT_NMPC)
        assert res.status == "ok", k
        assert res.accel_mps2 < -0.5  # measured -3.0 (a_min) on every call
        assert np.all(state.z[3, 1:] <= 1.05 * V_REF + 1e-6)


def test_the_config_knows_the_qp_solvers_the_nmpc_has_options_for():
    from common.config import QP_SOLVERS
    from vehicle_side.nmpc import QP_OPTIONS

    assert set(QP_SOLVERS) == set(QP_OPTIONS) and NmpcParams().qp_solver in QP_SOLVERS


def test_kkt_check_accepts_the_optimum_and_rejects_wrong_answers():
    """The solve status check: a QP with an active bound and an active constraint, solved by
    the NMPC's QP solver, passes; a moved step, a flipped multiplier or a NaN fails."""
    H = ca.DM([[2.0, 0.5], [0.5, 1.0]])
    g = ca.DM([-4.0, 1.0])
    C = ca.DM([[1.0, 1.0]])
    lbx, ubx, lbc, ubc = ca.DM([-1.0, -0.5]), ca.DM([1.5, 2.0]), ca.DM([-ca.inf]), ca.DM([0.8])
    qp = ca.conic("t", NmpcParams().qp_solver, {"h": H.sparsity(), "a": C.sparsity()})
    sol = qp(h=H, g=g, a=C, lbx=lbx, ubx=ubx, lba=lbc, uba=ubc)
    x, lx, lc = sol["x"], sol["lam_x"], sol["lam_a"]
    assert float(lc[0]) > 0.1 and float(lx[1]) < -0.1  # C x at its upper, x₁ at its lower

    def check(x=x, lx=lx, lc=lc):
        return np.array(kkt_check(x, lx, lc, H, g, C, lbx, ubx, lbc, ubc)).ravel()

    def accepted(k):
        return np.isfinite(k[0]) and k[1] <= KKT_TOL and k[2] <= KKT_TOL and k[3] <= 0

    assert accepted(check())
    assert not accepted(check(x=x + ca.DM([1e-3, 0.0])))  # not stationary any more
    assert not accepted(check(x=x + ca.DM([0.0, -1e-3])))  # below its lower bound
    assert not accepted(check(lc=-lc))  # a multiplier of the wrong sign
    assert not accepted(check(lx=lx + ca.DM([0.3, 0.0])))  # a multiplier on a free variable
    assert not accepted(check(x=ca.DM([np.nan, float(x[1])])))


@pytest.mark.slow
def test_solver_failure_triggers_fallback_then_safe_stop(out_dir, plant, monkeypatch):
    """From the 250th QP on every solve "fails" (~5 s in, in A).

    Measured: failures from 4.96 s, the 5th at 5.04 s, the safe stop at 5.05 s, at rest
    (< 0.2 m/s) 3.39 s later (2 m/s² from 6.1 m/s is 3.1 s), |ΔY| ≤ 0.18 m meanwhile.
    """
    accept = Nmpc._accept
    calls = {"n": 0}

    def patched(self, *args, **kwargs):
        calls["n"] += 1
        return False if calls["n"] > 250 else accept(self, *args, **kwargs)

    monkeypatch.setattr(Nmpc, "_accept", patched)
    s, traj = lap(out_dir, plant, overrides=["vehicle.s_end_m=200", "vehicle.max_time_s=20",
                                             "vehicle.off_course_m=0"])
    events = json.loads((Path(s["run_dir"]) / "vehicle_result.json").read_text())["events"]
    kinds = [e[1] for e in events]
    assert kinds.count("safe_stop") == 1 and "resume" not in kinds
    i_stop = kinds.index("safe_stop")
    before = [e for e in events[:i_stop] if e[1] == "fallback"]
    # one event when the streak starts, one when it reaches max_failures (not one per solve)
    assert len(before) == 2 and str(NmpcParams().max_failures) in before[1][2]
    t_fb = [e[0] for e in before]
    assert t_fb[1] - t_fb[0] == (NmpcParams().max_failures - 1) * round(1e6 * DT_NMPC)
    assert kinds.count("fallback") == 2  # no event flood while the car stands
    t_stop_s = events[i_stop][0] / 1e6
    assert 0 < t_stop_s - t_fb[-1] / 1e6 <= 0.011  # the next 10 ms tick
    assert s["nmpc"]["failures"] > 0 and s["nmpc"]["stops"] >= 1 and s["safe_stops"] == 1
    assert not s["completed"] and s["accel_min_mps2"] >= -3.0
    after = traj["t_s"] >= t_stop_s
    assert np.all(traj["safe_stop"][after] == 1)
    still = after & (traj["speed_mps"] < 0.2)
    assert np.any(still)
    assert traj["t_s"][still][0] - t_stop_s < 5.0
    assert np.max(traj["speed_mps"][traj["t_s"] > traj["t_s"][still][0]]) < 0.2
    assert np.max(np.abs(traj["dy_m"][after])) < 2.0


# --- 6. determinism --------------------------------------------------------------------------
def test_same_seed_gives_identical_trajectory(out_dir, plant):
    runs = [lap(out_dir, plant, overrides=["vehicle.s_end_m=80"])[0] for _ in range(2)]
    a, b = (Path(r["run_dir"]) / "vehicle_traj.csv" for r in runs)
    assert a.read_bytes() == b.read_bytes()
    assert runs[0]["completed"] and runs[0]["nmpc"]["solves"] > 500


# --- 7. SRPT on the EKF's estimate ----------------------------------------------------------
@pytest.mark.slow
def test_srpt_on_the_ekf_estimate_with_noise_set_5(out_dir, plant):
    """srpt-ekf over A-D with the worst noise set: the estimate drives the car, the speed gain
    shows in the 0.3 s window (gainV 1.05: ≈ 0.05 · V · 0.3 s along), no resets.

    Measured (whole lap, seed 1): ΔY ≤ 0.42 m, mean speeds ~5.8 m/s (the car believes it is
    at V_Ref), window Δx ≈ 0.10 m, β error ≤ 2.4°.
    """
    s, traj = lap(out_dir, plant, mode="srpt-ekf", overrides=["vehicle.s_end_m=200",
                                                              "noise_set=5"])
    assert s["completed"] and s["noise_set"] == 5
    ekf = s["ekf"]
    assert ekf["resets"] == 0 and ekf["beta_err_max_deg"] < 4.0
    assert 0.06 < ekf["window_0p3s"]["dx_max_m"] < 0.15
    assert ekf["window_0p3s"]["dy_max_m"] < 0.10 and ekf["window_0p3s"]["dpsi_max_deg"] < 0.5
    assert s["dy_max_m"] < 0.6
    # the car drives on what it believes: 1.05 · v ≈ V_Ref on the straights
    straight = (traj["s_m"] > 70) & (traj["s_m"] < 75)
    assert np.mean(traj["speed_mps"][straight]) == pytest.approx(V_REF / 1.05, rel=0.02)
    assert np.max(np.abs(traj["est_x_m"] - traj["x_m"])) > 0.5  # x, y drift: unobservable


def test_move_blocking_holds_each_input_over_its_block_and_validates():
    """The plan's inputs are constant within each block of ``input_blocks``, the states and
    the speed bound stay on every node, and bad blocks are refused with the rule."""
    p = NmpcParams(input_blocks=(1, 1, 2, 2, 2, 3, 3, 3, 3))
    nmpc = Nmpc(p=p)
    x0 = nmpc_x0(initial_state(V_REF))
    state = NmpcState()
    for _ in range(3):
        state, res = nmpc.solve(state, x0, (6.1, 0.5, 0.15), V_REF, DT_NMPC)
        assert res.status == "ok"
    assert state.w.shape == (2, p.n_steps) and state.z.shape == (7, p.n_steps + 1)
    start = 0
    for n in p.blocks:
        block = state.w[:, start:start + n]
        assert np.all(block == block[:, :1])
        start += n
    assert np.all(state.z[3, 1:] <= V_REF + 1e-6)
    assert NmpcParams(input_blocks=()).blocks == (1,) * 20
    for bad in ((2,) * 9, (0, 20), (2.5,) * 8):
        with pytest.raises(ValueError, match="input_blocks"):
            NmpcParams(input_blocks=bad)
