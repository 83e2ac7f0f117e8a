"""The certification spec of the public contract, and all of its validation.

``parse_spec(obj)`` turns a JSON/YAML object into an immutable :class:`Problem` or raises
:class:`~certify.errors.SpecError` listing every problem found, each with the dotted field and
the fix. Nothing is computed before a spec has passed here. Structural rules (types, finite
numbers, signs) are pydantic's; rules that relate fields (shapes, boxes inside boxes, g gᵀ
positive definite, limits) are checked afterwards so each can name its exact field.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import yaml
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

from certify.errors import ArgumentError, FieldProblem, SpecError
from certify.gp import Hyperparameters

__all__ = [
    "DEFAULT_CONFIDENCE",
    "DEFAULT_DECAY",
    "DEFAULT_REALIZATIONS",
    "DEFAULT_RESTARTS",
    "DEFAULT_RHO_INF_FRACTION",
    "DEFAULT_VALIDATION_STARTS",
    "BandBound",
    "BetaBound",
    "BoundSpec",
    "DataSection",
    "DataSpec",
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
    "ValidationSection",
    "ValidationSpec",
    "default_grid",
    "load_spec_file",
    "parse_csv",
    "parse_spec",
]

Array = NDArray[np.float64]

DEFAULT_REALIZATIONS = 100_000
DEFAULT_CONFIDENCE = 1.0 - 1e-10
DEFAULT_RESTARTS = 5
DEFAULT_DECAY = 0.5
DEFAULT_RHO_INF_FRACTION = 0.5
DEFAULT_VALIDATION_STARTS = 16
#: ``gp.fit_points``: the hyperparameters are fitted on at most this many rows (certify.subsets).
DEFAULT_FIT_POINTS = 1000
#: ``data.max_points``: the posterior is conditioned on at most this many rows (certify.subsets).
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


#: Largest n for `montecarlo.domain: "box"`: the Kac–Rice bound (certify.kacrice, which is
#: above this module) handles faces with up to three conditional variables.
BOX_MAX_DIMENSION = 3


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
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class DataSpec(_Model):
    x: list[list[Finite]] | None = None
    y: list[list[Finite]] | None = None
    xdot: list[list[Finite]] | None = None
    u: list[list[Finite]] | None = None
    csv: str | None = Field(
        None,
        description="CSV text with a header: x1..xn then y1..yn, or xdot1..xdotn and u1..um",
    )
    max_points: Count = Field(
        DEFAULT_MAX_POINTS,
        description="the posterior is conditioned on at most this many rows: more are reduced "
        "by greedy maximum posterior variance (seeded by gp.seed)",
    )

    @model_validator(mode="after")
    def _one_form(self) -> DataSpec:
        if self.y is not None and (self.xdot is not None or self.u is not None):
            raise ValueError("give `y`, or `xdot` and `u`, not both forms")
        has_xy = self.x is not None and self.y is not None and self.xdot is None
        has_xu = self.x is not None and self.xdot is not None and self.u is not None
        if self.csv is not None:
            if any(v is not None for v in (self.x, self.y, self.xdot, self.u)):
                raise ValueError("give either `csv` or arrays, not both")
        elif not (has_xy or has_xu) or (has_xy and self.u is not None):
            raise ValueError(
                "give `x` and `y` (y = f(x) + noise), or `x`, `xdot` and `u` (y = xdot − g u), "
                "or `csv`"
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


@dataclass(frozen=True, eq=False)
class DataSection:
    """``data``: the N×n inputs and outputs y = f(x) + w; ``source`` is the JSON object
    digested as the certificate's subject."""

    x: Array
    y: Array
    source: Mapping[str, Any]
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
    "list_type": "give a JSON list",
    "model_type": "give a JSON object",
}


def _problems_from(err: ValidationError) -> list[FieldProblem]:
    problems = []
    for e in err.errors():
        loc = [p for p in e["loc"] if not (isinstance(p, str) and "[" in p)]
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


