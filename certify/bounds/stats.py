"""Binomial statistics of the Monte-Carlo bound (docs/method.md §3, Proposition 1).

The Monte-Carlo engine stores, for every realization r and output i, the sup statistic
``T_ri = max_x |g_i(x)|`` of the normalized posterior error ``g_i = (f_i − μ_i)/σ_i`` on the
grid. The event ``E(β)`` of Proposition 1 holds for realization r iff ``T_ri ≤ β_i`` for all i,
so the number of successes k is binomial(S, P(E(β))) and an exact (Clopper–Pearson) interval
gives the certified statement. Everything here is a pure function of the stored T.

Numerics. Each end of the interval is computed from its own small tail probability δ/2,
never from ``1 − δ/2``: at δ = 10⁻¹⁰ the number ``1 − δ/2`` is rounded to a multiple of
1.1·10⁻¹⁶, which moves the tail probability by ~10⁻⁶ of itself and makes ``beta.ppf(1 − δ/2)``
(upper end) and ``beta.isf(1 − δ/2)`` (lower end) slightly anti-conservative. So the upper end
is ``beta.isf(δ/2, k+1, n−k)`` and the lower end ``beta.ppf(δ/2, k, n−k+1)``; tests compare both
with root-finding on the binomial tail.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from decimal import ROUND_CEILING, ROUND_FLOOR, Decimal

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class ConfidenceInterval:
    """A closed interval ``[lo, hi]`` for a probability."""

    lo: float
    hi: float

    def __post_init__(self) -> None:
        if not (0.0 <= self.lo <= self.hi <= 1.0):
            raise ValueError(f"not a probability interval: [{self.lo}, {self.hi}]")

    def to_list(self) -> list[float]:
        return [self.lo, self.hi]

    def __contains__(self, p: float) -> bool:
        return self.lo <= p <= self.hi


def delta_from_confidence(confidence: float) -> float:
    """δ = 1 − confidence, read from the decimal the user wrote.

    ``1 − 0.9999999999`` in binary floating point is 1.0000000827·10⁻¹⁰, not 10⁻¹⁰: the
    subtraction exposes the rounding of the input. The shortest decimal representation of the
    float (what the spec said) is subtracted exactly instead.
    """
    c = float(confidence)
    if not (0.0 < c < 1.0) or not math.isfinite(c):
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence!r}")
    return float(Decimal(1) - Decimal(repr(c)))


def clopper_pearson(k: int, n: int, confidence: float) -> ConfidenceInterval:
    """Exact two-sided binomial interval for k successes in n trials, level ``confidence``.

    Clopper & Pearson (1934): ``lo`` solves P(Bin(n, lo) ≥ k) = δ/2 and ``hi`` solves
    P(Bin(n, hi) ≤ k) = δ/2, i.e. ``lo = B⁻¹(δ/2; k, n−k+1)``, ``hi = B⁻¹(1−δ/2; k+1, n−k)``
    with B the Beta distribution. Edges: k = 0 gives lo = 0, hi = 1 − (δ/2)^{1/n};
    k = n gives lo = (δ/2)^{1/n}, hi = 1.
    """
    k, n = _as_count(k, "k"), _as_count(n, "n")
    if n < 1 or not (0 <= k <= n):
        raise ValueError(f"need 0 ≤ k ≤ n and n ≥ 1, got k={k}, n={n}")
    half = delta_from_confidence(confidence) / 2.0
    log_root = math.log(half) / n  # log (δ/2)^{1/n}
    if k == 0:
        return ConfidenceInterval(0.0, -math.expm1(log_root))
    if k == n:
        return ConfidenceInterval(math.exp(log_root), 1.0)
    lo = float(scipy.stats.beta.ppf(half, k, n - k + 1))  # lower tail δ/2, taken directly
    hi = float(scipy.stats.beta.isf(half, k + 1, n - k))  # upper tail δ/2, never 1 − δ/2
    return ConfidenceInterval(lo, hi)


def clopper_pearson_lower(k: int, n: int, confidence: float) -> float:
    """Lower end of :func:`clopper_pearson` (a valid one-sided bound at level 1 − δ/2)."""
    return clopper_pearson(k, n, confidence).lo


def round_outward(ci: ConfidenceInterval, digits: int) -> ConfidenceInterval:
    """Round ``lo`` down and ``hi`` up to ``digits`` decimals, exactly (decimal arithmetic).

    The result always contains ``ci``: rounding never makes a certified interval narrower.
    """
    if digits < 0:
        raise ValueError("digits must be ≥ 0")
    q = Decimal(1).scaleb(-digits)
    lo = Decimal(ci.lo).quantize(q, rounding=ROUND_FLOOR)  # Decimal(float) is exact
    hi = Decimal(ci.hi).quantize(q, rounding=ROUND_CEILING)
    return ConfidenceInterval(max(0.0, float(lo)), min(1.0, float(hi)))


def scenario_violation(realizations: int, confidence: float, support: int = 1) -> float:
    """ε such that, with confidence ``1 − δ``, the scenario solution is violated w.p. ≤ ε.

    Campi & Garatti (2008), Thm. 1: a convex scenario program with ``support`` decision
    variables built from S i.i.d. samples has P(V > ε) ≤ Σ_{j<d} C(S,j) εʲ (1−ε)^{S−j}
    = P(Bin(S, ε) ≤ d−1). Setting this to δ gives ε = B⁻¹(1−δ; d, S−d+1) (upper tail,
    via ``isf``). For one variable (the max of S samples) it is ``1 − δ^{1/S}``; the
    per-output box ``β_i = max_r T_ri`` of n outputs has d = n.
    """
    S = _as_count(realizations, "realizations")
    if not (1 <= support <= S):
        raise ValueError("need 1 ≤ support ≤ realizations")
    delta = delta_from_confidence(confidence)
    if support == 1:
        return -math.expm1(math.log(delta) / S)  # 1 − δ^{1/S}
    return float(scipy.stats.beta.isf(delta, support, S - support + 1))


@dataclass(frozen=True)
class DimensionBound:
    """Successes and interval of the event of one output alone (``T_ri ≤ β_i``)."""

    successes: int
    interval: ConfidenceInterval


@dataclass(frozen=True)
class ProbabilisticBound:
    """Certified Monte-Carlo statement for the event E(β) of Proposition 1.

    ``interval`` is the two-sided Clopper–Pearson interval at ``confidence`` for P(E(β)) on
    the sampling grid. ``scenario_beta`` is the per-output maximum over all realizations of
    ``T_ri``; with confidence ``confidence``, P(E(scenario_beta)) ≥ ``scenario_lower_bound``
    = 1 − ``scenario_violation`` (Campi–Garatti, n support constraints). The paper calls this
    "probability 1"; stated honestly it is that lower bound. ``scenario_violation_per_dimension``
    = 1 − δ^{1/S} is the same statement for one output alone.
    """

    beta: tuple[float, ...]
    realizations: int
    confidence: float
    successes: int
    estimate: float
    interval: ConfidenceInterval
    method: str
    per_dimension: tuple[DimensionBound, ...]
    scenario_beta: tuple[float, ...]
    scenario_violation: float
    scenario_violation_per_dimension: float

    @property
    def lower_bound(self) -> float:
        return self.interval.lo

    @property
    def scenario_lower_bound(self) -> float:
        return 1.0 - self.scenario_violation


def _as_count(v: object, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {type(v).__name__}")
    return int(v)


def _as_T(T: ArrayLike) -> NDArray[np.float64]:
    T = np.asarray(T, dtype=float)
    if T.ndim == 1:
        T = T[:, None]
    if T.ndim != 2 or T.shape[0] < 1 or T.shape[1] < 1:
        raise ValueError(f"T must have shape (realizations, outputs), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("T contains NaN or infinite values")
    return T


def _as_beta(beta: Sequence[float] | float, n: int) -> tuple[float, ...]:
    arr = np.asarray(beta, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    out = tuple(float(v) for v in arr.ravel())
    if len(out) != n:
        raise ValueError(f"beta must have one entry per output ({n}), got {len(out)}")
    if not all(math.isfinite(v) and v > 0 for v in out):
        raise ValueError("every beta_i must be a positive finite number")
    return out


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _method(k: int, S: int, beta: tuple[float, ...], confidence: float) -> str:
    delta = delta_from_confidence(confidence)
    betas = ", ".join(_fmt(b) for b in beta)
    return (
        f"Monte-Carlo over the GP posterior: S = {S} independent realizations of the normalized "
        "error g_i(x) = (f_i(x) − μ_i(x))/σ_i(x) were drawn on the sampling grid; "
        f"k = {k} of them satisfy max_x |g_i(x)| ≤ β_i for every output i (β = ({betas})). "
        f"The interval is the two-sided Clopper–Pearson interval at confidence 1 − δ, "
        f"δ = {delta:.3g}: lo = Beta⁻¹(δ/2; k, S−k+1), hi = Beta⁻¹(1−δ/2; k+1, S−k) "
        "(lo = 0 if k = 0, hi = 1 if k = S). The maximum is taken over grid points only, "
        "which cannot exceed the maximum over the continuous box: the lower end is "
        "therefore optimistic for the box, the upper end stays valid."
    )


def bound_for_beta(
    T: ArrayLike, beta: Sequence[float] | float, confidence: float
) -> ProbabilisticBound:
    """Certified interval for P(E(β)) from stored sup statistics ``T`` (S, n).

    A realization succeeds iff ``T_ri ≤ β_i`` for every output i (Proposition 1).
    """
    T = _as_T(T)
    S, n = T.shape
    b = _as_beta(beta, n)
    ok = T <= np.asarray(b)[None, :]
    k = int(np.count_nonzero(ok.all(axis=1)))
    per = tuple(
        DimensionBound(int(c), clopper_pearson(int(c), S, confidence))
        for c in np.count_nonzero(ok, axis=0)
    )
    return ProbabilisticBound(
        beta=b,
        realizations=S,
        confidence=float(confidence),
        successes=k,
        estimate=k / S,
        interval=clopper_pearson(k, S, confidence),
        method=_method(k, S, b, confidence),
        per_dimension=per,
        scenario_beta=tuple(float(v) for v in T.max(axis=0)),
        scenario_violation=scenario_violation(S, confidence, support=n),
        scenario_violation_per_dimension=scenario_violation(S, confidence, support=1),
    )


@dataclass(frozen=True)
class BetaForProbability:
    """Answer of the ``probability`` mode: the smallest common β certified at level p.

    ``reachable`` is False when even k = S successes give a lower bound below p; then
    ``beta`` and ``bound`` are None and ``realizations_needed`` says how many realizations
    would make p reachable at this confidence.
    """

    probability: float
    confidence: float
    realizations: int
    reachable: bool
    beta: float | None
    bound: ProbabilisticBound | None
    max_certifiable: float
    realizations_needed: int
    message: str


def realizations_needed(p: float, confidence: float) -> int:
    """Smallest S for which S successes out of S certify a lower bound ≥ p: (δ/2)^{1/S} ≥ p."""
    if not (0.0 < p < 1.0):
        raise ValueError("p must lie strictly between 0 and 1")
    half = delta_from_confidence(confidence) / 2.0
    S = max(1, math.ceil(math.log(half) / math.log(p)))
    while clopper_pearson(S, S, confidence).lo < p:  # guard against rounding in the log ratio
        S += 1
    return S


def beta_for_probability(T: ArrayLike, p: float, confidence: float) -> BetaForProbability:
    """Smallest common β whose certified lower bound of P(E(β)) is ≥ p.

    With ``U_r = max_i T_ri`` sorted increasingly, β = U_(k) gives (at least) k successes and
    the lower Clopper–Pearson end grows with k; k* is the smallest k with lo(k, S) ≥ p (binary
    search). k* depends only on (p, S, δ), not on the data, so the statement is valid although
    β is read off the same sample: P(U ≤ U_(k*)) is Beta(k*, S−k*+1)-distributed for continuous
    U, exactly the law the Clopper–Pearson lower end is the δ/2-quantile of.
    """
    T = _as_T(T)
    p = float(p)
    if not (0.0 < p < 1.0) or not math.isfinite(p):
        raise ValueError(f"probability must lie strictly between 0 and 1, got {p!r}")
    S = T.shape[0]
    top = clopper_pearson(S, S, confidence).lo
    needed = realizations_needed(p, confidence)
    if top < p:
        return BetaForProbability(
            probability=p,
            confidence=float(confidence),
            realizations=S,
            reachable=False,
            beta=None,
            bound=None,
            max_certifiable=top,
            realizations_needed=needed,
            message=(
                f"probability {p} is out of reach with {S} realizations at confidence "
                f"{confidence}: even if every realization succeeds, the certified lower bound "
                f"is only {_fmt(top)}. Use at least {needed} realizations."
            ),
        )
    lo_k, hi_k = 1, S  # invariant: lo(hi_k) ≥ p; find the smallest such k
    while lo_k < hi_k:
        mid = (lo_k + hi_k) // 2
        if clopper_pearson_lower(mid, S, confidence) >= p:
            hi_k = mid
        else:
            lo_k = mid + 1
    k_star = hi_k
    U = np.sort(T.max(axis=1))
    beta = float(U[k_star - 1])
    bound = bound_for_beta(T, beta, confidence)
    return BetaForProbability(
        probability=p,
        confidence=float(confidence),
        realizations=S,
        reachable=True,
        beta=beta,
        bound=bound,
        max_certifiable=top,
        realizations_needed=needed,
        message=(
            f"common β = {_fmt(beta)} (the {k_star}-th smallest of max_i T_ri over {S} "
            f"realizations) certifies P(E(β)) ≥ {_fmt(bound.interval.lo)} ≥ {p} at confidence "
            f"{confidence}."
        ),
    )
