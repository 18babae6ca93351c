"""Tests of netem.models and netem.presets: distributions, loss, impairments, traces, configs."""

from __future__ import annotations

import bisect
import csv
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from netem.distributions import Gev, Normal, Pareto, Uniform
from netem.models import (
    DelayConfig,
    DuplicateConfig,
    LinkConfig,
    LinkModel,
    LossConfig,
    RateConfig,
    ReorderConfig,
)
from netem.presets import (
    PRESETS,
    link_pair_config,
    link_pair_from_dict,
    link_pair_to_dict,
    load_link_pair,
)

PACKAGED = Path(__file__).resolve().parents[1] / "netem" / "data" / "cicv5g"
URBAN = PACKAGED / "urban_n78_v20_run01.csv"
"""The measured 5G trace as shipped with the package (a copy of shared/data/cicv5g)."""
SHARED_URBAN = Path(__file__).resolve().parents[2] / "shared" / "data" / "cicv5g" / URBAN.name
needs_shared = pytest.mark.skipif(not SHARED_URBAN.is_file(),
                                  reason=f"shared data missing: {SHARED_URBAN}")
PAPER = {"model": "gev", "shape": 0.29, "loc_s": 0.200, "scale_s": 0.009,
         "low_s": 0.169, "high_s": 0.300}


def link(delay=None, **parts) -> LinkConfig:
    return LinkConfig(delay=DelayConfig(**(delay or {})), **parts)


def delays(cfg: LinkConfig, n: int, seed: int = 0, dt_s: float = 1 / 30):
    """First-copy delays of n messages sent every dt_s (cfg must not lose messages)."""
    m = LinkModel(cfg, np.random.default_rng(seed))
    return np.array([m.transmit(i * dt_s, 100)[0] for i in range(n)]), m


def truncated_cdf(dist, lo: float, hi: float):
    f_lo, f_hi = dist.cdf(lo), dist.cdf(hi)
    return lambda x: np.clip((dist.cdf(x) - f_lo) / (f_hi - f_lo), 0.0, 1.0)


# --- delay distributions against scipy -----------------------------------------------------

GEV = stats.genextreme(c=-0.29, loc=0.200, scale=0.009)
KS_CASES = {
    "gev": ({"model": "gev", "shape": 0.29, "loc_s": 0.2, "scale_s": 0.009}, GEV.cdf),
    "gev_paper": (PAPER, truncated_cdf(GEV, 0.169, 0.300)),
    "gev_neg_shape": ({"model": "gev", "shape": -0.2, "loc_s": 0.1, "scale_s": 0.01},
                      stats.genextreme(c=0.2, loc=0.1, scale=0.01).cdf),
    "uniform": ({"model": "uniform", "low_s": 0.02, "high_s": 0.08},
                stats.uniform(loc=0.02, scale=0.06).cdf),
    "normal": ({"model": "normal", "mean_s": 0.05, "std_s": 0.01},
               truncated_cdf(stats.norm(0.05, 0.01), 0.01, np.inf)),
    "normal_cut_at_0": ({"model": "normal", "mean_s": 0.02, "std_s": 0.015},  # 9 % cut off
                        truncated_cdf(stats.norm(0.02, 0.015), 0.0, np.inf)),
    "pareto": ({"model": "pareto", "shape": 3.0, "scale_s": 0.01, "loc_s": 0.02},
               stats.pareto(3.0, loc=0.02, scale=0.01).cdf),
    "pareto_cut": ({"model": "pareto", "shape": 1.5, "scale_s": 0.01, "loc_s": 0.02,
                    "high_s": 0.06}, truncated_cdf(stats.pareto(1.5, loc=0.02, scale=0.01),
                                                   0.03, 0.06)),
}


@pytest.mark.parametrize("name", list(KS_CASES))
def test_delay_distribution_matches_scipy(name):
    d, cdf = KS_CASES[name]
    # a seed per case: KS is invariant under the monotone ppf, so one seed would give one p
    x, m = delays(link(d), 5000, seed=list(KS_CASES).index(name))
    assert stats.kstest(x, cdf).pvalue > 0.01
    assert x.min() >= m.min_delay_s
    if "high_s" in d:
        assert x.max() <= d["high_s"]


def test_lower_bounds_are_the_support_or_window_minimum():
    assert LinkModel(link(KS_CASES["gev"][0]), np.random.default_rng(0)).min_delay_s == (
        pytest.approx(0.2 - 0.009 / 0.29, abs=1e-15))
    bounds = {"gev_paper": 0.169, "gev_neg_shape": 0.0, "uniform": 0.02, "normal": 0.01,
              "normal_cut_at_0": 0.0, "pareto": 0.03, "pareto_cut": 0.03}
    for name, lo in bounds.items():
        m = LinkModel(link(KS_CASES[name][0]), np.random.default_rng(0))
        assert m.min_delay_s == pytest.approx(lo, abs=1e-15), name


