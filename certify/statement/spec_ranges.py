"""What a spec's numbers may be so that the pipeline can compute with them, as data.

A spec that :func:`certify.statement.spec.parse_spec` accepts must be computable: every number must
lie in
a range float64 can carry through the whole pipeline (no overflow to inf, no underflow to 0, no
simulation that never ends). :data:`RANGES` gives each numeric field its range; :data:`RELATIONS`
the rules that relate fields. ``parse_spec`` checks both before any work, and README.md's table
"Ranges of the numeric fields" is generated from them (``python tools/spec_ranges.py``).

The magnitude rule (derivation). float64 represents normal numbers in [2.2e-308, 1.8e308]. The
longest products of spec quantities the pipeline forms have six factors, e.g.

* the data term of Lemma 5, yᵀ(K + σ_f² I)⁻¹y ~ y²/σ_f² with y = ẋ − g u: (g u)²/σ_f²;
* the posterior mean μ = k(x, X)(K + σ_f² I)⁻¹y ~ s² · g u / σ_f²;
* Lemma 4 squared, B_i² = L_i² min_j l_ij / (2 e^{−1/2} s_i²) (five factors);
* the scaled distance (x − x')²/l² of the kernel (four).

With every factor in [1e-40, 1e40] each such product lies in [1e-240, 1e240]; the remaining
factor 1e68 covers the sums over N ≤ 10⁷ points, m inputs and the formulas' constants, so every
intermediate stays finite and normal. Coordinates and drift values may be 0 or tiny (they are
added, not divided by); the quantities that act as scales (noise_std, signal_std,
lengthscales, Lipschitz constants, band, β, decay, box widths) are bounded below as well.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certify.base.errors import FieldProblem
from certify.control.funnel import FIXED_STEP, FunnelParameters, integration_steps, loop_gain

__all__ = [
    "CONFIDENCE_FLOOR",
    "MAGNITUDE_MAX",
    "MAGNITUDE_MIN",
    "MAX_INTEGRATION_STEPS",
    "RANGES",
    "RELATIONS",
    "SIMULATION_MEMORY_BYTES",
    "NumberRange",
    "Relation",
    "box_problems",
    "fit_problems",
    "horizon_problems",
    "lengthscale_problems",
    "markdown_table",
    "range_problems",
    "realization_problems",
]

Array = NDArray[np.float64]

#: Largest magnitude of any spec number (see the module docstring: six factors ≤ 1e240).
MAGNITUDE_MAX = 1e40
#: Longest Savitzky–Golay window (samples): one window is one least-squares fit per ẋ.
MAX_DERIVATIVE_WINDOW = 10_001
#: Smallest value of a spec number that acts as a scale (a divisor somewhere).
MAGNITUDE_MIN = 1e-40
#: Largest integer that survives canonical JSON (RFC 8785: IEEE doubles) exactly.
SAFE_INTEGER = 2**53 - 1
#: Most integration steps of one closed-loop validation run (125× the case studies' ~800):
#: at the fixed step 0.01 a horizon of 1000 s.
MAX_INTEGRATION_STEPS = 100_000
#: Largest memory for the stored samples of the validation runs (t, x, u of every step).
SIMULATION_MEMORY_BYTES = 1 << 30
#: The plants every start is simulated under (the mean, the adversarial, and a known truth).
SIMULATED_PLANTS = 3
#: exp(−½ r²) stays ≥ 2.2e-308 (float64's smallest normal) for r ≤ √(2 · 708.39) ≈ 37.6.
UNDERFLOW_DISTANCE = 37.0
#: l ≤ 1e4 · width: across X the kernel still varies by ½(1e-4)² = 5e-9 ≈ 2·10⁷ ulps.
MAX_LENGTHSCALE_PER_WIDTH = 1e4
#: The fit's search ranges (gp.theta_bounds: s ∈ [1e-3, 1e4]·std(y), l ∈ [1e-3, 1e3]·width)
#: inside [MAGNITUDE_MIN, MAGNITUDE_MAX].
FIT_STD_MIN, FIT_STD_MAX = MAGNITUDE_MIN / 1e-3, MAGNITUDE_MAX / 1e4
FIT_WIDTH_MIN, FIT_WIDTH_MAX = MAGNITUDE_MIN / 1e-3, MAGNITUDE_MAX / 1e3
#: A state box must be wider than this fraction of its largest |end|: with the finest grid
#: (60 000 points on an axis) neighbouring grid points then differ by ≥ 75 ulps.
MIN_RELATIVE_WIDTH = 1e-9


@dataclass(frozen=True)
class NumberRange:
    """The range of one numeric field (every entry where ``field`` has ``[*]``).

    ``lo``/``hi`` are inclusive unless ``lo_open``/``hi_open``; ``hi`` may name a
    :class:`certify.statement.spec.Limits` attribute (a configurable limit, checked by the spec's
    limit
    rules, so not here). ``zero``: 0 is accepted as well (e.g. a boundary layer of 0).
    """

    field: str
    lo: float
    hi: float | str
    why: str
    fix: str
    lo_open: bool = False
    hi_open: bool = False
    zero: bool = False

    def contains(self, v: float) -> bool:
        """``v`` may be any Python int (no conversion to float, which would overflow)."""
        if self.zero and v == 0:
            return True
        above = v > self.lo if self.lo_open else v >= self.lo
        if isinstance(self.hi, str):
            return above
        return above and (v < self.hi if self.hi_open else v <= self.hi)

    def interval(self) -> str:
        """The range in words, e.g. ``[1e-40, 1e+40]``, ``(0, 1)``, ``0 or [1e-40, 1e+40]``."""
        hi = f"CERTIFY_{self.hi.upper()}" if isinstance(self.hi, str) else _num(self.hi)
        text = f"{'(' if self.lo_open else '['}{_num(self.lo)}, {hi}{')' if self.hi_open else ']'}"
        return f"0 or {text}" if self.zero else text

    def problem(self, path: str, v: float) -> FieldProblem:
        shown = (
            f"{v:.6g}"
            if isinstance(v, float) or abs(v) < 10**15
            else f"an integer of {len(str(abs(v)))} digits"
        )
        where = f"{shown} is outside the computable range {self.interval()}"
        return FieldProblem(path, f"{where}: {self.why}; fix: {self.fix}")


def _num(v: float) -> str:
    return "2^53 − 1" if v == SAFE_INTEGER else f"{v:g}"


_COORD = (
    "products of six spec numbers stay below 1e240 in float64"
    " (see certify/statement/spec_ranges.py)"
)
_SCALE = "it divides or multiplies other spec numbers; six factors stay within [1e-240, 1e240]"
_UNITS = "rescale the units of the spec"
_SEED = "seeds are written in the certificate's canonical JSON, exact up to 2^53 − 1"


def _coordinate(field: str) -> NumberRange:
    return NumberRange(field, -MAGNITUDE_MAX, MAGNITUDE_MAX, _COORD, _UNITS)


def _scale(field: str, fix: str = _UNITS, hi: float = MAGNITUDE_MAX) -> NumberRange:
    return NumberRange(field, MAGNITUDE_MIN, hi, _SCALE, fix)


#: The least ``montecarlo.confidence`` a spec may ask for, and the default of the CI gate's
#: ``certify verify --min-confidence`` (issue 23): a "certified" interval that holds with
#: probability below one half means nothing.
CONFIDENCE_FLOOR = 0.5


def _fraction(field: str, why: str) -> NumberRange:
    return NumberRange(field, 0.0, 1.0, why, "give a number strictly between 0 and 1", True, True)


def _count(field: str, lo: int, limit: str, why: str) -> NumberRange:
    return NumberRange(field, lo, limit, why, f"give an integer ≥ {lo}")


RANGES: tuple[NumberRange, ...] = (
    _coordinate("data.x[*][*]"),
    _coordinate("data.y[*][*]"),
    _coordinate("data.xdot[*][*]"),
    _coordinate("data.u[*][*]"),
    _coordinate("data.trajectories[*].t[*]"),
    _coordinate("data.trajectories[*].x[*][*]"),
    _coordinate("data.trajectories[*].u[*][*]"),
    NumberRange(
        "data.derivative.window",
        3,
        MAX_DERIVATIVE_WINDOW,
        "one least-squares fit of this many samples per estimated ẋ",
        "give an odd window of a few sample periods, e.g. 9",
    ),
    NumberRange(
        "data.derivative.polyorder",
        1,
        6,
        "a Savitzky–Golay polynomial's degree (its Vandermonde matrix stays well conditioned)",
        "give 2 or 3",
    ),
    NumberRange(
        "data.derivative.lam",
        MAGNITUDE_MIN,
        MAGNITUDE_MAX,
        "the smoothing spline's penalty multiplies the data's second differences",
        "give 0 (interpolation) or a penalty in the units of the data",
        zero=True,
    ),
    _count("data.max_points", 1, "max_model_points", "the posterior costs O(max_points³)"),
    NumberRange(
        "data.derivative.stride",
        1,
        SAFE_INTEGER,
        "one derivative is kept per this many samples",
        "give an integer ≥ 1",
    ),
    _coordinate("system.g[*][*]"),
    _scale("noise_std", "give the measurement noise in the units of the data (> 0)"),
    _coordinate("sets.state[*][*]"),
    _coordinate("sets.initial[*][*]"),
    _coordinate("sets.target[*][*]"),
    _scale("gp.hyperparameters[*].signal_std"),
    _scale("gp.hyperparameters[*].lengthscales[*]"),
    _count("gp.restarts", 0, "max_restarts", "each restart is one more L-BFGS-B fit"),
    _count("gp.fit_points", 1, "max_model_points", "the fit costs O(fit_points³) per step"),
    NumberRange("gp.seed", 0, SAFE_INTEGER, _SEED, "use a smaller seed"),
    _scale("bound.beta[*]"),
    _scale("bound.band[*]", "give the band in the units of the data (> 0)"),
    _fraction("bound.probability", "a probability; with 1 no finite sample certifies it"),
    _count("montecarlo.realizations", 1, "max_realizations", "see the realizations rule"),
    NumberRange(
        "montecarlo.confidence",
        CONFIDENCE_FLOOR,
        1.0,
        "1 − δ of the interval; below 0.5 the interval misses more often than it holds, so "
        "the certificate would state nothing",
        "give a confidence ≥ 0.5 and < 1, e.g. 0.99 or 0.9999999999",
        hi_open=True,
    ),
    _count("montecarlo.grid[*]", 2, "max_grid_points", "both ends of each axis (linspace)"),
    NumberRange("montecarlo.seed", 0, SAFE_INTEGER, _SEED, "use a smaller seed"),
    _fraction("montecarlo.stop.min_probability", "the gate's probability"),
    _scale("rkhs.lipschitz[*]"),
    NumberRange(
        "funnel.decay[*]",
        MAGNITUDE_MIN,
        float(MAX_INTEGRATION_STEPS),
        "the loop gain is ≥ ε̄, so the integrator needs ≥ ε̄ steps per second of simulated time",
        "use a rate like 0.5 (1/s)",
    ),
    _fraction("funnel.rho_inf_fraction", "ρ_i∞ must be > 0 and leave the funnel inside X_b"),
    _coordinate("funnel.eta[*]"),
    NumberRange(
        "funnel.boundary_layer[*]",
        MAGNITUDE_MIN,
        MAGNITUDE_MAX,
        "the layer divides the error e_i (0 is the paper's pure sign)",
        "give 0, or a width in the units of the state",
        zero=True,
    ),
    _count("validation.starts", 0, "max_validation_starts", "each start is simulated 3 times"),
    NumberRange("validation.seed", 0, SAFE_INTEGER, _SEED, "use a smaller seed"),
    NumberRange(
        "validation.holdout",
        0.0,
        0.5,
        "the fraction of rows held out for the calibration; the GP is refitted on the rest, "
        "which must stay at least half of the data",
        "give a fraction > 0 and ≤ 0.5, e.g. 0.2, or leave it out (no calibration)",
        lo_open=True,
    ),
)


@dataclass(frozen=True)
class Relation:
    """A rule relating fields: where it is reported, the rule, and why (for README)."""

    field: str
    rule: str
    why: str


BOX_WIDTH = Relation(
    "sets.state[i], sets.initial[i], sets.target[i]",
    f"hi − lo ≥ {MAGNITUDE_MIN:g}",
    "box widths are scales (the funnel's ρ, the fit's lengthscale bounds 1e-3 · width)",
)
STATE_RESOLUTION = Relation(
    "sets.state[i]",
    f"hi − lo ≥ {MIN_RELATIVE_WIDTH:g} · max(|lo|, |hi|)",
    "neighbouring grid points (≤ 60 000 per axis) stay distinct floats, ≥ 75 ulps apart",
)
LENGTHSCALE = Relation(
    "gp.hyperparameters[i].lengthscales[j]",
    f"Δ_j / {UNDERFLOW_DISTANCE:g} ≤ l_ij ≤ {MAX_LENGTHSCALE_PER_WIDTH:g} · w_j "
    "(w_j the width of sets.state[j], Δ_j = w_j / (grid_j − 1) the grid spacing)",
    "below, the correlation exp(−½(Δ/l)²) of neighbouring grid points underflows to 0; above, "
    "the kernel is constant across X to machine precision (a rank-one Gram matrix)",
)
FIT_SCALE = Relation(
    "data.y (output i), sets.state[j]",
    f"with gp.hyperparameters null: std(y_i) = 0 or in [{FIT_STD_MIN:g}, {FIT_STD_MAX:g}], and "
    f"the width of sets.state[j] in [{FIT_WIDTH_MIN:g}, {FIT_WIDTH_MAX:g}]",
    "the fit searches s_i ∈ [1e-3, 1e4] · std(y_i) and l_ij ∈ [1e-3, 1e3] · w_j "
    "(gp.theta_bounds); both searches must stay in the scale range [1e-40, 1e40]",
)
REALIZATIONS = Relation(
    "montecarlo.realizations",
    'S ≥ n; with domain "grid" and no stop also S ≥ log(2/δ)/log 2 (δ = 1 − confidence) '
    "and, with bound.probability p, (δ/2)^{1/S} ≥ p",
    "the scenario bound needs S ≥ n; on the grid the lower end is Clopper–Pearson's: below "
    "log(2/δ)/log 2 even S successes of S certify less than 1/2, below the last p is out of "
    "reach before sampling (in the box domain the Kac–Rice bound needs no sample)",
)
HORIZON = Relation(
    "funnel.decay, funnel.rho_inf_fraction, validation.starts",
    f"horizon · max(1/{FIXED_STEP:g}, loop gain) ≤ {MAX_INTEGRATION_STEPS:,} integration "
    f"steps, and their stored samples ≤ {SIMULATION_MEMORY_BYTES >> 20} MiB",
    "the validation simulates 1.5 T + 1 s (T = max_i ln(ρ_i0/(ρ*_i − ρ_i∞))/ε_i) at a step ≤ "
    "1/(max_i (1/ρ_i∞)(1/c_i + 1/d_i) + ε̄): a finite, bounded run",
)
RELATIONS: tuple[Relation, ...] = (
    BOX_WIDTH,
    STATE_RESOLUTION,
    LENGTHSCALE,
    FIT_SCALE,
    REALIZATIONS,
    HORIZON,
)


# --------------------------------------------------------------------------------------------
# Checking the per-field ranges

_PART = re.compile(r"\[\*\]|[A-Za-z_]+")
#: Problems reported per field pattern (a 5000 × 6 array of bad numbers is one problem, not 30 000).
_PER_FIELD = 3


def _entries(node: Any, parts: Sequence[str], path: str) -> Iterator[tuple[str, Any]]:
    """(dotted path, value) of every entry that matches the pattern ``parts``."""
    if not parts:
        yield path, node
        return
    head, rest = parts[0], parts[1:]
    if head == "[*]":
        if isinstance(node, list):
            for i, item in enumerate(node):
                yield from _entries(item, rest, f"{path}[{i}]")
    elif isinstance(node, Mapping) and node.get(head) is not None:
        yield from _entries(node[head], rest, f"{path}.{head}" if path else head)


def _out_of_range(rng: NumberRange, path: str, node: Any, depth: int) -> Iterator[FieldProblem]:
    """A fast path for numeric arrays (data), then entry by entry."""
    if depth and isinstance(node, list):
        try:
            a = np.asarray(node, dtype=float)
        except (TypeError, ValueError):
            a = None
        if a is not None and a.ndim == depth and a.size:
            good = _contains_array(rng, a)
            for idx in np.argwhere(~good)[:_PER_FIELD]:
                where = path + "".join(f"[{int(i)}]" for i in idx)
                yield rng.problem(where, float(a[tuple(idx)]))
            return
    for where, v in _entries(node, ["[*]"] * depth, path):
        if isinstance(v, int | float) and not isinstance(v, bool) and not rng.contains(v):
            yield rng.problem(where, v)


def _contains_array(rng: NumberRange, a: Array) -> NDArray[np.bool_]:
    good = a > rng.lo if rng.lo_open else a >= rng.lo
    if not isinstance(rng.hi, str):
        good &= a < rng.hi if rng.hi_open else a <= rng.hi
    return good | (a == 0) if rng.zero else good


def range_problems(values: Mapping[str, Any]) -> list[FieldProblem]:
    """Every entry of ``values`` (the validated spec as plain data) outside its range."""
    out: list[FieldProblem] = []
    for rng in RANGES:
        parts = _PART.findall(rng.field)
        depth = _trailing_stars(parts)
        found: list[FieldProblem] = []
        for path, node in _entries(values, parts[: len(parts) - depth], ""):
            found.extend(_out_of_range(rng, path, node, depth))
            if len(found) >= _PER_FIELD:
                break
        out.extend(found[:_PER_FIELD])
    return out


def _trailing_stars(parts: Sequence[str]) -> int:
    k = 0
    while k < len(parts) and parts[len(parts) - 1 - k] == "[*]":
        k += 1
    return k


# --------------------------------------------------------------------------------------------
# Relations


def box_problems(name: str, box: Array, state: bool) -> list[FieldProblem]:
    """Widths of a box (n × 2, lo < hi already checked): scales, and the grid's resolution."""
    out = []
    for i, (lo, hi) in enumerate(box):
        width = float(hi) - float(lo)  # lo, hi ≤ 1e40: no overflow
        if width < MAGNITUDE_MIN:
            out.append(
                FieldProblem(
                    f"{name}[{i}]",
                    f"width {width:.3g} is below {MAGNITUDE_MIN:g}: {BOX_WIDTH.why}; "
                    f"fix: {_UNITS}, or widen the interval",
                )
            )
        elif state and width < MIN_RELATIVE_WIDTH * max(abs(lo), abs(hi)):
            out.append(
                FieldProblem(
                    f"{name}[{i}]",
                    f"[{lo:.17g}, {hi:.17g}] is too narrow for its offset (width < "
                    f"{MIN_RELATIVE_WIDTH:g} · max(|lo|, |hi|)): {STATE_RESOLUTION.why}; "
                    "fix: shift the origin of this state (e.g. measure it from the box's centre)",
                )
            )
    return out


