"""Replay: recompute a certificate from its spec and compare every number it states.

:func:`replay` verifies the certificate, refuses a spec whose digest is not the certificate's
``spec_digest`` (:class:`~certify.base.errors.SpecMismatchError`), recomputes the whole certificate
with :func:`certify.pipeline.certify`, and compares the two predicates number by number. Each
number has a rule (:data:`RULES`, first match by path wins):

========================  ==========================================================  =========
rule                      what                                                        tolerance
========================  ==========================================================  =========
``float64``               σ̄, β̃, the Kac–Rice box lower end, the GP's hyperparameters,  1e-6 rel;
                          the controller (η, ρ, c, d, β, …) and the reach time        1e-4 rel
                                                                                      if fitted
``float32-sample``        numbers read off the float32 sup statistics T (scenario β;  exact on the
                          in probability mode β itself and all that follows from it)  same stack,
                                                                                      else r·2⁻²⁴
``montecarlo``            the Monte-Carlo counts and Clopper–Pearson intervals        exact on the
                                                                                      same stack,
                                                                                      else each
                                                                                      estimate in
                                                                                      the other's
                                                                                      interval
``simulation``            closed-loop simulation numbers (RK45, rtol 1e-6)            1e-4 rel
``exact``                 integers, booleans, the data, names of methods and winners  equal
``diagnostic``            round-off-level diagnostics (residual variances, the        shown, not
                          factor's rank, σ̄'s argmax, quadrature node counts)          judged
========================  ==========================================================  =========

Why these tolerances (README, "Replay"): every float64 number comes out of a Cholesky solve
with the kernel matrix (condition number ≲ 1e8 here: signal² / (noise² + jitter)), so a BLAS
kernel with another summation order moves it by about κ·u ≈ 1e8 · 1.1e-16 ≈ 1e-8, and the
optimisers on top of it (L-BFGS-B for the hyperparameters and σ̄'s polish) stop at a gradient
tolerance, not at a bit pattern; with the hyperparameters given, 1e-6 relative is a hundred
times that and still below the six significant digits the CLI prints. With the hyperparameters
fitted, the fit itself is the amplifier: L-BFGS-B stops at a relative decrease of ftol = 2.2e-9,
which leaves θ uncertain by about √ftol ≈ 5e-5, and all after the fit follows θ: 1e-4 relative.
The Monte-Carlo product runs in float32 (``sampler.dtype``):
each entry of ``F·Z`` is a rank-r inner product, with rounding error at most γ_r ≈ r·u₃₂
relative (Higham, Thm 3.1), r the largest factor rank. The sample itself depends only on the
seed, so on the same stack the counts and intervals must agree exactly; on another stack a
realization whose sup sits within that rounding of β may flip, and the statistic is then
judged by its own confidence: the replayed estimate lies in the original interval and vice
versa.

"Same stack" means the certificate's and the replay's ``software`` agree on Python, numpy,
scipy, the BLAS libraries (version, kernel, threads), the thread counts, the CPU model and the
lock digest (:func:`certify.base.stack.stack_differences`).
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from certify.base import stack
from certify.base.errors import ConvergenceWarning
from certify.statement import attest

__all__ = [
    "FITTED_RTOL",
    "FLOAT64_RTOL",
    "RULES",
    "SIMULATION_RTOL",
    "Comparison",
    "Replay",
    "compare_predicates",
    "float32_rtol",
    "float64_rtol",
    "replay",
]

Rule = Literal["float64", "float32-sample", "montecarlo", "simulation", "exact", "diagnostic"]

#: Relative tolerance of the float64 pipeline's numbers (see the module's docstring).
FLOAT64_RTOL = 1e-6
#: The same when the GP's hyperparameters (or noise) were fitted: L-BFGS-B stops when the
#: objective's relative decrease is below ftol = 2.2e-9 (scipy's default, factr = 1e7); at a
#: smooth optimum that leaves the optimiser's θ (log space) uncertain by about √ftol ≈ 4.7e-5,
#: whichever way round-off steers it, and every number after the fit follows θ to first order.
FITTED_RTOL = 1e-4
#: Below this absolute difference two float64 numbers agree whatever their size (numbers that
#: are zero up to round-off, e.g. an invariant box's corner at -2.999999999999999).
FLOAT64_ATOL = 1e-12
#: Relative tolerance of the closed-loop simulation's numbers: a hundred times the integrator's
#: rtol (1e-6; certify.control.simulate), since its adaptive step control follows any perturbation
#: of μ or σ with steps of its own.
SIMULATION_RTOL = 1e-4
_UNIT_ROUNDOFF = {"float32": 2.0**-24, "float64": 2.0**-53}

#: (pattern over the path with list indices written ``[]``, rule); the first match wins.
#: Paths matched by SKIP are not compared at all (how long, when, on what: not what).
SKIP = re.compile(
    r"^(created|spec_digest|software\..*|guarantee|"
    r".*\.(elapsed_s|factor_s|sampling_s|seconds|sampling_gflops|workers|chunk))$"
)
_RULE_TEXT: tuple[tuple[str, Rule], ...] = (
    (r"^probabilistic_bound\.sampler\.factors\[\]\.(rank|max_residual_variance|"
     r"max_diagonal_excess|noise_floor|sigma_rel_diff_vs_model|prior_rank|prior_residual)$",
     "diagnostic"),
    (r"^gp\.dimensions\[\]\.sigma_bar_argmax\[\]$", "diagnostic"),
    (r"^probabilistic_bound\.lower_bound\.kac_rice\[\]\.(spatial_nodes|cells_per_axis\..*|"
     r"nodes_per_cell|t_grid\.nodes|low_rank\..*|precision_nodes\..*)$", "diagnostic"),
    (r"^probabilistic_bound\.(successes|estimate|grid_interval\[\]|"
     r"per_dimension\[\]\.(successes|grid_interval\[\]))$", "montecarlo"),
    (r"^probabilistic_bound\.scenario_beta\[\]$", "float32-sample"),
    (r"^model\.(x\[\]\[\]|outputs\[\]\.y\[\])$", "exact"),
    (r"^validation\..*(max_reach_time|max_abs_u|t_final)$", "simulation"),
)  # fmt: skip
RULES: tuple[tuple[re.Pattern[str], Rule], ...] = tuple((re.compile(p), r) for p, r in _RULE_TEXT)
#: Strings compared for equality (a different method or winner is a different certificate);
#: other strings (descriptions, messages) are shown when they differ, not judged.
JUDGED_TEXT = re.compile(
    r"^(.*\.)?(method_name|winner|decision|domain|bound_mode|lipschitz_source|"
    r"hyperparameters_source|noise_source|kernel|dtype|precision|construction\[\]|form|rigour)$"
)


@dataclass(frozen=True)
class Comparison:
    """One number (or judged text) of the certificate, original against replayed."""

    path: str
    rule: Rule
    original: Any
    replayed: Any
    abs_diff: float | None
    rel_diff: float | None
    tolerance: float | None  # relative; None for exact, montecarlo and diagnostic rules
    ok: bool
    note: str = ""

    @property
    def differs(self) -> bool:
        return self.original != self.replayed

    def to_json(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "rule": self.rule,
            "original": self.original,
            "replayed": self.replayed,
            "abs_diff": self.abs_diff,
            "rel_diff": self.rel_diff,
            "tolerance": self.tolerance,
            "ok": self.ok,
            "note": self.note,
        }


@dataclass(frozen=True)
class Replay:
    """The outcome of one replay: every comparison, and the two numerical stacks."""

    reproduced: bool
    keyid: str
    spec_digest: str
    same_stack: bool
    #: the fields of the stack that differ (certify.base.stack.IDENTITY_FIELDS)
    stack_differences: tuple[str, ...]
    original_stack: Mapping[str, Any]
    replay_stack: Mapping[str, Any]
    #: "exact" (same stack and seed) or "within confidence"
    montecarlo_rule: str
    tolerances: Mapping[str, float | str]
    comparisons: tuple[Comparison, ...]
    skipped: int
    #: the recomputed (unsigned) statement
    statement: Mapping[str, Any]
    #: sections not compared, each with the reason (e.g. a validation against the true f)
    not_replayed: tuple[str, ...] = ()

    @property
    def failures(self) -> tuple[Comparison, ...]:
        return tuple(c for c in self.comparisons if not c.ok)

    @property
    def differences(self) -> tuple[Comparison, ...]:
        return tuple(c for c in self.comparisons if c.differs or not c.ok)

    def to_json(self, *, all_rows: bool = False) -> dict[str, Any]:
        rows = self.comparisons if all_rows else self.differences
        return {
            "reproduced": self.reproduced,
            "keyid": self.keyid,
            "spec_digest": self.spec_digest,
            "same_stack": self.same_stack,
            "stack_differences": list(self.stack_differences),
            "stacks": {"original": dict(self.original_stack), "replay": dict(self.replay_stack)},
            "montecarlo_rule": self.montecarlo_rule,
            "tolerances": dict(self.tolerances),
            "compared": len(self.comparisons),
            "differed": len(self.differences),
            "failed": len(self.failures),
            "skipped": self.skipped,
            "not_replayed": list(self.not_replayed),
            "rows": [c.to_json() for c in rows],
        }


# --------------------------------------------------------------------------------------------
# The one entry point


def replay(
    envelope: str | bytes | Mapping[str, Any],
    spec: Mapping[str, Any],
    keys: attest.KeySource,
    *,
    options: Any = None,
    limits: Any = None,
    checkpoint: Any = None,
    truth: Callable[[Any], Any] | None = None,
) -> Replay:
    """Verify ``envelope`` with ``keys``, check that ``spec`` is its spec, recompute it and
    compare. ``options``, ``limits``, ``checkpoint``, ``truth``: as for
    :func:`certify.pipeline.certify`. ``truth`` is the true drift f when the certificate's
    validation simulated it too (``validation.plants.truth``, e.g. ``certify demo``): the spec
    does not carry f. Without it, such a certificate's ``validation`` section is listed in
    ``not_replayed`` and not compared.

    Raises the SignatureError family (the certificate is not valid), SpecMismatchError (the
    spec's digest is not the certificate's), and whatever the pipeline raises on the spec."""
    from certify.pipeline import certify

    verified = attest.verify_envelope(envelope, keys)
    original = verified.statement["predicate"]
    attest.check_spec_digest(original, spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # the certificate has them too
        result = certify(spec, options=options, limits=limits, checkpoint=checkpoint, truth=truth)
    replayed = result.statement["predicate"]
    old_sw, new_sw = original.get("software") or {}, replayed.get("software") or {}
    moved = stack.stack_differences(old_sw, new_sw)
    not_replayed: tuple[str, ...] = ()
    if truth is None and "truth" in ((original.get("validation") or {}).get("plants") or {}):
        not_replayed = (
            "validation: the certificate also simulated the true drift f (validation.plants."
            "truth), which the spec does not carry; give it (certify replay --truth SYSTEM)",
        )
    comparisons, skipped = compare_predicates(
        original,
        replayed,
        same_stack=not moved,
        skip_sections=("validation",) if not_replayed else (),
    )
    return Replay(
        reproduced=all(c.ok for c in comparisons),
        keyid=verified.keyid,
        spec_digest=str(original.get("spec_digest")),
        same_stack=not moved,
        stack_differences=moved,
        original_stack=old_sw,
        replay_stack=new_sw,
        montecarlo_rule="exact" if not moved else "within confidence",
        tolerances={
            "float64": float64_rtol(original),
            "float32-sample": "exact" if not moved else float32_rtol(original),
            "montecarlo": "exact" if not moved else "each estimate inside the other's interval",
            "simulation": SIMULATION_RTOL,
        },
        comparisons=comparisons,
        skipped=skipped,
        statement=result.statement,
        not_replayed=not_replayed,
    )


# --------------------------------------------------------------------------------------------
# Comparing two predicates


def float64_rtol(predicate: Mapping[str, Any]) -> float:
    """FITTED_RTOL when the certificate's hyperparameters or noise were fitted, else
    FLOAT64_RTOL (hyperparameters given: no optimiser between the data and the numbers)."""
    gp = predicate.get("gp") or {}
    fitted = gp.get("hyperparameters_source") == "fitted" or any(
        d.get("noise_source") == "fitted" for d in gp.get("dimensions") or []
    )
    return FITTED_RTOL if fitted else FLOAT64_RTOL


def float32_rtol(predicate: Mapping[str, Any]) -> float:
    """γ_r = r·u/(1 − r·u) of the Monte-Carlo product: r the largest factor rank, u the unit
    round-off of the sampler's dtype (float32: 2⁻²⁴); at least :func:`float64_rtol`."""
    sampler = (predicate.get("probabilistic_bound") or {}).get("sampler") or {}
    u = _UNIT_ROUNDOFF.get(str(sampler.get("dtype", "float32")), 2.0**-24)
    ranks = [int(f.get("rank", 0)) for f in sampler.get("factors") or []] or [1]
    ru = max(ranks) * u
    return max(float64_rtol(predicate), ru / (1.0 - ru) if ru < 1 else 1.0)


