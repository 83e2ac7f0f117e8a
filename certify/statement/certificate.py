"""The certificate's predicate as one executable schema, and the one function that builds it.

Every section of ``predicate`` (CONTRACT, "The certificate") is a frozen pydantic model below;
:func:`build_predicate` fills them from the pipeline's results and nothing else writes a
certificate field. :func:`json_schema` is the published JSON Schema of the whole in-toto
statement (``docs/certificate.schema.json``, and the ``Statement`` schema of the service's
OpenAPI document), so an independent verifier can validate a certificate without this code.

The schema is versioned by the predicate type (``.../reachability/v1``): fields may be added
freely; renaming or dropping one needs a new version. Reading goes the other way:
:func:`controller_from_predicate` rebuilds the controller (μ, σ and the law of Theorem 1) from
a certificate alone.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

import numpy as np
from pydantic import ConfigDict, Field, ValidationError
from pydantic.fields import FieldInfo

from certify.base.errors import InvalidStatementError
from certify.statement import lower
from certify.statement.lowerbase import LowerResult
from certify.statement.section import (
    OMIT_IF_NONE,
    Interval,
    Matrix,
    Section,
    Vector,
    absent_if_none,
)

if TYPE_CHECKING:  # the builder reads these results; the schema itself needs none of them
    from certify.bounds.boxstatement import BoxStatement
    from certify.bounds.montecarlo import FactorInfo, MonteCarloResult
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
    from certify.statement.spec import Problem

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
]

STATEMENT_TYPE = "https://in-toto.io/Statement/v1"
PREDICATE_TYPE = "https://funnel-certify.dev/reachability/v1"
#: The published JSON Schema of a statement (``python tools/certificate_schema.py`` writes it;
#: a test keeps it equal to :func:`json_schema`).
SCHEMA_PATH = Path(__file__).resolve().parent.parent.parent / "docs" / "certificate.schema.json"

_absent_if_none = absent_if_none


# --------------------------------------------------------------------------------------------
# gp


class GPDimension(Section):
    """One output GP: its hyperparameters, evidence and σ̄_i = max over X of σ_i."""

    signal_std: float
    lengthscales: Vector
    noise_std: float = Field(description="σ_f used by this output (given, or learned)")
    noise_source: Literal["given", "fitted"]
    log_marginal_likelihood: float = Field(
        description="of the posterior used (on the rows of `model`), at these hyperparameters"
    )
    sigma_bar: float
    sigma_bar_argmax: Vector
    sigma_bar_method: str
    at_bound: list[bool] = Field(
        description="per log-parameter (log s, log l_j, and log(noise_std / s) when learned): "
        "the fit ended at its bound"
    )
    noise_std_interval: Interval | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="learned noise: approximate 95 % interval exp(log σ_f ± 1.96 sd), sd from "
        "the Laplace approximation (inverse negative LML Hessian over the free log-parameters)",
    )
    fit_log_marginal_likelihood: float | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="with a fit subset: the LML the optimiser reached on the fit subset",
    )


class RowChoiceSection(Section):
    """Which rows of the data (as given) a stage used, and how they were chosen."""

    rule: Literal["maximin", "greedy_posterior_variance"]
    description: str
    points: int
    rows_in: int
    seed: int
    indices: list[int] = Field(description="sorted row indices into the data as given")
    indices_sha256: str = Field(description="SHA-256 of the canonical JSON of `indices`")
    rows_sha256: str | None = Field(
        None,
        exclude_if=_absent_if_none,
        description='reduction: SHA-256 of the canonical JSON {"x": rows, "y": rows} of the '
        "rows the posterior is conditioned on (`model.x` and the outputs' y as columns)",
    )
    max_residual_variance: float | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="reduction: the largest posterior variance left at an unchosen row, in "
        "units of the selection kernel's unit signal variance",
    )
    lengthscales: Vector | None = OMIT_IF_NONE
    noise_ratio: float | None = OMIT_IF_NONE


class GPSection(Section):
    kernel: Literal["squared_exponential_ard"]
    hyperparameters_source: Literal["given", "fitted"]
    restarts: int
    dimensions: list[GPDimension]
    data_points: int = Field(description="rows of the data as given")
    model_points: int | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="rows the posterior is conditioned on (fewer than data_points after a "
        "reduction, see `reduction`)",
    )
    fit_subset: RowChoiceSection | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="gp.fit_points: the rows the hyperparameters were fitted on",
    )
    reduction: RowChoiceSection | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="data.max_points: the rows the posterior is conditioned on",
    )


# --------------------------------------------------------------------------------------------
# data


class DerivativeSection(Section):
    """How ẋ was estimated from trajectories (certify.model.derivatives)."""

    method: Literal["savgol", "spline"]
    method_source: Literal["given", "default"] = Field(
        description="default: savgol when every run is uniformly sampled, else spline"
    )
    window: list[int] | None = Field(
        None, exclude_if=_absent_if_none, description="Savitzky–Golay window per state"
    )
    window_source: Literal["given", "plug-in"] | None = OMIT_IF_NONE
    polyorder: int | None = OMIT_IF_NONE
    dt: Interval | None = Field(
        None, exclude_if=_absent_if_none, description="least and largest sample period"
    )
    lam: float | None = OMIT_IF_NONE
    lam_source: Literal["given", "gcv"] | None = OMIT_IF_NONE
    stride: int = Field(description="one derivative kept per this many samples")
    gap_factor: float = Field(description="a step above this many median steps splits a run")
    edges: str
    measurement_noise_std: Vector | None = Field(
        None, exclude_if=_absent_if_none, description="estimated from third differences"
    )
    derivative_error_std: Vector | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="predicted RMS error of ẋ (noise through the filter and leading bias)",
    )


class DropSection(Section):
    reason: str
    rows: int
    runs: int


class DataRecordSection(Section):
    """What was sent and what the GP was conditioned on."""

    form: Literal["x_y", "x_xdot_u", "trajectories"]
    rows: int = Field(description="rows (samples) as sent")
    points: int = Field(description="pairs (x, y) the GP is conditioned on")
    runs: int | None = OMIT_IF_NONE
    pieces: int | None = Field(
        None, exclude_if=_absent_if_none, description="runs split at gaps into this many"
    )
    derivative: DerivativeSection | None = OMIT_IF_NONE
    dropped: list[DropSection] | None = OMIT_IF_NONE


# --------------------------------------------------------------------------------------------
# probabilistic_bound


class DimensionBoundSection(Section):
    successes: int
    interval: Interval
    grid_interval: Interval | None = OMIT_IF_NONE


class FactorSection(Section):
    """How one output's correlation on the grid was factored (montecarlo.FactorInfo)."""

    output: int
    method: str
    precision: str
    rank: int
    points: int
    tolerance_requested: float
    tolerance: float
    tolerance_reached: bool
    max_residual_variance: float
    max_diagonal_excess: float
    noise_floor: float
    sigma_rel_diff_vs_model: float
    dtype: str
    seconds: float
    prior_rank: int | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="precision extended_low_rank: rank of the long-double factor of the prior "
        "kernel on data and grid",
    )
    prior_residual: float | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="precision extended_low_rank: its largest residual variance / s^2",
    )


