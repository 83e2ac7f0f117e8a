"""The certification spec of the public contract, and all of its validation.

``parse_spec(obj)`` turns a JSON/YAML object into an immutable :class:`Problem` or raises
:class:`~certify.base.errors.SpecError` listing every problem found, each with the dotted field and
the fix. Nothing is computed before a spec has passed here. Structural rules (types, finite
numbers, signs) are pydantic's, in strict mode (no JSON type is coerced); rules that relate
fields (shapes, boxes inside boxes, g gᵀ positive definite, limits) are checked afterwards so
each can name its exact field. The computable range of every numeric field and the relations
that keep a spec computable (horizon, lengthscales, realizations) are data in
:mod:`certify.statement.spec_ranges`, checked here too. Spec files are read by the one strict
parser,
:mod:`certify.base.jsonio`.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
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

from certify.base import jsonio
from certify.base.errors import (
    ArgumentError,
    DuplicateKeyError,
    FieldProblem,
    JSONInputError,
    SpecError,
)
from certify.base.userfiles import (
    MAX_DATA_FILE_BYTES,
    MAX_SPEC_FILE_BYTES,
    UserFileError,
    read_bounded_file,
    read_user_file,
)
from certify.bounds import kacrice
from certify.model import derivatives
from certify.model.derivatives import DerivativeRecord, DerivativeRule, Run, RunIssue
from certify.model.gp import Hyperparameters
from certify.statement import spec_ranges

__all__ = [
    "DATASET_ID",
    "DEFAULT_CONFIDENCE",
    "DEFAULT_DECAY",
    "DEFAULT_REALIZATIONS",
    "DEFAULT_RESTARTS",
    "DEFAULT_RHO_INF_FRACTION",
    "DEFAULT_VALIDATION_STARTS",
    "BandBound",
    "BetaBound",
    "BoundSpec",
    "DataEncoding",
    "DataForm",
    "DataSection",
    "DataShape",
    "DataSpec",
    "DerivativeSpec",
    "FunnelSection",
    "FunnelSpec",
    "GPSection",
    "GPSpec",
    "HyperSpec",
    "LimitRule",
    "Limits",
    "MonteCarloSection",
    "MonteCarloSpec",
    "ProbabilityBound",
    "Problem",
    "RKHSSection",
    "RKHSSpec",
    "SetsSection",
    "SetsSpec",
    "Spec",
    "SystemSection",
    "SystemSpec",
    "TrajectorySpec",
    "ValidationSection",
    "ValidationSpec",
    "data_shape",
    "default_grid",
    "load_spec_file",
    "parse_csv",
    "parse_spec",
    "parse_trajectory_csv",
    "trajectory_csv",
]

Array = NDArray[np.float64]

DEFAULT_REALIZATIONS = 100_000
DEFAULT_CONFIDENCE = 1.0 - 1e-10
DEFAULT_RESTARTS = 5
DEFAULT_DECAY = 0.5
DEFAULT_RHO_INF_FRACTION = 0.5
DEFAULT_VALIDATION_STARTS = 16
#: ``gp.fit_points``: the hyperparameters are fitted on at most this many rows
#: (certify.model.subsets).
DEFAULT_FIT_POINTS = 1000
#: ``data.max_points``: the posterior is conditioned on at most this many rows
#: (certify.model.subsets).
DEFAULT_MAX_POINTS = 5000


@dataclass(frozen=True)
class Limits:
    """Size limits of one certification: a plain value (the library reads no environment).

    The shells build it from their settings (``Settings.limits()``: ``CERTIFY_MAX_POINTS``
    etc.); each field's setting is ``CERTIFY_`` + its upper-cased name.
    """

    max_points: int = 20_000  # largest number N of data rows accepted
    #: most rows a GP is fitted on (gp.fit_points) or conditioned on (data.max_points)
    max_model_points: int = 5000
    max_dimension: int = 6  # largest state dimension n
    max_inputs: int = 12  # largest input dimension m
    max_realizations: int = 10_000_000  # most Monte-Carlo draws
    max_grid_points: int = 60_000  # most grid points (product over axes)
    max_restarts: int = 50  # most L-BFGS-B restarts per output
    max_validation_starts: int = 1000  # most random validation starts

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            least = 0 if f.name in ("max_restarts", "max_validation_starts") else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ArgumentError(f"Limits.{f.name} must be an integer ≥ {least}, got {value!r}")


def default_grid(n: int, max_points: int = 20_000) -> tuple[int, ...]:
    """101 points per axis up to n = 2, else the most points per axis within ``max_points``."""
    if n <= 2:
        return (101,) * n
    return (max(2, math.floor(max_points ** (1.0 / n) + 1e-9)),) * n


# --------------------------------------------------------------------------------------------
# Structure (pydantic)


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
    domain: Literal["box", "grid"] = Field(
        "box",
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
    seed: Seed = 0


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
        if v != 1:
            raise ValueError('only version 1 exists; set `"version": 1`')
        return v


# --------------------------------------------------------------------------------------------
# The validated problem: the spec's sections, as immutable values


#: How a data object gives the outputs (:class:`DataShape`); one name per accepted form.
DataForm = Literal["x_y", "x_xdot_u", "trajectories"]
#: How it is written: JSON arrays (or runs), or the text of ``data.csv``.
DataEncoding = Literal["json", "csv"]


@dataclass(frozen=True)
class DataShape:
    """What a ``data`` object holds, found from it alone (the service's ``POST /datasets``).

    ``form``: how the outputs are given — ``"x_y"`` (y = f(x) + w itself), ``"x_xdot_u"``
    (y = ẋ − g u) or ``"trajectories"`` (runs of t, x, u; ẋ is estimated); ``encoding``:
    ``"json"`` or ``"csv"`` (``data.csv`` text); ``rows``: data rows (samples) as sent; ``n``:
    the state dimension; ``m``: input columns of the data (0 for ``x_y``, whose data has none;
    the spec's ``system.g`` must then have m columns).
    """

    form: DataForm
    rows: int
    n: int
    m: int
    encoding: DataEncoding = "json"


@dataclass(frozen=True, eq=False)
class DataSection:
    """``data``: the N×n inputs and outputs y = f(x) + w; ``source`` is the JSON object
    digested as the certificate's subject. ``shape`` says what was sent (its rows may exceed
    N); ``derivative`` records how ẋ was estimated from trajectories (None for other forms)."""

    x: Array
    y: Array
    source: Mapping[str, Any]
    shape: DataShape | None = None
    derivative: DerivativeRecord | None = None
    #: ``data.max_points``: the posterior is conditioned on at most this many rows
    max_points: int = DEFAULT_MAX_POINTS


@dataclass(frozen=True, eq=False)
class SystemSection:
    """``system``: the known n×m input matrix g (g gᵀ positive definite)."""

    g: Array


@dataclass(frozen=True, eq=False)
class SetsSection:
    """``sets``: the boxes X, X_a, X_b as n×2 arrays of [lo, hi]."""

    state: Array
    initial: Array
    target: Array


@dataclass(frozen=True)
class GPSection:
    """``gp``: given hyperparameters (None = fit), restarts of the fit and their seed, and the
    most rows the fit uses."""

    hyperparameters: tuple[Hyperparameters, ...] | None
    restarts: int
    seed: int
    fit_points: int = DEFAULT_FIT_POINTS


@dataclass(frozen=True)
class BetaBound:
    """``bound.beta``: the band multipliers β_i themselves."""

    beta: tuple[float, ...]
    mode: ClassVar[Literal["beta"]] = "beta"


@dataclass(frozen=True)
class BandBound:
    """``bound.band``: the paper's form, the band widths β_i σ̄_i (so β_i = band_i / σ̄_i)."""

    band: tuple[float, ...]
    mode: ClassVar[Literal["band"]] = "band"


@dataclass(frozen=True)
class ProbabilityBound:
    """``bound.probability``: the smallest common β whose certified lower bound is ≥ p."""

    probability: float
    mode: ClassVar[Literal["probability"]] = "probability"


Bound = BetaBound | BandBound | ProbabilityBound


@dataclass(frozen=True)
class MonteCarloSection:
    """``montecarlo``: S realizations, confidence 1 − δ, the grid per axis and the seed."""

    realizations: int
    confidence: float
    grid: tuple[int, ...]
    seed: int
    domain: Literal["box", "grid"] = "box"
    #: ``montecarlo.stop.min_probability``: sequential sampling to this gate (None: fixed size)
    stop_min_probability: float | None = None


@dataclass(frozen=True)
class RKHSSection:
    """``rkhs``: the given Lipschitz-like constants L_i of Lemmas 4–5."""

    lipschitz: tuple[float, ...]


@dataclass(frozen=True)
class FunnelSection:
    """``funnel``: decay rates ε_i, ρ_i∞ as a fraction, η (None = default), boundary layer."""

    decay: tuple[float, ...]
    rho_inf_fraction: float
    eta: tuple[float, ...] | None
    boundary_layer: tuple[float, ...] | None


@dataclass(frozen=True)
class ValidationSection:
    """``validation``: random closed-loop starts in X_a and their seed."""

    starts: int
    seed: int


@dataclass(frozen=True, eq=False)
class Problem:
    """A validated spec: one frozen section per spec section. ``spec`` is the JSON to digest."""

    spec: Mapping[str, Any]
    data: DataSection
    system: SystemSection
    #: the given σ_f, or "fit": learned per output
    noise_std: float | Literal["fit"]
    sets: SetsSection
    gp: GPSection
    bound: Bound
    montecarlo: MonteCarloSection
    rkhs: RKHSSection | None
    funnel: FunnelSection
    validation: ValidationSection

    @property
    def n(self) -> int:
        return int(self.data.x.shape[1])

    @property
    def m(self) -> int:
        return int(self.system.g.shape[1])

    @property
    def N(self) -> int:
        return int(self.data.x.shape[0])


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


def _problems_from(err: ValidationError, prefix: tuple[str, ...] = ()) -> list[FieldProblem]:
    problems = []
    for e in err.errors():
        loc = [*prefix, *(p for p in e["loc"] if not (isinstance(p, str) and "[" in p))]
        msg = e["msg"].removeprefix("Value error, ")
        fix = _FIXES.get(e["type"])
        problems.append(FieldProblem(_loc(loc), f"{msg}; fix: {fix}" if fix else msg))
    return problems


def _box(rows: list[list[float]], name: str, n: int, problems: list[FieldProblem]) -> Array:
    if len(rows) != n or any(len(r) != 2 for r in rows):
        problems.append(
            FieldProblem(name, f"must be a list of {n} intervals [lo, hi], one per state axis")
        )
        return np.full((n, 2), np.nan)
    box = np.asarray(rows, dtype=float)
    for i, (lo, hi) in enumerate(box):
        if not lo < hi:
            problems.append(
                FieldProblem(
                    f"{name}[{i}]",
                    f"interval [{lo:g}, {hi:g}] is empty or reversed; write it as [lo, hi] with "
                    "lo < hi (it is never swapped for you)",
                )
            )
    return box


def _matrix(rows: Any, name: str, cols: int | None) -> tuple[Array, str | None]:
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


#: The CSV forms' headers: numbered column groups, and the trajectory form's two named columns.
_CSV_GROUPS = ("x", "y", "xdot", "u")
_CSV_NAMED = ("run", "t")
_CSV_FORMS = (
    "name the columns x1..xn then y1..yn (or xdot1..xdotn and u1..um; or run,t,x1..xn,u1..um "
    "for trajectories)"
)


def _csv_rows(text: str) -> list[list[str]]:
    """The rows of CSV text; a malformed line is named by its number, never quoted.

    Errors of the CSV forms cite line and column numbers, never the values: the text may come
    from a file the user did not mean to share (see :mod:`certify.base.userfiles`)."""
    reader = csv.reader(io.StringIO(text.strip()))
    try:
        rows = list(reader)
    except csv.Error as e:
        # csv's messages are fixed wordings ("line contains NUL", "field larger than ...")
        raise SpecError(
            FieldProblem("data.csv", f"line {reader.line_num} is not valid CSV ({e})")
        ) from None
    if len(rows) < 2:
        raise SpecError(FieldProblem("data.csv", "needs a header row and at least one data row"))
    return rows


def _csv_groups(header: list[str]) -> dict[str, list[int]]:
    """Column indices per group (x, y, xdot, u in numbered order; run and t alone)."""
    groups: dict[str, list[int]] = {}
    for j, h in enumerate(header):
        if h in _CSV_NAMED:
            if h in groups:
                raise SpecError(FieldProblem("data.csv", f"header column '{h}' appears twice"))
            groups[h] = [j]
            continue
        prefix = h.rstrip("0123456789")
        if prefix not in _CSV_GROUPS or prefix == h or not h.isascii():
            raise SpecError(
                FieldProblem(
                    "data.csv",
                    f"header (line 1) column {j + 1} is not x<i>, y<i>, xdot<i>, u<i>, run or t; "
                    + _CSV_FORMS,
                )
            )
        groups.setdefault(prefix, []).append(j)
    for prefix, cols in groups.items():
        if prefix in _CSV_NAMED:
            continue
        # columns may come in any order; each group must be exactly <prefix>1..<prefix>k
        # (the names are checked above to be <prefix><digits>: quoting them shows no data)
        index = {int(header[j][len(prefix) :]): j for j in cols}
        if sorted(index) != list(range(1, len(cols) + 1)) or len(index) != len(cols):
            names = ", ".join(header[j] for j in cols)
            raise SpecError(
                FieldProblem(
                    "data.csv",
                    f"columns {names} must be numbered {prefix}1..{prefix}{len(cols)} without "
                    "gaps or repeats",
                )
            )
        groups[prefix] = [index[i] for i in range(1, len(cols) + 1)]
    return groups


def _csv_header(rows: list[list[str]]) -> list[str]:
    return [h.strip().lower() for h in rows[0]]


def _is_trajectory_csv(text: str) -> bool:
    """A CSV whose header names a ``run`` or ``t`` column is the trajectory form."""
    first = next(csv.reader(io.StringIO(text.strip())), [])
    return any(h.strip().lower() in _CSV_NAMED for h in first)


def _csv_values(row: list[str], width: int, line: int, skip: int | None = None) -> list[float]:
    """The numbers of one CSV line (column ``skip``, a label, reads as NaN); a SpecError
    naming the line otherwise."""
    if len(row) != width:
        raise SpecError(
            FieldProblem("data.csv", f"line {line} has {len(row)} values, the header has {width}")
        )
    values = []
    for j, c in enumerate(row):
        try:
            values.append(math.nan if j == skip else float(c))
        except ValueError:
            raise SpecError(
                FieldProblem("data.csv", f"line {line} column {j + 1} is not a number")
            ) from None
    return values


def parse_csv(text: str) -> dict[str, list[list[float]]]:
    """CSV with a header row x1..xn and either y1..yn or xdot1..xdotn, u1..um → array form."""
    rows = _csv_rows(text)
    header = _csv_header(rows)
    groups = _csv_groups(header)
    if any(k in groups for k in _CSV_NAMED):
        raise SpecError(
            FieldProblem("data.csv", "run and t columns are the trajectory form: run,t,x..,u..")
        )
    if "y" in groups and ("xdot" in groups or "u" in groups):
        raise SpecError(FieldProblem("data.csv", "give y columns, or xdot and u, not both"))
    out: dict[str, list[list[float]]] = {k: [] for k in groups}
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        values = _csv_values(row, len(header), line)
        for col, v in enumerate(values, start=1):
            if not math.isfinite(v):
                raise SpecError(
                    FieldProblem(
                        "data.csv", f"line {line} column {col} is NaN/inf; give finite numbers"
                    )
                )
        for k, cols in groups.items():
            out[k].append([values[j] for j in cols])
    return out


# --------------------------------------------------------------------------------------------
# Trajectories: runs of (t, x, u), from JSON or CSV, become (x, ẋ, u) by certify.model.derivatives


@dataclass(frozen=True)
class _TrajectoryTable:
    """Runs in the JSON form, with what names a row of one in a problem: for CSV the run's
    label and the line of each of its rows (None for the JSON form, named by index)."""

    runs: tuple[Mapping[str, list[Any]], ...]
    labels: tuple[str, ...] | None = None
    lines: tuple[tuple[int, ...], ...] | None = None

    def problem(self, issue: RunIssue) -> FieldProblem:
        """The FieldProblem of a run's issue, in the words of the form the runs came in."""
        if self.labels is None or self.lines is None:
            field = f"data.trajectories[{issue.run}].{issue.column}"
            if issue.row is None:
                return FieldProblem(field, issue.message)
            return FieldProblem(field, f"row {issue.row}: {issue.message}")
        label = self.labels[issue.run]
        if issue.row is None:
            return FieldProblem("data.csv", f"run {label!r} ({issue.column}): {issue.message}")
        line = self.lines[issue.run][issue.row]
        return FieldProblem(
            "data.csv",
            f"line {line} (run {label!r}, row {issue.row}, {issue.column}): {issue.message}",
        )

    @property
    def input_field(self) -> str:
        return "data.csv" if self.lines is not None else "data.trajectories[0].u"


def _trajectory_table(text: str) -> _TrajectoryTable:
    """A CSV of header run,t,x1..xn,u1..um: each run's rows (contiguous or not) in file order."""
    rows = _csv_rows(text)
    header = _csv_header(rows)
    groups = _csv_groups(header)
    missing = [k for k in ("run", "t", "x", "u") if k not in groups]
    if missing or "y" in groups or "xdot" in groups:
        raise SpecError(
            FieldProblem(
                "data.csv",
                "a trajectory CSV has exactly the columns run,t,x1..xn,u1..um"
                + (f"; missing: {', '.join(missing)}" if missing else ""),
            )
        )
    by_run: dict[str, dict[str, list[Any]]] = {}
    lines: dict[str, list[int]] = {}
    jrun, jt = groups["run"][0], groups["t"][0]
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        values = _csv_values(row, len(header), line, skip=jrun)
        label = row[jrun].strip()
        if not label:
            raise SpecError(FieldProblem("data.csv", f"line {line} has an empty run label"))
        run = by_run.setdefault(label, {"t": [], "x": [], "u": []})
        run["t"].append(values[jt])
        run["x"].append([values[j] for j in groups["x"]])
        run["u"].append([values[j] for j in groups["u"]])
        lines.setdefault(label, []).append(line)
    if not by_run:
        raise SpecError(FieldProblem("data.csv", "needs at least one data row"))
    return _TrajectoryTable(
        tuple(by_run.values()),
        tuple(by_run),
        tuple(tuple(lines[k]) for k in by_run),
    )


def parse_trajectory_csv(text: str) -> list[dict[str, list[Any]]]:
    """A CSV with header run,t,x1..xn,u1..um → the ``data.trajectories`` form: one entry per
    run label in order of first appearance, its rows in file order (they need not be
    contiguous)."""
    return [dict(r) for r in _trajectory_table(text).runs]


def trajectory_csv(
    trajectories: Sequence[Mapping[str, Any]], labels: Sequence[str] | None = None
) -> str:
    """The CSV form (header run,t,x1..xn,u1..um) of trajectories {t, x, u}: the inverse of
    :func:`parse_trajectory_csv`; runs are labelled by ``labels`` (default 0, 1, …).
    Numbers are written with repr, so they read back exactly."""
    if not trajectories:
        raise ArgumentError("trajectory_csv: no trajectories")
    n, m = len(trajectories[0]["x"][0]), len(trajectories[0]["u"][0])
    names = [str(i) for i in range(len(trajectories))] if labels is None else list(labels)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["run", "t", *(f"x{i + 1}" for i in range(n)), *(f"u{i + 1}" for i in range(m))])
    for name, run in zip(names, trajectories, strict=True):
        for t, x, u in zip(run["t"], run["x"], run["u"], strict=True):
            w.writerow([name, repr(float(t)), *(repr(float(v)) for v in (*x, *u))])
    return out.getvalue()


