"""The one entry point: spec → problem → GP → σ̄ → bounds → controller → validation → statement.

The CLI, the SDK's server and the service all call :func:`certify`; nothing else computes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from certify.base.deadline import Checkpoint
from certify.base.errors import CertifyError, InfeasibleError, ModelError, StageError
from certify.base.runstats import StageRun, blas_threads
from certify.bounds.fastposterior import fast_model
from certify.bounds.rkhs import DeterministicBound, SigmaBar, deterministic_bound, sigma_bars
from certify.diagnostics import convergence_warnings, warn_all
from certify.model.gp import FitReport, GPModel
from certify.model.subsets import ModelBuild, build_model
from certify.statement import attest
from certify.statement.certificate import build_predicate
from certify.statement.spec import Limits, Problem, parse_spec
from certify.statement.spec_problem import BandBound, ProbabilityBound

if TYPE_CHECKING:
    from certify.bounds.boxstatement import BoxStatement
    from certify.bounds.kacrice import BoxBound
    from certify.bounds.montecarlo import MonteCarloResult
    from certify.bounds.stats import BetaForProbability, ProbabilisticBound
    from certify.control.funnel import Controller, FunnelParameters
    from certify.control.simulate import ValidationResult
    from certify.statement.sequential import SequentialBound, SequentialMonitor, SequentialState

__all__ = [
    "STAGES",
    "CertificationResult",
    "RunOptions",
    "certify",
    "check_invariant_box",
    "stage_reason",
]

#: progress(stage, done, total): stage is one of STAGES; done/total count work in that stage.
#: (With montecarlo.stop in the box domain, box_bound runs before montecarlo: it decides.)
Progress = Callable[[str, int, int], None]
Cancel = Callable[[], bool]
STAGES = (
    "validate",
    "fit",
    "sigma_bar",
    "montecarlo",
    "box_bound",
    "controller",
    "simulate",
    "sign",
)


@dataclass(frozen=True)
class RunOptions:
    """How (not what) to compute: these never change a certificate's numbers."""

    n_jobs: int | None = None
    batch_size: int | None = None
    dtype: str = "float32"


@dataclass(frozen=True, eq=False)
class CertificationResult:
    """Everything one certification produced. ``statement`` is the unsigned in-toto statement."""

    problem: Problem
    model: GPModel
    fit: tuple[FitReport, ...]
    sigma_bar: tuple[SigmaBar, ...]
    deterministic: DeterministicBound
    montecarlo: MonteCarloResult
    probabilistic: ProbabilisticBound
    controller: Controller
    validation: ValidationResult
    statement: dict[str, Any]
    envelope: dict[str, Any] | None
    timings: Mapping[str, float] = field(default_factory=dict)
    #: Convergence warnings of the fit and the σ̄ polish (see certify.diagnostics).
    warnings: tuple[str, ...] = ()
    #: The Kac–Rice bound in the box domain (None in the grid domain).
    box: BoxBound | None = None
    #: With montecarlo.stop: the stopped run and its decision (None for a fixed-size run).
    sequential: SequentialBound | None = None
    #: How the model's rows were chosen (fit subset, reduction: certify.model.subsets).
    build: ModelBuild | None = None
    #: Per stage: wall and CPU seconds, processes and BLAS threads (the run summary, not signed).
    stages: tuple[StageRun, ...] = ()

    @property
    def predicate(self) -> dict[str, Any]:
        return self.statement["predicate"]


def _bound(
    problem: Problem, sb: tuple[SigmaBar, ...], T: np.ndarray
) -> tuple[ProbabilisticBound, BetaForProbability | None]:
    """The certified bound for the spec's bound, and for `probability` how β was found."""
    from certify.bounds import stats

    bound = problem.bound
    confidence = problem.montecarlo.confidence
    if isinstance(bound, ProbabilityBound):
        found = stats.beta_for_probability(T, bound.probability, confidence)
        if found.bound is None:
            raise InfeasibleError(f"bound.probability: {found.message}")
        return found.bound, found
    return stats.bound_for_beta(T, _fixed_beta(problem, sb), confidence), None


def _fixed_beta(problem: Problem, sb: tuple[SigmaBar, ...]) -> tuple[float, ...]:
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