class SamplerSection(Section):
    """How the realizations were drawn (everything but the statistics T themselves)."""

    grid: list[int]
    realizations: int
    seed: int
    dtype: str
    chunk: int
    streams: str
    factors: list[FactorSection]
    residual: str
    elapsed_s: float
    factor_s: float
    sampling_s: float
    flops: float
    sampling_gflops: float
    workers: int
    requested: int | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="with montecarlo.stop: the cap asked for (realizations were drawn)",
    )


class StoppingRuleSection(Section):
    """``montecarlo.stop``: when the sequential sampling stopped (certify.statement.sequential)."""

    min_probability: float
    confidence: float
    max_realizations: int
    check_every: int
    lower_end: Literal["confidence_sequence", "kac_rice"] = Field(
        description="what the pass side compared with p: the grid confidence sequence's lower "
        "end, or the box's Kac–Rice lower end (computed before sampling)"
    )
    rule: str


class ProbabilitySearchSection(Section):
    """The `probability` mode: how the smallest common β certified at level p was found."""

    probability: float
    confidence: float
    realizations: int
    reachable: bool
    beta: float | None
    max_certifiable: float
    realizations_needed: int
    message: str
    domain: Literal["box", "grid"] | None = OMIT_IF_NONE
    grid_beta: float | None = OMIT_IF_NONE