def _runs(table: _TrajectoryTable) -> tuple[list[Run], list[RunIssue]]:
    """The table's runs as arrays; ragged or empty runs are issues naming run and row."""
    runs, issues = [], []
    for i, r in enumerate(table.runs):
        mine = []
        if not r["t"]:
            mine.append(RunIssue(i, None, "t", "is empty; a run needs samples"))
        columns: tuple[Literal["x", "u"], ...] = ("x", "u")
        for column in columns:
            rows = r[column]
            widths = [len(row) for row in rows]
            bad = [k for k, w in enumerate(widths) if w != widths[0]]
            if bad:
                k = bad[0]
                mine.append(
                    RunIssue(i, k, column, f"has {widths[k]} values, row 0 has {widths[0]}")
                )
        issues.extend(mine)
        if not mine:
            runs.append(Run.of(r["t"], r["x"], r["u"]))
    return runs, issues


_TRAJECTORY_ENTRY = re.compile(r"data\.trajectories\[(\d+)\]\.(t|x|u)\[(\d+)\]")


def _check_trajectory_ranges(table: _TrajectoryTable) -> None:
    """Every logged number in its computable range (certify.statement.spec_ranges) before any
    arithmetic
    on it; NaN/inf are left to the run checks, which name them as such."""

    def finite(rows: Any) -> Any:
        try:
            a = np.asarray(rows, dtype=float)
        except ValueError:  # ragged rows: the run checks name them; check the entries alone
            return [finite(r) for r in rows]
        return np.where(np.isfinite(a), a, 0.0).tolist() if a.size else rows

    runs = [{k: finite(r[k]) for k in ("t", "x", "u")} for r in table.runs]
    found = spec_ranges.range_problems({"data": {"trajectories": runs}})
    if not found:
        return
    if table.labels is None or table.lines is None:
        raise SpecError(found)
    out = []
    for p in found:  # in the CSV's words: its line, the run's label, the row in the run
        m = _TRAJECTORY_ENTRY.match(p.field)
        if m is None:
            out.append(FieldProblem("data.csv", p.message))
            continue
        run, column, row = int(m.group(1)), m.group(2), int(m.group(3))
        line = table.lines[run][row]
        where = f"line {line} (run {table.labels[run]!r}, row {row}, {column})"
        out.append(FieldProblem("data.csv", f"{where}: {p.message}"))
    raise SpecError(out)


