"""The structure of a spec (pydantic, strict mode), and its problems as :class:`FieldProblem`.

Structural rules (types, finite numbers, signs) are pydantic's, in strict mode: no JSON type is
coerced. :class:`Spec` is the whole spec (its JSON schema is the service's request body);
:func:`problems_from` says each of pydantic's findings with its dotted field and the fix, and
:func:`check_signable` that the spec can be digested as canonical JSON in the certificate;
:func:`matrix` reads a list of rows as a rectangular array (the data's and ``system.g``). The
rules that relate fields are :mod:`certify.statement.spec_sections`'.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)

from certify.base.errors import FieldProblem, SpecError
from certify.model import derivatives
from certify.model.derivatives import DerivativeRule
from certify.statement.spec_problem import (
    DEFAULT_CONFIDENCE,
    DEFAULT_DOMAIN,
    DEFAULT_FIT_POINTS,
    DEFAULT_MAX_POINTS,
    DEFAULT_REALIZATIONS,
    DEFAULT_RESTARTS,
    DEFAULT_RHO_INF_FRACTION,
    DEFAULT_VALIDATION_STARTS,
    Array,
    Domain,
)

__all__ = [
    "DATASET_ID",
    "BoundSpec",
    "DataSpec",
    "DerivativeSpec",
    "FunnelSpec",
    "GPSpec",
    "HyperSpec",
    "MonteCarloSpec",
    "RKHSSpec",
    "SetsSpec",
    "Spec",
    "StopSpec",
    "SystemSpec",
    "TrajectorySpec",
    "ValidationSpec",
    "check_signable",
    "matrix",
    "problems_from",
]


def _no_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise ValueError("must be a number, not true/false")
    return v


NoBool = BeforeValidator(_no_bool)
Finite = Annotated[float, NoBool, Field(allow_inf_nan=False)]
Positive = Annotated[float, NoBool, Field(gt=0, allow_inf_nan=False)]
#: Seeds must survive canonical JSON (RFC 8785: integers up to 2⁵³ − 1) in the certificate.
Seed = Annotated[int, NoBool, Field(ge=0, le=2**53 - 1)]
#: A count that is an integer in the JSON itself: no "2000", no 2000.0, no true.
Count = Annotated[int, Strict(), Field(ge=1)]


def _noise_std(v: Any) -> Any:
    """``noise_std``: a positive finite number, or exactly the string "fit"; nothing coerced."""
    if isinstance(v, str):
        if v == "fit":
            return v
        raise ValueError('give a positive number, or the string "fit" to learn it per output')
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError('give a positive number, or the string "fit" to learn it per output')
    if not (math.isfinite(v) and v > 0):
        raise ValueError('must be a positive finite number (or "fit" to learn it per output)')
    return float(v)


NoiseStd = Annotated[
    Annotated[float, Field(gt=0, allow_inf_nan=False)] | Literal["fit"],
    BeforeValidator(_noise_std),
]


class _Model(BaseModel):
    """Strict: a JSON type is never coerced ("2000" or true is not a number, 2.0 is not an
    integer); integers are accepted where numbers are (JSON does not tell 1 from 1.0)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


#: ``data.dataset``: the id of a dataset uploaded to the service, ``sha256:`` + the hex SHA-256
#: of the RFC 8785 canonical JSON of its data object (= the certificate's subject digest).
DATASET_ID = r"^sha256:[0-9a-f]{64}$"


#: Strict numbers of the trajectory form: no "1.5" strings, no true/false (not coerced).
StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
StrictCount = Annotated[int, Field(strict=True, ge=1)]


class TrajectorySpec(_Model):
    """One logged run: sample times t (strictly increasing), states x and inputs u per sample."""

    t: list[StrictFinite]
    x: list[list[StrictFinite]]
    u: list[list[StrictFinite]]


class DerivativeSpec(_Model):
    """``data.derivative``: how ẋ is estimated from trajectories (certify.model.derivatives)."""

    method: Literal["savgol", "spline"] | None = Field(
        None,
        description="'savgol' (Savitzky–Golay, uniform sampling) or 'spline' (smoothing "
        "spline); default: savgol when every run is uniformly sampled, else spline",
    )
    window: Annotated[int, Field(strict=True, ge=3)] | None = Field(
        None, description="Savitzky–Golay window (odd); default: the plug-in rule"
    )
    polyorder: Annotated[int, Field(strict=True, ge=1, le=6)] | None = Field(
        None,
        description=f"Savitzky–Golay polynomial order (default {derivatives.DEFAULT_POLYORDER})",
    )
    lam: Annotated[float, Field(strict=True, ge=0, allow_inf_nan=False)] | None = Field(
        None, description="smoothing-spline penalty λ; default: chosen by GCV"
    )
    stride: StrictCount | None = Field(
        None,
        description="keep one derivative per this many samples; default: the Savitzky–Golay "
        "window (independent errors), 1 for the spline",
    )

    @model_validator(mode="after")
    def _parameters_of_the_method(self) -> DerivativeSpec:
        sg = [k for k in ("window", "polyorder") if getattr(self, k) is not None]
        if sg and self.method != "savgol":
            raise ValueError(
                f'{" and ".join(sg)} are Savitzky–Golay parameters: set "method": "savgol"'
            )
        if self.lam is not None and self.method != "spline":
            raise ValueError('lam is the smoothing-spline penalty: set "method": "spline"')
        if self.window is not None:
            p = derivatives.DEFAULT_POLYORDER if self.polyorder is None else self.polyorder
            if self.window % 2 == 0 or self.window <= p:
                raise ValueError(
                    f"window must be an odd number of samples larger than polyorder {p}, got "
                    f"{self.window}"
                )
        return self

    def rule(self) -> DerivativeRule:
        return DerivativeRule(self.method, self.window, self.polyorder, self.lam, self.stride)


