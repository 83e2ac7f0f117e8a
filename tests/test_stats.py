"""Binomial statistics: Clopper–Pearson against independent computations, outward rounding,
the scenario bound, and the two certification modes (fixed β, target probability)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.optimize
import scipy.stats

from certify.bounds.stats import (
    ConfidenceInterval,
    beta_for_probability,
    bound_for_beta,
    clopper_pearson,
    delta_from_confidence,
    realizations_needed,
    round_outward,
    scenario_violation,
)

PAPER_CONFIDENCE = 1 - 1e-10


def cp_by_root_finding(k: int, n: int, delta: float) -> tuple[float, float]:
    """Independent Clopper–Pearson: solve the binomial tail equations in log space."""
    lo = 0.0
    if k > 0:
        f = lambda p: scipy.stats.binom.logsf(k - 1, n, p) - math.log(delta / 2)  # noqa: E731
        lo = scipy.optimize.brentq(f, 1e-300, k / n, xtol=1e-300, rtol=1e-15, maxiter=500)
    hi = 1.0
    if k < n:
        g = lambda p: scipy.stats.binom.logcdf(k, n, p) - math.log(delta / 2)  # noqa: E731
        hi = scipy.optimize.brentq(g, k / n, 1.0, xtol=1e-300, rtol=1e-15, maxiter=500)
    return lo, hi


def test_delta_is_read_from_the_written_decimal():
    assert delta_from_confidence(0.9999999999) == 1e-10
    assert delta_from_confidence(0.95) == pytest.approx(0.05, rel=1e-15)
    with pytest.raises(ValueError):
        delta_from_confidence(1.0)
    with pytest.raises(ValueError):
        delta_from_confidence(float("nan"))


@pytest.mark.parametrize("n", [1, 7, 1000, 10**6])
@pytest.mark.parametrize("confidence", [0.95, PAPER_CONFIDENCE])
def test_edges_have_the_closed_form(n, confidence):
    half = delta_from_confidence(confidence) / 2
    ci0 = clopper_pearson(0, n, confidence)
    assert ci0.lo == 0.0
    assert ci0.hi == pytest.approx(1 - half ** (1 / n), rel=1e-9)
    # definition: P(Bin(n, hi) ≤ 0) = (1 − hi)^n = δ/2 (up to the float spacing of hi near 1)
    assert n * math.log1p(-ci0.hi) == pytest.approx(math.log(half), rel=1e-5)
    cin = clopper_pearson(n, n, confidence)
    assert cin.hi == 1.0
    assert cin.lo == pytest.approx(half ** (1 / n), rel=1e-12)


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (10, 10), (37, 200), (990, 1000)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.999])
def test_matches_scipy_binomtest_exact(k, n, confidence):
    ref = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    ci = clopper_pearson(k, n, confidence)
    assert ci.lo == pytest.approx(ref.low, rel=1e-9, abs=1e-15)
    assert ci.hi == pytest.approx(ref.high, rel=1e-9, abs=1e-15)


@pytest.mark.parametrize(
    "k,n", [(990050, 10**6), (5, 100), (1, 10**6), (999999, 10**6), (500, 1000), (3, 7)]
)
@pytest.mark.parametrize("delta", [1e-10, 1e-15])
def test_matches_root_finding_at_tiny_delta(k, n, delta):
    ci = clopper_pearson(k, n, 1 - delta)
    # 1 − delta is a rounded float; the implementation reads back the decimal, so compare with
    # the δ it actually used
    used = delta_from_confidence(1 - delta)
    lo_ref, hi_ref = cp_by_root_finding(k, n, used)
    assert ci.lo == pytest.approx(lo_ref, rel=1e-11)
    assert ci.hi == pytest.approx(hi_ref, rel=1e-11)


def test_interval_shrinks_with_n_and_contains_the_estimate():
    widths = []
    for n in (10**3, 10**4, 10**5, 10**6):
        k = int(0.99 * n)
        ci = clopper_pearson(k, n, PAPER_CONFIDENCE)
        assert ci.lo < k / n < ci.hi
        widths.append(ci.hi - ci.lo)
    assert all(a > b for a, b in itertools.pairwise(widths))


def test_paper_count_gives_an_interval_of_the_normal_width():
    """10⁶ realizations, 990 050 successes, confidence 1 − 10⁻¹⁰ (paper, Sec. V)."""
    n, k = 10**6, 990050
    ci = clopper_pearson(k, n, PAPER_CONFIDENCE)
    p = k / n
    z = scipy.stats.norm.isf(0.5e-10)  # hand check: width ≈ 2 z sqrt(p(1−p)/n)
    assert ci.hi - ci.lo == pytest.approx(2 * z * math.sqrt(p * (1 - p) / n), rel=0.01)
    assert ci.lo < p < ci.hi
    r = round_outward(ci, 4)
    assert r.lo <= ci.lo and r.hi >= ci.hi
    assert round(r.lo, 4) == r.lo and round(r.hi, 4) == r.hi


def test_paper_interval_is_an_exact_interval_for_a_count_near_990050():
    """The paper's [0.9894, 0.9907] is the outward-rounded Clopper–Pearson interval of a count
    within a few tens of 990 050. At exactly 990 050 the exact interval is
    [0.98939…, 0.99068…] (it rounds to [0.9893, 0.9907]); the symmetric normal-approximation
    interval there is [0.98941, 0.99069], which is what rounds to the paper's numbers."""
    n = 10**6
    paper = (0.9894, 0.9907)
    ks = [
        k
        for k in range(989950, 990151)
        if (lambda r: (r.lo, r.hi))(round_outward(clopper_pearson(k, n, PAPER_CONFIDENCE), 4))
        == paper
    ]
    assert ks, "no count reproduces the paper's interval"
    assert ks == list(range(ks[0], ks[-1] + 1))  # one contiguous range of counts
    assert abs((ks[0] + ks[-1]) / 2 - 990050) < 50
    p, z = 0.99005, scipy.stats.norm.isf(0.5e-10)
    half_width = z * math.sqrt(p * (1 - p) / n)
    wald = ConfidenceInterval(p - half_width, p + half_width)
    assert wald.lo <= 0.98941 and wald.hi >= 0.99069
    r = round_outward(wald, 4)
    assert (r.lo, r.hi) == paper