def _checked_runs(data: DataSpec, table: _TrajectoryTable) -> tuple[list[Run], DerivativeRule]:
    """The table's runs and the derivative rule, or a SpecError naming every run issue."""
    rule = data.derivative.rule() if data.derivative is not None else DerivativeRule()
    runs, issues = _runs(table)
    issues = issues or derivatives.run_issues(runs, rule)
    if issues:
        raise SpecError([table.problem(i) for i in issues])
    return runs, rule


def _table(data: DataSpec) -> _TrajectoryTable | None:
    """The runs of the trajectory form (JSON or CSV); None for the other forms."""
    if data.trajectories is not None:
        return _TrajectoryTable(tuple({"t": r.t, "x": r.x, "u": r.u} for r in data.trajectories))
    if data.csv is not None and _is_trajectory_csv(data.csv):
        return _trajectory_table(data.csv)
    if data.derivative is not None:
        raise SpecError(
            FieldProblem(
                "data.derivative",
                "applies to trajectories only; give data.trajectories or a CSV with columns "
                "run,t,x1..xn,u1..um, or remove data.derivative",
            )
        )
    return None


def _check_signable(obj: Mapping[str, Any], field: str = "spec") -> None:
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


def _length(field: str, got: int, n: int, noun: str = "values") -> FieldProblem | None:
    """The one length rule: a per-axis (or per-output) list has exactly n entries."""
    if got == n:
        return None
    return FieldProblem(field, f"give n = {n} {noun}, got {got}")