def _box(
    problem: Problem,
    model: GPModel,
    sb: tuple[SigmaBar, ...],
    T: np.ndarray,
    checkpoint: Checkpoint,
    n_jobs: int | None,
) -> tuple[ProbabilisticBound, BetaForProbability | None, BoxStatement, BoxBound]:
    """The box statement (docs/box_bound.md): β from the spec or, in probability mode, the
    smallest common β whose Kac–Rice box lower end reaches p; the upper end from the grid."""
    from certify.bounds import boxstatement, kacrice, stats

    bound, confidence = problem.bound, problem.montecarlo.confidence
    box_x = problem.sets.state
    check = checkpoint.poll("box_bound")
    search: BetaForProbability | None
    if isinstance(bound, ProbabilityBound):
        grid_found = stats.beta_for_probability(T, bound.probability, confidence)
        start = max(0.5, (grid_found.beta or 3.0) - 1.0)  # the box β is rarely much smaller
        kr = kacrice.box_bound(model, box_x, start, n_jobs=n_jobs, check=check)
        beta = kr.smallest_common_beta(bound.probability)
        if beta is None:
            top = float(min(b.t[-1] for b in kr.outputs))
            raise InfeasibleError(
                f"bound.probability: {bound.probability} is out of reach on the box: even at "
                f"β = {top:.3g} the Kac–Rice lower end is {kr.lower([top] * problem.n):.6g}"
            )
        prob, search = stats.bound_for_beta(T, beta, confidence), grid_found
    else:
        prob, search = _bound(problem, sb, T)
        kr = kacrice.box_bound(
            model, box_x, boxstatement.box_t_min(prob.beta), n_jobs=n_jobs, check=check
        )
    return prob, search, boxstatement.box_statement(prob, kr), kr


@dataclass(frozen=True, eq=False)
class _Gate:
    """montecarlo.stop before sampling: β, the monitor, and in the box domain the Kac–Rice
    bound at β (its lower end decides the pass side; it needs no sample)."""

    beta: tuple[float, ...]
    monitor: SequentialMonitor
    box: BoxBound | None


def _gate(
    problem: Problem,
    model: GPModel,
    sb: tuple[SigmaBar, ...],
    on_update: Callable[[SequentialState], None] | None,
    checkpoint: Checkpoint,
    n_jobs: int | None,
) -> _Gate | None:
    from certify.bounds import boxstatement, kacrice
    from certify.statement import sequential

    rule = sequential.rule_for(problem)
    if rule is None:
        return None
    beta = _fixed_beta(problem, sb)
    kr, lower = None, None
    if problem.montecarlo.domain == "box":
        kr = kacrice.box_bound(
            model,
            problem.sets.state,
            boxstatement.box_t_min(beta),
            n_jobs=n_jobs,
            check=checkpoint.poll("box_bound"),
        )
        lower = sequential.FixedLower(kr.lower(beta))  # min(box lower, CS upper end)
    monitor = sequential.SequentialMonitor(rule, beta, lower=lower, on_update=on_update)
    return _Gate(beta, monitor, kr)


def _stopped(
    gate: _Gate, T: np.ndarray
) -> tuple[ProbabilisticBound, SequentialBound, BoxStatement | None]:
    """The stopped run's grid statement (grid CS), its decision, and the box statement."""
    from certify.bounds import boxstatement
    from certify.statement import sequential

    rule, lower = gate.monitor.rule, gate.monitor.lower
    seq = sequential.sequential_bound(T, gate.beta, rule, lower)
    prob = seq.grid_bound()
    box = None if gate.box is None else boxstatement.box_statement(prob, gate.box)
    return prob, seq, box


def _synthesize(problem: Problem, beta: np.ndarray) -> FunnelParameters:
    """Theorem 1 for the problem's sets and funnel options with the certified β."""
    from certify.control.funnel import synthesize

    f = problem.funnel
    return synthesize(
        problem.sets.initial,
        problem.sets.target,
        beta=beta,
        g=problem.system.g,
        decay=np.asarray(f.decay),
        rho_inf_fraction=f.rho_inf_fraction,
        eta=None if f.eta is None else np.asarray(f.eta),
        boundary_layer=None if f.boundary_layer is None else np.asarray(f.boundary_layer),
    )


