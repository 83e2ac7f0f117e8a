"""The validated spec as immutable values: :class:`Problem`, its sections, and :class:`Limits`.

:func:`certify.statement.spec.parse_spec` builds a :class:`Problem` from a spec; the defaults of
the spec's fields and the names of ``montecarlo.domain`` are here too, below everything that
reads them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from certify.base.errors import ArgumentError, FieldProblem
from certify.bounds import kacrice
from certify.model.derivatives import DerivativeRecord
from certify.model.gp import Hyperparameters

__all__ = [
    "BOX_MAX_DIMENSION",
    "DEFAULT_CONFIDENCE",
    "DEFAULT_DECAY",
    "DEFAULT_DOMAIN",
    "DEFAULT_FIT_POINTS",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_REALIZATIONS",
    "DEFAULT_RESTARTS",
    "DEFAULT_RHO_INF_FRACTION",
    "DEFAULT_VALIDATION_STARTS",
    "Array",
    "BandBound",
    "BetaBound",
    "Bound",
    "DataEncoding",
    "DataForm",
    "DataSection",
    "DataShape",
    "Domain",
    "FunnelSection",
    "GPSection",
    "Limits",
    "MonteCarloSection",
    "ProbabilityBound",
    "Problem",
    "RKHSSection",
    "SetsSection",
    "SystemSection",
    "ValidationSection",
    "default_grid",
    "domain_problem",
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
# ``montecarlo.domain``: the lower bound a spec chooses, and the dimensions it supports (the
# names and the check are here alone; the schema and the sections use them)

#: The names ``montecarlo.domain`` accepts: 'box' (Kac–Rice bound on the continuous box) and
#: 'grid' (the grid points only).
Domain = Literal["box", "grid"]
DEFAULT_DOMAIN: Domain = "box"

#: Largest n for `montecarlo.domain: "box"`: the Kac–Rice bound's one constant.
BOX_MAX_DIMENSION = kacrice.MAX_DIMENSION


def domain_problem(domain: Domain, n: int) -> FieldProblem | None:
    """Whether the chosen lower bound supports a state of dimension n (None: it does)."""
    if domain == "box" and n > BOX_MAX_DIMENSION:
        return FieldProblem(
            "montecarlo.domain",
            f"the box statement is supported for n ≤ {BOX_MAX_DIMENSION} states, this spec "
            f'has n = {n}; set "domain": "grid" for a statement on the grid points only',
        )
    return None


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
    domain: Domain = DEFAULT_DOMAIN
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
    """``validation``: random closed-loop starts in X_a and their seed; ``holdout`` (None: off)
    the fraction of rows held out for the calibration (certify.bounds.calibration)."""

    starts: int
    seed: int
    holdout: float | None = None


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