@dataclass(frozen=True)
class LimitRule:
    """One size limit: ``field`` of the spec, the size it has, and the Limits attribute."""

    field: str
    what: str
    value: int
    limit: str
    fix: str

    def check(self, limits: Limits) -> FieldProblem | None:
        bound = getattr(limits, self.limit)
        if self.value <= bound:
            return None
        return FieldProblem(
            self.field,
            f"{self.what} = {self.value} exceeds the limit {bound}; {self.fix} "
            f"(or raise CERTIFY_{self.limit.upper()})",
        )


def _limit_rules(
    spec: Spec, n: int, N: int, m: int, grid: tuple[int, ...], data_field: str = "data.x"
) -> list[LimitRule]:
    """Every size limit of a spec, as data: (field, size, limit, fix)."""
    fewer = "subsample the data" + (
        " (or raise data.derivative.stride)" if data_field != "data.x" else ""
    )
    return [
        LimitRule(data_field, "dimension n", n, "max_dimension", "reduce the state dimension"),
        LimitRule(data_field, "N (data rows)", N, "max_points", fewer),
        LimitRule(
            "data.max_points",
            "rows the posterior is conditioned on, min(N, data.max_points)",
            min(N, spec.data.max_points),
            "max_model_points",
            "set a smaller data.max_points",
        ),
        LimitRule(
            "gp.fit_points",
            "rows the fit uses, min(N, gp.fit_points)",
            min(N, spec.gp.fit_points),
            "max_model_points",
            "set a smaller gp.fit_points",
        ),
        LimitRule("system.g", "m (inputs)", m, "max_inputs", "use fewer inputs"),
        LimitRule("gp.restarts", "restarts", spec.gp.restarts, "max_restarts", "use fewer"),
        LimitRule(
            "montecarlo.grid",
            "grid points (product over axes)",
            math.prod(grid),
            "max_grid_points",
            "use fewer points per axis",
        ),
        LimitRule(
            "montecarlo.realizations",
            "realizations",
            spec.montecarlo.realizations,
            "max_realizations",
            "use fewer",
        ),
        LimitRule(
            "validation.starts",
            "starts",
            spec.validation.starts,
            "max_validation_starts",
            "use fewer",
        ),
    ]