def _leaves(obj: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            yield from _leaves(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, list) and obj:
        for i, v in enumerate(obj):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, obj


def _shape(path: str) -> str:
    return re.sub(r"\[\d+\]", "[]", path)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _rule_of(shape: str, value: Any, probability_mode: bool) -> Rule:
    for pattern, rule in RULES:
        if pattern.match(shape):
            return rule
    if shape.startswith("validation.") and isinstance(value, float):
        return "simulation"
    if isinstance(value, float):
        # in probability mode β is read off the float32 statistics: all after it follows
        return "float32-sample" if probability_mode else "float64"
    return "exact"


def _diffs(a: Any, b: Any) -> tuple[float | None, float | None]:
    if not (_number(a) and _number(b)):
        return None, None
    d = abs(float(a) - float(b))
    scale = max(abs(float(a)), abs(float(b)))
    return d, (d / scale if scale > 0 else 0.0)


def _within(a: float, b: float, rtol: float, atol: float) -> bool:
    d = abs(a - b)
    return d <= atol or d <= rtol * max(abs(a), abs(b)) or (math.isnan(a) and math.isnan(b))


def compare_predicates(
    original: Mapping[str, Any],
    replayed: Mapping[str, Any],
    *,
    same_stack: bool,
    skip_sections: tuple[str, ...] = (),
) -> tuple[tuple[Comparison, ...], int]:
    """Every leaf of both predicates under its rule, but those of ``skip_sections``; returns
    (comparisons, number skipped)."""
    a, b = dict(_leaves(original)), dict(_leaves(replayed))
    pb = original.get("probabilistic_bound") or {}
    probability_mode = pb.get("bound_mode") == "probability"
    f64, f32 = float64_rtol(original), float32_rtol(original)
    mc_ok = _montecarlo_agrees(original, replayed, same_stack)
    out: list[Comparison] = []
    skipped = 0
    for path in list(a) + [p for p in b if p not in a]:
        shape = _shape(path)
        if SKIP.match(shape) or shape.split(".")[0].split("[")[0] in skip_sections:
            skipped += 1
            continue
        x, y = a.get(path), b.get(path)
        if path not in a or path not in b:
            out.append(_row(path, "exact", x, y, None, False, "present in only one"))
            continue
        if isinstance(x, str) or isinstance(y, str):
            judged = JUDGED_TEXT.match(shape) is not None
            out.append(_row(path, "exact", x, y, None, x == y or not judged, "text"))
            continue
        rule = _rule_of(shape, x, probability_mode)
        if shape in _INTERVALS:
            rule = _interval_rule(path, pb, probability_mode)
        out.append(_judge(path, rule, x, y, same_stack, (f64, f32), mc_ok))
    return tuple(out), skipped


_INTERVALS = ("probabilistic_bound.interval[]", "probabilistic_bound.per_dimension[].interval[]")


def _interval_rule(path: str, pb: Mapping[str, Any], probability_mode: bool) -> Rule:
    """``interval[0]`` (overall and per output) is the lower-bound method's own number where it
    computed it (the box: the Kac–Rice float64 integral, unless lowered to the grid's upper
    end); the rest is Monte-Carlo."""
    from certify.statement import lower

    method = lower.REGISTRY.get(str(pb.get("domain", "grid")))
    if not (path.endswith("[0]") and method is not None and method.computed_lower_end(pb)):
        return "montecarlo"
    return "float32-sample" if probability_mode else "float64"


def _judge(
    path: str,
    rule: Rule,
    x: Any,
    y: Any,
    same_stack: bool,
    rtols: tuple[float, float],
    mc_ok: bool,
) -> Comparison:
    if rule == "diagnostic":
        return _row(path, rule, x, y, None, True, "round-off level: shown, not judged")
    if rule == "montecarlo":
        note = "same stack and seed: exact" if same_stack else "each estimate in the other's CI"
        return _row(path, rule, x, y, None, mc_ok, note)
    if rule == "exact" or not (_number(x) and _number(y)):
        return _row(path, "exact", x, y, None, x == y)
    if rule == "float32-sample" and same_stack:
        return _row(path, rule, x, y, None, x == y, "same stack and seed: exact")
    tol = {"float64": rtols[0], "simulation": SIMULATION_RTOL}.get(rule, rtols[1])
    return _row(path, rule, x, y, tol, _within(float(x), float(y), tol, FLOAT64_ATOL))


def _row(
    path: str, rule: Rule, x: Any, y: Any, tol: float | None, ok: bool, note: str = ""
) -> Comparison:
    d, r = _diffs(x, y)
    return Comparison(path, rule, x, y, d, r, tol, bool(ok), note)


def _intervals(pred: Mapping[str, Any]) -> list[tuple[float, float, float]]:
    """(estimate, lo, hi) of each Monte-Carlo interval: the grid one, then per output."""
    pb = pred.get("probabilistic_bound") or {}
    n = int(pb.get("realizations") or 0)
    out = []
    grid = pb.get("grid_interval") or pb.get("interval")
    if grid and n:
        out.append((float(pb["successes"]) / n, float(grid[0]), float(grid[1])))
    for d in pb.get("per_dimension") or []:
        ci = d.get("grid_interval") or d.get("interval")
        if ci and n:
            out.append((float(d["successes"]) / n, float(ci[0]), float(ci[1])))
    return out


def _montecarlo_agrees(a: Mapping[str, Any], b: Mapping[str, Any], same_stack: bool) -> bool:
    """Same stack and seed: every count and interval equal. Otherwise: each estimate lies in
    the other's interval (grid interval and per output), realizations equal."""
    pa, pb = a.get("probabilistic_bound") or {}, b.get("probabilistic_bound") or {}
    if pa.get("realizations") != pb.get("realizations") or pa.get("seed") != pb.get("seed"):
        return False
    ia, ib = _intervals(a), _intervals(b)
    if len(ia) != len(ib):
        return False
    if same_stack:
        return ia == ib
    return all(
        lo_a <= eb <= hi_a and lo_b <= ea <= hi_b
        for (ea, lo_a, hi_a), (eb, lo_b, hi_b) in zip(ia, ib, strict=True)
    )