_DOMAIN_WORDS = "'box': interval[0] holds on the continuous box X; 'grid': on grid points"


class ProbabilisticBoundSection(Section):
    """Proposition 1 estimated by Monte-Carlo: P(E(β)) with a Clopper–Pearson interval."""

    beta: Vector
    band: Vector = Field(description="β_i σ̄_i")
    realizations: int
    confidence: float
    successes: int
    estimate: float
    interval: Interval
    method: str
    per_dimension: list[DimensionBoundSection]
    scenario_beta: Vector
    scenario_lower_bound: float
    scenario_violation: float
    scenario_violation_per_dimension: float
    grid: list[int]
    seed: int
    bound_mode: Literal["beta", "band", "probability"]
    sampler: SamplerSection
    # The two fields of the lower-bound method: their types follow certify.statement.lower
    # (_follow_registry below): ``domain`` names a member, ``lower_bound`` is its section (a
    # union discriminated by ``method``).
    domain: str = Field(description=_DOMAIN_WORDS)
    grid_interval: Interval = Field(description="the grid-only Clopper–Pearson interval")
    lower_bound: Section | None = OMIT_IF_NONE
    probability_search: ProbabilitySearchSection | None = OMIT_IF_NONE
    # With montecarlo.stop (sequential sampling; `realizations` then counts the rows drawn):
    sequential: bool | None = OMIT_IF_NONE
    decision: Literal["pass", "fail", "undecided"] | None = OMIT_IF_NONE
    min_probability: float | None = OMIT_IF_NONE
    max_realizations: int | None = OMIT_IF_NONE
    stopping_rule: StoppingRuleSection | None = OMIT_IF_NONE
    scenario_method: str | None = OMIT_IF_NONE


# --------------------------------------------------------------------------------------------
# deterministic_bound, controller, model, validation, sets


class DeterministicBoundSection(Section):
    """Lemmas 4–5: β̃_i from an RKHS-norm bound, or the reason it does not exist (`error`)."""

    lipschitz: Vector
    lipschitz_source: Literal["given", "estimated"]
    rkhs_norm_bound: Vector
    radicand: Vector
    lipschitz_method: str | None = OMIT_IF_NONE
    error: str | None = OMIT_IF_NONE
    beta_tilde: Vector | None = OMIT_IF_NONE
    beta_tilde_sigma_bar: Vector | None = OMIT_IF_NONE


class ControllerSection(Section):
    """All constants of Theorem 1 (CONTRACT keys first, then what re-checking needs)."""

    eta: Vector
    rho0: Vector
    rho_inf: Vector
    decay: Vector
    decay_max: float
    c: Vector
    d: Vector
    beta: Vector
    g: Matrix
    reach_time: float
    boundary_layer: Vector = Field(description="φ_i of the smoothed sign; 0 = the pure sign")
    law: str
    reach_time_per_dimension: Vector
    rho_star: Vector
    rho_inf_fraction: float
    xi_nonempty: list[bool]
    construction: list[str]
    initial: Matrix
    target: Matrix
    invariant_box: Matrix


class ModelOutput(Section):
    y: Vector
    signal_std: float
    lengthscales: Vector
    jitter: float
    noise_std: float | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="this output's σ_f when learned (else the section's noise_std)",
    )


class ModelSection(Section):
    """Everything needed to evaluate μ(x) and σ(x) exactly anywhere."""

    kernel: Literal["squared_exponential_ard"]
    prior_mean: Literal["zero"]
    formula: str
    noise_std: float = Field(
        description="σ_f of every output; where outputs[i].noise_std is present (learned "
        "noise) that one is output i's, and this is output 0's"
    )
    x: Matrix
    outputs: list[ModelOutput]


class PlantSection(Section):
    trajectories: int
    reached: int
    reached_by_reach_time: int
    funnel_violations: int
    max_reach_time: float | None
    max_abs_u: float


class ValidationSection(PlantSection):
    """Closed-loop simulation summary (all plants together), then per plant."""

    reach_time_bound: float
    t_final: float
    integrator: str
    plants: dict[str, PlantSection]
    ok: bool
    gp_evaluation: str | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="how the simulation evaluated μ and σ: 'exact', or at large N σ through "
        "the low-rank identity of certify/bounds/fastposterior.py with the largest relative gap "
        "bound of σ² to the exact one (μ exact)",
    )