#: Why ``data.dataset`` cannot be certified by the library alone (``certify run``).
DATASET_NEEDS_SERVICE = (
    "refers to a dataset uploaded to a certify service, which only that service can resolve "
    "(it replaces the id by the data when the spec is submitted): certify through it with "
    "`certify submit SPEC --server URL`, or put the data itself in `data` (x and y, x, xdot "
    "and u, or csv)"
)


@dataclass(frozen=True, eq=False)
class _Parsed:
    """The data of any form as arrays (x with y, or x with xdot and u), and what was sent:
    the form, its rows, and for trajectories the runs' table and the derivative estimate."""

    arrays: Mapping[str, Any]
    form: DataForm
    rows: int
    table: _TrajectoryTable | None = None
    derivative: DerivativeRecord | None = None

    @property
    def field(self) -> str:
        """The field naming the data as a whole (in a size limit's problem)."""
        if self.table is None:
            return "data.x"
        return "data.csv" if self.table.lines is not None else "data.trajectories"


def _arrays(data: DataSpec) -> _Parsed:
    """The data arrays of any form (inline arrays, CSV text, trajectories: ẋ estimated)."""
    if data.dataset is not None:
        raise SpecError(FieldProblem("data.dataset", DATASET_NEEDS_SERVICE))
    table = _table(data)
    if table is not None:
        _check_trajectory_ranges(table)
        runs, rule = _checked_runs(data, table)
        est = derivatives.estimate(runs, rule)
        arrays: dict[str, Any] = {"x": est.x, "y": None, "xdot": est.xdot, "u": est.u}
        return _Parsed(arrays, "trajectories", est.record.rows, table, est.record)
    if data.csv is None:
        arrays = {"x": data.x, "y": data.y, "xdot": data.xdot, "u": data.u}
    else:
        parsed = parse_csv(data.csv)
        arrays = {k: parsed.get(k) for k in ("x", "y", "xdot", "u")}
        if arrays["x"] is None or not (
            arrays["y"] is not None or (arrays["xdot"] is not None and arrays["u"] is not None)
        ):
            raise SpecError(
                FieldProblem("data.csv", "needs columns x1..xn and y1..yn (or xdot.., u..)")
            )
    form: DataForm = "x_y" if arrays["y"] is not None else "x_xdot_u"
    return _Parsed(arrays, form, len(arrays["x"] or []))


def _plain(arrays: Mapping[str, Any]) -> dict[str, Any]:
    """The data arrays as lists (the range checks read JSON-like values; trajectories give
    the estimated ẋ as numpy arrays)."""
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in arrays.items()}


def data_shape(data: Any) -> DataShape:
    """Validate a spec's ``data`` object on its own and say what it holds.

    Every data form a spec accepts is recognised here, in one place; the checks are those of
    :func:`parse_spec` that need no other section (the ones against ``system.g``, ``sets`` and
    the size limits come when a spec uses the data); for trajectories every run issue is found
    but no ẋ is estimated. Raises :class:`SpecError` listing every problem, fields named
    ``data.*`` as in a spec. A ``data.dataset`` reference is no data: it raises too (only the
    service resolves it).
    """
    if not isinstance(data, Mapping):
        raise SpecError(FieldProblem("data", "must be a JSON object (e.g. with x and y)"))
    try:
        spec = DataSpec.model_validate(data)
    except ValidationError as e:
        raise SpecError(_problems_from(e, ("data",))) from None
    _check_signable(data, "data")
    if spec.dataset is not None:
        raise SpecError(FieldProblem("data.dataset", DATASET_NEEDS_SERVICE))
    encoding: DataEncoding = "csv" if spec.csv is not None else "json"
    table = _table(spec)
    if table is not None:
        _check_trajectory_ranges(table)
        runs, _ = _checked_runs(spec, table)
        rows = sum(len(r) for r in runs)
        n, m = runs[0].x.shape[1], runs[0].u.shape[1]
        return DataShape("trajectories", rows, n, m, encoding)
    parsed = _arrays(spec)
    out_of_range = spec_ranges.range_problems({"data": parsed.arrays})  # as parse_spec will
    if out_of_range:
        raise SpecError(out_of_range)
    x = _inputs(parsed.arrays)
    N, n = x.shape
    problems: list[FieldProblem] = []
    parts = _outputs(parsed.arrays, N, n, None, problems)
    if problems:
        raise SpecError(problems)
    m = 0 if parsed.form == "x_y" else int(parts["u"].shape[1])
    return DataShape(parsed.form, N, n, m, encoding)