def test_constant_delay_is_exact():
    x, m = delays(link({"model": "constant", "value_s": 0.06}), 100)
    assert np.all(x == 0.06) and m.min_delay_s == 0.06


def test_draws_are_inverse_cdf_of_one_uniform_each():
    x, _ = delays(link(KS_CASES["gev"][0]), 20, seed=3)
    np.testing.assert_allclose(x, GEV.ppf(np.random.default_rng(3).random(20)), rtol=1e-14)


@pytest.mark.parametrize("xi", [0.29, 0.0, -0.2, 0.5, 1e-12])
def test_closed_form_gev_is_scipys(xi):
    ours, ref = Gev(xi, 0.2, 0.009), stats.genextreme(c=-xi, loc=0.2, scale=0.009)
    q = np.concatenate([np.random.default_rng(5).random(5000), [1e-300, 0.5, 1 - 1e-16]])
    np.testing.assert_allclose([ours.ppf(v) for v in q], ref.ppf(q), rtol=1e-12)
    assert ours.ppf(0.0) == ref.ppf(0.0) and ours.ppf(1.0) == ref.ppf(1.0)  # the endpoints
    assert ours.support() == pytest.approx(tuple(ref.support()), rel=1e-15)
    x = ref.ppf(np.linspace(1e-6, 1 - 1e-6, 501))
    np.testing.assert_allclose([ours.cdf(v) for v in x], ref.cdf(x), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("ours, ref", [
    (Uniform(0.02, 0.08), stats.uniform(loc=0.02, scale=0.06)),
    (Normal(0.05, 0.01), stats.norm(0.05, 0.01)),
    (Pareto(1.5, 0.01, 0.02), stats.pareto(1.5, loc=0.02, scale=0.01)),
], ids=["uniform", "normal", "pareto"])
def test_closed_form_distributions_are_scipys(ours, ref):
    q = np.concatenate([np.random.default_rng(6).random(5000), [1e-12, 0.5, 1 - 1e-12]])
    np.testing.assert_allclose([ours.ppf(v) for v in q], ref.ppf(q), rtol=1e-12)
    assert ours.ppf(0.0) == ref.ppf(0.0) and ours.ppf(1.0) == ref.ppf(1.0)
    assert ours.support() == tuple(ref.support())
    x = ref.ppf(np.linspace(1e-6, 1 - 1e-6, 501))
    np.testing.assert_allclose([ours.cdf(v) for v in x], ref.cdf(x), rtol=1e-12, atol=1e-15)


def test_link_model_imports_no_scipy():
    import subprocess
    import sys

    code = "import netem.models, sys; print('scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1]).stdout
    assert out.strip() == "False"


def test_documented_draw_streams_delay_then_loss_reorder_duplicate_children():
    cfg = link({"model": "uniform", "low_s": 0.01, "high_s": 0.02},
               loss=LossConfig(model="bernoulli", p=0.3),
               reorder=ReorderConfig(prob=0.5, extra_delay_s=0.1),
               duplicate=DuplicateConfig(prob=0.5, extra_delay_s=0.05))
    m = LinkModel(cfg, np.random.default_rng(11))
    delay = np.random.default_rng(11)
    loss, reorder, dup = delay.spawn(3)
    for i in range(500):  # a lost message draws in every stream too
        u_loss, u_delay, u_reorder, u_dup = (g.random() for g in (loss, delay, reorder, dup))
        d = 0.01 + 0.01 * u_delay + (0.1 if u_reorder < 0.5 else 0.0)
        expect = [] if u_loss < 0.3 else [d] + ([d + 0.05] if u_dup < 0.5 else [])
        np.testing.assert_allclose(m.transmit(i / 30, 200), expect, rtol=1e-13)


GEV_DELAY = {"model": "gev", "shape": 0.29, "loc_s": 0.2, "scale_s": 0.009, "low_s": 0.169,
             "high_s": 0.3}


def _pattern(cfg: LinkConfig, n: int = 400, seed: int = 3) -> tuple[list[float], str]:
    """(the first copy's delay of each delivered message, lost/kept per message)."""
    m = LinkModel(cfg, np.random.default_rng(seed))
    out = [m.transmit(i / 30, 200) for i in range(n)]
    return [d[0] for d in out if d], "".join("x" if not d else "." for d in out)


@pytest.mark.parametrize("loss", [LossConfig(), LossConfig(model="bernoulli", p=0.0),
                                  LossConfig(model="gilbert_elliott", p_good_to_bad=0.0,
                                             p_bad_to_good=1.0, loss_good=0.0)],
                         ids=["none", "bernoulli p=0", "gilbert-elliott, never lossy"])
def test_the_loss_model_does_not_move_the_delays(loss):
    """Common random numbers: a loss model that loses nothing leaves every delay as it is,
    and so do reordering and duplication (their own streams)."""
    plain, _ = _pattern(link(GEV_DELAY))
    delays, kept = _pattern(link(GEV_DELAY, loss=loss,
                                 duplicate=DuplicateConfig(prob=0.3, extra_delay_s=0.01)))
    assert set(kept) == {"."} and delays == plain


def test_the_delay_model_does_not_move_the_losses():
    loss = LossConfig(model="bernoulli", p=0.3)
    patterns = {_pattern(link(delay, loss=loss, duplicate=dup))[1]
                for delay in (GEV_DELAY, {"model": "constant", "value_s": 0.06},
                              {"model": "uniform", "low_s": 0.01, "high_s": 0.02})
                for dup in (DuplicateConfig(), DuplicateConfig(prob=0.5))}
    assert len(patterns) == 1 and 0.2 < next(iter(patterns)).count("x") / 400 < 0.4


# --- the paper preset (SPEC §1) ---------------------------------------------------------------


def test_paper_preset_truncated_gev():
    down, up = link_pair_config("paper")
    n = 20000
    x, m = delays(down, n, seed=2024)
    lo, hi = 0.169, 0.300
    assert x.min() >= lo and x.max() <= hi
    mass = GEV.cdf(hi) - GEV.cdf(lo)
    # expected truncated moments and median, numerically from scipy
    mean_t = GEV.expect(lambda v: v, lb=lo, ub=hi, conditional=True)
    std_t = math.sqrt(GEV.expect(lambda v: (v - mean_t) ** 2, lb=lo, ub=hi, conditional=True))
    median_t = GEV.ppf(GEV.cdf(lo) + 0.5 * mass)
    assert GEV.mean() == pytest.approx(0.2088, abs=1e-4)  # SPEC: untruncated mean 208.8 ms
    assert 0.207 < mean_t < GEV.mean()  # truncation of the upper tail lowers the mean
    assert x.mean() == pytest.approx(mean_t, abs=4 * std_t / math.sqrt(n))  # 4 standard errors
    se_median = 1 / (2 * GEV.pdf(median_t) * math.sqrt(n))
    assert np.median(x) == pytest.approx(median_t, abs=4 * se_median)
    assert median_t == pytest.approx(0.2035, abs=2e-4)  # SPEC median 203.5 ms, barely moved
    # fraction of draws rejected ≈ P(X > 0.3) = 0.694 % (SPEC: 0.7 %), binomial 4 sigma
    redrawn = m.stats()["redrawn"]
    frac = redrawn / (n + redrawn)
    assert frac == pytest.approx(1 - mass, abs=4 * math.sqrt(mass * (1 - mass) / (n + redrawn)))
    assert 1 - mass == pytest.approx(0.007, abs=0.0007)
    assert (m.min_delay_s, LinkModel(up, np.random.default_rng(0)).min_delay_s) == (0.169, 0.06)


def test_none_preset_is_zero_delay_with_zero_lookahead():
    for cfg in link_pair_config("none"):
        x, m = delays(cfg, 50)
        assert np.all(x == 0.0) and m.min_delay_s == 0.0


# --- loss ---------------------------------------------------------------------------------------


def ge_run(loss: LossConfig, n: int, seed: int) -> np.ndarray:
    m = LinkModel(LinkConfig(loss=loss), np.random.default_rng(seed))
    return np.array([not m.transmit(i * 0.01, 10) for i in range(n)])


def markov_sigma(p_gb: float, p_bg: float, lg: float, lb: float, n: int) -> float:
    """Standard error of the loss rate: state part with the chain's correlation time
    (1 + λ)/(1 − λ), λ = 1 − p_gb − p_bg, plus the per-message Bernoulli part."""
    pi_b = p_gb / (p_gb + p_bg)
    lam = 1 - p_gb - p_bg
    rate = (1 - pi_b) * lg + pi_b * lb
    var = pi_b * (1 - pi_b) * (lb - lg) ** 2 * (1 + lam) / (1 - lam) + rate * (1 - rate)
    return math.sqrt(var / n)


@pytest.mark.parametrize("lg, lb", [(0.0, 1.0), (0.01, 0.7)])
def test_gilbert_elliott_loss_rate_matches_closed_form(lg, lb):
    loss = LossConfig(model="gilbert_elliott", p_good_to_bad=0.02, p_bad_to_good=0.25,
                      loss_good=lg, loss_bad=lb)
    n = 200_000
    lost = ge_run(loss, n, seed=5)
    expect = (0.25 * lg + 0.02 * lb) / 0.27
    assert loss.stationary_loss_rate() == pytest.approx(expect, rel=1e-12)
    assert lost.mean() == pytest.approx(expect, abs=4 * markov_sigma(0.02, 0.25, lg, lb, n))


def test_gilbert_elliott_mean_burst_length():
    lost = ge_run(LossConfig(model="gilbert_elliott", p_good_to_bad=0.02, p_bad_to_good=0.25),
                  200_000, seed=6)
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    # geometric with mean 1/p_bg = 4, std sqrt(1 − p)/p; 4 standard errors
    assert bursts.mean() == pytest.approx(4.0, abs=4 * math.sqrt(0.75) / 0.25 / math.sqrt(
        len(bursts)))
    assert len(bursts) > 3000


def test_bernoulli_loss_rate_and_counters():
    m = LinkModel(LinkConfig(loss=LossConfig(model="bernoulli", p=0.1)), np.random.default_rng(1))
    n = 20000
    got = sum(bool(m.transmit(i * 0.01, 10)) for i in range(n))
    s = m.stats()
    assert s["dropped_loss"] == n - got and s["sent"] == n and s["delivered"] == got
    assert s["dropped_loss"] / n == pytest.approx(0.1, abs=4 * math.sqrt(0.09 / n))
    assert LossConfig(model="bernoulli", p=0.1).stationary_loss_rate() == 0.1
    assert LossConfig().stationary_loss_rate() == 0.0


# --- duplication, reordering, rate limit ----------------------------------------------------


def test_duplication_rate_and_extra_delay():
    cfg = link({"model": "uniform", "low_s": 0.05, "high_s": 0.06},
               duplicate=DuplicateConfig(prob=0.05, extra_delay_s=0.004))
    m = LinkModel(cfg, np.random.default_rng(2))
    n = 20000
    outs = [m.transmit(i / 30, 100) for i in range(n)]
    dups = [o for o in outs if len(o) == 2]
    assert all(len(o) in (1, 2) for o in outs)
    assert len(dups) / n == pytest.approx(0.05, abs=4 * math.sqrt(0.05 * 0.95 / n))
    assert all(b - a == pytest.approx(0.004, abs=1e-15) for a, b in dups)
    assert m.stats()["duplicated"] == len(dups) and m.stats()["delivered"] == n + len(dups)


def test_reordering_lets_later_messages_overtake():
    cfg = link({"model": "constant", "value_s": 0.05},
               reorder=ReorderConfig(prob=0.1, extra_delay_s=0.2))
    m = LinkModel(cfg, np.random.default_rng(3))
    n = 5000
    t = np.arange(n) / 30
    arrival = np.array([ti + m.transmit(ti, 100)[0] for ti in t])
    late = arrival - t > 0.1
    assert late.mean() == pytest.approx(0.1, abs=4 * math.sqrt(0.09 / n))
    assert m.stats()["reordered"] == late.sum()
    overtaken = np.flatnonzero(arrival[:-1] > arrival[1:])  # the next message arrived first
    # exactly the held messages whose successor was not held (0.2 s > the 1/30 s gap)
    assert np.array_equal(overtaken, np.flatnonzero(late[:-1] & ~late[1:]))
    assert len(overtaken) > 400


def test_rate_limit_spaces_back_to_back_messages_and_drops_on_overflow():
    rate = RateConfig(bytes_per_s=10_000.0, queue_limit_bytes=1500)  # 500 B take 0.05 s
    m = LinkModel(link({"model": "constant", "value_s": 0.02}, rate=rate),
                  np.random.default_rng(0))
    out = [m.transmit(0.0, 500) for _ in range(5)]
    assert out[3] == [] and out[4] == []  # backlog 1500 B + 500 B > 1500 B
    np.testing.assert_allclose([o[0] for o in out[:3]], [0.07, 0.12, 0.17], rtol=1e-12)
    assert m.stats()["dropped_queue"] == 2
    # once the queue has drained a message sees only its own transmission time
    assert m.transmit(1.0, 500) == [pytest.approx(0.07, rel=1e-12)]
    # sending exactly at the link rate never queues up
    m2 = LinkModel(link({"model": "constant", "value_s": 0.0}, rate=rate),
                   np.random.default_rng(0))
    assert all(m2.transmit(i * 0.05, 500) == [pytest.approx(0.05, abs=1e-12)]
               for i in range(1000))
    assert m2.stats()["dropped_queue"] == 0


# --- properties: lower bound, counters, determinism ------------------------------------------


@pytest.fixture(scope="module")
def tiny_trace(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("trace") / "tiny.csv"
    p.write_text("t_send_s,rtt_ms,owd_s\n0.0,10,0.5\n1.0,20,0.25\n2.0,40,0.125\n")
    return p


DELAYS = [d for d, _ in KS_CASES.values()] + [{"model": "constant", "value_s": 0.03}]
LOSSES = [LossConfig(), LossConfig(model="bernoulli", p=0.3),
          LossConfig(model="gilbert_elliott", p_good_to_bad=0.2, p_bad_to_good=0.3,
                     loss_good=0.05, loss_bad=0.8)]
prob_delay = dict(prob=st.floats(0, 1), extra_delay_s=st.floats(0, 0.5))


@settings(max_examples=80, deadline=None)
@given(delay=st.sampled_from(DELAYS + ["trace"]), loss=st.sampled_from(LOSSES),
       dup=st.builds(DuplicateConfig, **prob_delay),
       reo=st.one_of(st.just(ReorderConfig()),  # a message it reorders is held > 0 s
                     st.builds(ReorderConfig, prob=st.floats(0, 1),
                               extra_delay_s=st.floats(1e-6, 0.5))),
       rate=st.one_of(st.just(RateConfig()), st.builds(
           RateConfig, bytes_per_s=st.floats(1e3, 1e6), queue_limit_bytes=st.integers(0, 5000))),
       msgs=st.lists(st.tuples(st.floats(0, 0.1), st.integers(0, 3000)), min_size=1,
                     max_size=40),
       seed=st.integers(0, 2**32 - 1))
def test_every_delay_is_at_least_min_delay(tiny_trace, delay, loss, dup, reo, rate, msgs, seed):
    if delay == "trace":
        delay = {"model": "trace", "path": str(tiny_trace), "offset_s": 0.01}
    cfg = link(delay, loss=loss, duplicate=dup, reorder=reo, rate=rate)
    m = LinkModel(cfg, np.random.default_rng(seed))
    t = 0.0
    for dt, size in msgs:
        t += dt
        out = m.transmit(t, size)
        assert len(out) <= 2 and all(d >= m.min_delay_s for d in out)
        assert len(out) < 2 or out[1] >= out[0]
    s = m.stats()
    assert s["sent"] == len(msgs)
    assert s["delivered"] == s["sent"] - s["dropped_loss"] - s["dropped_queue"] + s["duplicated"]
    assert s["delivered"] == 0 or s["delay_s"]["min"] >= m.min_delay_s


def run_lossy(seed: int):
    down, _ = link_pair_config("lossy")
    cfg = LinkConfig(delay=down.delay, loss=down.loss, duplicate=down.duplicate,
                     reorder=ReorderConfig(prob=0.1, extra_delay_s=0.05),
                     rate=RateConfig(bytes_per_s=50_000.0, queue_limit_bytes=4000))
    m = LinkModel(cfg, np.random.default_rng(seed))
    return [m.transmit(i / 30, 1200 + 37 * (i % 7)) for i in range(2000)], m.stats()


def test_same_seed_same_outputs_other_seed_differs():
    a, sa = run_lossy(42)
    b, sb = run_lossy(42)
    c, _ = run_lossy(43)
    assert a == b and sa == sb  # bit-identical floats
    assert a != c


# --- trace replay ----------------------------------------------------------------------------


def trace_link(path, **kw) -> LinkModel:
    cfg = LinkConfig.from_dict({"delay": {"model": "trace", "path": str(path), **kw}})
    return LinkModel(cfg, np.random.default_rng(0))


def test_trace_lookup_loop_and_hold(tiny_trace):
    m = trace_link(tiny_trace)  # rtt 10, 20, 40 ms at 0, 1, 2 s; period 3 s; one way = half
    got = [m.transmit(t, 10)[0] for t in (0.0, 0.5, 1.0, 2.9, 3.0, 4.5, -0.5, 300.0)]
    np.testing.assert_allclose(got, [0.005, 0.005, 0.01, 0.02, 0.005, 0.01, 0.02, 0.005],
                               rtol=1e-12)
    hold = trace_link(tiny_trace, loop=False, scale=2.0, offset_s=0.1)
    got = [hold.transmit(t, 10)[0] for t in (-1.0, 1.5, 50.0)]
    np.testing.assert_allclose(got, [0.11, 0.12, 0.14], rtol=1e-12)
    assert hold.min_delay_s == pytest.approx(0.11, rel=1e-12)
    seconds = trace_link(tiny_trace, column="owd_s", one_way_fraction=1.0)
    assert seconds.transmit(2.0, 10) == [0.125] and seconds.min_delay_s == 0.125


def test_trace_replays_the_urban_cicv5g_file():
    with URBAN.open() as f:
        rows = [(float(r["t_send_s"]), float(r["rtt_ms"])) for r in csv.DictReader(f)]
    times = [r[0] for r in rows]
    m = trace_link(URBAN, offset_s=0.18)
    assert m.min_delay_s == pytest.approx(11 * 0.5e-3 + 0.18, rel=1e-12)
    assert m.transmit(0.0, 100) == [pytest.approx(26 * 0.5e-3 + 0.18, rel=1e-12)]
    assert m.transmit(0.06, 100) == [pytest.approx(21 * 0.5e-3 + 0.18, rel=1e-12)]
    for t in np.random.default_rng(9).uniform(0, 359.5, 200):
        expect = rows[bisect.bisect_right(times, t) - 1][1] * 0.5e-3 + 0.18
        assert m.transmit(t, 100) == [pytest.approx(expect, rel=1e-12)]
    period = times[-1] + 0.055  # last sample time + the median gap
    for t in (0.0, 0.06, 0.2, 100.03):  # looping: one period later gives the same sample
        assert m.transmit(t + period, 100) == m.transmit(t, 100)
        assert m.transmit(t + 3 * period, 100) == m.transmit(t, 100)


def test_trace_paths_resolve_and_missing_file_raises(tiny_trace, tmp_path, monkeypatch):
    rel = DelayConfig.from_dict({"model": "trace", "path": "tiny.csv"}, base_dir=tiny_trace.parent)
    assert Path(rel.path) == tiny_trace.resolve()
    monkeypatch.setenv("SRPT_SHARED_DATA", str(tiny_trace.parent))
    env = DelayConfig.from_dict({"model": "trace", "path": "${SRPT_SHARED_DATA}/tiny.csv"})
    assert env == rel
    monkeypatch.chdir(tiny_trace.parent)
    assert DelayConfig.from_dict({"model": "trace", "path": "../" + tiny_trace.parent.name
                                  + "/tiny.csv"}) == rel
    with pytest.raises(FileNotFoundError, match="gone.csv"):
        DelayConfig.from_dict({"model": "trace", "path": "gone.csv"}, base_dir=tmp_path)
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "gone.csv")):
        LinkModel(link({"model": "trace", "path": str(tmp_path / "gone.csv")}),
                  np.random.default_rng(0))