def certify(
    spec: Mapping[str, Any] | Problem,
    *,
    signer: Any = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    options: RunOptions | None = None,
    limits: Limits | None = None,
    truth: Callable[[np.ndarray], np.ndarray] | None = None,
    on_sequential: Callable[[SequentialState], None] | None = None,
    checkpoint: Checkpoint | None = None,
) -> CertificationResult:
    """Certify one spec end to end. ``signer``: a private key or KeyRing; None = unsigned.

    ``truth``: the real drift f, when known (built-in systems, simulators); the closed-loop
    validation then runs it too, as a third plant beside μ and the adversarial in-band plant.
    ``on_sequential(state)``: with ``montecarlo.stop``, the running confidence sequence while
    sampling. In the box domain the Kac–Rice bound is then computed before sampling (at the β
    of the beta/band mode): its lower end decides the pass side. Even a pass it decides needs
    no sample, but the first chunk is always drawn, so the upper end exists.
    ``checkpoint`` (certify.base.deadline): when to stop — a cancel request or a time limit; every
    stage polls it and the run ends with CanceledError or TimedOutError naming the stage.
    ``cancel()`` (True = stop) is the older form of ``checkpoint.cancel``.

    Errors: the library's named errors (:class:`~certify.base.errors.CertifyError`) as raised;
    anything else that fails inside a stage becomes :class:`~certify.base.errors.StageError` naming
    the stage (the last one reported to ``progress``). Exceptions raised by the callbacks
    themselves pass through unchanged.
    """
    stage = _StageTracker(progress)
    try:
        return _certify(
            spec,
            signer=signer,
            report=stage.report,
            cancel=cancel,
            options=options,
            limits=limits,
            truth=truth,
            on_sequential=on_sequential,
            checkpoint=checkpoint,
        )
    except CertifyError:
        raise
    except Exception as exc:
        if exc is stage.raised:
            raise
        raise StageError(stage.current, stage_reason(exc)) from exc