def _or_empty(rows: Any) -> Any:
    return [] if rows is None else rows


def _inputs(arrays: Mapping[str, list[list[float]] | None]) -> Array:
    """data.x as an N×n array; anything else is fatal (every later rule needs n)."""
    x, msg = _matrix(_or_empty(arrays["x"]), "data.x", None)
    if msg:
        raise SpecError(FieldProblem("data.x", msg))
    if x.shape[1] == 0:
        raise SpecError(FieldProblem("data.x", "rows are empty; each row is one state x ∈ R^n"))
    return x


def _system(system: SystemSpec, n: int, problems: list[FieldProblem]) -> SystemSection:
    """g: default identity; must be n×m with g gᵀ positive definite (docs/method.md §1)."""
    if system.g is None:
        return SystemSection(np.eye(n))
    g, msg = _matrix(system.g, "system.g", None)
    if msg or g.shape[0] != n:
        problems.append(
            FieldProblem("system.g", msg or f"must have n = {n} rows, has {g.shape[0]}")
        )
        return SystemSection(np.eye(n))
    ev = np.linalg.eigvalsh(g @ g.T)
    if ev[0] <= 1e-12 * max(ev[-1], 1e-300):
        problems.append(
            FieldProblem(
                "system.g",
                "g gᵀ is singular (not positive definite): g needs full row rank n "
                f"(m ≥ n = {n}); every state must be actuated",
            )
        )
    return SystemSection(g)


def _outputs(
    arrays: Mapping[str, list[list[float]] | None],
    N: int,
    n: int,
    m: int | None,
    problems: list[FieldProblem],
) -> dict[str, Array]:
    """data.y (N×n), or data.xdot (N×n) and data.u (N×m; m None: any one width) as arrays;
    each array's problem is appended, and a malformed array is left out of the result."""
    out: dict[str, Array] = {}
    names = ("y",) if arrays["y"] is not None else ("xdot", "u")
    for name in names:
        cols = m if name == "u" else n
        a, msg = _matrix(arrays[name] or [], f"data.{name}", cols)
        if msg or len(a) != N:
            problems.append(
                FieldProblem(f"data.{name}", msg or f"has {len(a)} rows, data.x has {N}")
            )
        else:
            out[name] = a
    return out


def _data(
    arrays: Mapping[str, list[list[float]] | None],
    x: Array,
    g: Array,
    source: Mapping[str, Any],
    problems: list[FieldProblem],
) -> DataSection:
    """y directly, or y = ẋ − g u (docs/method.md §1); every array has N rows."""
    N, n = x.shape
    parts = _outputs(arrays, N, n, g.shape[1], problems)
    if "y" in parts:
        return DataSection(x, parts["y"], source)
    if "xdot" in parts and "u" in parts:
        return DataSection(x, parts["xdot"] - parts["u"] @ g.T, source)
    return DataSection(x, np.zeros((N, n)), source)  # a problem was appended


def _trajectory_data(
    parsed: _Parsed, g: Array, source: Mapping[str, Any], problems: list[FieldProblem]
) -> DataSection:
    """y = ẋ − g u at the kept samples of the runs (docs/method.md §1)."""
    assert parsed.table is not None and parsed.derivative is not None
    x, xdot, u = (np.asarray(parsed.arrays[k], dtype=float) for k in ("x", "xdot", "u"))
    m = g.shape[1]
    y = xdot
    if u.shape[1] != m:
        problems.append(
            FieldProblem(
                parsed.table.input_field,
                f"u has {u.shape[1]} inputs per sample; system.g has m = {m} columns, one per "
                "input",
            )
        )
    else:
        y = xdot - u @ g.T
    encoding: DataEncoding = "csv" if parsed.table.lines is not None else "json"
    shape = DataShape("trajectories", parsed.rows, x.shape[1], u.shape[1], encoding)
    return DataSection(x, y, source, shape, parsed.derivative)


def _sets(sets: SetsSpec, x: Array, problems: list[FieldProblem]) -> SetsSection:
    """Three boxes of n intervals; X_a ⊆ X, X_b ⊆ X; some data inside X."""
    n = x.shape[1]
    state = _box(sets.state, "sets.state", n, problems)
    initial = _box(sets.initial, "sets.initial", n, problems)
    target = _box(sets.target, "sets.target", n, problems)
    for name, what, box in (("sets.initial", "X_a", initial), ("sets.target", "X_b", target)):
        for i in range(n):
            if np.isnan(box[i]).any() or np.isnan(state[i]).any():
                continue
            if box[i, 0] < state[i, 0] or box[i, 1] > state[i, 1]:
                problems.append(
                    FieldProblem(
                        f"{name}[{i}]",
                        f"{what} must lie inside the state box X: [{box[i, 0]:g}, {box[i, 1]:g}] "
                        f"⊄ [{state[i, 0]:g}, {state[i, 1]:g}]; enlarge sets.state or shrink it",
                    )
                )
    if not np.isnan(state).any() and len(x):
        outside = np.any((x < state[:, 0]) | (x > state[:, 1]), axis=1)
        if outside.all():
            problems.append(
                FieldProblem("data.x", "no data point lies inside sets.state; check the units")
            )
    return SetsSection(state, initial, target)