def lengthscale_problems(
    hypers: Sequence[tuple[float, Sequence[float]]], state: Array, grid: Sequence[int]
) -> list[FieldProblem]:
    """Given lengthscales against the state box and its grid (the LENGTHSCALE relation)."""
    out = []
    width = state[:, 1] - state[:, 0]
    for i, (_, lengthscales) in enumerate(hypers):
        for j, l in enumerate(lengthscales):
            spacing = width[j] / (grid[j] - 1)
            lo, hi = spacing / UNDERFLOW_DISTANCE, MAX_LENGTHSCALE_PER_WIDTH * width[j]
            if lo <= l <= hi:
                continue
            side = "grid spacing" if l < lo else "state width"
            out.append(
                FieldProblem(
                    f"gp.hyperparameters[{i}].lengthscales[{j}]",
                    f"{l:.6g} is outside [{lo:.3g}, {hi:.3g}] for this box and grid (the "
                    f"{side} bounds it): {LENGTHSCALE.why}; fix: give a lengthscale in that range "
                    "(or null hyperparameters to fit them)",
                )
            )
    return out


def fit_problems(y: Array, state: Array) -> list[FieldProblem]:
    """The fit's search ranges stay inside the scale range (the FIT_SCALE relation)."""
    out = []
    for i, sd in enumerate(np.std(y, axis=0).tolist()):
        if sd != 0 and not FIT_STD_MIN <= sd <= FIT_STD_MAX:
            out.append(
                FieldProblem(
                    "data.y" if i == 0 else f"data.y (output {i})",
                    f"output {i} has std {sd:.3g}, outside [{FIT_STD_MIN:g}, {FIT_STD_MAX:g}]: "
                    f"{FIT_SCALE.why}; fix: {_UNITS}, or give gp.hyperparameters",
                )
            )
    for j, w in enumerate((state[:, 1] - state[:, 0]).tolist()):
        if not FIT_WIDTH_MIN <= w <= FIT_WIDTH_MAX:
            out.append(
                FieldProblem(
                    f"sets.state[{j}]",
                    f"width {w:.3g} is outside [{FIT_WIDTH_MIN:g}, {FIT_WIDTH_MAX:g}]: "
                    f"{FIT_SCALE.why}; fix: {_UNITS}, or give gp.hyperparameters",
                )
            )
    return out