class SetsSection(Section):
    state: Matrix
    initial: Matrix
    target: Matrix


class BlasLibrarySection(Section):
    """One BLAS/LAPACK or OpenMP library loaded when the statement was made (threadpoolctl)."""

    user_api: str = Field(description="'blas' or 'openmp'")
    internal_api: str = Field(description="e.g. openblas, mkl, blis, flexiblas, openmp")
    version: str | None
    kernel: str | None = Field(
        description="the kernel in use (OpenBLAS/BLIS `architecture`, e.g. SkylakeX, Haswell; "
        "OPENBLAS_CORETYPE overrides it); null where the library does not say"
    )
    threading_layer: str | None
    num_threads: int
    prefix: str
    filename: str = Field(description="the shared object's file name (numpy's and scipy's)")


class Software(Section):
    """What computed the certificate: the package, and (since issue 20) the numerical stack
    below it (certify.base.stack). The stack's fields are absent from older certificates."""

    name: str
    version: str
    python: str | None = OMIT_IF_NONE
    implementation: str | None = OMIT_IF_NONE
    numpy: str | None = OMIT_IF_NONE
    scipy: str | None = OMIT_IF_NONE
    blas: list[BlasLibrarySection] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="the BLAS/LAPACK (and OpenMP) libraries loaded, with version and kernel",
    )
    threads: dict[str, int] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="threads per user API (blas, openmp) when the statement was made, and "
        "`cpus`; the fit, σ̄ polish, Monte-Carlo and simulation pin BLAS to 1 thread",
    )
    environment: dict[str, str] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="thread and kernel environment variables that were set "
        "(OPENBLAS_NUM_THREADS, OMP_NUM_THREADS, OPENBLAS_CORETYPE, ...)",
    )
    cpu: str | None = OMIT_IF_NONE
    machine: str | None = OMIT_IF_NONE
    platform: str | None = OMIT_IF_NONE
    lock: str | None = Field(
        None,
        exclude_if=_absent_if_none,
        pattern="^(sha256:[0-9a-f]{64}|unlocked)$",
        description="sha256 of the requirements.lock the install came from, or 'unlocked'",
    )


class Predicate(Section):
    """The predicate of ``https://funnel-certify.dev/reachability/v1``."""

    gp: GPSection
    probabilistic_bound: ProbabilisticBoundSection
    deterministic_bound: DeterministicBoundSection
    controller: ControllerSection
    model: ModelSection
    validation: ValidationSection
    sets: SetsSection
    guarantee: str
    data: DataRecordSection | None = OMIT_IF_NONE
    # Added by attest.build_statement when the statement is made:
    spec_digest: str | None = OMIT_IF_NONE
    software: Software | None = OMIT_IF_NONE
    created: str | None = OMIT_IF_NONE


class Digest(Section):
    sha256: Annotated[str, Field(pattern="^[0-9a-f]{64}$")]


class Subject(Section):
    name: str
    digest: Digest


class Statement(Section):
    """An in-toto Statement v1 carrying the reachability predicate."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    type_: Literal["https://in-toto.io/Statement/v1"] = Field(alias="_type")
    subject: Annotated[list[Subject], Field(min_length=1)]
    predicate_type: Literal["https://funnel-certify.dev/reachability/v1"] = Field(
        alias="predicateType"
    )
    predicate: Predicate


def _follow_registry() -> None:
    """Type ``domain`` and ``lower_bound`` from the registry of lower-bound methods and rebuild
    the models that contain them: ``domain`` is one of its names, ``lower_bound`` the section of
    one of its members, discriminated by the section's ``Literal`` ``method``."""
    names = tuple(lower.REGISTRY)
    sections = tuple(m.section for m in lower.REGISTRY.values() if m.section is not None)
    fields = ProbabilisticBoundSection.model_fields
    fields["domain"] = FieldInfo.from_annotated_attribute(
        Literal[names],  # type: ignore[arg-type]
        Field(description=_DOMAIN_WORDS),
    )
    union: Any = (
        sections[0]
        if len(sections) == 1
        else Annotated[Union[sections], Field(discriminator="method")]  # noqa: UP007
    )
    fields["lower_bound"] = FieldInfo.from_annotated_attribute(union | None, OMIT_IF_NONE)
    for model in (ProbabilisticBoundSection, Predicate, Statement):
        model.model_rebuild(force=True)


