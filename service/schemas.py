"""Response bodies of the API (``XPublic``), as pydantic models for the OpenAPI document."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from certify.statement.spec_problem import DataEncoding, DataForm
from service.store.base import DatasetRecord, JobRecord

#: Largest ``offset`` of a listing: 2^53 − 1, exact in every JSON reader and inside SQL's
#: 64-bit integer (SQLite and PostgreSQL refuse more, which surfaced as a 500).
MAX_OFFSET = 2**53 - 1


class FieldErrorPublic(BaseModel):
    field: str = Field(examples=["sets.initial[0]"])
    message: str = Field(examples=["X_a must lie inside the state box X; enlarge sets.state"])


class ProblemPublic(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(examples=["https://funnel-certify.dev/problems/spec-invalid"])
    title: str = Field(examples=["The spec is invalid"])
    status: int = Field(examples=[422])
    detail: str = Field(examples=["1 problem(s) in the spec; each names its field and the fix"])
    instance: str | None = Field(None, examples=["/certify"])
    errors: list[FieldErrorPublic] | None = None
    request_id: str | None = None


class SequentialPublic(BaseModel):
    """With ``montecarlo.stop``: the anytime-valid confidence sequence so far."""

    drawn: int = Field(examples=[2816])
    successes: int = Field(examples=[2810])
    interval: list[float] = Field(examples=[[0.9801, 0.9996]])
    decision: Literal["pass", "fail", "continue"]


class ProgressPublic(BaseModel):
    stage: str | None = Field(
        None, description="validate, fit, sigma_bar, montecarlo, controller, simulate, sign"
    )
    done: int = Field(examples=[40000])
    total: int = Field(examples=[100000])
    sequential: SequentialPublic | None = None


class AttemptPublic(BaseModel):
    """One lost run of a job."""

    attempt: int = Field(description="the run's attempt number", examples=[1])
    reason: str = Field(examples=["the worker process was killed by SIGKILL"])
    at: str = Field(description="when it was found lost (RFC 3339)")


class JobPublic(BaseModel):
    id: str
    status: Literal["queued", "running", "succeeded", "failed", "canceled"]
    progress: ProgressPublic
    error: ProblemPublic | None = None
    certificate_url: str | None = Field(None, examples=["/certificates/0f4c..."])
    report_url: str | None = Field(None, examples=["/certificates/0f4c.../report"])
    created: str
    started: str | None = None
    finished: str | None = None
    attempts: int = Field(description="runs started (more than 1 after a restart)")
    attempt_log: list[AttemptPublic] = Field(
        default_factory=list,
        description="the runs of this job that were lost (its worker process died, its "
        "replica's lease expired, the service stopped), oldest first",
    )
    cancel_requested: bool = False
    warnings: list[str] = Field(
        default_factory=list,
        description="convergence warnings of the fit and the σ̄ polish (the result may not be "
        "the optimum it stands for)",
    )


class JobListPublic(BaseModel):
    jobs: list[JobPublic]
    count: int


class DatasetPublic(BaseModel):
    """An uploaded dataset (``data`` only with ``?include=data``)."""

    id: str = Field(
        pattern=r"^sha256:[0-9a-f]{64}$",
        description="sha256: + the hex SHA-256 of the RFC 8785 canonical JSON of the data: the "
        "subject digest of every certificate made from it",
        examples=["sha256:6a1f0c3e9b2d4f5a6b7c8d9e0f1a2b3c4d5e6f708192a3b4c5d6e7f8091a2b3c"],
    )
    rows: int = Field(description="data rows N", examples=[400])
    n: int = Field(description="state dimension", examples=[2])
    m: int = Field(description="input columns of the data (0 for the x_y form)", examples=[0])
    form: DataForm = Field(
        description="x_y: outputs y given; x_xdot_u: y = xdot − g u; trajectories: runs of "
        "t, x, u (xdot estimated, data.derivative)"
    )
    encoding: DataEncoding = Field(description="arrays, or the `csv` text form")
    bytes: int = Field(description="size of the canonical JSON", examples=[18250])
    created: str
    data: dict[str, Any] | None = Field(
        None, description="the data object (canonical JSON decoded), with `?include=data` only"
    )


class DatasetListPublic(BaseModel):
    datasets: list[DatasetPublic]
    count: int


class SignaturePublic(BaseModel):
    keyid: str
    sig: str


class EnvelopePublic(BaseModel):
    """A DSSE envelope whose payload is the base64 in-toto Statement v1."""

    model_config = ConfigDict(extra="allow")

    payloadType: str = Field(examples=["application/vnd.in-toto+json"])  # noqa: N815 (DSSE)
    payload: str
    signatures: list[SignaturePublic]


class VerifyPublic(BaseModel):
    valid: bool
    keyid: str | None = None
    statement: dict[str, Any] | None = None
    error: str | None = Field(None, examples=["SignatureMismatchError"])
    detail: str | None = None


class ReplayRowPublic(BaseModel):
    """One number of the certificate, original against replayed (certify.replay.Comparison)."""

    path: str = Field(examples=["gp.dimensions[0].sigma_bar"])
    rule: Literal["float64", "float32-sample", "montecarlo", "simulation", "exact", "diagnostic"]
    original: Any = None
    replayed: Any = None
    abs_diff: float | None = None
    rel_diff: float | None = None
    tolerance: float | None = Field(None, description="relative; null: exact or its own rule")
    ok: bool
    note: str = ""


class ReplayPublic(BaseModel):
    """``POST /certificates/{id}/replay``: the certificate recomputed from its spec."""

    reproduced: bool = Field(description="every number within its tolerance")
    keyid: str
    spec_digest: str
    same_stack: bool
    stack_differences: list[str] = Field(examples=[["blas"]])
    stacks: dict[str, dict[str, Any]] = Field(
        description="`original`: the certificate's software section; `replay`: this server's"
    )
    montecarlo_rule: str = Field(examples=["exact", "within confidence"])
    tolerances: dict[str, float | str]
    compared: int
    differed: int
    failed: int
    skipped: int
    rows: list[ReplayRowPublic] = Field(
        description="the numbers that differ or fail (every number with ?all=true)"
    )


class ControllerPublic(BaseModel):
    """``GET /certificates/{id}/controller``: the certificate's controller as source files."""

    lang: str = Field(examples=["c", "python"])
    statement_sha256: str = Field(
        description="SHA-256 of the signed statement (the DSSE payload), embedded in the code"
    )
    keyid: str = Field(description="the key the certificate was verified against")
    spec_digest: str
    n: int = Field(description="states (FC_N)")
    m: int = Field(description="inputs (FC_M)")
    points: int = Field(description="data points embedded (FC_NDATA)")
    flops_per_call: int = Field(description="n (N^2 + (4n + 6) N): one call's arithmetic")
    embedded_doubles: int = Field(description="static data, in doubles")
    files: dict[str, str] = Field(
        description="file name → text: fc_controller.h and fc_controller.c (c), or "
        "fc_controller.py (python)"
    )