def _matrix(rows: list[list[float]], name: str, cols: int | None) -> tuple[Array, str | None]:
    if not rows:
        return np.zeros((0, cols or 0)), f"{name} is empty; give at least one row"
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        return np.zeros((0, 0)), f"{name} rows have different lengths {sorted(widths)}"
    a = np.asarray(rows, dtype=float)
    if cols is not None and a.shape[1] != cols:
        return a, f"{name} has {a.shape[1]} columns, expected {cols}"
    return a, None


def parse_csv(text: str) -> dict[str, list[list[float]]]:
    """CSV with a header row x1..xn and either y1..yn or xdot1..xdotn, u1..um → array form."""
    rows = list(csv.reader(io.StringIO(text.strip())))
    if len(rows) < 2:
        raise SpecError(FieldProblem("data.csv", "needs a header row and at least one data row"))
    header = [h.strip().lower() for h in rows[0]]
    groups: dict[str, list[int]] = {}
    for j, h in enumerate(header):
        prefix = h.rstrip("0123456789")
        if prefix not in ("x", "y", "xdot", "u") or prefix == h:
            raise SpecError(
                FieldProblem(
                    "data.csv",
                    f"header column {j + 1} '{h}' is not x<i>, y<i>, xdot<i> or u<i>; name the "
                    "columns x1..xn then y1..yn (or xdot1..xdotn and u1..um)",
                )
            )
        groups.setdefault(prefix, []).append(j)
    for prefix, cols in groups.items():
        # columns may come in any order; each group must be exactly <prefix>1..<prefix>k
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
    if "y" in groups and ("xdot" in groups or "u" in groups):
        raise SpecError(FieldProblem("data.csv", "give y columns, or xdot and u, not both"))
    out: dict[str, list[list[float]]] = {k: [] for k in groups}
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise SpecError(
                FieldProblem(
                    "data.csv", f"line {line} has {len(row)} values, the header has {len(header)}"
                )
            )
        try:
            values = [float(c) for c in row]
        except ValueError:
            raise SpecError(
                FieldProblem("data.csv", f"line {line} has a value that is not a number")
            ) from None
        if not all(math.isfinite(v) for v in values):
            raise SpecError(
                FieldProblem("data.csv", f"line {line} has NaN/inf; give finite numbers")
            )
        for k, cols in groups.items():
            out[k].append([values[j] for j in cols])
    return out


