"""What a lower-bound method is: the protocol every member of the registry follows.

A certified interval is [lower end, grid upper end]: the grid Monte-Carlo's Clopper–Pearson
interval (or confidence sequence) gives the upper end on any domain it contains, and a
*lower-bound method* says on which domain its lower end holds and how it was found. The
method is named by ``montecarlo.domain``; :mod:`certify.statement.lower` holds the registry.
A member computes its bound (:meth:`LowerBound.compute`), or with ``montecarlo.stop`` the
fixed lower end it feeds the sequential gate before sampling (:meth:`LowerBound.prepare`),
and writes its own certificate section (``lower_bound``, a union discriminated by ``method``),
and its words in the guarantee.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from certify.base.errors import InfeasibleError, ModelError
from certify.statement.section import Section
from certify.statement.spec_problem import BandBound, ProbabilityBound, Problem

if TYPE_CHECKING:
    from certify.bounds.rkhs import SigmaBar
    from certify.bounds.stats import BetaForProbability, ConfidenceInterval, ProbabilisticBound
    from certify.model.gp import GPModel
    from certify.statement.sequential import SequentialBound

__all__ = [
    "DomainStatement",
    "LowerBound",
    "LowerResult",
    "Prepared",
    "Shown",
    "fixed_beta",
    "grid_bound",
]

#: ``check()``: the run's cancellation / time-limit poll for the stage, None: nothing can stop
#: the run (certify.base.deadline.Checkpoint.poll).
Check = Callable[[], None] | None
#: ``shown(ci)``: an interval as the guarantee prints it (rounded outward).
Shown = Callable[["ConfidenceInterval"], str]


class DomainStatement(Protocol):
    """The interval a member certifies on its domain (e.g. the box statement)."""

    @property
    def interval(self) -> ConfidenceInterval: ...
    @property
    def per_dimension(self) -> tuple[ConfidenceInterval, ...]: ...
    @property
    def method(self) -> str: ...


@dataclass(frozen=True, eq=False)
class Prepared:
    """Before sampling (``montecarlo.stop``): the fixed lower end at β that decides the pass
    side, and what the member computed to find it (given back to :meth:`LowerBound.stopped`)."""

    lower: float | None
    detail: Any = None
    workers: int = 1


@dataclass(frozen=True, eq=False)
class LowerResult:
    """What a member computed: the grid statement at β it rests on, how β was found (the
    ``probability`` mode), its own statement (None: the grid interval is the statement) and its
    raw result (``detail``, e.g. the Kac–Rice :class:`~certify.bounds.kacrice.BoxBound`)."""

    method: str
    probabilistic: ProbabilisticBound
    search: BetaForProbability | None = None
    statement: DomainStatement | None = None
    detail: Any = None
    workers: int = 1


class LowerBound(Protocol):
    """One lower-bound method, named by ``montecarlo.domain``."""

    #: The ``montecarlo.domain`` value (and ``probabilistic_bound.domain`` in the certificate).
    name: str
    #: The pipeline stage it runs in (one of ``certify.pipeline.STAGES``), None: no own stage.
    stage: str | None
    #: Its ``lower_bound`` certificate section (a ``Literal`` ``method`` field), None: none.
    section: type[Section] | None
    #: With montecarlo.stop: what the pass side compares with p (StoppingRuleSection.lower_end),
    #: its words in the rule, and the note added to the method; None: the confidence sequence.
    gate_lower_end: str | None
    gate_words: str | None
    gate_note: str | None
    #: What the guarantee adds after Theorem 1's sentence ("" : nothing).
    caveat: str
    #: Where the event holds, in the words of a summary ("in the box X", "on the grid").
    where: str

    def supports(self, n: int) -> str | None:
        """None if a problem with n states is supported, else why not (the spec's message)."""
        ...

    def compute(
        self,
        problem: Problem,
        model: GPModel,
        sigma_bar: tuple[SigmaBar, ...],
        T: Any,
        check: Check,
        n_jobs: int | None,
    ) -> LowerResult:
        """The bound for a fixed-size sample T (per-realization sup statistics)."""
        ...

    def prepare(
        self,
        problem: Problem,
        model: GPModel,
        beta: tuple[float, ...],
        check: Check,
        n_jobs: int | None,
    ) -> Prepared:
        """montecarlo.stop: what is known at β before sampling."""
        ...

    def stopped(self, grid: ProbabilisticBound, prepared: Prepared) -> LowerResult:
        """montecarlo.stop: the result once the sequential run stopped (``grid``: its grid CS)."""
        ...

    def certificate_section(self, result: LowerResult) -> Section | None:
        """The certificate's ``probabilistic_bound.lower_bound`` (None: left out)."""
        ...

    def search_update(self, result: LowerResult, found: BetaForProbability) -> dict[str, Any]:
        """Fields of ``probability_search`` this method replaces ({}: the grid's search)."""
        ...

    def guarantee(self, problem: Problem, result: LowerResult, shown: Shown) -> str:
        """The guarantee's sentence on the interval (fixed-size run, before Theorem 1's)."""
        ...

    def sequential_guarantee(
        self,
        problem: Problem,
        result: LowerResult,
        seq: SequentialBound,
        sample: str,
        verdict: str,
        shown: Shown,
    ) -> str:
        """The same for a sequential run: ``sample`` describes the CS, ``verdict`` the decision."""
        ...

    def computed_lower_end(self, pb: Mapping[str, Any]) -> bool:
        """Whether the certificate's ``interval[0]`` (overall and per output) is this method's
        own computed number rather than the grid's Monte-Carlo end (``certify replay`` then
        compares it as a float64 computation, not as a sample)."""
        ...

    def summary_lines(self, pb: Mapping[str, Any]) -> list[str]:
        """The lines a text summary of a certificate adds for this method, read from its
        ``probabilistic_bound`` (``certify run`` / ``verify``:
        ``certify.cli_output.summary_lines``)."""
        ...


def fixed_beta(problem: Problem, sb: Sequence[SigmaBar]) -> tuple[float, ...]:
    """β of the `beta` and `band` modes, known before sampling (σ̄ is computed first)."""
    bound = problem.bound
    if isinstance(bound, BandBound):
        # The paper states the band β_i σ̄_i; β_i = band_i / σ̄_i (docs/method.md §3).
        for i, s in enumerate(sb):
            if not s.value > 0:
                raise ModelError(
                    f"bound.band[{i}]: σ̄_{i} = max_x σ_{i}(x) is 0 to float64 precision, so "
                    f"β = band/σ̄ does not exist; the data pin output {i} down completely (raise "
                    "noise_std to the real noise), or give bound.beta"
                )
        return tuple(float(b / s.value) for b, s in zip(bound.band, sb, strict=True))
    if isinstance(bound, ProbabilityBound):  # spec.py refuses it with montecarlo.stop
        raise ValueError("bound.probability chooses β from the sample: no β before sampling")
    return tuple(float(b) for b in bound.beta)


def grid_bound(
    problem: Problem, sb: Sequence[SigmaBar], T: Any
) -> tuple[ProbabilisticBound, BetaForProbability | None]:
    """The grid's certified bound for the spec's bound, and for `probability` how β was found."""
    from certify.bounds import stats

    bound = problem.bound
    confidence = problem.montecarlo.confidence
    if isinstance(bound, ProbabilityBound):
        found = stats.beta_for_probability(T, bound.probability, confidence)
        if found.bound is None:
            raise InfeasibleError(f"bound.probability: {found.message}")
        return found.bound, found
    return stats.bound_for_beta(T, fixed_beta(problem, sb), confidence), None