@needs_shared
def test_shared_data_path_relative_to_repository(monkeypatch):
    monkeypatch.delenv("SRPT_SHARED_DATA", raising=False)
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    d = DelayConfig.from_dict({"model": "trace", "path": "../shared/data/cicv5g/" + URBAN.name})
    assert d == DelayConfig.from_dict(
        {"model": "trace", "path": "${SRPT_SHARED_DATA}/cicv5g/" + URBAN.name})


# --- configuration -------------------------------------------------------------------------------

GEV_OK = {"model": "gev", "shape": 0.29, "loc_s": 0.2, "scale_s": 0.009}
BAD_CONFIGS = [
    ({"downlink": {"delay": {**GEV_OK, "scale_s": -1.0}}}, r"downlink\.delay\.scale_s must be > 0"),
    ({"downlink": {"delay": {**GEV_OK, "scale_s": None}}}, r"downlink\.delay\.scale_s is required"),
    ({"uplink": {"loss": {"model": "bernoulli", "p": 1.5}}},
     r"uplink\.loss\.p must be in \[0, 1\]"),
    ({"downlink": {"delay": {"model": "warp"}}}, r"downlink\.delay\.model must be one of"),
    ({"downlink": {"delay": {"model": "constant", "value_s": 0.1, "shape": 1.0}}},
     r"downlink\.delay\.shape is not a parameter of the delay model 'constant'"),
    ({"downlink": {"delay": {"model": "constant", "valu_s": 0.1}}},
     r"downlink\.delay\.valu_s is not a parameter of the delay model 'constant' "
     r"\(expected one of \['model', 'value_s'\]\)"),
    ({"downlink": {"duplicate": {"p": 0.1}}},
     r"downlink\.duplicate\.p is not a known key \(expected one of \['prob', 'extra_delay_s'\]"),
    ({"downlink": {"delay": {**GEV_OK, "low_s": 0.29, "high_s": 0.30}}},
     r"downlink\.delay\.low_s, high_s: the window \[0\.29, 0\.3\] s holds 0\.00"),
    ({"downlink": {"delay": {**GEV_OK, "low_s": 0.3, "high_s": 0.2}}},
     r"downlink\.delay\.high_s must be > low_s"),
    ({"uplink": {"delay": {"model": "normal", "mean_s": 0.1, "std_s": 0.0}}},
     r"uplink\.delay\.std_s must be > 0"),
    ({"uplink": {"delay": {"model": "uniform", "low_s": 0.1, "high_s": math.inf}}},
     r"uplink\.delay\.high_s must be finite"),
    ({"uplink": {"delay": {"model": "pareto", "shape": 0.0, "scale_s": 0.01}}},
     r"uplink\.delay\.shape must be > 0"),
    ({"uplink": {"delay": {"model": "constant", "value_s": "fast"}}},
     r"uplink\.delay\.value_s must be a number"),
    ({"uplink": {"delay": {"model": "constant", "value_s": True}}},
     r"uplink\.delay\.value_s must be a number"),
    ({"uplink": {"delay": {"model": "constant", "value_s": math.nan}}},
     r"uplink\.delay\.value_s must be finite"),
    ({"uplink": {"delay": {"model": "constant", "value_s": -0.01}}},
     r"uplink\.delay\.value_s must be >= 0"),
    ({"downlink": {"loss": {"model": "gilbert_elliott", "p_good_to_bad": 0.1}}},
     r"downlink\.loss\.p_bad_to_good is required"),
    ({"downlink": {"loss": {"model": "none", "p": 0.1}}},
     r"downlink\.loss\.p is not a parameter of the loss model 'none'"),
    ({"uplink": {"rate": {"bytes_per_s": 1000, "queue_limit_bytes": 1.5}}},
     r"uplink\.rate\.queue_limit_bytes must be an integer"),
    ({"uplink": {"rate": {"queue_limit_bytes": 100}}},
     r"uplink\.rate\.queue_limit_bytes must be 0 when bytes_per_s = 0"),
    ({"uplink": {"rate": {"bytes_per_s": -5}}}, r"uplink\.rate\.bytes_per_s must be >= 0"),
    ({"uplink": {"duplicate": {"prob": -0.1}}}, r"uplink\.duplicate\.prob must be in \[0, 1\]"),
    ({"uplink": {"reorder": {"extra_delay_s": -1}}},
     r"uplink\.reorder\.extra_delay_s must be in \[0, MAX_DELAY_S = 600\] s"),
    ({"downlink": {"delay": {"model": "constant", "value_s": 1e12}}},  # ran ahead for ever
     r"downlink\.delay\.value_s must be <= MAX_DELAY_S = 600 s"),
    ({"downlink": {"delay": {**GEV_OK, "high_s": 1e4}}},
     r"downlink\.delay\.high_s must be <= MAX_DELAY_S = 600 s"),
    ({"downlink": {"delay": {**GEV_OK, "loc_s": 1e6}}},
     r"downlink\.delay\.low_s, high_s: the window \[1e\+06, 600\] s holds 0 of"),
    ({"uplink": {"jitter": {}}}, r"uplink\.jitter is not a link table"),
    ({"uplink": {"delay": 0.06}}, r"uplink\.delay must be a table"),
    ({"sideways": {}}, r"sideways is not a link direction"),
    ({"downlink": 3}, r"downlink must be a table"),
    ({"uplink": {"delay": {"model": "constant"}}},  # it has a default, but it is required
     r"uplink\.delay\.value_s is required by the delay model 'constant'"),
    ({"uplink": {"delay": {}}}, r"uplink\.delay\.value_s is required"),
    ({"uplink": {"reorder": {"prob": 0.5}}},  # held for nothing: nothing overtakes it
     r"uplink\.reorder\.extra_delay_s must be > 0 when prob > 0"),
    # a Gumbel far above the window's low end (its CDF at 0 s underflows) is fine: no error
]


