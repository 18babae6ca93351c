"""Estimator safety: an EKF divergence monitor and a speed guard on the raw wheel speed.

Two independent layers below the NMPC (issue 13 item 5), both pure: their state is a
:class:`SafetyState` inside the stack's :class:`~vehicle_side.stack.StackState`, advanced
by :func:`monitor_update`, :func:`guard_observe` and :func:`guard_apply` with the limits of
:class:`SafetyLimits` (from ``[vehicle.safety]``, :class:`common.config.SafetyConfig`).

**Divergence monitor** (srpt-ekf only: the other modes have no estimator). Over a sliding
window of the last N updates (``nis_window_s``):

* NIS gate. The normalised innovation squared ε_k = ν_kᵀ S_k⁻¹ ν_k of a consistent filter
  is χ²(m) with m = 4 measurements, independent across k, so the window's sum is χ²(mN)
  (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and
  Navigation*, 2001, §5.4.2). If the innovations' real covariance is κ S, the sum over κ
  is χ²(mN). The gate on the window's mean NIS is ``κ · χ²_{mN}(1 − α) / N``
  (:func:`nis_gate`): a filter whose innovations are within κ times its own S passes
  with probability 1 − α per window.
* Wheel speed against the estimate: ``|mean(z_Vx − V̂_x)| > vx_gap_mps + vx_gap_rel ·
  |mean z_Vx|`` over the same window, a model-free check of the state the NMPC relies on
  most (the reading's noise, 0.083 m/s, averages to 0.012 m/s over 50 samples; its gain
  error, up to 5 %, is what ``vx_gap_rel`` allows).

Either gate latches a fault (one event, the reason with its numbers); the node's watchdog
then stops the car in lane for the rest of the run.

Why κ = 50 (measured on the paper's track, srpt-ekf, noise sets 1-5, delay none and
paper, seeds 1-3, 30 laps): this EKF is not consistent in the textbook sense — the mean
NIS per update is 5.1-15.0 (χ²(4): 4) and the 0.5 s window's mean reaches 73-103, at
t ≈ 8.7-9.1 s (the R = 8 m corner on μ = 0.7, where the real tyres leave the linear range
the EKF's model assumes) — against a κ = 1 gate of 6.2 (α = 10⁻⁶, N = 50). κ = 50 puts
the gate at 310, 3.0 times the worst normal window; on μ = 0.1 the window's mean passes
10⁴. The wheel-speed gate, 0.5 m/s + 5 % (0.81 m/s at V_Ref = 6.11 m/s), is 3× the
worst normal window (0.27 m/s, noise sets with the 1.05 gain).

The χ² quantile is Wilson and Hilferty's cube-root normal approximation, with the normal
quantile of the standard library (no scipy at run time: DESIGN, issue 12 item 7). Against
``scipy.stats.chi2.ppf`` at 1 − α = 1 − 10⁻⁶ it is 0.06 % high for mN = 200 (the default
window), 0.5 % for mN = 40 (tests): on the side of fewer false alarms.

**Speed guard** (every mode). It reads the raw wheel speed — the speed encoder's
reading in srpt-ekf (noise, gain error), the actual speed in lad and srpt-actual (whose
sensors are ideal) — never the estimate, and caps the acceleration demand (NMPC, speed
hold or safe stop alike) at ``gain · (limit − r̄)``, r̄ the mean of the readings over
``speed_guard_window_s``, limit = ``wheel_speed_gain_min · (speed_limit_ratio −
speed_guard_margin) · V_Ref``; once the cap has bound, the limit drops to the hold speed
``wheel_speed_gain_min · speed_guard_hold_ratio · V_Ref`` until the demand has stayed
under the cap for :data:`RELEASE_S` (hysteresis). A reading r = g v with g ≥
``wheel_speed_gain_min`` keeps the actual speed v ≤ r / g_min; a reading that is high
(the noise sets' g = 1.05) only makes the guard act sooner.

The guard must not act in normal laps, and the gain error squeezes it: there the NMPC
holds the *estimate*, which follows the reading, near V_Ref, so with g = 1.05 r̄ reaches
1.048 V_Ref (at the start, where the car is at V_Ref exactly; ~1.04 V_Ref later, the
EKF's V_x sitting 0.25 m/s under the reading). Measured on the 18 laps of noise sets 1,
2 and 5: a limit of 1.045 V_Ref with gain 8 s⁻¹ leaves the NMPC's demand uncapped by
≥ 0.116 m/s² in all of them; 1.0425 V_Ref caps one tick, 1.04 V_Ref 32 ticks. A reading
held at 1.045 V_Ref with g = 1 would let the encoder's noise (σ 0.083 m/s) carry the car
to 1.055 V_Ref (measured, estimate forced wrong): hence the lower hold speed, 1.02
V_Ref, once engaged, which normal laps never reach. A ``wheel_speed_gain_min`` below 1
(a reading that may read low) lowers both and would cap normal laps of the 1.05-gain
noise sets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import NamedTuple

from common.config import SafetyConfig
from vehicle_side.params import VehicleParams
from vehicle_side.sensors import N_MEAS

RELEASE_S = 0.5
"""The guard counts as released after this long without capping the demand, s."""


def chi2_quantile(p: float, dof: int) -> float:
    """χ²_dof quantile at probability ``p`` (Wilson-Hilferty: dof·(1 − c + z√c)³,
    c = 2/(9 dof), z the standard normal quantile), -.

    References
    ----------
    E. B. Wilson, M. M. Hilferty, "The distribution of chi-square", PNAS 17 (1931) 684.
    """
    if not 0.0 < p < 1.0 or dof < 1:
        raise ValueError(f"chi2_quantile needs 0 < p < 1 and dof ≥ 1, got {p!r}, {dof!r}")
    c = 2.0 / (9.0 * dof)
    return dof * max(0.0, 1.0 - c + NormalDist().inv_cdf(p) * math.sqrt(c)) ** 3


def nis_gate(window: int, n_meas: int, false_alarm: float, inflation: float) -> float:
    """Gate on the mean NIS over ``window`` updates: κ χ²_{mN}(1 − α) / N, -."""
    return inflation * chi2_quantile(1.0 - false_alarm, n_meas * window) / window


@dataclass(frozen=True)
class SafetyLimits:
    """The numbers the monitor and the guard compare against, derived once per run."""

    monitor: bool
    """The divergence monitor runs (srpt-ekf and ``[vehicle.safety] monitor``)."""
    window: int
    """Updates in the monitor's window, -."""
    nis_gate: float
    """Gate on the window's mean NIS, -."""
    vx_gap_mps: float
    vx_gap_rel: float
    guard: bool
    """The speed guard caps the demand (``[vehicle.safety] speed_guard``)."""
    guard_limit_mps: float
    """Below this the guard leaves the filtered wheel-speed reading free, m/s."""
    guard_hold_mps: float
    """Where it holds the reading once engaged, m/s."""
    guard_gain_1ps: float
    guard_window: int
    """Readings in the guard's moving mean, -."""
    bound_mps: float
    """The actual speed the guard keeps below (``speed_limit_ratio`` × V_Ref), m/s."""
    release_ticks: int
    """Ticks without capping after which the guard counts as released, -."""
    tick_s: float
    accel_min_mps2: float = VehicleParams.accel_min_mps2
    """a_min (paper eq. ``inputConstraints2``): the guard's cap is never below it, m/s²."""

    @classmethod
    def from_config(cls, cfg: SafetyConfig, v_ref_mps: float, tick_s: float,
                    with_ekf: bool, n_meas: int = N_MEAS,
                    accel_min_mps2: float = VehicleParams.accel_min_mps2) -> SafetyLimits:
        window = max(1, round(cfg.nis_window_s / tick_s))
        return cls(monitor=cfg.monitor and with_ekf, window=window,
                   nis_gate=nis_gate(window, n_meas, cfg.nis_false_alarm, cfg.nis_inflation),
                   vx_gap_mps=cfg.vx_gap_mps, vx_gap_rel=cfg.vx_gap_rel,
                   guard=cfg.speed_guard,
                   guard_limit_mps=cfg.wheel_speed_gain_min * v_ref_mps
                   * (cfg.speed_limit_ratio - cfg.speed_guard_margin),
                   guard_hold_mps=cfg.wheel_speed_gain_min * v_ref_mps
                   * cfg.speed_guard_hold_ratio,
                   guard_gain_1ps=cfg.speed_guard_gain_1ps,
                   guard_window=max(1, round(cfg.speed_guard_window_s / tick_s)),
                   bound_mps=cfg.speed_limit_ratio * v_ref_mps,
                   release_ticks=max(1, round(RELEASE_S / tick_s)), tick_s=tick_s,
                   accel_min_mps2=accel_min_mps2)


