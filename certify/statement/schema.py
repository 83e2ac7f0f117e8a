"""The certificate's predicate as one executable schema: every section a frozen pydantic model.

:func:`json_schema` is the published JSON Schema of the whole in-toto statement
(``docs/certificate.schema.json``, and the ``Statement`` schema of the service's OpenAPI
document), so an independent verifier can validate a certificate without this code;
:func:`parse_statement` validates one. The schema is versioned by the predicate type
(``.../reachability/v1``): fields may be added freely; renaming or dropping one needs a new
version. ``probabilistic_bound.domain`` and ``lower_bound`` follow the registry of lower-bound
methods (:mod:`certify.statement.lower`). The builder is :mod:`certify.statement.certificate`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import ConfigDict, Field, ValidationError
from pydantic.fields import FieldInfo

from certify.base.errors import InvalidStatementError
from certify.statement import lower
from certify.statement.section import (
    OMIT_IF_NONE,
    Interval,
    Matrix,
    Section,
    Vector,
    absent_if_none,
)

__all__ = [
    "PREDICATE_TYPE",
    "SCHEMA_PATH",
    "STATEMENT_TYPE",
    "BlasLibrarySection",
    "CalibrationOutput",
    "CalibrationSection",
    "ControllerSection",
    "DataRecordSection",
    "DerivativeSection",
    "DeterministicBoundSection",
    "Digest",
    "DimensionBoundSection",
    "DropSection",
    "FactorSection",
    "GPDimension",
    "GPSection",
    "ModelOutput",
    "ModelSection",
    "PlantSection",
    "Predicate",
    "ProbabilisticBoundSection",
    "ProbabilitySearchSection",
    "ResidualSummary",
    "RowChoiceSection",
    "SamplerSection",
    "SetsSection",
    "Software",
    "Statement",
    "StoppingRuleSection",
    "Subject",
    "ValidationSection",
    "json_schema",
    "json_schema_text",
    "parse_statement",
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
    fit_coarse_points: int | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="a fit on more than 500 rows is coarse-to-fine: every start is optimised "
        "on a random subset of this many of its rows first, and the best optima there are "
        "optimised on all of them (docs/method.md §2)",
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


class ResidualSummary(Section):
    """The standardized residuals z = (y − μ)/√(σ² + σ_n²) at the held-out points."""

    mean: float
    sd: float
    max_abs: float
    levels: Vector = Field(description="plotting positions (k + 1/2)/K of `quantiles`")
    quantiles: Vector = Field(description="z's empirical quantiles at `levels` (QQ plot)")


class CalibrationOutput(Section):
    beta: float
    nominal: float = Field(description="2Φ(β) − 1, the pointwise level the band must reach")
    covered: int = Field(description="held-out points with |y − μ| ≤ β √(σ² + σ_n²)")
    n: int
    coverage: float
    interval: Interval = Field(description="exact two-sided Clopper–Pearson interval")
    ok: bool = Field(description="the interval's upper end ≥ nominal")
    z: ResidualSummary


class CalibrationSection(Section):
    """``validation.holdout``: the band's coverage at held-out rows after a refit without them
    (certify/bounds/calibration.py); absent when holdout is off."""

    holdout: float
    seed: int
    rule: str
    rows_in: int
    held_out: int
    indices: list[int] = Field(description="sorted held-out row indices into the data as given")
    indices_sha256: str = Field(description="SHA-256 of the canonical JSON of `indices`")
    confidence: float = Field(description="confidence of the Clopper–Pearson intervals")
    outputs: list[CalibrationOutput]
    ok: bool = Field(description="every output's coverage is not clearly below its nominal")
    warnings: list[str]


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
    calibration: CalibrationSection | None = OMIT_IF_NONE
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