@pytest.mark.parametrize("d, msg", BAD_CONFIGS, ids=[m for _, m in BAD_CONFIGS])
def test_config_errors_name_the_field(d, msg):
    with pytest.raises(ValueError, match="^" + msg):
        link_pair_config(d)


def test_trace_config_errors_name_the_field(tiny_trace):
    base = {"model": "trace", "path": str(tiny_trace)}
    for extra, msg in [({"column": "owd_ms"}, r"downlink\.delay\.column 'owd_ms' is not in"),
                       ({"column": "owd"}, r"downlink\.delay\.column must be a column name"),
                       ({"column": "t_send_s"}, r"downlink\.delay\.column must be a column "
                                                r"name ending in _ms or _s \(not the time"),
                       ({"one_way_fraction": 0.0}, r"downlink\.delay\.one_way_fraction must be"),
                       ({"loop": 1}, r"downlink\.delay\.loop must be true or false"),
                       ({"offset_s": -0.01}, r"downlink\.delay\.offset_s: the smallest trace "
                                             r"delay is -0\.005 s"),
                       ({"offset_s": 601.0}, r"downlink\.delay\.scale, offset_s: the largest "
                                             r"trace delay is 601\.\d+ s \(> MAX_DELAY_S")]:
        with pytest.raises(ValueError, match="^" + msg):
            link_pair_config({"downlink": {"delay": {**base, **extra}}})