class MonitorState(NamedTuple):
    """The divergence monitor's window, its verdict (latched) and its statistics."""

    nis: tuple[float, ...] = ()
    """NIS of the last ``window`` updates."""
    gap: tuple[float, ...] = ()
    """Wheel-speed reading minus the updated V_x estimate, the same updates, m/s."""
    reading: tuple[float, ...] = ()
    """The wheel-speed readings of those updates, m/s."""
    sums: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Running sums of the three windows (updated, not re-summed, at 100 Hz)."""
    fault: str = ""
    """Why the estimate was judged diverged ("" while it is not); latched."""
    fault_t_us: int = -1
    nis_mean_max: float = 0.0
    """Largest window mean NIS so far (full windows only), -."""
    gap_max_mps: float = 0.0
    """Largest |window mean gap| so far, m/s."""
    gap_ratio_max: float = 0.0
    """Largest |window mean gap| / its gate so far, -."""


class GuardState(NamedTuple):
    """The speed guard's readings and its counters."""

    readings: tuple[float, ...] = ()
    """The last ``guard_window`` wheel-speed readings, m/s."""
    engaged: bool = False
    """The cap bound within the last ``release_ticks`` ticks."""
    idle_ticks: int = 0
    engagements: int = 0
    capped_ticks: int = 0
    reading_mean_max_mps: float = 0.0
    """Largest mean of a full window of readings so far, m/s."""
    headroom_min_mps2: float = math.inf
    """Smallest cap − demand so far (negative: the cap bound), m/s²."""


