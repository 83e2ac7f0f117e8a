"""Anytime-valid confidence sequences for a Bernoulli probability (Robbins' beta mixture).

A confidence sequence (CS) is a sequence of intervals ``C_n`` with
``P(∃ n ≥ 1: p ∉ C_n) ≤ δ``: it holds simultaneously for every sample size, so it stays valid
at any data-dependent stopping time (Howard, Ramdas, McAuliffe & Sekhon 2021, "Time-uniform,
nonparametric, nonasymptotic confidence sequences", Ann. Statist. 49(2), §1–3). Peeking at a
fixed-n Clopper–Pearson interval after every batch and stopping when it "looks decided" has
no such guarantee.

Construction (Robbins 1970; Howard et al. 2021, the beta-binomial conjugate mixture). After n
Bernoulli(p) draws with k successes (f = n − k failures), the likelihood ratio of q against
p₀ is ``Λ_n(q; p₀) = (q/p₀)^k ((1−q)/(1−p₀))^f``. For q ≥ p₀ ≥ p each factor has expectation
``p q/p₀ + (1−p)(1−q)/(1−p₀) ≤ 1``, so under any p ≤ p₀ the mixture over the uniform prior
*truncated to [p₀, 1]*

    M⁺_n(p₀) = ∫_{p₀}^1 Λ_n(q; p₀) dq / (1 − p₀)
             = B(k+1, f+1) · I_{1−p₀}(f+1, k+1) / ((1 − p₀) p₀^k (1 − p₀)^f)          (1)

is a non-negative supermartingale with ``M⁺_0 = 1`` (B the Beta function, I the regularized
incomplete Beta function). Ville's inequality gives ``P(∃ n: M⁺_n(p) ≥ 1/α) ≤ α``, so the
lower end ``L_n = inf {p₀ : M⁺_n(p₀) < 1/α}`` satisfies ``P(∃ n: L_n > p) ≤ α``. The upper end
is the mirror image (successes ↔ failures, p ↔ 1 − p): ``U_n = 1 − L_n(f, n)``. With
``α = δ/2`` on each side, ``[L_n, U_n]`` is a two-sided CS at confidence 1 − δ, the same
split as the two-sided Clopper–Pearson interval of :mod:`certify.bounds.stats`.

Root. ``h(p₀) = log M⁺_n(p₀)`` has ``h'(p₀) = (1 − 1/M⁺)/(1 − p₀) − (k/p₀ − f/(1−p₀))``, which is
< 0 wherever M⁺ ≥ 1 and p₀ < k/(n+1); and on [k/(n+1), 1] the average (1) is at most
``max_q Λ_n(q; p₀) ≤ e``. So for ``α < 1/e`` the set ``{M⁺ ≥ 1/α}`` is an interval [0, L_n)
with L_n the unique root of ``h = log(1/α)`` in (0, k/(n+1)), found by bracketing and then
moved down until it is provably not above the root (the reported end is conservative).

Truncating the prior to the alternative q ≥ p₀ (the one-sided mixture) spends no prior mass on
the side that cannot reject, which makes the CS 1.18–1.19× the width of the fixed-n
Clopper–Pearson interval at n = 10⁶, δ = 10⁻¹⁰ (the price of holding for every n at once;
``benchmarks/sequential.py`` prints the table).
Everything is in log space (``betaln``, ``log`` of ``betaincc``, ``xlogy``/``xlog1py``).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import scipy.optimize
import scipy.special
from numpy.typing import ArrayLike, NDArray

from certify.bounds.stats import ConfidenceInterval, delta_from_confidence

Decision = Literal["pass", "fail", "continue"]

#: The root argument above needs log(1/α) > 1 on each side (α = δ/2): confidence > 1 − 2/e.
MIN_CONFIDENCE = 1.0 - 2.0 / math.e

METHOD = (
    "Robbins' beta-binomial mixture confidence sequence (Howard, Ramdas, McAuliffe & Sekhon "
    "2021), one-sided on each side with the uniform prior truncated to the alternative: "
    "L_n = inf{p0 : M_n(p0) < 2/δ} with M_n(p0) = ∫_{p0}^1 (q/p0)^k ((1−q)/(1−p0))^(n−k) "
    "dq/(1−p0) = B(k+1, n−k+1) I_{1−p0}(n−k+1, k+1) / ((1−p0) p0^k (1−p0)^(n−k)); U_n is the "
    "mirror image (k ↔ n−k, p ↔ 1−p). By Ville's inequality, P(∃ n: p ∉ [L_n, U_n]) ≤ δ, so "
    "the interval is valid at any data-dependent stopping time."
)


def log_mixture(k: ArrayLike, n: ArrayLike, p0: ArrayLike) -> NDArray[np.float64]:
    """``log M⁺_n(p₀)`` of eq. (1): the one-sided beta mixture against ``p ≤ p₀`` (vectorized).

    Large values are evidence that ``p > p₀``. ``p₀`` must lie in (0, 1); ``0 ≤ k ≤ n``.
    """
    k = np.asarray(k, dtype=float)
    n = np.asarray(n, dtype=float)
    p0 = np.asarray(p0, dtype=float)
    f = n - k
    with np.errstate(divide="ignore"):
        tail = np.log(scipy.special.betaincc(k + 1.0, f + 1.0, p0))  # I_{1−p0}(f+1, k+1)
    return (
        scipy.special.betaln(k + 1.0, f + 1.0)
        + tail
        - np.log1p(-p0)
        - scipy.special.xlogy(k, p0)
        - scipy.special.xlog1py(f, -p0)
    )


def log_mixture_scalar(k: int, n: int, p0: float) -> float:
    """:func:`log_mixture` for one point, without array overhead (the root finder's inner loop)."""
    f = n - k
    tail = float(scipy.special.betaincc(k + 1.0, f + 1.0, p0))
    if tail <= 0.0:
        return -math.inf
    out = float(scipy.special.betaln(k + 1.0, f + 1.0)) + math.log(tail) - math.log1p(-p0)
    if k:
        out -= k * math.log(p0)
    if f:
        out -= f * math.log1p(-p0)
    return out


def _check(k: int, n: int) -> tuple[int, int]:
    if isinstance(k, bool) or isinstance(n, bool):
        raise TypeError("k and n must be integers")
    k, n = int(k), int(n)
    if n < 0 or not (0 <= k <= n):
        raise ValueError(f"need 0 ≤ k ≤ n, got k={k}, n={n}")
    return k, n


def lower_end(k: int, n: int, alpha: float) -> float:
    """``L_n = inf {p₀ : M⁺_n(p₀) < 1/α}``, rounded down (module docstring, "Root").

    ``P(∃ n: L_n > p) ≤ α``. Edges: n = 0 or k = 0 give 0 (M⁺ ≤ 1 when k = 0).
    """
    k, n = _check(k, n)
    if not (0.0 < alpha < 1.0 / math.e):
        raise ValueError(f"alpha must lie in (0, 1/e), got {alpha!r}")
    if n == 0 or k == 0:
        return 0.0
    level = -math.log(alpha)

    def h(p0: float) -> float:
        return log_mixture_scalar(k, n, p0) - level

    right = k / (n + 1.0)  # h(right) ≤ 1 − level < 0 (module docstring)
    left = math.ldexp(right, -60)
    while h(left) <= 0.0:  # only for tiny k/n: the root is below left, go down
        if left < 1e-300:
            return 0.0
        left = math.ldexp(left, -60)
    root = scipy.optimize.brentq(h, left, right, xtol=1e-300, rtol=4 * np.finfo(float).eps)
    lo, step = root, max(abs(root) * 8 * np.finfo(float).eps, 1e-300)
    while lo > 0.0 and h(lo) < 0.0:  # h strictly decreasing: h(lo) ≥ 0 ⇔ lo ≤ L_n
        lo = max(0.0, lo - step)
        step *= 2.0
    return float(lo)


def upper_end(k: int, n: int, alpha: float) -> float:
    """``U_n = 1 − L_n(n − k, n)``, rounded up: ``P(∃ n: U_n < p) ≤ α``."""
    k, n = _check(k, n)
    return float(min(1.0, np.nextafter(1.0 - lower_end(n - k, n, alpha), 2.0)))


def confidence_sequence(k: int, n: int, confidence: float) -> ConfidenceInterval:
    """Two-sided CS ``[L_n, U_n]`` at level ``confidence`` = 1 − δ (δ/2 per side).

    The guarantee holds for all n simultaneously: ``P(∃ n: p ∉ CS(k_n, n)) ≤ δ``.
    """
    delta = delta_from_confidence(confidence)
    if not confidence > MIN_CONFIDENCE:
        raise ValueError(
            f"confidence must exceed 1 − 2/e ≈ {MIN_CONFIDENCE:.4f} for the confidence "
            f"sequence, got {confidence!r}"
        )
    half = delta / 2.0
    return ConfidenceInterval(lower_end(k, n, half), upper_end(k, n, half))


def decide(lower: float, upper: float, p: float) -> Decision:
    """The gate "P ≥ p?" from an anytime-valid interval ``[lower, upper]``.

    ``pass`` when ``lower ≥ p``, ``fail`` when ``upper < p``, else ``continue``. ``lower`` may
    come from another valid bound (e.g. a box-valid lower end) than ``upper``.
    """
    if not (0.0 <= lower <= upper <= 1.0):
        raise ValueError(f"not a probability interval: [{lower}, {upper}]")
    if lower >= p:
        return "pass"
    if upper < p:
        return "fail"
    return "continue"