class DataSpec(_Model):
    x: list[list[Finite]] | None = None
    y: list[list[Finite]] | None = None
    xdot: list[list[Finite]] | None = None
    u: list[list[Finite]] | None = None
    csv: str | None = Field(
        None,
        description="CSV text with a header: x1..xn then y1..yn, or xdot1..xdotn and u1..um, "
        "or run,t,x1..xn,u1..um (trajectories)",
    )
    dataset: str | None = Field(
        None,
        pattern=DATASET_ID,
        description="the id of a dataset uploaded to the service (POST /datasets); the service "
        "replaces it by that data when the spec is submitted",
    )

    trajectories: list[TrajectorySpec] | None = Field(
        None, description="logged runs {t, x, u}; ẋ is estimated (data.derivative)"
    )
    derivative: DerivativeSpec | None = None
    max_points: Count = Field(
        DEFAULT_MAX_POINTS,
        description="the posterior is conditioned on at most this many rows: more are reduced "
        "by greedy maximum posterior variance (seeded by gp.seed)",
    )

    @model_validator(mode="after")
    def _one_form(self) -> DataSpec:
        if self.dataset is not None:
            given = (self.x, self.y, self.xdot, self.u, self.csv, self.trajectories)
            if any(v is not None for v in given) or self.derivative is not None:
                raise ValueError("give either `dataset` (an uploaded dataset's id) or the data")
            return self
        arrays = [k for k in ("x", "y", "xdot", "u") if getattr(self, k) is not None]
        if self.trajectories is not None:
            if arrays or self.csv is not None:
                raise ValueError("give `trajectories` alone, not with `csv` or arrays")
            return self
        if self.derivative is not None and self.csv is None:
            raise ValueError(
                "`derivative` applies to trajectories: give `trajectories` (or a CSV with "
                "columns run,t,x1..xn,u1..um)"
            )
        if self.y is not None and (self.xdot is not None or self.u is not None):
            raise ValueError("give `y`, or `xdot` and `u`, not both forms")
        has_xy = self.x is not None and self.y is not None and self.xdot is None
        has_xu = self.x is not None and self.xdot is not None and self.u is not None
        if self.csv is not None:
            if arrays:
                raise ValueError("give either `csv` or arrays, not both")
        elif not (has_xy or has_xu) or (has_xy and self.u is not None):
            raise ValueError(
                "give `x` and `y` (y = f(x) + noise), or `x`, `xdot` and `u` (y = xdot − g u), "
                "`trajectories` (t, x, u per run), or `csv`"
            )
        return self


class SystemSpec(_Model):
    g: list[list[Finite]] | None = None


class SetsSpec(_Model):
    state: list[list[Finite]]
    initial: list[list[Finite]]
    target: list[list[Finite]]


class HyperSpec(_Model):
    signal_std: Positive
    lengthscales: list[Positive]


class GPSpec(_Model):
    hyperparameters: list[HyperSpec] | None = None
    restarts: int = Field(DEFAULT_RESTARTS, ge=0)
    seed: Seed = Field(
        0,
        description="seed of the random restarts, the fit subset and the data reduction "
        "(independent of montecarlo)",
    )
    fit_points: Count = Field(
        DEFAULT_FIT_POINTS,
        description="the hyperparameters are fitted on at most this many rows (a seeded "
        "maximin subset); the posterior uses every row",
    )


class BoundSpec(_Model):
    beta: list[Positive] | None = None
    band: list[Positive] | None = None
    probability: float | None = Field(None, gt=0, lt=1, allow_inf_nan=False)

    @model_validator(mode="after")
    def _exactly_one(self) -> BoundSpec:
        given = [k for k in ("beta", "band", "probability") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of `beta` (list), `band` (list, β_i σ̄_i) or `probability`; "
                f"got {given or 'none'}"
            )
        return self


class StopSpec(_Model):
    min_probability: float = Field(
        gt=0, lt=1, allow_inf_nan=False, description="the gate: is P(E(β)) ≥ this?"
    )


class MonteCarloSpec(_Model):
    realizations: int = Field(DEFAULT_REALIZATIONS, gt=0)
    confidence: float = Field(DEFAULT_CONFIDENCE, gt=0, lt=1, allow_inf_nan=False)
    grid: list[Annotated[int, Field(ge=2)]] | None = None
    seed: Seed = 0
    stop: StopSpec | None = Field(
        None, description="sequential sampling: stop once 'P(E(β)) ≥ min_probability?' is decided"
    )
    domain: Domain = Field(
        DEFAULT_DOMAIN,
        description="'box': the lower end holds on the continuous box X (Kac–Rice bound); "
        "'grid': on the grid points only",
    )