_new = tuple.__new__  # a NamedTuple from its fields in order, without _replace's cost (100 Hz)


class SafetyState(NamedTuple):
    monitor: MonitorState = MonitorState()
    guard: GuardState = GuardState()


def monitor_update(m: MonitorState, lim: SafetyLimits, t_us: int, nis: float,
                   reading_mps: float, vx_est_mps: float
                   ) -> tuple[MonitorState, tuple[str, str] | None]:
    """The monitor after one EKF update (NIS, wheel-speed reading, updated V̂_x); the
    ``("fallback", "estimator fault: " + reason)`` event when it trips (once: the fault
    latches; the event kinds are the wire format's, ``common.messages.Event``)."""
    if m.fault or not lim.monitor:
        return m, None
    n, gap = lim.window, reading_mps - vx_est_mps
    if len(m.nis) == n:  # full: the oldest update leaves the window and its sums
        w_nis, w_gap, w_read = m.nis[1:] + (nis,), m.gap[1:] + (gap,), m.reading[1:] + (
            reading_mps,)
        sums = (m.sums[0] + nis - m.nis[0], m.sums[1] + gap - m.gap[0],
                m.sums[2] + reading_mps - m.reading[0])
    else:
        w_nis, w_gap, w_read = m.nis + (nis,), m.gap + (gap,), m.reading + (reading_mps,)
        sums = (m.sums[0] + nis, m.sums[1] + gap, m.sums[2] + reading_mps)
    if len(w_nis) < n:
        return _new(MonitorState, (w_nis, w_gap, w_read, sums, "", -1, m.nis_mean_max,
                                   m.gap_max_mps, m.gap_ratio_max)), None
    nis_mean, gap_mean = sums[0] / n, sums[1] / n
    gap_gate = lim.vx_gap_mps + lim.vx_gap_rel * abs(sums[2] / n)
    fault = ""
    if not nis_mean <= lim.nis_gate:  # (a NaN NIS trips too)
        fault = (f"ekf_diverged: mean NIS {nis_mean:.4g} over {n * lim.tick_s:.2f} s > gate "
                 f"{lim.nis_gate:.4g}")
    elif not abs(gap_mean) <= gap_gate:
        fault = (f"ekf_diverged: wheel speed vs estimate {gap_mean:+.2f} m/s (mean over "
                 f"{n * lim.tick_s:.2f} s) > gate {gap_gate:.2f} m/s")
    new = _new(MonitorState, (w_nis, w_gap, w_read, sums, fault, t_us if fault else -1,
                              max(m.nis_mean_max, nis_mean),
                              max(m.gap_max_mps, abs(gap_mean)),
                              max(m.gap_ratio_max, abs(gap_mean) / gap_gate)))
    return new, (("fallback", f"estimator fault: {fault}") if fault else None)


