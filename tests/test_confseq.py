"""The beta-mixture confidence sequence against independent computations and by simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.stats

from certify.bounds import confseq
from certify.bounds.confseq import confidence_sequence, decide, log_mixture, lower_end
from certify.bounds.stats import clopper_pearson


def log_mixture_quad(k: int, n: int, p0: float) -> float:
    """log M⁺_n(p₀) by direct numerical integration of the mixture of likelihood ratios.

    M⁺ = ∫_{p₀}^1 (q/p₀)^k ((1−q)/(1−p₀))^(n−k) dq / (1 − p₀); the integrand is scaled by its
    maximum over [p₀, 1] (at max(p₀, k/n)) so quad sees numbers of order one.
    """
    f = n - k

    def log_lr(q: float) -> float:
        return k * math.log(q / p0) + (f * math.log((1 - q) / (1 - p0)) if f else 0.0)

    mode = max(p0, k / n)
    top = log_lr(mode) if mode < 1 else k * math.log(1 / p0)
    width = math.sqrt(max(mode * (1 - mode), 1.0 / n) / n)
    pts = [q for q in (mode - 8 * width, mode, mode + 8 * width) if p0 < q < 1]
    val, _ = scipy.integrate.quad(
        lambda q: math.exp(log_lr(q) - top),
        p0,
        1.0,
        points=pts or None,
        limit=500,
        epsabs=0.0,
        epsrel=1e-12,
    )
    return top + math.log(val) - math.log1p(-p0)


@pytest.mark.parametrize(
    "k,n,p0",
    [
        (7, 10, 0.3),
        (0, 25, 0.2),
        (25, 25, 0.8),
        (480, 500, 0.9),
        (2970, 3000, 0.97),
        (1, 2000, 1e-4),
        (1500, 3000, 0.45),
        (3000, 3000, 0.995),
    ],
)
def test_closed_form_equals_numerical_integration(k, n, p0):
    expected = log_mixture_quad(k, n, p0)
    assert float(log_mixture(k, n, p0)) == pytest.approx(expected, abs=1e-8)
    assert confseq.log_mixture_scalar(k, n, p0) == pytest.approx(expected, abs=1e-8)


@pytest.mark.parametrize("k,n,delta", [(9, 10, 0.05), (290, 300, 1e-3), (1940, 2000, 1e-6)])
def test_lower_end_is_the_root_found_by_brute_force(k, n, delta):
    """Bisection on the quad-integrated mixture gives the same end; ours is not above it."""
    level = math.log(2 / delta)
    a, b = 1e-12, k / (n + 1)  # quad-based h is > 0 at a and < 0 at b
    assert log_mixture_quad(k, n, a) > level > log_mixture_quad(k, n, b)
    for _ in range(60):
        mid = 0.5 * (a + b)
        a, b = (mid, b) if log_mixture_quad(k, n, mid) >= level else (a, mid)
    ours = lower_end(k, n, delta / 2)
    assert ours == pytest.approx(a, rel=1e-9)
    assert float(log_mixture(k, n, ours)) >= level  # conservative: the reported end is rejected


def test_rejection_region_is_an_interval_below_the_end():
    """h = log M⁺ decreases below k/(n+1) and never reaches the level above the end."""
    k, n, alpha = 930, 1000, 1e-4
    lo = lower_end(k, n, alpha)
    grid = np.linspace(1e-6, 1 - 1e-9, 20001)
    h = log_mixture(k, n, grid)
    below = grid < k / (n + 1)
    assert np.all(np.diff(h[below]) < 0)
    assert np.all(h[grid > lo] < -math.log(alpha))
    assert np.all(h[grid < lo] >= -math.log(alpha))


def test_edges_and_mirror_symmetry():
    assert confidence_sequence(0, 0, 0.99).to_list() == [0.0, 1.0]
    assert confidence_sequence(0, 50, 0.99).lo == 0.0
    assert confidence_sequence(50, 50, 0.99).hi == 1.0
    for k, n in ((3, 40), (37, 40), (999, 1000)):
        a, b = confidence_sequence(k, n, 0.999), confidence_sequence(n - k, n, 0.999)
        assert a.lo == pytest.approx(1 - b.hi, abs=1e-15)
        assert a.lo <= k / n <= a.hi
    # k = n: M⁺ has the closed form (1 − p^(n+1)) / ((n+1)(1 − p) pⁿ); its root is the end
    n, alpha = 200, 1e-6
    lo = lower_end(n, n, alpha)
    closed = math.log1p(-(lo ** (n + 1))) - math.log(n + 1) - math.log1p(-lo) - n * math.log(lo)
    assert closed == pytest.approx(-math.log(alpha), abs=1e-9)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="0 ≤ k ≤ n"):
        confidence_sequence(5, 4, 0.99)
    with pytest.raises(ValueError, match="1 − 2/e"):
        confidence_sequence(1, 4, 0.2)
    with pytest.raises(ValueError, match="alpha"):
        lower_end(1, 4, 0.5)
    with pytest.raises(ValueError, match="probability interval"):
        decide(0.9, 0.8, 0.5)


def test_decide():
    assert decide(0.98, 0.99, 0.98) == "pass"
    assert decide(0.90, 0.979, 0.98) == "fail"
    assert decide(0.97, 0.99, 0.98) == "continue"


def test_width_against_clopper_pearson_at_the_papers_size():
    """The price of anytime validity at n = 10⁶, δ = 10⁻¹⁰: between 1× and 1.3× the CP width."""
    n, k, conf = 10**6, 990_050, 1 - 1e-10
    cs, cp = confidence_sequence(k, n, conf), clopper_pearson(k, n, conf)
    ratio = (cs.hi - cs.lo) / (cp.hi - cp.lo)
    assert 1.0 < ratio <= 1.3
    assert cs.lo < cp.lo and cs.hi > cp.hi


# --------------------------------------------------------------------------------------------
# coverage by simulation: Bernoulli streams of known p, stopped by the rule


def stopped_streams(
    p: float, gate: float, delta: float, streams: int, n_max: int, every: int, seed: int
):
    """(stopping n, k at that n) of each stream under the CS rule, vectorized over streams.

    The rule stops at the first boundary where the CS decides the gate; the mixture's
    screen ``log M⁺(k, n, gate) ≥ log(2/δ)`` (pass) / mirrored (fail) is that event.
    """
    rng = np.random.default_rng(seed)
    x = rng.random((streams, n_max)) < p
    ns = np.arange(every, n_max + 1, every)
    ks = np.cumsum(x, axis=1)[:, ns - 1]
    level = math.log(2 / delta)
    decided = (log_mixture(ks, ns, gate) >= level) | (log_mixture(ns - ks, ns, 1 - gate) >= level)
    at_cap = decided[:, -1].copy()
    decided[:, -1] = True  # the cap
    j = np.argmax(decided, axis=1)
    return ns[j], ks[np.arange(streams), j], ns, ks, at_cap


@pytest.mark.parametrize(
    "delta,gate,stopping",
    [
        (1e-2, 0.9, "rarely"),  # gate = p: the rule stops only where the CS excludes p
        (1e-3, 0.9, "rarely"),
        (1e-2, 0.87, "mostly"),  # gate below p: most streams pass early
        (1e-3, 0.87, "mostly"),
    ],
)
def test_interval_at_the_stopping_time_covers_p(delta, gate, stopping):
    p, every = 0.9, 25
    n_stop, k_stop, ns, ks, at_cap = stopped_streams(p, gate, delta, 1500, 2500, every, seed=7)
    stopped = np.flatnonzero(n_stop < ns[-1])
    capped = np.flatnonzero(n_stop == ns[-1])
    misses = 0
    for i in stopped:  # the production CS and decision agree with the screen at τ and before
        n, k = int(n_stop[i]), int(k_stop[i])
        ci = confidence_sequence(k, n, 1 - delta)
        assert decide(ci.lo, ci.hi, gate) != "continue"
        if n > ns[0]:
            prev = confidence_sequence(int(ks[i, n // every - 2]), n - every, 1 - delta)
            assert decide(prev.lo, prev.hi, gate) == "continue"
        misses += p not in ci
    for i in capped:  # at the cap: decided there or not, as the screen says
        if gate == p and not at_cap[i]:  # ... and so contains p (no CS needed to know)
            continue
        ci = confidence_sequence(int(k_stop[i]), int(n_stop[i]), 1 - delta)
        assert (decide(ci.lo, ci.hi, gate) != "continue") == at_cap[i]
        misses += p not in ci
    assert misses / len(n_stop) <= delta
    early = len(stopped) / len(n_stop)
    assert early > 0.5 if stopping == "mostly" else early <= delta


def test_peeking_clopper_pearson_fails_the_same_check():
    """Negative control: stopping when the fixed-n interval looks decided misses p too often."""
    p, gate, delta, every, n_max = 0.9, 0.9, 1e-2, 25, 2500
    rng = np.random.default_rng(7)
    x = rng.random((1500, n_max)) < p
    ns = np.arange(every, n_max + 1, every)
    ks = np.cumsum(x, axis=1)[:, ns - 1]
    lo = scipy.stats.beta.ppf(delta / 2, ks, ns - ks + 1)
    hi = np.where(ks == ns, 1.0, scipy.stats.beta.isf(delta / 2, ks + 1, np.maximum(ns - ks, 1)))
    decided = (lo >= gate) | (hi < gate)
    decided[:, -1] = True
    j = np.argmax(decided, axis=1)
    r = np.arange(len(j))
    misses = np.mean((lo[r, j] > p) | (hi[r, j] < p))
    assert misses > 3 * delta


def test_min_confidence_constant():
    assert confseq.MIN_CONFIDENCE == pytest.approx(1 - 2 / math.e)