def test_round_outward_contains_and_is_exact():
    rng = np.random.default_rng(3)
    for _ in range(200):
        lo, hi = np.sort(rng.uniform(0, 1, 2))
        ci = ConfidenceInterval(float(lo), float(hi))
        for d in (0, 2, 4, 7):
            r = round_outward(ci, d)
            assert r.lo <= ci.lo and r.hi >= ci.hi
            assert r.hi - r.lo <= ci.hi - ci.lo + 2 * 10.0**-d + 1e-15
    assert round_outward(ConfidenceInterval(0.5, 0.75), 2) == ConfidenceInterval(0.5, 0.75)
    r = round_outward(ConfidenceInterval(0.98939373, 0.99067859), 4)
    assert (r.lo, r.hi) == (0.9893, 0.9907)


def test_scenario_violation():
    S, delta = 10**6, 1e-10
    eps1 = scenario_violation(S, 1 - delta, support=1)
    assert eps1 == pytest.approx(1 - delta ** (1 / S), rel=1e-9)
    assert eps1 == pytest.approx(math.log(1 / delta) / S, rel=1e-4)  # ≈ 2.3·10⁻⁵
    eps2 = scenario_violation(S, 1 - delta, support=2)
    assert scipy.stats.binom.cdf(1, S, eps2) == pytest.approx(delta, rel=1e-8)
    assert eps2 > eps1


def test_scenario_violation_covers_by_simulation():
    """P^S(V > ε) = δ for the max of S uniforms, V = 1 − max (support 1): check the rate."""
    S, delta, reps = 50, 0.2, 4000
    eps = scenario_violation(S, 1 - delta)
    V = 1 - np.random.default_rng(0).uniform(size=(reps, S)).max(axis=1)
    rate = np.mean(V > eps)
    assert abs(rate - delta) < 4 * math.sqrt(delta * (1 - delta) / reps)