class RKHSSpec(_Model):
    lipschitz: list[Positive]


class FunnelSpec(_Model):
    decay: list[Positive] | None = None
    rho_inf_fraction: float = Field(DEFAULT_RHO_INF_FRACTION, gt=0, lt=1, allow_inf_nan=False)
    eta: list[Finite] | None = None
    boundary_layer: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] | None = None


class ValidationSpec(_Model):
    starts: int = Field(DEFAULT_VALIDATION_STARTS, ge=0)
    seed: Seed = Field(
        0, description="seed of the random starts and of the held-out rows (holdout)"
    )
    holdout: float | None = Field(
        None,
        allow_inf_nan=False,
        description="held-out calibration: this fraction in (0, 0.5] of the rows (chosen with "
        "validation.seed) is held out, the GP refitted on the rest and the coverage of "
        "beta*sqrt(sigma^2 + noise_std^2) checked there; absent: off",
    )


class Spec(_Model):
    version: Literal[1]
    data: DataSpec
    system: SystemSpec = SystemSpec()
    noise_std: NoiseStd = Field(
        description='measurement noise std of y, or "fit" to learn it per output'
    )
    sets: SetsSpec
    gp: GPSpec = GPSpec()
    bound: BoundSpec
    montecarlo: MonteCarloSpec = MonteCarloSpec()
    rkhs: RKHSSpec | None = None
    funnel: FunnelSpec = FunnelSpec()
    validation: ValidationSpec = ValidationSpec()

    @field_validator("version", mode="before")
    @classmethod
    def _version(cls, v: Any) -> Any:
        # strict: an integer, and bool is not one (True == 1 and 1.0 == 1 in Python)
        if type(v) is not int:
            raise ValueError(
                f'must be the integer 1, not {type(v).__name__} {v!r}; set `"version": 1`'
            )
        if v != 1:
            raise ValueError('only version 1 exists; set `"version": 1`')
        return v


def _loc(loc: Sequence[int | str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + part
    return out or "spec"


_FIXES = {
    "missing": "add this field",
    "extra_forbidden": "remove this field (not part of spec version 1; check its spelling)",
    "finite_number": "replace NaN/inf by a finite number",
    "greater_than": "use a larger value",
    "greater_than_equal": "use a larger value",
    "less_than": "use a smaller value",
    "float_parsing": "give a number",
    "int_parsing": "give an integer",
    "int_from_float": "give an integer",
    "float_type": "give a JSON number within ±1.8e308 (not a string, not true/false)",
    "int_type": "give a JSON integer like 2000 (not a string, not true/false, not 2e3 or 2000.0)",
    "string_type": "give a JSON string",
    "bool_type": "give true or false",
    "list_type": "give a JSON list",
    "model_type": "give a JSON object",
    "dict_type": "give a JSON object",
}


def problems_from(err: ValidationError, prefix: tuple[str, ...] = ()) -> list[FieldProblem]:
    """pydantic's findings, each with its dotted field (after ``prefix``) and the fix."""
    problems = []
    for e in err.errors():
        loc = [*prefix, *(p for p in e["loc"] if not (isinstance(p, str) and "[" in p))]
        msg = e["msg"].removeprefix("Value error, ")
        fix = _FIXES.get(e["type"])
        problems.append(FieldProblem(_loc(loc), f"{msg}; fix: {fix}" if fix else msg))
    return problems


def matrix(rows: Any, name: str, cols: int | None) -> tuple[Array, str | None]:
    """Rows (lists, or an already rectangular array) as an array; a message if they are not."""
    if isinstance(rows, np.ndarray) and rows.ndim == 2 and len(rows):
        a = np.asarray(rows, dtype=float)
    else:
        if not len(rows):
            return np.zeros((0, cols or 0)), f"{name} is empty; give at least one row"
        widths = {len(r) for r in rows}
        if len(widths) != 1:
            return np.zeros((0, 0)), f"{name} rows have different lengths {sorted(widths)}"
        a = np.asarray(rows, dtype=float)
    if cols is not None and a.shape[1] != cols:
        return a, f"{name} has {a.shape[1]} columns, expected {cols}"
    return a, None


def check_signable(obj: Mapping[str, Any], field: str = "spec") -> None:
    """The spec and its data are digested as RFC 8785 JSON in the certificate: check now."""
    from certify.base.canonical import canonical_json
    from certify.base.errors import UnsignableValueError

    try:
        canonical_json(obj)
    except UnsignableValueError as e:
        where, _, reason = str(e).partition(": ")  # "$.bound.beta[1]: why" names the entry
        sub = where.removeprefix("$").removeprefix(".")
        if field != "spec" and sub:
            sub = f"{field}{sub}" if sub.startswith("[") else f"{field}.{sub}"
        raise SpecError(
            FieldProblem(sub or field, f"cannot be written as canonical JSON (RFC 8785): {reason}")
        ) from None