class JWKSPublic(BaseModel):
    keys: list[dict[str, str]]


class HealthPublic(BaseModel):
    status: Literal["ok"]
    version: str
    workers: int
    running: int


def rfc3339(t: float | None) -> str | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def job_public(job: JobRecord) -> dict[str, Any]:
    return {
        "id": job.id,
        "status": job.status,
        "progress": {
            "stage": job.stage,
            "done": job.done,
            "total": job.total,
            **(job.progress_detail or {}),
        },
        "error": job.error,
        "certificate_url": f"/certificates/{job.certificate_id}" if job.certificate_id else None,
        "report_url": f"/certificates/{job.certificate_id}/report" if job.certificate_id else None,
        "created": rfc3339(job.created),
        "started": rfc3339(job.started),
        "finished": rfc3339(job.finished),
        "attempts": job.attempt,
        "attempt_log": [
            {"attempt": a["attempt"], "reason": a["reason"], "at": rfc3339(a["at"])}
            for a in job.attempt_log
        ],
        "cancel_requested": job.cancel_requested,
        "warnings": list(job.warnings),
    }


def dataset_public(dataset: DatasetRecord) -> dict[str, Any]:
    """The dataset's metadata, and its data when the record carries it."""
    body: dict[str, Any] = {
        "id": dataset.id,
        "rows": dataset.rows,
        "n": dataset.n,
        "m": dataset.m,
        "form": dataset.form,
        "encoding": dataset.encoding,
        "bytes": dataset.bytes,
        "created": rfc3339(dataset.created),
    }
    if dataset.data is not None:
        body["data"] = dataset.data
    return body