def synthetic_T(S: int, n: int, seed: int) -> np.ndarray:
    return np.abs(np.random.default_rng(seed).standard_normal((S, n, 20))).max(axis=2)


def test_bound_for_beta_counts_by_hand():
    T = np.array([[1.0, 2.0], [3.0, 0.5], [0.2, 0.1], [2.5, 2.5]])
    b = bound_for_beta(T, [2.5, 2.0], 0.95)
    # rows: (1 ≤ 2.5, 2 ≤ 2) ok; (3 > 2.5) no; ok; (2.5 ok, 2.5 > 2) no
    assert b.successes == 2 and b.estimate == 0.5
    assert [d.successes for d in b.per_dimension] == [3, 3]
    assert b.interval == clopper_pearson(2, 4, 0.95)
    assert b.scenario_beta == (3.0, 2.5)
    assert b.per_dimension[0].interval == clopper_pearson(3, 4, 0.95)
    scalar = bound_for_beta(T, 2.5, 0.95)
    assert scalar.beta == (2.5, 2.5) and scalar.successes == 3
    with pytest.raises(ValueError):
        bound_for_beta(T, [1.0], 0.95)
    with pytest.raises(ValueError):
        bound_for_beta(T, [1.0, -1.0], 0.95)


def test_bound_is_monotone_in_beta_and_has_contract_keys():
    T = synthetic_T(5000, 2, 1)
    prev = -1
    for beta in np.linspace(1.5, 4.5, 13):
        b = bound_for_beta(T, beta, PAPER_CONFIDENCE)
        assert b.successes >= prev
        prev = b.successes
    assert len(b.per_dimension) == 2 and b.realizations == 5000
    assert all(d.successes >= b.successes for d in b.per_dimension)
    assert str(b.successes) in b.method and str(b.realizations) in b.method
    assert b.scenario_lower_bound == 1 - scenario_violation(5000, PAPER_CONFIDENCE, 2)
    rounded = round_outward(b.interval, 4)
    assert rounded.lo <= b.interval.lo and rounded.hi >= b.interval.hi


def test_beta_for_probability_is_the_smallest_certified_beta():
    T = synthetic_T(20000, 2, 2)
    p, conf = 0.95, 1 - 1e-6
    res = beta_for_probability(T, p, conf)
    assert res.reachable and res.beta is not None and res.bound is not None
    assert res.bound.interval.lo >= p
    U = np.sort(T.max(axis=1))
    assert res.beta in U
    below = U[U < res.beta]
    assert bound_for_beta(T, below[-1], conf).interval.lo < p  # next smaller β fails
    k = res.bound.successes
    assert clopper_pearson(k - 1, len(T), conf).lo < p <= clopper_pearson(k, len(T), conf).lo


def test_beta_for_probability_out_of_reach():
    T = synthetic_T(100, 2, 3)
    res = beta_for_probability(T, 0.99, PAPER_CONFIDENCE)
    assert not res.reachable and res.beta is None and res.bound is None
    assert res.max_certifiable == clopper_pearson(100, 100, PAPER_CONFIDENCE).lo < 0.99
    S = res.realizations_needed
    assert clopper_pearson(S, S, PAPER_CONFIDENCE).lo >= 0.99
    assert clopper_pearson(S - 1, S - 1, PAPER_CONFIDENCE).lo < 0.99
    assert S == realizations_needed(0.99, PAPER_CONFIDENCE)
    assert "out of reach" in res.message


def test_beta_for_probability_covers_by_simulation():
    """β read off the same sample still certifies: P(F(β) ≥ p) ≥ 1 − δ/2 (uniform U: F(β)=β)."""
    rng = np.random.default_rng(4)
    S, p, conf, reps = 300, 0.9, 0.8, 600
    hits = 0
    for _ in range(reps):
        res = beta_for_probability(rng.uniform(size=(S, 1)), p, conf)
        hits += res.beta >= p
    target = 1 - (1 - conf) / 2
    assert hits / reps >= target - 4 * math.sqrt(target * (1 - target) / reps)