def _gp(gp: GPSpec, n: int, problems: list[FieldProblem]) -> GPSection:
    """Given hyperparameters: one entry per output, each with n lengthscales."""
    if gp.hyperparameters is None:
        return GPSection(None, gp.restarts, gp.seed, gp.fit_points)
    found = [_length("gp.hyperparameters", len(gp.hyperparameters), n, "entries (one per output)")]
    if found[0] is None:
        found = [
            _length(f"gp.hyperparameters[{i}].lengthscales", len(h.lengthscales), n, "lengthscales")
            for i, h in enumerate(gp.hyperparameters)
        ]
    mine = [p for p in found if p is not None]
    problems.extend(mine)
    hypers = None
    if not mine:
        hypers = tuple(
            Hyperparameters(h.signal_std, tuple(h.lengthscales)) for h in gp.hyperparameters
        )
    return GPSection(hypers, gp.restarts, gp.seed, gp.fit_points)


def _bound(bound: BoundSpec, n: int, problems: list[FieldProblem]) -> Bound:
    """Exactly one of beta, band (n values each) or probability (pydantic checked which)."""
    if bound.probability is not None:
        return ProbabilityBound(float(bound.probability))
    if bound.beta is not None:
        problem = _length("bound.beta", len(bound.beta), n)
        problems.extend([problem] if problem else [])
        return BetaBound(tuple(float(v) for v in bound.beta))
    assert bound.band is not None  # BoundSpec._exactly_one
    problem = _length("bound.band", len(bound.band), n)
    problems.extend([problem] if problem else [])
    return BandBound(tuple(float(v) for v in bound.band))


def _montecarlo(mc: MonteCarloSpec, n: int, problems: list[FieldProblem]) -> MonteCarloSection:
    """One grid count per axis (default: :func:`default_grid`)."""
    grid = tuple(mc.grid) if mc.grid is not None else default_grid(n)
    problem = _length("montecarlo.grid", len(grid), n, "counts (one per axis)")
    problems.extend([problem] if problem else [])
    if mc.domain == "box" and n > kacrice.MAX_DIMENSION:  # the Kac–Rice bound's largest n
        problems.append(
            FieldProblem(
                "montecarlo.domain",
                f"the box statement is supported for n ≤ {kacrice.MAX_DIMENSION} states, this spec "
                f'has n = {n}; set "domain": "grid" for a statement on the grid points only',
            )
        )
    stop = None if mc.stop is None else mc.stop.min_probability
    return MonteCarloSection(mc.realizations, mc.confidence, grid, mc.seed, mc.domain, stop)


def _rkhs(rkhs: RKHSSpec | None, n: int, problems: list[FieldProblem]) -> RKHSSection | None:
    if rkhs is None:
        return None
    problem = _length("rkhs.lipschitz", len(rkhs.lipschitz), n)
    problems.extend([problem] if problem else [])
    return RKHSSection(tuple(rkhs.lipschitz))


def _funnel(f: FunnelSpec, target: Array, problems: list[FieldProblem]) -> FunnelSection:
    """n values per list; a given η in the interior of X_b (docs/method.md §4)."""
    n = len(target)
    decay = tuple(f.decay) if f.decay is not None else (DEFAULT_DECAY,) * n
    eta = tuple(f.eta) if f.eta is not None else None
    layer = tuple(f.boundary_layer) if f.boundary_layer is not None else None
    for name, vec in (
        ("funnel.decay", decay),
        ("funnel.eta", eta),
        ("funnel.boundary_layer", layer),
    ):
        problem = None if vec is None else _length(name, len(vec), n)
        problems.extend([problem] if problem else [])
    if eta is not None and len(eta) == n and not np.isnan(target).any():
        for i, e in enumerate(eta):
            if not target[i, 0] < e < target[i, 1]:
                problems.append(
                    FieldProblem(
                        f"funnel.eta[{i}]",
                        f"η must lie in the interior of X_b: {e:g} ∉ ({target[i, 0]:g}, "
                        f"{target[i, 1]:g}); choose a point strictly inside sets.target",
                    )
                )
    return FunnelSection(decay, f.rho_inf_fraction, eta, layer)


def parse_spec(obj: Any, limits: Limits | None = None) -> Problem:
    """Validate a spec object (already decoded JSON/YAML) into a :class:`Problem`.

    ``limits`` default to :class:`Limits`'s defaults; the shells pass their settings' limits.
    Every section is checked and every problem reported at once (except a data.x that gives
    no dimension n, which every other rule needs).
    """
    limits = limits if limits is not None else Limits()
    if not isinstance(obj, Mapping):
        raise SpecError(FieldProblem("spec", "must be a JSON object; see the spec in README.md"))
    try:
        spec = Spec.model_validate(obj)
    except ValidationError as e:
        raise SpecError(_problems_from(e)) from None
    _check_signable(obj)
    parsed = _arrays(spec.data)
    # every number in its computable range before any arithmetic on it
    # (certify.statement.spec_ranges)
    out_of_range = spec_ranges.range_problems(
        {**spec.model_dump(exclude={"data"}), "data": _plain(parsed.arrays)}
    )
    if out_of_range:
        raise SpecError(out_of_range)
    x = _inputs(parsed.arrays)
    N, n = x.shape
    problems: list[FieldProblem] = []
    system = _system(spec.system, n, problems)
    if parsed.table is not None:
        data = _trajectory_data(parsed, system.g, obj["data"], problems)
    else:
        data = _data(parsed.arrays, x, system.g, obj["data"], problems)
        m = 0 if parsed.form == "x_y" else system.g.shape[1]
        encoding: DataEncoding = "csv" if spec.data.csv is not None else "json"
        data = replace(data, shape=DataShape(parsed.form, parsed.rows, n, m, encoding))
    data = replace(data, max_points=spec.data.max_points)
    sets = _sets(spec.sets, x, problems)
    gp = _gp(spec.gp, n, problems)
    bound = _bound(spec.bound, n, problems)
    montecarlo = _montecarlo(spec.montecarlo, n, problems)
    rkhs = _rkhs(spec.rkhs, n, problems)
    funnel = _funnel(spec.funnel, sets.target, problems)
    validation = ValidationSection(spec.validation.starts, spec.validation.seed)
    problems.extend(_stop_problems(spec))
    for rule in _limit_rules(spec, n, N, system.g.shape[1], montecarlo.grid, parsed.field):
        problem = rule.check(limits)
        problems.extend([problem] if problem else [])
    if not problems:
        problems.extend(_computable(spec, data.y, sets, gp, montecarlo, funnel, system))
    if problems:
        raise SpecError(problems)
    return Problem(
        spec=dict(obj),
        data=data,
        system=system,
        noise_std=spec.noise_std,
        sets=sets,
        gp=gp,
        bound=bound,
        montecarlo=montecarlo,
        rkhs=rkhs,
        funnel=funnel,
        validation=validation,
    )