_follow_registry()
lower.on_register(_follow_registry)


def json_schema() -> dict[str, Any]:
    """The JSON Schema (2020-12) of a certificate's statement, as published."""
    schema = Statement.model_json_schema(by_alias=True)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://funnel-certify.dev/reachability/v1/statement.schema.json",
        **schema,
    }


def json_schema_text() -> str:
    """:func:`json_schema` as the bytes of ``docs/certificate.schema.json``."""
    return json.dumps(json_schema(), indent=2, ensure_ascii=False, sort_keys=True) + "\n"


def parse_statement(statement: Mapping[str, Any]) -> Statement:
    """Validate a statement against the schema. Raises InvalidStatementError naming the field."""
    try:
        return Statement.model_validate(statement)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "statement"
        raise InvalidStatementError(
            f"{where}: {first['msg']} ({e.error_count()} problem(s) in the statement)"
        ) from None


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
) -> Predicate:
    """The certificate's predicate from the pipeline's results: the one place it is written.

    ``sequential`` (montecarlo.stop): the stopped run; ``probabilistic`` is then its grid
    statement (:meth:`certify.statement.sequential.SequentialBound.grid_bound`). ``build``: how the
    model's rows were chosen (fit subset, reduction; certify.model.subsets). ``lower_bound``:
    the lower-bound method's result (certify.statement.lower); without it, ``box`` (a box
    statement) or the grid statement."""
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
    )


# --------------------------------------------------------------------------------------------
# Reading a certificate back


def gp_model(section: Mapping[str, Any]) -> GPModel:
    """The exact GP model of a certificate's `model` section."""
    from certify.model.gp import GPModel, GPPosterior, Hyperparameters

    try:
        m = ModelSection.model_validate(section)
    except ValidationError as e:
        raise InvalidStatementError(f"model: section is incomplete or malformed: {e}") from None
    X = np.asarray(m.x, dtype=float)
    outs = tuple(
        GPPosterior.condition(
            X,
            np.asarray(o.y, float),
            Hyperparameters(o.signal_std, tuple(o.lengthscales)),
            m.noise_std if o.noise_std is None else o.noise_std,
        )
        for o in m.outputs
    )
    return GPModel(outs)


def check_model_rows(predicate: Mapping[str, Any]) -> None:
    """A reduced dataset (``gp.reduction``): the rows of ``model`` are the ones recorded.

    Recomputes ``rows_sha256`` from ``model.x`` and the outputs' y and compares it, and checks
    that ``model`` has ``points`` rows and ``indices`` has as many sorted, distinct entries
    below ``rows_in``. A verifier holding the data can further check
    ``x[indices] == model.x``. Raises InvalidStatementError on a mismatch."""
    from certify.model.subsets import indices_digest, rows_digest

    red = (predicate.get("gp") or {}).get("reduction")
    if red is None:
        return
    model = predicate.get("model") or {}
    try:
        x = np.asarray(model["x"], dtype=float)
        y = np.stack([np.asarray(o["y"], dtype=float) for o in model["outputs"]], axis=1)
        idx = [int(i) for i in red["indices"]]
    except (KeyError, TypeError, ValueError) as e:
        raise InvalidStatementError(f"gp.reduction / model: malformed: {e}") from None
    if len(x) != red.get("points") or len(idx) != len(x):
        raise InvalidStatementError("gp.reduction: points does not match the rows of model.x")
    if idx != sorted(set(idx)) or (idx and not 0 <= idx[0] <= idx[-1] < red.get("rows_in", 0)):
        raise InvalidStatementError("gp.reduction.indices: must be sorted, distinct rows")
    if indices_digest(idx) != red.get("indices_sha256"):
        raise InvalidStatementError("gp.reduction.indices_sha256 does not match its indices")
    if rows_digest(x, y) != red.get("rows_sha256"):
        raise InvalidStatementError(
            "gp.reduction.rows_sha256 does not match the rows of model: the model is not "
            "conditioned on the recorded rows"
        )