def realization_problems(
    realizations: int, confidence: float, n: int, probability: float | None, grid_lower: bool
) -> list[FieldProblem]:
    """Enough realizations for the statement to say something (the REALIZATIONS relation).

    ``grid_lower``: the lower end is the grid's Clopper–Pearson end (``domain: "grid"``,
    fixed size); in the box domain the Kac–Rice bound can give it without any sample.
    """
    from certify.bounds.stats import delta_from_confidence, realizations_needed

    if realizations < n:
        return [
            FieldProblem(
                "montecarlo.realizations",
                f"the scenario bound over n = {n} outputs needs S ≥ n; fix: use at least {n}",
            )
        ]
    if not grid_lower:
        return []
    delta = delta_from_confidence(confidence)
    needed = math.ceil(math.log(2.0 / delta) / math.log(2.0) - 1e-12)
    why = (
        f"with S = {realizations}, even S successes of S certify a lower bound of only "
        f"{(delta / 2) ** (1 / realizations):.3g} at confidence {confidence:g}"
    )
    if probability is not None:
        p_needed = realizations_needed(probability, confidence)
        if p_needed > needed:
            needed, why = p_needed, f"bound.probability {probability:g} is out of reach: {why}"
    if realizations >= needed:
        return []
    return [
        FieldProblem("montecarlo.realizations", f"{why}; fix: use at least {needed} realizations")
    ]


