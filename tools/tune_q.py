"""Tuning of the EKF's process noise Q (paper §2 "Prediction noise", eq. ``costFmincon``).

The paper's procedure: one lap with actual states and zero-mean Gaussian measurements is
recorded; the EKF is replayed on it and the variances of the six observable states
[β, ψ̇, F_yF, F_yR, δ, V_x] are chosen to minimise

    J = W_pos · RMS(‖relative position error over 0.3 s‖) + W_head · RMS(|relative heading
        error over 0.3 s|),   W_pos = 1, W_head = 1e-2 (heading in rad)

(:func:`common.metrics.window_errors`). The paper used Matlab's fmincon; here
``scipy.optimize.minimize`` (Nelder–Mead) works on log10 of the standard deviations, which
keeps them positive and spans decades. Q of x, y, ψ stays at the paper's value (they are
unobservable, their noise "arbitrarily assigned").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize

from common.metrics import window_errors
from vehicle_side.ekf import Q_PAPER_STD, EkfParams, EkfState, ekf_input, step_10ms
from vehicle_side.ekf import X as EX
from vehicle_side.sensors import measure, noise_set

TUNED = (EX.BETA, EX.YAW_RATE, EX.FY_F, EX.FY_R, EX.STEER, EX.VX)
"""The states whose process noise is tuned, in the paper's order."""
W_POS, W_HEAD = 1.0, 1e-2
WINDOW_LAG = 30  # 0.3 s at 100 Hz


@dataclass(frozen=True)
class Recording:
    """A lap at 100 Hz: the true state rows, the inputs applied, the measurements."""

    truth: dict[str, np.ndarray]
    z: np.ndarray  # (n, 4): measurement taken at the end of step k (i.e. at row k + 1)


def record(traj: dict[str, np.ndarray], seed: int = 1) -> Recording:
    """Measurements with noise set 1 (Gaussian only) for a recorded trajectory."""
    rng = np.random.default_rng(seed)
    truth = np.column_stack([traj["ay_mps2"], traj["yaw_rate_radps"], traj["speed_mps"],
                             traj["steer_rad"]])
    # the a_y column of row k is the plant output at the end of step k; the others are the
    # state at the start of row k, so they are taken from row k + 1
    z_truth = np.column_stack([truth[:-1, 0], truth[1:, 1], truth[1:, 2], truth[1:, 3]])
    return Recording(traj, measure(z_truth, noise_set(1), rng))


def replay(rec: Recording, params: EkfParams) -> dict[str, np.ndarray]:
    """The EKF over the recording from the true initial state; estimated pose per row."""
    t = rec.truth
    x0 = np.zeros(len(EX))
    x0[EX.BETA], x0[EX.YAW_RATE], x0[EX.YAW] = t["beta_rad"][0], t["yaw_rate_radps"][0], \
        t["yaw_rad"][0]
    x0[EX.FY_F], x0[EX.FY_R] = t["fy_front_n"][0], t["fy_rear_n"][0]
    x0[EX.VX], x0[EX.X], x0[EX.Y], x0[EX.STEER] = t["speed_mps"][0], t["x_m"][0], \
        t["y_m"][0], t["steer_rad"][0]
    state = EkfState.initial(x0, params)
    n = len(rec.z)
    est = np.empty((n + 1, 3))
    est[0] = x0[[EX.X, EX.Y, EX.YAW]]
    for k in range(n):
        u = ekf_input(t["steer_rate_radps"][k], t["accel_cmd_mps2"][k])
        state, _ = step_10ms(state, u, rec.z[k], params)
        est[k + 1] = state.x[[EX.X, EX.Y, EX.YAW]]
    return {"x_m": est[:, 0], "y_m": est[:, 1], "yaw_rad": est[:, 2]}


def cost(rec: Recording, params: EkfParams) -> float:
    """J of eq. ``costFmincon`` for the EKF with ``params`` on the recording."""
    e = replay(rec, params)
    t = rec.truth
    dx, dy, dpsi = window_errors(t["x_m"], t["y_m"], t["yaw_rad"], e["x_m"], e["y_m"],
                                 e["yaw_rad"], WINDOW_LAG)
    if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(dpsi))):
        return math.inf
    return float(W_POS * np.sqrt(np.mean(dx * dx + dy * dy))
                 + W_HEAD * np.sqrt(np.mean(dpsi * dpsi)))


def with_std(params: EkfParams, std6) -> EkfParams:
    """``params`` with the six tuned standard deviations (Q = std² / 10, eq. processCovariance)."""
    q = list(params.q_diag)
    for i, s in zip(TUNED, std6, strict=True):
        q[i] = float(s) ** 2 / 10.0
    return replace(params, q_diag=tuple(q))


def tune(rec: Recording, start_std=None, maxiter: int = 80) -> dict:
    """Minimise J over log10 of the six standard deviations; returns both Q and both J."""
    base = EkfParams.from_noise(noise_set(1))
    paper_std = np.array([Q_PAPER_STD[i] for i in TUNED])
    start = paper_std if start_std is None else np.asarray(start_std, dtype=float)

    def objective(log_std):
        return cost(rec, with_std(base, 10.0 ** log_std))

    res = minimize(objective, np.log10(start), method="Nelder-Mead",
                   options={"maxiter": maxiter, "xatol": 0.02, "fatol": 1e-6})
    tuned = 10.0 ** res.x
    return {
        "states": [EX(i).name for i in TUNED],
        "paper_std": paper_std.tolist(),
        "start_std": start.tolist(),
        "tuned_std": tuned.tolist(),
        "q_diag": list(with_std(base, tuned).q_diag),  # the run config's vehicle.ekf.q_diag
        "J_paper": cost(rec, with_std(base, paper_std)),
        "J_start": objective(np.log10(start)),
        "J_tuned": float(res.fun),
        "evaluations": int(res.nfev),
        "converged": bool(res.success),
    }
