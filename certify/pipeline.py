"""The one entry point: spec → problem → GP → σ̄ → bounds → controller → validation → statement.

The CLI, the SDK's server and the service all call :func:`certify`; nothing else computes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from certify.base.deadline import Checkpoint, Poll
from certify.base.errors import CertifyError, InfeasibleError, SpecError, StageError
from certify.base.runstats import StageRun, blas_threads
from certify.bounds.fastposterior import fast_model
from certify.bounds.kacrice import BoxBound
from certify.bounds.rkhs import DeterministicBound, SigmaBar, deterministic_bound, sigma_bars
from certify.diagnostics import convergence_warnings, warn_all
from certify.model.gp import FitReport, GPModel
from certify.model.subsets import ModelBuild, build_model
from certify.statement import attest, lower
from certify.statement.certificate import build_predicate
from certify.statement.lowerbase import LowerBound, LowerResult, Prepared, fixed_beta
from certify.statement.spec import Limits, Problem, parse_spec

if TYPE_CHECKING:
    from certify.bounds.calibration import Calibration
    from certify.bounds.montecarlo import MonteCarloResult
    from certify.bounds.stats import ProbabilisticBound
    from certify.control.funnel import Controller, FunnelParameters
    from certify.control.simulate import ValidationResult
    from certify.statement.sequential import SequentialBound, SequentialMonitor, SequentialState

__all__ = [
    "STAGES",
    "CertificationResult",
    "RunOptions",
    "Stage",
    "StageRunner",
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
    "calibration",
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
    #: The Kac–Rice bound in the box domain (None for the other lower-bound methods).
    box: BoxBound | None = None
    #: With montecarlo.stop: the stopped run and its decision (None for a fixed-size run).
    sequential: SequentialBound | None = None
    #: How the model's rows were chosen (fit subset, reduction: certify.model.subsets).
    build: ModelBuild | None = None
    #: Per stage: wall and CPU seconds, processes and BLAS threads (the run summary, not signed).
    stages: tuple[StageRun, ...] = ()
    #: What the lower-bound method of montecarlo.domain computed (certify.statement.lower).
    lower_bound: LowerResult | None = None
    #: validation.holdout: the held-out calibration (None: holdout off).
    calibration: Calibration | None = None

    @property
    def predicate(self) -> dict[str, Any]:
        return self.statement["predicate"]


@dataclass(frozen=True, eq=False)
class _Gate:
    """montecarlo.stop before sampling: β, the monitor, and what the lower-bound method knew at
    β (the box: the Kac–Rice bound, whose lower end decides the pass side; it needs no sample)."""

    beta: tuple[float, ...]
    monitor: SequentialMonitor
    prepared: Prepared


def _stopped(member: LowerBound, gate: _Gate, T: np.ndarray) -> tuple[LowerResult, SequentialBound]:
    """The stopped run's grid statement (grid CS), its decision, and the method's statement."""
    from certify.statement import sequential

    rule, lower_end = gate.monitor.rule, gate.monitor.lower
    seq = sequential.sequential_bound(T, gate.beta, rule, lower_end)
    return member.stopped(seq.grid_bound(), gate.prepared), seq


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
    run = StageRunner(progress, _checkpoint(checkpoint, cancel))
    return _certify(spec, run, options or RunOptions(), limits, truth, on_sequential, signer)


class Stage:
    """The stage being run: its poll for the work, and what it computed in (the run summary)."""

    def __init__(self, name: str, check: Poll | None) -> None:
        self.name, self.check = name, check
        self.processes: int = 1
        self.threads: int | None = None  # None: the BLAS threads at the end of the stage

    def used(self, processes: int, threads: int | None = 1) -> None:
        self.processes, self.threads = processes, threads


class StageRunner:
    """Runs the stages of one certification; each stage is ``with run.stage(name, total) as st``.

    Once for every stage: the progress report at its start (``progress(name, 0, total)``), the
    cancellation / time-limit check, the wall and CPU seconds (``timings``, ``stages``: the
    run summary), and the error mapping — the library's named errors pass as raised, anything
    else becomes :class:`~certify.base.errors.StageError` naming the stage; what the caller's
    progress callback raised passes through unchanged.
    """

    def __init__(self, progress: Progress | None, checkpoint: Checkpoint) -> None:
        self.progress, self.checkpoint = progress, checkpoint
        self.timings: dict[str, float] = {}
        self.stages: list[StageRun] = []
        self._raised: BaseException | None = None

    def report(self, stage: str, done: int, total: int) -> None:
        if self.progress is not None:
            try:
                self.progress(stage, done, total)
            except BaseException as exc:
                self._raised = exc
                raise

    def check(self, stage: str) -> None:
        self.checkpoint.check(stage)

    @contextmanager
    def stage(self, name: str, total: int | None = 1) -> Iterator[Stage]:
        """``total`` None: the stage reports its own progress from the start."""
        if total is not None:
            self.report(name, 0, total)
        t0, c0 = time.perf_counter(), time.process_time()
        st = Stage(name, self.checkpoint.poll(name))
        try:
            self.check(name)
            yield st
        except CertifyError:
            raise
        except Exception as exc:
            if exc is self._raised:
                raise
            raise StageError(name, stage_reason(exc)) from exc
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        threads = blas_threads() if st.threads is None else st.threads
        self.timings[name] = wall
        self.stages.append(StageRun(name, wall, cpu, st.processes, threads))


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
    run: StageRunner,
    options: RunOptions,
    limits: Limits | None,
    truth: Callable[[np.ndarray], np.ndarray] | None,
    on_sequential: Callable[[SequentialState], None] | None,
    signer: Any,
) -> CertificationResult:
    """The stages in order (STAGES); each is one small function run by ``run``."""
    problem = _validate(spec, limits, run)
    built = _fit(problem, run)
    model = built.model
    sb, det = _sigma_bar(problem, model, run)
    notes = convergence_warnings(built.reports, sb)
    warn_all(notes, stacklevel=4)  # the caller of certify(), above _certify
    member = _lower_bound_method(problem)
    gate = _gate(problem, model, sb, member, on_sequential, run, options)
    mc = _montecarlo(problem, model, gate, run, options)
    lower_result, seq = _lower_bound(problem, model, sb, mc, member, gate, run, options)
    calibration = _calibration(problem, lower_result.probabilistic.beta, run)
    if calibration is not None and calibration.warnings():
        notes += calibration.warnings()
        warn_all(calibration.warnings(), stacklevel=4)
    controller = _controller(problem, model, lower_result.probabilistic, run)
    validation = _simulate(problem, controller, model, truth, run)
    with run.stage("sign") as st:
        predicate = build_predicate(
            problem,
            fit=built.reports,
            sigma_bar=sb,
            deterministic=det,
            montecarlo=mc,
            probabilistic=lower_result.probabilistic,
            search=lower_result.search,
            controller=controller,
            validation=validation,
            sequential=seq,
            build=built,
            lower_bound=lower_result,
            calibration=calibration,
        )
        statement, envelope = _sign(problem, predicate.to_json(), signer, run, st)
    return CertificationResult(
        problem=problem,
        model=model,
        fit=built.reports,
        sigma_bar=sb,
        deterministic=det,
        montecarlo=mc,
        probabilistic=lower_result.probabilistic,
        controller=controller,
        validation=validation,
        statement=statement,
        envelope=envelope,
        timings=dict(run.timings),
        warnings=notes,
        box=lower_result.detail if isinstance(lower_result.detail, BoxBound) else None,
        sequential=seq,
        build=built,
        stages=tuple(run.stages),
        lower_bound=lower_result,
        calibration=calibration,
    )


def _validate(
    spec: Mapping[str, Any] | Problem, limits: Limits | None, run: StageRunner
) -> Problem:
    with run.stage("validate"):
        problem = spec if isinstance(spec, Problem) else parse_spec(spec, limits)
        # The funnel's geometry does not depend on β: refuse an infeasible task before any work.
        check_invariant_box(
            _synthesize(problem, np.ones(problem.n)).invariant_box, problem.sets.state
        )
        run.check("validate")
    return problem


def _fit(problem: Problem, run: StageRunner) -> ModelBuild:
    with run.stage("fit", problem.n) as st:
        return _build(problem, problem.data.x, problem.data.y, st.check)


def _build(problem: Problem, x: np.ndarray, y: np.ndarray, check: Poll | None) -> ModelBuild:
    """The model of rows ``x``, ``y`` with the spec's gp options (the fit stage's build)."""
    return build_model(
        x,
        y,
        None if problem.noise_std == "fit" else problem.noise_std,
        problem.gp.hyperparameters,
        restarts=problem.gp.restarts,
        seed=problem.gp.seed,
        box_width=problem.sets.state[:, 1] - problem.sets.state[:, 0],
        fit_points=problem.gp.fit_points,
        max_points=problem.data.max_points,
        check=check,
    )


def _calibration(problem: Problem, beta: tuple[float, ...], run: StageRunner) -> Calibration | None:
    """validation.holdout: refit without the held-out rows (the fit stage's options), and the
    band's coverage at them (certify.bounds.calibration); None when holdout is off."""
    from certify.bounds.calibration import calibrate

    fraction = problem.validation.holdout
    if fraction is None:
        return None
    with run.stage("calibration", problem.n) as st:
        st.used(1)

        def refit(x: np.ndarray, y: np.ndarray) -> GPModel:
            return _build(problem, x, y, st.check).model

        return calibrate(
            problem.data.x,
            problem.data.y,
            beta,
            fraction,
            problem.validation.seed,
            refit,
            check=st.check,
        )


def _sigma_bar(
    problem: Problem, model: GPModel, run: StageRunner
) -> tuple[tuple[SigmaBar, ...], DeterministicBound]:
    with run.stage("sigma_bar", problem.n) as st:
        sb = sigma_bars(model, problem.sets.state, check=st.check)
        lipschitz = None if problem.rkhs is None else problem.rkhs.lipschitz
        return sb, deterministic_bound(model, tuple(s.value for s in sb), lipschitz)


def _lower_bound_method(problem: Problem) -> LowerBound:
    """The registered lower-bound method of ``montecarlo.domain``, if it supports the problem."""
    member = lower.member(problem.montecarlo.domain)
    why = member.supports(problem.n)
    if why is not None:
        raise SpecError(why, "montecarlo.domain")
    return member


def _gate(
    problem: Problem,
    model: GPModel,
    sb: tuple[SigmaBar, ...],
    member: LowerBound,
    on_update: Callable[[SequentialState], None] | None,
    run: StageRunner,
    options: RunOptions,
) -> _Gate | None:
    """montecarlo.stop: the method's fixed lower end at β (in its own stage), and the monitor."""
    from certify.statement import sequential

    rule = sequential.rule_for(problem)
    if rule is None:
        return None
    beta = fixed_beta(problem, sb)
    if member.stage is None:
        prepared = member.prepare(problem, model, beta, run.checkpoint.poll("montecarlo"), None)
    else:
        with run.stage(member.stage, problem.n) as st:
            prepared = member.prepare(problem, model, beta, st.check, options.n_jobs)
            st.used(prepared.workers)
    # min(the method's lower end, CS upper end); without one, the CS's own lower end
    fixed = None if prepared.lower is None else sequential.FixedLower(prepared.lower)
    monitor = sequential.SequentialMonitor(rule, beta, lower=fixed, on_update=on_update)
    return _Gate(beta, monitor, prepared)


def _montecarlo(
    problem: Problem, model: GPModel, gate: _Gate | None, run: StageRunner, options: RunOptions
) -> MonteCarloResult:
    from certify.bounds import montecarlo

    mc = problem.montecarlo
    with run.stage("montecarlo", None) as st:  # the engine reports (done, total)
        result = montecarlo.sample_sup_statistics(
            model,
            problem.sets.state,
            mc.grid,
            mc.realizations,
            mc.seed,
            n_jobs=options.n_jobs,
            batch_size=options.batch_size,
            dtype=options.dtype,
            progress=lambda done, total: run.report("montecarlo", done, total),
            stop=None if gate is None else gate.monitor,
            check=st.check,
        )
        st.used(result.workers)
    return result


def _lower_bound(
    problem: Problem,
    model: GPModel,
    sb: tuple[SigmaBar, ...],
    mc: MonteCarloResult,
    member: LowerBound,
    gate: _Gate | None,
    run: StageRunner,
    options: RunOptions,
) -> tuple[LowerResult, SequentialBound | None]:
    """The certified interval: the method's bound on the sample (in its own stage, if it has
    one), or with montecarlo.stop its statement at the stopping time."""
    if gate is not None:
        return _stopped(member, gate, mc.T)
    if member.stage is None:
        check = run.checkpoint.poll("montecarlo")
        return member.compute(problem, model, sb, mc.T, check, options.n_jobs), None
    with run.stage(member.stage, problem.n) as st:
        result = member.compute(problem, model, sb, mc.T, st.check, options.n_jobs)
        st.used(result.workers)
    return result, None


def _controller(
    problem: Problem, model: GPModel, prob: ProbabilisticBound, run: StageRunner
) -> Controller:
    from certify.control.funnel import Controller

    with run.stage("controller"):
        return Controller(_synthesize(problem, np.asarray(prob.beta)), model)


def _simulate(
    problem: Problem,
    controller: Controller,
    model: GPModel,
    truth: Callable[[np.ndarray], np.ndarray] | None,
    run: StageRunner,
) -> ValidationResult:
    from certify.control.simulate import validate

    sets = problem.sets
    with run.stage("simulate") as st:
        st.used(1)
        return validate(
            controller,
            fast_model(model, np.asarray(sets.state, dtype=float)),
            initial=sets.initial,
            target=sets.target,
            truth=truth,
            k=problem.validation.starts,
            seed=problem.validation.seed,
            check=st.check,
        )


def _sign(
    problem: Problem, predicate: dict[str, Any], signer: Any, run: StageRunner, st: Stage
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The in-toto statement of the predicate, and its DSSE envelope when there is a signer."""
    statement = attest.build_statement(
        data=problem.data.source, spec=problem.spec, predicate=predicate
    )
    run.check(st.name)
    envelope = attest.sign_statement(statement, signer) if signer is not None else None
    return statement, envelope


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