def horizon_problems(p: FunnelParameters, starts: int, m: int) -> list[FieldProblem]:
    """The validation's simulation is finite and bounded (the HORIZON relation)."""
    with np.errstate(all="ignore"):
        T = p.reach_time
        gain = loop_gain(p.rho_inf, p.c, p.d, p.decay)
        steps = integration_steps(p)
    runs = SIMULATED_PLANTS * (2**p.n + 1 + starts)
    memory = steps * runs * 8.0 * (3 * p.n + m + 1)  # t, x (twice, while stored) and u per step
    if math.isfinite(steps) and steps <= MAX_INTEGRATION_STEPS:
        if memory <= SIMULATION_MEMORY_BYTES:
            return []
        return [
            FieldProblem(
                "validation.starts",
                f"{runs} closed-loop runs of ≈ {steps:.3g} steps would store ≈ "
                f"{memory / 2**20:.0f} MiB of samples (limit {SIMULATION_MEMORY_BYTES >> 20} "
                "MiB); fix: use fewer validation.starts, or a shorter horizon (a larger "
                "funnel.decay)",
            )
        ]
    decay_bound = float(np.max(p.decay)) >= gain - float(np.max(p.decay))
    if not math.isfinite(T) or horizon_steps(T) > MAX_INTEGRATION_STEPS:
        field, fix = "funnel.decay", "use a larger decay rate (T = ln(ρ0/(ρ* − ρ∞))/ε)"
    elif decay_bound:
        field, fix = "funnel.decay", "use a smaller decay rate"
    else:
        field, fix = (
            "funnel.rho_inf_fraction",
            "use a larger fraction (the limit funnel ρ∞ sets the loop gain 1/ρ∞), or a wider "
            "sets.target",
        )
    return [
        FieldProblem(
            field,
            f"the closed-loop validation would need {steps:.3g} integration steps (reach time T "
            f"= {T:.3g} s, loop gain {gain:.3g}/s; at most {MAX_INTEGRATION_STEPS:,}): "
            f"{HORIZON.why}; fix: {fix}",
        )
    ]


def horizon_steps(T: float) -> float:
    """Steps of the horizon 1.5 T + 1 at the integrator's largest step."""
    return (1.5 * T + 1.0) / FIXED_STEP


# --------------------------------------------------------------------------------------------
# Documentation


def markdown_table() -> str:
    """README's table of ranges and relations (``python tools/spec_ranges.py`` prints it)."""

    def row(*cells: str) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    rows = ["| field | range | why |", "|---|---|---|"]
    rows += [row(f"`{r.field}`", r.interval(), r.why) for r in RANGES]
    rows += ["", "| rule on | relation | why |", "|---|---|---|"]
    rows += [row(f"`{rel.field}`", rel.rule, rel.why) for rel in RELATIONS]
    return "\n".join(rows) + "\n"