def _computable(
    spec: Spec,
    y: Array,
    sets: SetsSection,
    gp: GPSection,
    mc: MonteCarloSection,
    f: FunnelSection,
    system: SystemSection,
) -> list[FieldProblem]:
    """The relations of certify.statement.spec_ranges: box widths, given lengthscales against the
    box
    and its grid, enough realizations, a finite and bounded closed-loop validation."""
    from certify.base.errors import CertifyError
    from certify.control.funnel import synthesize

    n = len(sets.state)
    out = spec_ranges.box_problems("sets.state", sets.state, state=True)
    out += spec_ranges.box_problems("sets.initial", sets.initial, state=False)
    out += spec_ranges.box_problems("sets.target", sets.target, state=False)
    if gp.hyperparameters is not None:
        hypers = [(h.signal_std, h.lengthscales) for h in gp.hyperparameters]
        out += spec_ranges.lengthscale_problems(hypers, sets.state, mc.grid)
    else:
        out += spec_ranges.fit_problems(y, sets.state)
    grid_lower = mc.domain == "grid" and mc.stop_min_probability is None
    out += spec_ranges.realization_problems(
        mc.realizations, mc.confidence, n, spec.bound.probability, grid_lower
    )
    if out:
        return out
    try:  # the funnel's geometry does not depend on β; an infeasible task is the pipeline's
        with np.errstate(all="ignore"):
            params = synthesize(
                sets.initial,
                sets.target,
                beta=np.ones(n),
                g=system.g,
                decay=np.asarray(f.decay),
                rho_inf_fraction=f.rho_inf_fraction,
                eta=None if f.eta is None else np.asarray(f.eta),
                boundary_layer=None if f.boundary_layer is None else np.asarray(f.boundary_layer),
            )
    except CertifyError:
        return out
    return spec_ranges.horizon_problems(params, spec.validation.starts, system.g.shape[1])


def _stop_problems(spec: Spec) -> list[FieldProblem]:
    """``montecarlo.stop`` needs a β fixed before sampling and a usable confidence."""
    from certify.bounds.confseq import MIN_CONFIDENCE

    mc, out = spec.montecarlo, list[FieldProblem]()
    if mc.stop is None:
        return out
    if spec.bound.probability is not None:
        out.append(
            FieldProblem(
                "montecarlo.stop",
                "cannot be combined with bound.probability: the probability mode chooses β from "
                "the whole sample and keeps the fixed-size path; remove montecarlo.stop (or "
                "--min-probability), or give bound.beta or bound.band",
            )
        )
    if mc.confidence <= MIN_CONFIDENCE:
        out.append(
            FieldProblem(
                "montecarlo.confidence",
                f"must exceed 1 − 2/e ≈ {MIN_CONFIDENCE:.4f} with montecarlo.stop (the "
                "confidence sequence needs it); use e.g. 0.99",
            )
        )
    return out


def _decode_text(raw: bytes, field: str, name: str) -> str:
    """UTF-8 text of a file; the error cites the byte offset, never the bytes."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SpecError(
            FieldProblem(
                field, f"{name} is not UTF-8 text (byte offset {e.start}); save it as UTF-8"
            )
        ) from None


def _parse_spec_text(text: str, yaml_form: bool, name: str) -> Any:
    """JSON or YAML by the one strict parser (certify.base.jsonio: duplicate keys, depth, size and
    NaN refused); errors give the line and column, never the text found there."""
    try:
        return jsonio.loads_yaml(text) if yaml_form else jsonio.loads(text)
    except DuplicateKeyError as e:
        raise SpecError(list(e.problems)) from None
    except JSONInputError as e:
        raise SpecError(FieldProblem("spec", f"{name} is not valid JSON/YAML: {e}")) from None


def load_spec_file(path: str | Path) -> dict[str, Any]:
    """Read a spec from JSON or YAML (at most ``MAX_SPEC_FILE_BYTES``).

    ``data: {file: "x.csv"}`` is read with :func:`certify.base.userfiles.read_user_file`: a regular
    file inside the spec's folder (no absolute path, no ``..``, no symlink out of it), at most
    ``MAX_DATA_FILE_BYTES``. Errors name the field and never quote the files' contents.
    """
    path = Path(path)
    try:
        raw = read_bounded_file(path, "spec", MAX_SPEC_FILE_BYTES)
    except UserFileError as e:
        raise SpecError(FieldProblem("spec", e.message)) from None
    text = _decode_text(raw, "spec", path.name)
    obj = _parse_spec_text(text, path.suffix.lower() in (".yaml", ".yml"), path.name)
    if isinstance(obj, dict) and isinstance(obj.get("data"), dict) and "file" in obj["data"]:
        data = dict(obj["data"])
        relative = data.pop("file")
        if "csv" in data:
            raise SpecError(FieldProblem("data.file", "give data.file or data.csv, not both"))
        content = read_user_file(path.parent, relative, "data.file", MAX_DATA_FILE_BYTES)
        data["csv"] = _decode_text(content, "data.file", repr(relative))
        try:  # the user wrote data.file: its problems are named so (with the file's lines)
            if _is_trajectory_csv(data["csv"]):
                _trajectory_table(data["csv"])
            else:
                parse_csv(data["csv"])
        except SpecError as e:
            raise SpecError(
                [FieldProblem("data.file", f"{relative!r}: {p.message}") for p in e.problems]
            ) from None
        obj = {**obj, "data": data}
    return obj