def _vector(d: Mapping[str, Any], key: str, n: int | None) -> np.ndarray:
    try:
        v = np.asarray(d[key], dtype=float)
    except KeyError:
        raise InvalidStatementError(f"controller: missing key {key!r}") from None
    except (TypeError, ValueError) as e:
        raise InvalidStatementError(f"controller.{key}: malformed numbers: {e}") from None
    if v.ndim != 1 or (n is not None and v.shape != (n,)) or not np.all(np.isfinite(v)):
        raise InvalidStatementError(f"controller.{key}: must be {n or 'n'} finite numbers")
    return v


def _matrix(d: Mapping[str, Any], key: str, n: int) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=float)
    except KeyError:
        raise InvalidStatementError(f"controller: missing key {key!r}") from None
    except (TypeError, ValueError) as e:
        raise InvalidStatementError(f"controller.{key}: malformed numbers: {e}") from None
    if a.ndim != 2 or a.shape[0] != n or not np.all(np.isfinite(a)):
        raise InvalidStatementError(f"controller.{key}: must be a finite matrix with {n} rows")
    return a


def funnel_parameters(d: Mapping[str, Any]) -> FunnelParameters:
    """Theorem 1's constants from a `controller` section; every stored number is used as is.

    Derived fields a section may lack (ρ*, T_i, Ξ_i ≠ ∅, the invariant box) are recomputed
    from the stored constants exactly as :func:`certify.control.funnel.synthesize` computes them.
    """
    from certify.base.arrays import frozen_array
    from certify.control import funnel

    n = len(_vector(d, "eta", None))
    names = ("eta", "rho0", "rho_inf", "decay", "c", "d", "beta", "boundary_layer")
    vec = {k: _vector(d, k, n) for k in names}
    g, initial, target = (_matrix(d, k, n) for k in ("g", "initial", "target"))
    if np.any(vec["c"] <= 0) or np.any(vec["d"] <= 0) or np.any(vec["rho_inf"] <= 0):
        raise InvalidStatementError("controller: c, d and rho_inf must be positive")
    rs = np.asarray(d.get("rho_star", funnel.rho_star(vec["eta"], vec["c"], vec["d"], target)))
    T = np.asarray(
        d.get(
            "reach_time_per_dimension",
            funnel.reach_time(vec["rho0"], vec["rho_inf"], rs, vec["decay"]),
        ),
        dtype=float,
    )
    lo_x, hi_x = funnel.xi_set(initial, target)
    nonempty = tuple(bool(v) for v in d.get("xi_nonempty", list(lo_x <= hi_x)))
    default_construction = ["xi" if a < b else "hull" for a, b in zip(lo_x, hi_x, strict=True)]
    construction = tuple(str(v) for v in d.get("construction", default_construction))
    fraction = float(d.get("rho_inf_fraction", float(np.max(vec["rho_inf"] / rs))))
    inv = d.get("invariant_box")
    invariant = (
        np.asarray(inv, dtype=float)
        if inv is not None
        else funnel.invariant_box(
            vec["eta"],
            vec["rho0"] + vec["rho_inf"],
            vec["c"],
            vec["d"],
            vec["rho_inf"],
            vec["boundary_layer"],
            initial,
        )
    )
    return funnel.FunnelParameters(
        **{k: frozen_array(v) for k, v in vec.items()},
        g=frozen_array(g),
        initial=frozen_array(initial),
        target=frozen_array(target),
        rho_star=frozen_array(rs),
        reach_time_per_dimension=frozen_array(T),
        xi_nonempty=nonempty,
        construction=construction,
        rho_inf_fraction=fraction,
        invariant_box=frozen_array(invariant),
    )


def controller_from_predicate(predicate: Mapping[str, Any]) -> Controller:
    """The controller of a certificate's predicate (`model` + `controller`), exactly."""
    from certify.control.funnel import Controller

    for key in ("model", "controller"):
        if key not in predicate:
            raise InvalidStatementError(f"{key}: the predicate has no `{key}` section")
    check_model_rows(predicate)
    model = gp_model(predicate["model"])
    params = funnel_parameters(predicate["controller"])
    if model.n != params.n:
        raise InvalidStatementError(
            f"controller: model has {model.n} outputs but the controller {params.n} dimensions"
        )
    return Controller(params, model)
