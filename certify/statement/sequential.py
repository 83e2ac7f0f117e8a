"""Sequential Monte-Carlo for a gate "is P(E(β)) ≥ p?" that stops as soon as it is decided.

The engine (:func:`certify.bounds.montecarlo.sample_sup_statistics`) draws realizations in fixed
seeded chunks of ``CHUNK`` rows. A :class:`SequentialMonitor`, passed as its ``stop`` hook,
counts the successes ``T_ri ≤ β_i ∀ i`` (Proposition 1) chunk by chunk and, at every chunk
boundary n, evaluates the anytime-valid confidence sequence of :mod:`certify.bounds.confseq` and
:func:`~certify.bounds.confseq.decide`: ``pass`` once the lower end is ≥ p, ``fail`` once the upper
end is < p, else go on, up to ``max_realizations`` (then ``undecided``). Because the CS holds
for all n at once, the interval at this data-dependent stopping time keeps its confidence.

The stopping point is a function of the rows alone (chunk boundaries are fixed by the seed's
stream layout, not by task sizes or workers), so :func:`replay` on the first rows of a
fixed-size run with the same seed gives the same decision at the same n: a verifier can
reproduce it. :func:`sequential_bound` turns the drawn prefix into the certificate's section.

Box domain. The lower end used for the decision may be replaced by another anytime-valid
lower bound (e.g. a box-valid one, deterministic or a function of the grid CS) through the
``lower`` argument of :class:`SequentialMonitor`, :func:`replay` and :func:`sequential_bound`
(or :func:`with_lower` afterwards); the upper end always comes from the grid CS. The pipeline
passes :class:`FixedLower` (the Kac–Rice box lower end at β, computed before sampling): it is
deterministic, so it needs none of δ and the grid CS keeps the whole confidence budget.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike, NDArray

from certify.bounds import confseq
from certify.bounds.confseq import Decision
from certify.bounds.montecarlo import CHUNK
from certify.bounds.stats import (
    ConfidenceInterval,
    DimensionBound,
    ProbabilisticBound,
    delta_from_confidence,
)

if TYPE_CHECKING:
    from certify.statement.spec_problem import Problem

Outcome = Literal["pass", "fail", "undecided"]
#: (grid CS at n) → the lower end to decide with; default: the CS's own lower end.
LowerFn = Callable[[ConfidenceInterval], float]


@dataclass(frozen=True)
class StopRule:
    """``montecarlo.stop``: decide "P(E(β)) ≥ min_probability?" at confidence ``confidence``.

    The CS is evaluated after every ``check_every`` realizations (the engine's chunk) and after
    the last; sampling ends at the first decision or at ``max_realizations``.
    """

    min_probability: float
    confidence: float
    max_realizations: int
    check_every: int = CHUNK

    def __post_init__(self) -> None:
        if not (0.0 < self.min_probability < 1.0):
            raise ValueError("min_probability must lie strictly between 0 and 1")
        if not self.confidence > confseq.MIN_CONFIDENCE:
            raise ValueError(f"confidence must exceed {confseq.MIN_CONFIDENCE:.4f}")
        if self.max_realizations < 1 or self.check_every < 1:
            raise ValueError("max_realizations and check_every must be positive")

    def description(self, lower: str = "the lower end of the confidence sequence") -> str:
        """The rule in words; ``lower``: what the pass side compares with p."""
        p = f"{self.min_probability:g}"
        return (
            f"after every {self.check_every} realizations (and after the last), stop with "
            f"'pass' as soon as {lower} is ≥ {p}, with 'fail' as soon as the upper end of the "
            f"confidence sequence is < {p}; 'undecided' if neither happened within "
            f"{self.max_realizations} realizations"
        )


@dataclass(frozen=True)
class SequentialState:
    """The test after ``drawn`` realizations: successes, CS, and what it says."""

    drawn: int
    successes: int
    interval: ConfidenceInterval
    lower: float
    decision: Decision


@dataclass(frozen=True)
class FixedLower:
    """A lower end that does not depend on the sample (the box's Kac–Rice end at β).

    As a ``lower`` hook it gives ``min(value, ci.hi)``. The monitor knows its value, so where
    it is below p (pass impossible) it keeps screening the fail side cheaply.
    """

    value: float

    def __call__(self, ci: ConfidenceInterval) -> float:
        return min(self.value, ci.hi)


def successes(T: ArrayLike, beta: Sequence[float]) -> NDArray[np.bool_]:
    """Per row: ``T_ri ≤ β_i`` for every output i (the event E(β) of Proposition 1)."""
    T = np.asarray(T, dtype=float)
    return np.all(T <= np.asarray(beta, dtype=float)[None, :], axis=1)


def evaluate(k: int, n: int, rule: StopRule, lower: LowerFn | None = None) -> SequentialState:
    """The CS at (k, n) and :func:`confseq.decide` on it.

    ``lower(ci)`` replaces the lower end; it is clipped to [0, ci.hi] (a lower bound above a
    valid upper bound can only be lowered, never trusted).
    """
    ci = confseq.confidence_sequence(k, n, rule.confidence)
    lo = ci.lo if lower is None else min(max(float(lower(ci)), 0.0), ci.hi)
    return SequentialState(n, k, ci, lo, confseq.decide(lo, ci.hi, rule.min_probability))


class SequentialMonitor:
    """The engine's ``stop`` hook: feed chunks of T in order; True once decided or capped.

    Before computing the CS at a boundary it screens with one evaluation of the mixture at p
    per side (:func:`confseq.log_mixture`): where neither side can reach its level the CS
    cannot decide, so most boundaries cost two ufunc calls. ``on_update(state)`` is called at
    every boundary where the CS was computed (at least every ``report_every`` realizations).
    """

    def __init__(
        self,
        rule: StopRule,
        beta: Sequence[float],
        *,
        lower: LowerFn | None = None,
        on_update: Callable[[SequentialState], None] | None = None,
        report_every: int = 16 * CHUNK,
    ) -> None:
        self.rule, self.beta, self.lower = rule, tuple(float(b) for b in beta), lower
        self.on_update = on_update
        self.report_every = report_every
        self.k = self.n = 0
        self.state: SequentialState | None = None
        self._pending = 0  # rows since the last boundary
        self._last_report = 0
        self._level = math.log(2.0 / delta_from_confidence(rule.confidence)) - 1e-6

    def __call__(self, rows: NDArray[np.float64]) -> bool:
        ok = successes(rows, self.beta)
        i = 0
        while i < len(ok):  # boundaries are every check_every rows, whatever the chunk size
            take = min(len(ok) - i, self.rule.check_every - self._pending)
            take = min(take, self.rule.max_realizations - self.n)
            if take <= 0:
                return True
            self.k += int(np.count_nonzero(ok[i : i + take]))
            self.n += take
            self._pending += take
            i += take
            at_end = self.n >= self.rule.max_realizations
            if (self._pending == self.rule.check_every or at_end) and self._boundary(at_end):
                return True
            if self._pending == self.rule.check_every:
                self._pending = 0
        return self.n >= self.rule.max_realizations

    def _boundary(self, at_end: bool) -> bool:
        due = self.n - self._last_report >= self.report_every
        if not (at_end or due or self._may_decide()):
            return False
        self.state = evaluate(self.k, self.n, self.rule, self.lower)
        self._last_report = self.n
        if self.on_update is not None:
            self.on_update(self.state)
        return self.state.decision != "continue"

    def _may_decide(self) -> bool:
        """False only where the CS provably says ``continue`` (screen, with a margin)."""
        p = self.rule.min_probability
        fail_side = confseq.log_mixture_scalar(self.n - self.k, self.n, 1.0 - p)
        if fail_side >= self._level:
            return True
        if isinstance(self.lower, FixedLower):
            return self.lower.value >= p  # pass needs it ≥ p (and then any boundary decides)
        if self.lower is not None:
            return True  # another lower end: no screen for the pass side
        return confseq.log_mixture_scalar(self.k, self.n, p) >= self._level


def replay(
    T: ArrayLike, beta: Sequence[float], rule: StopRule, lower: LowerFn | None = None
) -> SequentialState:
    """Run the stopping rule over the rows of T (a fixed-size run or a drawn prefix).

    Returns the state at the stopping time; on a prefix that ends before a decision and before
    ``max_realizations`` it is the state at its last row with decision ``continue``.
    """
    T = np.asarray(T, dtype=float)
    monitor = SequentialMonitor(rule, beta, lower=lower, report_every=rule.max_realizations)
    for a in range(0, len(T), CHUNK):
        if monitor(T[a : a + CHUNK]):
            break
    if monitor.state is None or monitor.state.drawn != monitor.n:
        return evaluate(monitor.k, monitor.n, rule, lower)
    return monitor.state


#: The method text of a sequential run in the box domain (beside the box and grid methods).
BOX_NOTE = (
    "Sequential decision in the box domain: the pass side compares the box lower end (the "
    "Kac–Rice bound at β, computed before sampling) with p, the fail side the upper end of the "
    "grid confidence sequence. The Kac–Rice end is deterministic given the model and uses none "
    "of the confidence budget, so no split of δ is needed: the confidence sequence keeps the "
    "whole δ, and [box lower end, CS upper end] holds with confidence 1 − δ at the "
    "data-dependent stopping time."
)

SCENARIO_METHOD = (
    "Campi–Garatti at the stopping time: the j-th boundary of the rule is given "
    "δ_j = δ/(j(j+1)), so the scenario statement holds whichever boundary it stopped at"
)


def scenario_violation_anytime(n: int, confidence: float, support: int, check_every: int) -> float:
    """Campi–Garatti's ε (see :func:`certify.bounds.stats.scenario_violation`) valid at a stopping
    time.

    The j-th boundary gets δ_j = δ / (j (j + 1)) (Σ_j δ_j = δ, a union bound over the boundaries),
    so the statement holds whichever boundary the rule stopped at.
    """
    delta = delta_from_confidence(confidence)
    j = -(-n // check_every)
    dj = delta / (j * (j + 1.0))
    if support == 1:
        return -math.expm1(math.log(dj) / n)  # 1 − δ_j^{1/n}
    return float(scipy.stats.beta.isf(dj, support, n - support + 1))


@dataclass(frozen=True)
class SequentialBound:
    """The certified statement of a sequential run at its stopping time."""

    beta: tuple[float, ...]
    rule: StopRule
    state: SequentialState
    decision: Outcome
    per_dimension: tuple[DimensionBound, ...]
    scenario_beta: tuple[float, ...]
    scenario_violation: float
    scenario_violation_per_dimension: float

    @property
    def interval(self) -> ConfidenceInterval:
        return ConfidenceInterval(self.state.lower, self.state.interval.hi)

    @property
    def lower_bound(self) -> float:
        return self.state.lower

    @property
    def realizations(self) -> int:
        return self.state.drawn

    @property
    def successes(self) -> int:
        return self.state.successes

    def method(self) -> str:
        betas = ", ".join(f"{b:.6g}" for b in self.beta)
        return (
            f"confidence sequence: {confseq.METHOD} Sequential Monte-Carlo over the GP posterior "
            f"with β = ({betas}): realizations of max_x |g_i(x)| on the sampling grid were drawn "
            f"in seeded chunks and the stopping rule (stopping_rule) was applied; it stopped "
            f"after n = {self.state.drawn} realizations (k = {self.state.successes} successes) "
            f"with decision '{self.decision}'. These n rows are exactly the first n of the "
            "fixed-size run with the same seed. The maximum is taken over grid points only: the "
            "grid lower end is optimistic for the continuous box, the upper end stays valid."
        )

    def grid_bound(self) -> ProbabilisticBound:
        """The grid statement at the stopping time: the grid CS (not the replaced lower end),
        per output the CS of its own event, the scenario statement valid at a stopping time."""
        return ProbabilisticBound(
            beta=self.beta,
            realizations=self.state.drawn,
            confidence=self.rule.confidence,
            successes=self.state.successes,
            estimate=self.state.successes / self.state.drawn,
            interval=self.state.interval,
            method=self.method(),
            per_dimension=self.per_dimension,
            scenario_beta=self.scenario_beta,
            scenario_violation=self.scenario_violation,
            scenario_violation_per_dimension=self.scenario_violation_per_dimension,
        )


def sequential_bound(
    T: ArrayLike, beta: Sequence[float], rule: StopRule, lower: LowerFn | None = None
) -> SequentialBound:
    """The certificate's statement from the drawn rows T (the engine stopped by the rule).

    ``T`` must be the prefix the rule stopped at (or all ``max_realizations`` rows): the rule
    is replayed on it and must not ask for more rows.
    """
    T = np.asarray(T, dtype=float)
    if T.ndim != 2 or len(T) < 1:
        raise ValueError(f"T must have shape (realizations, outputs), got {T.shape}")
    b = tuple(float(v) for v in beta)
    if len(b) != T.shape[1]:
        raise ValueError(f"beta must have one entry per output ({T.shape[1]})")
    state = replay(T, b, rule, lower)
    if state.drawn != len(T):
        raise ValueError(f"the rule stopped at {state.drawn} rows, T has {len(T)}")
    if state.decision == "continue" and state.drawn < rule.max_realizations:
        raise ValueError("the rule is undecided before max_realizations: T is not a stopped run")
    ok = T <= np.asarray(b)[None, :]
    per = tuple(
        DimensionBound(int(c), confseq.confidence_sequence(int(c), len(T), rule.confidence))
        for c in np.count_nonzero(ok, axis=0)
    )
    n, outputs = T.shape
    outcome: Outcome = "undecided" if state.decision == "continue" else state.decision
    return SequentialBound(
        beta=b,
        rule=rule,
        state=state,
        decision=outcome,
        per_dimension=per,
        scenario_beta=tuple(float(v) for v in T.max(axis=0)),
        scenario_violation=scenario_violation_anytime(
            n, rule.confidence, outputs, rule.check_every
        ),
        scenario_violation_per_dimension=scenario_violation_anytime(
            n, rule.confidence, 1, rule.check_every
        ),
    )


def with_lower(bound: SequentialBound, lower: float) -> SequentialBound:
    """The same bound with another lower end (e.g. the box lower end), decision recomputed.

    The lower end is clipped to [0, upper end], as in :func:`evaluate`.
    """
    state = replace(bound.state, lower=min(max(float(lower), 0.0), bound.state.interval.hi))
    d = confseq.decide(state.lower, state.interval.hi, bound.rule.min_probability)
    state = replace(state, decision=d)
    outcome: Outcome = "undecided" if d == "continue" else d
    return replace(bound, state=state, decision=outcome)


def rule_for(problem: Problem) -> StopRule | None:
    """The spec's ``montecarlo.stop`` as a :class:`StopRule` (None without it)."""
    mc = problem.montecarlo
    if mc.stop_min_probability is None:
        return None
    return StopRule(
        min_probability=float(mc.stop_min_probability),
        confidence=float(mc.confidence),
        max_realizations=int(mc.realizations),
    )
