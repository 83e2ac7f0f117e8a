"""The sections of a spec but its data, checked against the data and one another.

Each ``parse_<section>`` turns a validated section (:mod:`certify.statement.spec_schema`) into
its immutable value (:mod:`certify.statement.spec_problem`), appending every problem it finds
with its exact field: shapes (one entry per axis or output), boxes inside boxes, g gᵀ positive
definite. :func:`limit_rules` are the size limits as data; :func:`stop_problems` and
:func:`computable_problems` the relations of ``montecarlo.stop`` and of
:mod:`certify.statement.spec_ranges` (horizon, lengthscales, realizations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from certify.base.errors import FieldProblem
from certify.model.gp import Hyperparameters
from certify.statement import spec_ranges
from certify.statement.spec_problem import (
    DEFAULT_DECAY,
    Array,
    BandBound,
    BetaBound,
    Bound,
    FunnelSection,
    GPSection,
    Limits,
    MonteCarloSection,
    ProbabilityBound,
    RKHSSection,
    SetsSection,
    SystemSection,
    ValidationSection,
    default_grid,
    domain_problem,
)
from certify.statement.spec_schema import (
    BoundSpec,
    FunnelSpec,
    GPSpec,
    MonteCarloSpec,
    RKHSSpec,
    SetsSpec,
    Spec,
    SystemSpec,
    ValidationSpec,
    matrix,
)

__all__ = [
    "LimitRule",
    "computable_problems",
    "limit_rules",
    "parse_bound",
    "parse_funnel",
    "parse_gp",
    "parse_montecarlo",
    "parse_rkhs",
    "parse_sets",
    "parse_system",
    "parse_validation",
    "stop_problems",
]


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


def _length(field: str, got: int, n: int, noun: str = "values") -> FieldProblem | None:
    """The one length rule: a per-axis (or per-output) list has exactly n entries."""
    if got == n:
        return None
    return FieldProblem(field, f"give n = {n} {noun}, got {got}")


def parse_system(system: SystemSpec, n: int, problems: list[FieldProblem]) -> SystemSection:
    """g: default identity; must be n×m with g gᵀ positive definite (docs/method.md §1)."""
    if system.g is None:
        return SystemSection(np.eye(n))
    g, msg = matrix(system.g, "system.g", None)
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


def parse_sets(sets: SetsSpec, x: Array, problems: list[FieldProblem]) -> SetsSection:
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


def parse_gp(gp: GPSpec, n: int, problems: list[FieldProblem]) -> GPSection:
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


def parse_bound(bound: BoundSpec, n: int, problems: list[FieldProblem]) -> Bound:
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


def parse_montecarlo(mc: MonteCarloSpec, n: int, problems: list[FieldProblem]) -> MonteCarloSection:
    """One grid count per axis (default: :func:`default_grid`)."""
    grid = tuple(mc.grid) if mc.grid is not None else default_grid(n)
    problem = _length("montecarlo.grid", len(grid), n, "counts (one per axis)")
    problems.extend([problem] if problem else [])
    problem = domain_problem(mc.domain, n)
    problems.extend([problem] if problem else [])
    stop = None if mc.stop is None else mc.stop.min_probability
    return MonteCarloSection(mc.realizations, mc.confidence, grid, mc.seed, mc.domain, stop)


def parse_rkhs(rkhs: RKHSSpec | None, n: int, problems: list[FieldProblem]) -> RKHSSection | None:
    if rkhs is None:
        return None
    problem = _length("rkhs.lipschitz", len(rkhs.lipschitz), n)
    problems.extend([problem] if problem else [])
    return RKHSSection(tuple(rkhs.lipschitz))


def parse_funnel(f: FunnelSpec, target: Array, problems: list[FieldProblem]) -> FunnelSection:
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


def limit_rules(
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


def computable_problems(
    spec: Spec,
    y: Array,
    sets: SetsSection,
    gp: GPSection,
    mc: MonteCarloSection,
    f: FunnelSection,
    system: SystemSection,
) -> list[FieldProblem]:
    """The relations of certify.statement.spec_ranges: box widths, given lengthscales against the
    box and its grid, enough realizations, a finite and bounded closed-loop validation."""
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


def stop_problems(spec: Spec) -> list[FieldProblem]:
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


def parse_validation(v: ValidationSpec, N: int, problems: list[FieldProblem]) -> ValidationSection:
    """``validation``; a ``holdout`` must hold out at least one row (⌊holdout · N⌋ ≥ 1)."""
    if v.holdout is not None and 0 < v.holdout <= 0.5 and math.floor(v.holdout * N) < 1:
        problems.append(
            FieldProblem(
                "validation.holdout",
                f"{v.holdout:g} of the {N} data rows holds out no row (floor(holdout * N) = 0); "
                "fix: give a larger fraction (≤ 0.5) or more data, or leave holdout out",
            )
        )
    return ValidationSection(v.starts, v.seed, v.holdout)
