"""The one function that builds a certificate's predicate: :func:`build_predicate`.

Every section of ``predicate`` (CONTRACT, "The certificate") is a frozen pydantic model of
:mod:`certify.statement.schema`; :func:`build_predicate` fills them from the pipeline's results
and nothing else writes a certificate field. The lower-bound method of ``montecarlo.domain``
(:mod:`certify.statement.lower`) writes its own section and words. Reading goes the other way:
:mod:`certify.statement.readback` rebuilds the controller (μ, σ and the law of Theorem 1) from a
certificate alone. The names of both modules are importable from here too.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from certify.statement import lower
from certify.statement.lowerbase import LowerResult
from certify.statement.readback import (
    check_model_rows,
    controller_from_predicate,
    funnel_parameters,
    gp_model,
)
from certify.statement.schema import (
    PREDICATE_TYPE,
    SCHEMA_PATH,
    STATEMENT_TYPE,
    CalibrationOutput,
    CalibrationSection,
    ControllerSection,
    DataRecordSection,
    DerivativeSection,
    DeterministicBoundSection,
    DimensionBoundSection,
    DropSection,
    FactorSection,
    GPDimension,
    GPSection,
    ModelOutput,
    ModelSection,
    PlantSection,
    Predicate,
    ProbabilisticBoundSection,
    ProbabilitySearchSection,
    ResidualSummary,
    RowChoiceSection,
    SamplerSection,
    SetsSection,
    Statement,
    StoppingRuleSection,
    ValidationSection,
    json_schema,
    json_schema_text,
    parse_statement,
)

if TYPE_CHECKING:  # the builder reads these results; the schema itself needs none of them
    from certify.bounds.boxstatement import BoxStatement
    from certify.bounds.calibration import Calibration
    from certify.bounds.correlation import FactorInfo
    from certify.bounds.montecarlo import MonteCarloResult
    from certify.bounds.rkhs import DeterministicBound, SigmaBar
    from certify.bounds.stats import (
        BetaForProbability,
        ConfidenceInterval,
        DimensionBound,
        ProbabilisticBound,
    )
    from certify.control.funnel import Controller, FunnelParameters
    from certify.control.simulate import PlantSummary, ValidationResult
    from certify.model.gp import FitReport, GPModel
    from certify.model.subsets import ModelBuild, RowChoice
    from certify.statement.sequential import SequentialBound
    from certify.statement.spec_problem import Problem

__all__ = [
    "PREDICATE_TYPE",
    "SCHEMA_PATH",
    "STATEMENT_TYPE",
    "Predicate",
    "Statement",
    "build_predicate",
    "check_model_rows",
    "controller_from_predicate",
    "funnel_parameters",
    "gp_model",
    "guarantee_text",
    "json_schema",
    "json_schema_text",
    "parse_statement",
]


# --------------------------------------------------------------------------------------------
# The one builder


def _floats(a: Any) -> Any:
    return np.asarray(a, dtype=float).tolist()


def _gp(
    problem: Problem,
    fit: Sequence[FitReport],
    sb: Sequence[SigmaBar],
    build: ModelBuild | None = None,
) -> GPSection:
    given = problem.gp.hyperparameters is not None
    subset = None if build is None else build.fit_subset
    reduction = None if build is None else build.reduction
    model_points = None if build is None else len(build.model.outputs[0].X)
    return GPSection(
        kernel="squared_exponential_ard",
        hyperparameters_source="given" if given else "fitted",
        restarts=0 if given else problem.gp.restarts,
        dimensions=[_gp_dimension(r, s, subset is not None) for r, s in zip(fit, sb, strict=True)],
        data_points=problem.N,
        model_points=model_points,
        fit_subset=None if subset is None else _row_choice(subset),
        reduction=None if reduction is None or build is None else _row_choice(reduction, build),
    )


def _gp_dimension(r: FitReport, s: SigmaBar, subset: bool) -> GPDimension:
    interval = r.noise_interval
    return GPDimension(
        signal_std=r.hyper.signal_std,
        lengthscales=list(r.hyper.lengthscales),
        noise_std=r.noise_std,
        noise_source="fitted" if r.noise_fitted else "given",
        log_marginal_likelihood=r.log_marginal_likelihood,
        sigma_bar=s.value,
        sigma_bar_argmax=list(s.argmax),
        sigma_bar_method=(
            f"grid scan {'x'.join(map(str, s.scan_grid))} over X, then bounded "
            "L-BFGS-B polishing of the best candidates"
        ),
        at_bound=list(r.at_bound),
        noise_std_interval=None if interval is None else list(interval),
        fit_log_marginal_likelihood=r.fit_log_marginal_likelihood if subset else None,
        fit_coarse_points=r.coarse_points,
    )


def _row_choice(c: RowChoice, build: ModelBuild | None = None) -> RowChoiceSection:
    from certify.model.subsets import rows_digest

    rows = None
    if build is not None:
        first = build.model.outputs[0]
        rows = rows_digest(first.X, np.stack([o.y for o in build.model.outputs], axis=1))
    return RowChoiceSection(
        rule=c.rule,  # type: ignore[arg-type]  # checked by pydantic
        description=c.description,
        points=c.points,
        rows_in=c.rows_in,
        seed=c.seed,
        indices=list(c.indices),
        indices_sha256=c.indices_sha256,
        rows_sha256=rows,
        max_residual_variance=c.max_residual_variance,
        lengthscales=None if c.lengthscales is None else list(c.lengthscales),
        noise_ratio=c.noise_ratio,
    )


def data_record_section(problem: Problem) -> DataRecordSection | None:
    """The data as sent (form, rows) and, for trajectories, how ẋ was estimated."""
    data = problem.data
    if data.shape is None:
        return None
    rec = data.derivative
    if rec is None:
        return DataRecordSection(form=data.shape.form, rows=data.shape.rows, points=problem.N)
    if rec.method == "savgol":
        h = (max(rec.window or (1,)) - 1) // 2
        edges = f"trimmed: {h} samples at each end of each stretch (no centred window fits)"
    else:
        edges = "kept: the spline's derivative is less accurate at the first and last samples"
    derivative = DerivativeSection(
        method=rec.method,
        method_source=rec.method_source,
        window=None if rec.window is None else list(rec.window),
        window_source=rec.window_source,
        polyorder=rec.polyorder,
        dt=None if rec.dt is None else list(rec.dt),
        lam=rec.lam,
        lam_source=rec.lam_source,
        stride=rec.stride,
        gap_factor=rec.gap_factor,
        edges=edges,
        measurement_noise_std=_optional_list(rec.measurement_noise_std),
        derivative_error_std=_optional_list(rec.derivative_error_std),
    )
    return DataRecordSection(
        form=data.shape.form,
        rows=data.shape.rows,
        points=problem.N,
        runs=rec.runs,
        pieces=rec.pieces,
        derivative=derivative,
        dropped=[DropSection(reason=d.reason, rows=d.rows, runs=d.runs) for d in rec.drops],
    )


def _optional_list(v: Sequence[float] | None) -> list[float] | None:
    return None if v is None else [float(a) for a in v]


def _dimension(d: DimensionBound) -> DimensionBoundSection:
    return DimensionBoundSection(successes=d.successes, interval=d.interval.to_list())


def _factor(f: FactorInfo) -> FactorSection:
    return FactorSection(
        output=f.output,
        method=f.method,
        precision=f.precision,
        rank=f.rank,
        points=f.points,
        tolerance_requested=f.tolerance_requested,
        tolerance=f.tolerance,
        tolerance_reached=f.tolerance_reached,
        max_residual_variance=f.max_residual_variance,
        max_diagonal_excess=f.max_diagonal_excess,
        noise_floor=f.noise_floor,
        sigma_rel_diff_vs_model=f.sigma_rel_diff_vs_model,
        dtype=f.dtype,
        seconds=f.seconds,
        prior_rank=f.prior_rank,
        prior_residual=f.prior_residual,
    )


def sampler_section(mc: MonteCarloResult) -> SamplerSection:
    from certify.bounds.montecarlo import RESIDUAL_NOTE, STREAMS_NOTE

    return SamplerSection(
        grid=list(mc.grid),
        realizations=mc.realizations,
        seed=mc.seed,
        dtype=mc.dtype,
        chunk=mc.chunk,
        streams=STREAMS_NOTE,
        factors=[_factor(f) for f in mc.factors],
        residual=RESIDUAL_NOTE,
        elapsed_s=mc.elapsed,
        factor_s=mc.factor_seconds,
        sampling_s=mc.sampling_seconds,
        flops=mc.flops,
        sampling_gflops=mc.sampling_gflops,
        workers=mc.workers,
        requested=mc.requested,
    )


def _search(
    found: BetaForProbability | None, result: LowerResult
) -> ProbabilitySearchSection | None:
    """How β was found; a lower-bound method may read it off its own lower end (the box keeps
    the grid's own search beside it as ``grid_beta`` and in the message)."""
    if found is None:
        return None
    grid = ProbabilitySearchSection(
        probability=found.probability,
        confidence=found.confidence,
        realizations=found.realizations,
        reachable=found.reachable,
        beta=found.beta,
        max_certifiable=found.max_certifiable,
        realizations_needed=found.realizations_needed,
        message=found.message,
    )
    update = lower.member(result.method).search_update(result, found)
    return grid.model_copy(update=update) if update else grid


def _probabilistic(
    problem: Problem,
    sigma_bar: Sequence[float],
    mc: MonteCarloResult,
    result: LowerResult,
    seq: SequentialBound | None = None,
) -> ProbabilisticBoundSection:
    """The grid statement, its lower ends replaced by the method's own statement where it has
    one (the box: docs/box_bound.md); with montecarlo.stop, the stopping rule and its decision
    (certify.statement.sequential)."""
    prob, member = result.probabilistic, lower.member(result.method)
    per = [_dimension(d) for d in prob.per_dimension]
    interval, method = prob.interval.to_list(), prob.method
    own = result.statement
    if own is not None:
        interval = own.interval.to_list()
        method = f"{own.method} Grid statement: {prob.method}"
        if seq is not None and member.gate_note is not None:
            method = f"{method} {member.gate_note}"
        per = [
            DimensionBoundSection(
                successes=d.successes, interval=ci.to_list(), grid_interval=d.interval
            )
            for d, ci in zip(per, own.per_dimension, strict=True)
        ]
    return ProbabilisticBoundSection(
        beta=list(prob.beta),
        band=[float(b * s) for b, s in zip(prob.beta, sigma_bar, strict=True)],
        realizations=prob.realizations,
        confidence=prob.confidence,
        successes=prob.successes,
        estimate=prob.estimate,
        interval=interval,
        method=method,
        per_dimension=per,
        scenario_beta=list(prob.scenario_beta),
        scenario_lower_bound=prob.scenario_lower_bound,
        scenario_violation=prob.scenario_violation,
        scenario_violation_per_dimension=prob.scenario_violation_per_dimension,
        grid=list(problem.montecarlo.grid),
        seed=problem.montecarlo.seed,
        bound_mode=problem.bound.mode,
        sampler=sampler_section(mc),
        domain=member.name,
        grid_interval=prob.interval.to_list(),
        lower_bound=member.certificate_section(result),
        probability_search=_search(result.search, result),
        **({} if seq is None else _sequential_fields(seq, result)),
    )


def _sequential_fields(seq: SequentialBound, result: LowerResult) -> dict[str, Any]:
    from certify.statement.sequential import SCENARIO_METHOD

    rule, member = seq.rule, lower.member(result.method)
    words = member.gate_words
    return {
        "sequential": True,
        "decision": seq.decision,
        "min_probability": rule.min_probability,
        "max_realizations": rule.max_realizations,
        "stopping_rule": StoppingRuleSection(
            min_probability=rule.min_probability,
            confidence=rule.confidence,
            max_realizations=rule.max_realizations,
            check_every=rule.check_every,
            lower_end=member.gate_lower_end or "confidence_sequence",  # type: ignore[arg-type]
            rule=rule.description() if words is None else rule.description(words),
        ),
        "scenario_method": SCENARIO_METHOD,
    }


def deterministic_section(det: DeterministicBound) -> DeterministicBoundSection:
    exists = det.error is None
    return DeterministicBoundSection(
        lipschitz=list(det.lipschitz),
        lipschitz_source=det.lipschitz_source,  # type: ignore[arg-type]  # checked by pydantic
        rkhs_norm_bound=list(det.rkhs_norm_bound),
        radicand=list(det.radicand),
        lipschitz_method=det.lipschitz_method or None,
        error=det.error,
        beta_tilde=list(det.beta_tilde or ()) if exists else None,
        beta_tilde_sigma_bar=list(det.beta_tilde_sigma_bar or ()) if exists else None,
    )


def controller_section(p: FunnelParameters) -> ControllerSection:
    """The certificate's `controller` section of Theorem 1's constants."""
    from certify.control.funnel import LAW

    return ControllerSection(
        eta=_floats(p.eta),
        rho0=_floats(p.rho0),
        rho_inf=_floats(p.rho_inf),
        decay=_floats(p.decay),
        decay_max=p.decay_max,
        c=_floats(p.c),
        d=_floats(p.d),
        beta=_floats(p.beta),
        g=_floats(p.g),
        reach_time=p.reach_time,
        boundary_layer=_floats(p.boundary_layer),
        law=LAW,
        reach_time_per_dimension=_floats(p.reach_time_per_dimension),
        rho_star=_floats(p.rho_star),
        rho_inf_fraction=p.rho_inf_fraction,
        xi_nonempty=list(p.xi_nonempty),
        construction=list(p.construction),
        initial=_floats(p.initial),
        target=_floats(p.target),
        invariant_box=_floats(p.invariant_box),
    )


def model_section(model: GPModel, learned_noise: bool | None = None) -> ModelSection:
    """Everything needed to evaluate μ and σ exactly anywhere (the certificate's `model`).

    ``learned_noise``: write each output's σ_f (default: when the outputs' σ_f differ)."""
    from certify.model.gp import MODEL_FORMULA

    first = model.outputs[0]
    learned = (
        len({o.noise_std for o in model.outputs}) > 1 if learned_noise is None else learned_noise
    )
    return ModelSection(
        kernel="squared_exponential_ard",
        prior_mean="zero",
        formula=MODEL_FORMULA,
        noise_std=first.noise_std,
        x=first.X.tolist(),
        outputs=[
            ModelOutput(
                y=o.y.tolist(),
                signal_std=o.hyper.signal_std,
                lengthscales=list(o.hyper.lengthscales),
                jitter=o.jitter,
                noise_std=o.noise_std if learned else None,
            )
            for o in model.outputs
        ],
    )


def _plant(s: PlantSummary) -> dict[str, Any]:
    return {
        "trajectories": s.trajectories,
        "reached": s.reached,
        "reached_by_reach_time": s.reached_by_reach_time,
        "funnel_violations": s.funnel_violations,
        "max_reach_time": s.max_reach_time,
        "max_abs_u": s.max_abs_u,
    }


def validation_section(v: ValidationResult) -> ValidationSection:
    return ValidationSection(
        **_plant(v.total),
        reach_time_bound=v.reach_time,
        t_final=v.t_final,
        integrator=v.integrator,
        plants={k: PlantSection(**_plant(s)) for k, s in v.per_plant.items()},
        ok=v.ok,
        gp_evaluation=None if v.gp_evaluation == "exact" else v.gp_evaluation,
    )


def guarantee_text(
    problem: Problem,
    prob: ProbabilisticBound,
    reach_time: float,
    box: BoxStatement | None = None,
    seq: SequentialBound | None = None,
    *,
    result: LowerResult | None = None,
) -> str:
    """The guarantee in words a control engineer can check by hand. Intervals are rounded
    outward to 6 decimals, so the text never claims more than the numbers. ``result``: the
    lower-bound method's (default: the box statement ``box`` if given, else the grid's)."""
    from certify.bounds.stats import round_outward

    def shown(ci: ConfidenceInterval) -> str:
        r = round_outward(ci, 6)
        return f"[{r.lo:.6f}, {r.hi:.6f}]"

    result = result or _lower_result(prob, box)
    member = lower.member(result.method)
    reach = (
        "On E(beta), the funnel controller with the parameters below keeps every trajectory "
        f"from X_a inside the funnel and inside X_b from t = {reach_time:.6g} on (Theorem 1)."
    )
    if seq is None:
        interval = member.guarantee(problem, result, shown)
    else:
        interval = _sequential_guarantee(problem, prob, seq, result, shown)
    return f"{interval} {reach}{member.caveat}"


def _lower_result(
    prob: ProbabilisticBound,
    box: BoxStatement | None,
    search: BetaForProbability | None = None,
) -> LowerResult:
    """The older call form (a box statement or none) as a lower-bound result."""
    return LowerResult("grid" if box is None else "box", prob, search, box)


def _sequential_guarantee(
    problem: Problem,
    prob: ProbabilisticBound,
    seq: SequentialBound,
    result: LowerResult,
    shown: Any,
) -> str:
    """The statement of a sequential run (montecarlo.stop), with its decision."""
    rule = seq.rule
    p = f"{rule.min_probability:g}"
    grid = "x".join(map(str, problem.montecarlo.grid))
    verdict = {
        "pass": f"the certified lower bound is >= {p} (decision: pass)",
        "fail": f"the certified upper bound is < {p} (decision: fail)",
        "undecided": (
            f"neither was shown within {rule.max_realizations} realizations (decision: undecided)"
        ),
    }[seq.decision]
    sample = (
        f"an anytime-valid confidence sequence over {prob.successes} of {prob.realizations} "
        f"posterior realizations on the {grid} grid over X, valid at the data-dependent "
        "stopping time of the sequential rule"
    )
    member = lower.member(result.method)
    return member.sequential_guarantee(problem, result, seq, sample, verdict, shown)


def calibration_section(c: Calibration) -> CalibrationSection:
    """``validation.holdout``: the held-out calibration (certify.bounds.calibration)."""
    from certify.bounds.calibration import SPLIT_RULE, quantile_levels
    from certify.model.subsets import indices_digest

    levels = list(quantile_levels())
    outputs = [
        CalibrationOutput(
            beta=b,
            nominal=o.nominal,
            covered=o.covered,
            n=o.n,
            coverage=o.coverage,
            interval=list(o.interval),
            ok=o.ok,
            z=ResidualSummary(
                mean=o.z_mean,
                sd=o.z_sd,
                max_abs=o.z_max_abs,
                levels=levels,
                quantiles=list(o.z_quantiles),
            ),
        )
        for b, o in zip(c.beta, c.outputs, strict=True)
    ]
    return CalibrationSection(
        holdout=c.holdout,
        seed=c.seed,
        rule=SPLIT_RULE,
        rows_in=c.rows_total,
        held_out=len(c.rows),
        indices=list(c.rows),
        indices_sha256=indices_digest(c.rows),
        confidence=c.confidence,
        outputs=outputs,
        ok=c.ok,
        warnings=list(c.warnings()),
    )


def build_predicate(
    problem: Problem,
    *,
    fit: Sequence[FitReport],
    sigma_bar: Sequence[SigmaBar],
    deterministic: DeterministicBound,
    montecarlo: MonteCarloResult,
    probabilistic: ProbabilisticBound,
    search: BetaForProbability | None,
    controller: Controller,
    validation: ValidationResult,
    box: BoxStatement | None = None,
    sequential: SequentialBound | None = None,
    build: ModelBuild | None = None,
    lower_bound: LowerResult | None = None,
    calibration: Calibration | None = None,
) -> Predicate:
    """The certificate's predicate from the pipeline's results: the one place it is written.

    ``sequential`` (montecarlo.stop): the stopped run; ``probabilistic`` is then its grid
    statement (:meth:`certify.statement.sequential.SequentialBound.grid_bound`). ``build``: how the
    model's rows were chosen (fit subset, reduction; certify.model.subsets). ``lower_bound``:
    the lower-bound method's result (certify.statement.lower); without it, ``box`` (a box
    statement) or the grid statement. ``calibration``: the held-out calibration (holdout)."""
    params = controller.params
    learned = any(r.noise_fitted for r in fit)
    result = lower_bound or _lower_result(probabilistic, box, search)
    return Predicate(
        gp=_gp(problem, fit, sigma_bar, build),
        probabilistic_bound=_probabilistic(
            problem, [s.value for s in sigma_bar], montecarlo, result, sequential
        ),
        deterministic_bound=deterministic_section(deterministic),
        controller=controller_section(params),
        model=model_section(controller.model, learned),  # type: ignore[arg-type]  # a GPModel
        validation=validation_section(validation),
        sets=SetsSection(
            state=problem.sets.state.tolist(),
            initial=problem.sets.initial.tolist(),
            target=problem.sets.target.tolist(),
        ),
        guarantee=guarantee_text(
            problem, probabilistic, params.reach_time, seq=sequential, result=result
        ),
        data=data_record_section(problem),
        calibration=None if calibration is None else calibration_section(calibration),
    )