class _StageTracker:
    """The stage last reported, and what the caller's progress callback raised (if anything)."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress, self.current = progress, STAGES[0]
        self.raised: BaseException | None = None

    def report(self, stage: str, done: int, total: int) -> None:
        self.current = stage
        if self.progress is not None:
            try:
                self.progress(stage, done, total)
            except BaseException as exc:
                self.raised = exc
                raise


def stage_reason(exc: BaseException) -> str:
    """Why a stage failed, in words (the exception itself goes to the logs as the cause)."""
    if isinstance(exc, MemoryError):
        return "it ran out of memory; use fewer data points, grid points or realizations"
    if isinstance(exc, ArithmeticError | ValueError | np.linalg.LinAlgError):
        return (
            f"a numerical routine failed ({str(exc)[:200] or 'no message'}): some number of the "
            "spec is at the edge of what float64 can compute here; see 'Ranges of the numeric "
            "fields' in README.md and rescale the spec"
        )
    return "an unexpected internal error; the log has the details (please report it)"


def _certify(
    spec: Mapping[str, Any] | Problem,
    *,
    signer: Any,
    report: Progress,
    cancel: Cancel | None,
    options: RunOptions | None,
    limits: Limits | None,
    truth: Callable[[np.ndarray], np.ndarray] | None,
    on_sequential: Callable[[SequentialState], None] | None,
    checkpoint: Checkpoint | None,
) -> CertificationResult:
    from certify.bounds import montecarlo
    from certify.control.funnel import Controller
    from certify.control.simulate import validate

    options = options or RunOptions()
    cp = _checkpoint(checkpoint, cancel)
    timings: dict[str, float] = {}
    stages: list[StageRun] = []
    t0, c0 = time.perf_counter(), time.process_time()

    def lap(stage: str, processes: int = 1, threads: int | None = None) -> None:
        nonlocal t0, c0
        now, cpu = time.perf_counter(), time.process_time()
        timings[stage] = now - t0
        used = blas_threads() if threads is None else threads
        stages.append(StageRun(stage, now - t0, cpu - c0, processes, used))
        t0, c0 = now, cpu

    report("validate", 0, 1)
    problem = spec if isinstance(spec, Problem) else parse_spec(spec, limits)
    sets = problem.sets
    # The funnel's geometry does not depend on β: refuse an infeasible task before any work.
    check_invariant_box(_synthesize(problem, np.ones(problem.n)).invariant_box, sets.state)
    cp.check("validate")
    lap("validate")

    report("fit", 0, problem.n)
    built = build_model(
        problem.data.x,
        problem.data.y,
        None if problem.noise_std == "fit" else problem.noise_std,
        problem.gp.hyperparameters,
        restarts=problem.gp.restarts,
        seed=problem.gp.seed,
        box_width=sets.state[:, 1] - sets.state[:, 0],
        fit_points=problem.gp.fit_points,
        max_points=problem.data.max_points,
        check=cp.poll("fit"),
    )
    model, fit = built.model, built.reports
    lap("fit")
    report("sigma_bar", 0, problem.n)
    sb = sigma_bars(model, sets.state, check=cp.poll("sigma_bar"))
    lipschitz = None if problem.rkhs is None else problem.rkhs.lipschitz
    det = deterministic_bound(model, tuple(s.value for s in sb), lipschitz)
    lap("sigma_bar")
    notes = convergence_warnings(fit, sb)
    warn_all(notes, stacklevel=4)  # the caller of certify(), above _certify

    mc_spec = problem.montecarlo
    if mc_spec.stop_min_probability is not None and mc_spec.domain == "box":
        report("box_bound", 0, problem.n)
    gate = _gate(problem, model, sb, on_sequential, cp, options.n_jobs)
    if gate is not None and gate.box is not None:
        lap("box_bound", gate.box.workers, 1)
    mc = montecarlo.sample_sup_statistics(
        model,
        sets.state,
        mc_spec.grid,
        mc_spec.realizations,
        mc_spec.seed,
        n_jobs=options.n_jobs,
        batch_size=options.batch_size,
        dtype=options.dtype,
        progress=lambda done, total: report("montecarlo", done, total),
        stop=None if gate is None else gate.monitor,
        check=cp.poll("montecarlo"),
    )
    lap("montecarlo", mc.workers, 1)
    box: BoxStatement | None = None
    kr: BoxBound | None = None
    seq: SequentialBound | None = None
    if gate is not None:
        prob, seq, box = _stopped(gate, mc.T)
        search, kr = None, gate.box
    elif problem.montecarlo.domain == "box":
        report("box_bound", 0, problem.n)
        prob, search, box, kr = _box(problem, model, sb, mc.T, cp, options.n_jobs)
        lap("box_bound", kr.workers, 1)
    else:
        prob, search = _bound(problem, sb, mc.T)

    report("controller", 0, 1)
    cp.check("controller")
    controller = Controller(_synthesize(problem, np.asarray(prob.beta)), model)
    lap("controller")
    report("simulate", 0, 1)
    validation = validate(
        controller,
        fast_model(model, np.asarray(sets.state, dtype=float)),
        initial=sets.initial,
        target=sets.target,
        truth=truth,
        k=problem.validation.starts,
        seed=problem.validation.seed,
        check=cp.poll("simulate"),
    )
    lap("simulate", 1, 1)

    report("sign", 0, 1)
    cp.check("sign")
    predicate = build_predicate(
        problem,
        fit=fit,
        sigma_bar=sb,
        deterministic=det,
        montecarlo=mc,
        probabilistic=prob,
        search=search,
        box=box,
        controller=controller,
        validation=validation,
        sequential=seq,
        build=built,
    )
    statement = attest.build_statement(
        data=problem.data.source, spec=problem.spec, predicate=predicate.to_json()
    )
    cp.check("sign")
    envelope = attest.sign_statement(statement, signer) if signer is not None else None
    lap("sign")
    return CertificationResult(
        problem=problem,
        model=model,
        fit=fit,
        sigma_bar=sb,
        deterministic=det,
        montecarlo=mc,
        probabilistic=prob,
        controller=controller,
        validation=validation,
        statement=statement,
        envelope=envelope,
        timings=timings,
        warnings=notes,
        box=kr,
        sequential=seq,
        build=built,
        stages=tuple(stages),
    )


def _checkpoint(checkpoint: Checkpoint | None, cancel: Cancel | None) -> Checkpoint:
    """The run's checkpoint, with the older ``cancel`` hook folded in."""
    cp = checkpoint or Checkpoint()
    if cancel is None:
        return cp
    if cp.cancel is None:
        return Checkpoint(cancel, cp.expires, cp.limit_s)
    first = cp.cancel
    return Checkpoint(lambda: bool(cancel() or first()), cp.expires, cp.limit_s)


def check_invariant_box(box: np.ndarray, state: np.ndarray) -> None:
    """Theorem 1 needs the band on every state a trajectory can visit: that box must lie in X.

    ``box`` (from the synthesis) contains every trajectory from X_a on E(β); the band is only
    sampled and bounded on X, so a box leaving X voids the guarantee.
    """
    bad = [
        i
        for i in range(len(state))
        if box[i, 0] < state[i, 0] - 1e-12 or box[i, 1] > state[i, 1] + 1e-12
    ]
    if bad:
        i = bad[0]
        raise InfeasibleError(
            f"sets.state[{i}]: the funnel's trajectories may visit [{box[i, 0]:.6g}, "
            f"{box[i, 1]:.6g}] along axis {i}, outside X = [{state[i, 0]:g}, {state[i, 1]:g}] "
            "where the error band is known; enlarge sets.state or lower "
            "funnel.rho_inf_fraction / funnel.boundary_layer"
        )