def _check_signable(obj: Mapping[str, Any]) -> None:
    """The spec and its data are digested as RFC 8785 JSON in the certificate: check now."""
    from certify.canonical import canonical_json
    from certify.errors import UnsignableValueError

    try:
        canonical_json(obj)
    except UnsignableValueError as e:
        raise SpecError(
            FieldProblem("spec", f"cannot be written as canonical JSON (RFC 8785): {e}")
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


def _limit_rules(spec: Spec, n: int, N: int, m: int, grid: tuple[int, ...]) -> list[LimitRule]:
    """Every size limit of a spec, as data: (field, size, limit, fix)."""
    return [
        LimitRule("data.x", "dimension n", n, "max_dimension", "reduce the state dimension"),
        LimitRule("data.x", "N (data rows)", N, "max_points", "subsample the data"),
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


def _arrays(data: DataSpec) -> dict[str, list[list[float]] | None]:
    """The data arrays of either form (inline arrays or CSV text)."""
    if data.csv is None:
        return {"x": data.x, "y": data.y, "xdot": data.xdot, "u": data.u}
    parsed = parse_csv(data.csv)
    arrays = {k: parsed.get(k) for k in ("x", "y", "xdot", "u")}
    if arrays["x"] is None or not (
        arrays["y"] is not None or (arrays["xdot"] is not None and arrays["u"] is not None)
    ):
        raise SpecError(
            FieldProblem("data.csv", "needs columns x1..xn and y1..yn (or xdot.., u..)")
        )
    return arrays


def _inputs(arrays: Mapping[str, list[list[float]] | None]) -> Array:
    """data.x as an N×n array; anything else is fatal (every later rule needs n)."""
    x, msg = _matrix(arrays["x"] or [], "data.x", None)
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


def _data(
    arrays: Mapping[str, list[list[float]] | None],
    x: Array,
    g: Array,
    source: Mapping[str, Any],
    problems: list[FieldProblem],
) -> DataSection:
    """y directly, or y = ẋ − g u (docs/method.md §1); every array has N rows."""
    N, n = x.shape
    if arrays["y"] is not None:
        y, msg = _matrix(arrays["y"], "data.y", n)
        if msg or len(y) != N:
            problems.append(FieldProblem("data.y", msg or f"has {len(y)} rows, data.x has {N}"))
        return DataSection(x, np.asarray(y, dtype=float), source)
    xdot, msg = _matrix(arrays["xdot"] or [], "data.xdot", n)
    if msg or len(xdot) != N:
        problems.append(FieldProblem("data.xdot", msg or f"has {len(xdot)} rows, data.x has {N}"))
    u, msg2 = _matrix(arrays["u"] or [], "data.u", g.shape[1])
    if msg2 or len(u) != N:
        problems.append(FieldProblem("data.u", msg2 or f"has {len(u)} rows, data.x has {N}"))
    y = xdot - u @ g.T if not (msg or msg2) and len(xdot) == len(u) == N else xdot
    return DataSection(x, np.asarray(y, dtype=float), source)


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
    if mc.domain == "box" and n > BOX_MAX_DIMENSION:
        problems.append(
            FieldProblem(
                "montecarlo.domain",
                f"the box statement is supported for n ≤ {BOX_MAX_DIMENSION} states, this spec "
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
    arrays = _arrays(spec.data)
    x = _inputs(arrays)
    N, n = x.shape
    problems: list[FieldProblem] = []
    system = _system(spec.system, n, problems)
    data = replace(
        _data(arrays, x, system.g, obj["data"], problems), max_points=spec.data.max_points
    )
    sets = _sets(spec.sets, x, problems)
    gp = _gp(spec.gp, n, problems)
    bound = _bound(spec.bound, n, problems)
    montecarlo = _montecarlo(spec.montecarlo, n, problems)
    rkhs = _rkhs(spec.rkhs, n, problems)
    funnel = _funnel(spec.funnel, sets.target, problems)
    validation = ValidationSection(spec.validation.starts, spec.validation.seed)
    problems.extend(_stop_problems(spec))
    for rule in _limit_rules(spec, n, N, system.g.shape[1], montecarlo.grid):
        problem = rule.check(limits)
        problems.extend([problem] if problem else [])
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


def _stop_problems(spec: Spec) -> list[FieldProblem]:
    """``montecarlo.stop`` needs a β fixed before sampling and a usable confidence."""
    from certify.confseq import MIN_CONFIDENCE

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


def load_spec_file(path: str | Path) -> dict[str, Any]:
    """Read a spec from JSON or YAML. ``data: {file: "x.csv"}`` is read relative to the spec."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SpecError(FieldProblem("spec", f"cannot read {path.name}: {e.strerror}")) from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            obj = yaml.safe_load(text)
        else:
            obj = json.loads(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise SpecError(FieldProblem("spec", f"{path.name} is not valid JSON/YAML: {e}")) from None
    if isinstance(obj, dict) and isinstance(obj.get("data"), dict) and "file" in obj["data"]:
        data = dict(obj["data"])
        csv_path = (path.parent / str(data.pop("file"))).resolve()
        try:
            data["csv"] = csv_path.read_text(encoding="utf-8")
        except OSError as e:
            raise SpecError(
                FieldProblem("data.file", f"cannot read {csv_path.name}: {e.strerror}")
            ) from None
        obj = {**obj, "data": data}
    return obj