def guard_observe(g: GuardState, lim: SafetyLimits, reading_mps: float) -> GuardState:
    """The guard after a new wheel-speed reading (a non-finite one is not a reading)."""
    if not math.isfinite(reading_mps):
        return g
    r = g.readings[1 - lim.guard_window:] + (reading_mps,)
    top = g.reading_mean_max_mps
    if len(r) == lim.guard_window:
        top = max(top, sum(r) / len(r))
    return _new(GuardState, (r, *g[1:5], top, g.headroom_min_mps2))


def guard_cap(g: GuardState, lim: SafetyLimits) -> float:
    """Ceiling on the acceleration demand, m/s² (inf until the window of readings is full,
    or off): gain × (limit − r̄), the limit the hold speed while engaged, and never below
    a_min: the car brakes no harder for the guard than it may. (A mean of fewer readings
    is noisier: at the start of a lap with the 1.05 gain, the first reading alone reaches
    1.068 V_Ref, measured.)"""
    if not lim.guard or len(g.readings) < lim.guard_window:
        return math.inf
    target = lim.guard_hold_mps if g.engaged else lim.guard_limit_mps
    return max(lim.guard_gain_1ps * (target - sum(g.readings) / len(g.readings)),
               lim.accel_min_mps2)


def guard_apply(g: GuardState, lim: SafetyLimits, accel_mps2: float
                ) -> tuple[float, GuardState, tuple[str, str] | None]:
    """(demand after the cap, the guard's new state, an event when it engages or is
    released)."""
    cap = guard_cap(g, lim)
    if cap - accel_mps2 < g.headroom_min_mps2:
        g = g._replace(headroom_min_mps2=cap - accel_mps2)
    if accel_mps2 <= cap:
        if not g.engaged:
            return accel_mps2, g, None
        idle = g.idle_ticks + 1
        if idle < lim.release_ticks:
            return accel_mps2, g._replace(idle_ticks=idle), None
        return accel_mps2, g._replace(engaged=False, idle_ticks=idle), (
            "info", f"speed guard released ({idle * lim.tick_s:.1f} s without capping)")
    event = None
    if not g.engaged:
        mean = sum(g.readings) / len(g.readings)
        event = ("fallback", f"speed guard: wheel speed {mean:.2f} m/s near its limit "
                                f"{lim.guard_limit_mps:.2f} m/s: acceleration demand "
                                f"{accel_mps2:.2f} capped at {cap:.2f} m/s², holding "
                                f"{lim.guard_hold_mps:.2f} m/s")
    return cap, g._replace(engaged=True, idle_ticks=0,
                           engagements=g.engagements + (not g.engaged),
                           capped_ticks=g.capped_ticks + 1), event


STANDSTILL_MPS = 0.1
"""|Mean wheel-speed reading| below which the car stands (:func:`stopped`), m/s."""


def stopped(g: GuardState) -> bool:
    """The car stands: the guard's mean reading is below :data:`STANDSTILL_MPS`."""
    return len(g.readings) > 0 and abs(sum(g.readings) / len(g.readings)) < STANDSTILL_MPS


def safety_summary(s: SafetyState, lim: SafetyLimits) -> dict:
    """The ``safety`` section of the run summary (statistics in SI units)."""
    m, g = s.monitor, s.guard
    return {
        "estimator_faults": int(bool(m.fault)),
        "monitor": {"active": lim.monitor, "fault": m.fault or None,
                    "fault_t_s": m.fault_t_us / 1e6 if m.fault else None,
                    "nis_gate": lim.nis_gate if lim.monitor else None,
                    "nis_window_mean_max": m.nis_mean_max if lim.monitor else None,
                    "vx_gap_window_max_mps": m.gap_max_mps if lim.monitor else None,
                    "vx_gap_ratio_max": m.gap_ratio_max if lim.monitor else None},
        "speed_guard": {"active": lim.guard, "limit_mps": lim.guard_limit_mps,
                        "hold_mps": lim.guard_hold_mps,
                        "bound_mps": lim.bound_mps, "engagements": g.engagements,
                        "capped_ticks": g.capped_ticks,
                        "reading_mean_max_mps": g.reading_mean_max_mps,
                        "headroom_min_mps2": g.headroom_min_mps2},
    }