def test_a_trace_that_is_not_numbers_names_its_file_and_row(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_send_s,rtt_ms\n0,abc\n1,x\n")
    with pytest.raises(ValueError, match=r"^downlink\.delay\.path: .*bad\.csv: could not "
                                         r"convert string 'abc'.* row 0"):
        link_pair_config({"downlink": {"delay": {"model": "trace", "path": str(bad)}}})


def test_toml_file_loading_and_errors(tiny_trace, tmp_path):
    f = tmp_path / "one_way.toml"
    f.write_text(f'[downlink.delay]\nmodel = "trace"\npath = "{tiny_trace.name}"\n')
    (tmp_path / tiny_trace.name).write_bytes(tiny_trace.read_bytes())
    down, up = link_pair_config(f)  # a trace path relative to the file's folder
    assert Path(down.delay.path) == (tmp_path / tiny_trace.name).resolve()
    assert up == LinkConfig() and link_pair_config(str(f)) == (down, up)
    bad = tmp_path / "bad.toml"
    bad.write_text('[uplink.loss]\nmodel = "bernoulli"\np = 2.0\n')
    with pytest.raises(ValueError, match=r"bad\.toml: uplink\.loss\.p must be in"):
        load_link_pair(bad)
    with pytest.raises(FileNotFoundError):
        link_pair_config(tmp_path / "absent.toml")
    gone = tmp_path / "gone.toml"
    gone.write_text('[uplink.delay]\nmodel = "trace"\npath = "gone.csv"\n')
    with pytest.raises(FileNotFoundError, match=r"gone\.toml: uplink\.delay\.path: delay "
                                                r"trace not found: .*gone\.csv"):
        link_pair_config(gone)
    with pytest.raises(ValueError, match="unknown link preset 'papr'"):
        link_pair_config("papr")


def test_presets_round_trip_and_are_read_only():
    names = ["none", "paper", "lossy"] + (["urban5g"] if URBAN.is_file() else [])
    for name in names:
        down, up = link_pair_config(name)
        assert link_pair_from_dict(link_pair_to_dict(down, up)) == (down, up), name
        assert LinkConfig.from_dict(down.to_dict()) == down
    assert link_pair_config("paper") == PRESETS["paper"]
    with pytest.raises(TypeError):
        PRESETS["mine"] = PRESETS["none"]  # type: ignore[index]
    lossy_down, lossy_up = link_pair_config("lossy")
    assert lossy_down.loss.stationary_loss_rate() == pytest.approx(
        (0.25 * 0.001 + 0.02 * 0.9) / 0.27)
    assert lossy_up.loss.p == 0.01 and lossy_up.delay.value_s == 0.06


def test_urban5g_example_lookahead():
    down, up = (LinkModel(c, np.random.default_rng(0)) for c in link_pair_config("urban5g"))
    assert down.min_delay_s == pytest.approx(0.1855) and up.min_delay_s == pytest.approx(0.0155)


def test_extreme_parameters_give_numbers_not_overflows():
    """The closed forms stay finite where exp() would overflow: the GEV's CDF far below its
    location (a Gumbel 800 scales above the window's low end; ξ > 0 just above its lower
    end) and the Pareto's quantile near 1 for a tiny shape (then +inf: redrawn)."""
    assert Gev(0.0, 0.2, 0.00025).cdf(0.0) == 0.0
    assert Gev(0.01, 1.0, 0.009).cdf(0.100001) == 0.0
    assert Pareto(0.02, 0.01, 0.05).ppf(1 - 1e-7) == math.inf
    down, _ = link_pair_config({"downlink": {"delay": {"model": "gev", "shape": 0.0,
                                                       "loc_s": 0.2, "scale_s": 0.00025}}})
    x, m = delays(down, 200)
    assert 0.19 < x.min() and x.max() < 0.21 and m.min_delay_s == 0.0
