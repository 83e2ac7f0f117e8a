"""Reading and printing a certificate's values for the report (:mod:`certify.report.render`).

A statement may come from anyone, so every field the report relies on is checked here before
use (:class:`ReportError` names the field). Numbers that are bounds are rounded outward: the
probability interval as the CLI prints it (:func:`interval_text`), upper bounds up and lower
bounds down (:func:`bound_text`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import ROUND_CEILING, ROUND_FLOOR, Decimal
from typing import Any, Literal, TypeGuard

from certify.base.errors import CertifyError
from certify.bounds.stats import ConfidenceInterval, delta_from_confidence, round_outward
from certify.report.html import Markup, escape, join, tag

#: Decimals of printed probabilities (the CLI's `verify`/`run` summary prints the same).
PROBABILITY_DIGITS = 6
#: Significant digits of other printed numbers.
DIGITS = 6

Status = Literal["pass", "fail", "undecided", "certified"]


class ReportError(CertifyError, ValueError):
    """The statement lacks a field the report needs, or holds a value of the wrong kind."""


# --------------------------------------------------------------------------------------------
# What the report is told besides the statement


@dataclass(frozen=True)
class Signature:
    """What is known of the envelope's signature: verified against ``keyid``, or not at all.

    ``against`` names the key material (e.g. "keys.pem", "the service's signing keys");
    ``claimed_keyid`` is the key id an unverified envelope names (unchecked).
    """

    verified: bool
    keyid: str | None = None
    against: str | None = None
    claimed_keyid: str | None = None

    def __post_init__(self) -> None:
        if self.verified and not self.keyid:
            raise ValueError("a verified signature needs the keyid it verified against")


@dataclass(frozen=True)
class Verdict:
    """Whether the certified lower bound meets the threshold (``certified``: none was given)."""

    status: Status
    threshold: float | None
    lower: float
    source: str

    @property
    def label(self) -> str:
        return {
            "pass": "PASS",
            "fail": "FAIL",
            "undecided": "UNDECIDED",
            "certified": "CERTIFIED",
        }[self.status]


# --------------------------------------------------------------------------------------------
# Reading the statement (it may come from anyone: every field is checked before use)


def value_at(obj: Any, path: str) -> Any:
    """The value at a dotted path (a number indexes a list), or None where a key is missing."""
    for key in path.split("."):
        if isinstance(obj, list) and key.isdigit() and int(key) < len(obj):
            obj = obj[int(key)]
        elif isinstance(obj, Mapping) and key in obj:
            obj = obj[key]
        else:
            return None
    return obj


def section_of(obj: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    """``obj[key]`` if it is a JSON object, else an empty one (an absent or broken section)."""
    v = obj.get(key)
    return v if isinstance(v, Mapping) else {}


def list_of(obj: Mapping[str, Any], key: str) -> list[Any]:
    """``obj[key]`` if it is a list, else an empty one."""
    v = obj.get(key)
    return v if isinstance(v, list) else []


def is_number(v: Any) -> TypeGuard[int | float]:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def number_at(pred: Mapping[str, Any], path: str) -> float:
    v = value_at(pred, path)
    if not is_number(v):
        raise ReportError(f"predicate.{path}: expected a finite number, got {v!r:.80}")
    return float(v)


def numbers_at(pred: Mapping[str, Any], path: str, length: int | None = None) -> list[float]:
    v = value_at(pred, path)
    if not isinstance(v, list) or not v or not all(is_number(x) for x in v):
        raise ReportError(f"predicate.{path}: expected a list of finite numbers, got {v!r:.80}")
    if length is not None and len(v) != length:
        raise ReportError(f"predicate.{path}: expected {length} numbers, got {len(v)}")
    return [float(x) for x in v]


def boxes_at(pred: Mapping[str, Any], name: str) -> list[tuple[float, float]]:
    v = value_at(pred, f"sets.{name}")
    ok = (
        isinstance(v, list)
        and v
        and all(isinstance(r, list) and len(r) == 2 and all(is_number(x) for x in r) for r in v)
    )
    if not ok:
        raise ReportError(f"predicate.sets.{name}: expected a list of [lo, hi] intervals")
    return [(float(lo), float(hi)) for lo, hi in v]


def _interval_at(pred: Mapping[str, Any], path: str) -> ConfidenceInterval:
    lo, hi = numbers_at(pred, path, 2)
    try:
        return ConfidenceInterval(lo, hi)
    except ValueError:
        raise ReportError(
            f"predicate.{path}: [{lo}, {hi}] is not a probability interval (need 0 ≤ lo ≤ hi ≤ 1)"
        ) from None


def certified_interval(pred: Mapping[str, Any]) -> ConfidenceInterval:
    """The certified interval ``probabilistic_bound.interval`` (checked to be one)."""
    return _interval_at(pred, "probabilistic_bound.interval")


def domain_of(pred: Mapping[str, Any]) -> str:
    """The lower-bound method that made the lower end: ``probabilistic_bound.domain`` ("grid"
    when absent: the certificates made before the box bound were grid statements)."""
    d = value_at(pred, "probabilistic_bound.domain")
    if d is None:
        return "grid"
    if not isinstance(d, str) or not d:
        raise ReportError(f"predicate.probabilistic_bound.domain: {d!r:.80} is not a method name")
    return d


@dataclass(frozen=True)
class KacRiceOutput:
    """``lower_bound.kac_rice[i]``: B_i(β_i) ≥ E[# local maxima of g_i above β_i on X]."""

    output: int
    beta: float
    expected_maxima: float
    quadrature_allowance: float
    sup_abs_exceedance: float
    precision: str = "—"
    smallest_cell: float | None = None


@dataclass(frozen=True)
class BoxReading:
    """The box statement of a "box"-domain certificate (docs/box_bound.md §6).

    ``interval`` is [box lower end, grid upper end]; ``grid_interval`` the grid-only
    Clopper–Pearson interval; ``winner`` the lower bound that gave the lower end.
    """

    interval: ConfidenceInterval
    grid_interval: ConfidenceInterval
    winner: str
    candidates: dict[str, float]
    lowered_to_grid_upper_end: bool
    kac_rice: tuple[KacRiceOutput, ...]
    rigour: dict[str, str] | None = None

    @property
    def discretization_allowance(self) -> float:
        """``grid_interval[0] − interval[0]``: what the box statement gives up against the grid
        points alone (negative where the deterministic box bound beats the grid's sampled
        lower end)."""
        return self.grid_interval.lo - self.interval.lo


def box_reading(pred: Mapping[str, Any]) -> BoxReading | None:
    """The checked box statement, or None for a certificate of another method."""
    if domain_of(pred) != "box":
        return None
    where = "probabilistic_bound.lower_bound"
    lb = value_at(pred, where)
    if not isinstance(lb, Mapping):
        raise ReportError(f"predicate.{where}: a 'box' certificate needs its lower_bound section")
    winner = lb.get("winner")
    candidates = lb.get("candidates")
    if not isinstance(winner, str) or not isinstance(candidates, Mapping):
        raise ReportError(f"predicate.{where}: needs a winner (text) and candidates (an object)")
    if not all(is_number(v) for v in candidates.values()):
        raise ReportError(f"predicate.{where}.candidates: expected numbers")
    rows = lb.get("kac_rice")
    if not isinstance(rows, list):
        raise ReportError(f"predicate.{where}.kac_rice: expected a list, one entry per output")
    kr = []
    for i in range(len(rows)):
        at = f"{where}.kac_rice.{i}"
        kr.append(
            KacRiceOutput(
                output=int(number_at(pred, f"{at}.output")),
                beta=number_at(pred, f"{at}.beta"),
                expected_maxima=number_at(pred, f"{at}.expected_maxima_above_beta"),
                quadrature_allowance=number_at(pred, f"{at}.quadrature_allowance"),
                sup_abs_exceedance=number_at(pred, f"{at}.sup_abs_exceedance_bound"),
                precision=_precision_text(rows[i]),
                smallest_cell=_smallest_cell(rows[i]),
            )
        )
    rigour = lb.get("rigour")
    if rigour is not None and not (
        isinstance(rigour, Mapping) and all(isinstance(v, str) for v in rigour.values())
    ):
        raise ReportError(f"predicate.{where}.rigour: expected an object of texts")
    return BoxReading(
        interval=certified_interval(pred),
        grid_interval=_interval_at(pred, "probabilistic_bound.grid_interval"),
        winner=winner,
        candidates={str(k): float(v) for k, v in candidates.items()},
        lowered_to_grid_upper_end=lb.get("lowered_to_grid_upper_end") is True,
        kac_rice=tuple(kr),
        rigour=None if rigour is None else {str(k): str(v) for k, v in rigour.items()},
    )


def _precision_text(row: Any) -> str:
    """'extended', 'float64' or e.g. 'mixed (extended 900, float64 100)' from a kac_rice row."""
    if not isinstance(row, Mapping):
        return "—"
    p = row.get("precision")
    nodes = row.get("precision_nodes")
    text = p if isinstance(p, str) else "—"
    if isinstance(nodes, Mapping) and len(nodes) > 1:
        text += " (" + ", ".join(f"{k} {v}" for k, v in sorted(nodes.items())) + ")"
    return text


def _smallest_cell(row: Any) -> float | None:
    """The smallest cell half-width of the x-quadrature over the faces of a kac_rice row."""
    mesh = row.get("mesh") if isinstance(row, Mapping) else None
    if not isinstance(mesh, Mapping):
        return None
    sizes = [
        float(v["smallest_half"])
        for v in mesh.values()
        if isinstance(v, Mapping) and is_number(v.get("smallest_half")) and v["smallest_half"] > 0
    ]
    return min(sizes) if sizes else None


def confidence_of(pred: Mapping[str, Any]) -> float:
    c = number_at(pred, "probabilistic_bound.confidence")
    if not 0.0 < c < 1.0:
        raise ReportError(f"predicate.probabilistic_bound.confidence: {c} is not in (0, 1)")
    return c


def verdict(pred: Mapping[str, Any], min_probability: float | None = None) -> Verdict:
    """Pass/fail of the certified lower bound against ``min_probability``.

    Without a threshold, a sequential decision the certificate records
    (``probabilistic_bound.decision``, with its threshold) is shown; otherwise the bound is
    only stated (``certified``).
    """
    lower = certified_interval(pred).lo
    if min_probability is not None:
        if not 0.0 <= min_probability <= 1.0:
            raise ReportError(f"--min-probability: {min_probability} is not in [0, 1]")
        status: Status = "pass" if lower >= min_probability else "fail"
        return Verdict(status, min_probability, lower, "the threshold given to this report")
    decision = value_at(pred, "probabilistic_bound.decision")
    if decision in ("pass", "fail", "undecided"):
        threshold = next(
            (
                float(v)
                for v in (
                    value_at(pred, "probabilistic_bound.min_probability"),
                    value_at(pred, "probabilistic_bound.stopping_rule.min_probability"),
                    value_at(pred, "probabilistic_bound.stop.min_probability"),
                )
                if is_number(v)
            ),
            None,
        )
        return Verdict(decision, threshold, lower, "the certificate's sequential decision")
    return Verdict("certified", None, lower, "no threshold given")


# --------------------------------------------------------------------------------------------
# Numbers as printed


def interval_text(ci: ConfidenceInterval | Sequence[float]) -> str:
    """``[lo, hi]`` rounded outward to 6 decimals, exactly as ``certify verify`` prints it."""
    if not isinstance(ci, ConfidenceInterval):
        ci = ConfidenceInterval(float(ci[0]), float(ci[1]))
    shown = round_outward(ci, PROBABILITY_DIGITS)
    return f"[{shown.lo:.{PROBABILITY_DIGITS}f}, {shown.hi:.{PROBABILITY_DIGITS}f}]"


def lower_text(ci: ConfidenceInterval) -> str:
    """The lower end as :func:`interval_text` prints it (rounded down)."""
    return f"{round_outward(ci, PROBABILITY_DIGITS).lo:.{PROBABILITY_DIGITS}f}"


def probability_down(p: float) -> str:
    """A lower bound of a probability to 6 decimals, rounded down (as :func:`lower_text`)."""
    return lower_text(ConfidenceInterval(p, 1.0))


def bound_text(x: float, direction: Literal["up", "down"], digits: int = DIGITS) -> str:
    """``x`` to ``digits`` significant digits, rounded up (upper bounds) or down (lower ones)."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    d = Decimal(x)  # exact
    q = Decimal(1).scaleb(d.adjusted() - digits + 1)
    r = d.quantize(q, rounding=ROUND_CEILING if direction == "up" else ROUND_FLOOR)
    return f"{float(r):.{digits}g}"


def g6(v: Any) -> str:
    """A number with 6 significant digits (the CLI's format); anything else as text."""
    if is_number(v):
        return f"{float(v):.6g}"
    if isinstance(v, list) and any(isinstance(x, list) for x in v):
        return ", ".join(f"[{g6(x)}]" if isinstance(x, list) else g6(x) for x in v)
    if isinstance(v, list):
        return ", ".join(g6(x) for x in v)
    if isinstance(v, bool):
        return "yes" if v else "no"
    return "—" if v is None else str(v)


def interval_g(lo: float, hi: float) -> str:
    return f"[{lo:g}, {hi:g}]"


def box_text(box: Sequence[tuple[float, float]]) -> str:
    return " × ".join(interval_g(lo, hi) for lo, hi in box)


def confidence_markup(c: float, *, exact: bool = True) -> Markup:
    """``1 − 10⁻ᵏ`` when δ is a power of ten (else ``1 − δ``), with the exact value."""
    delta = delta_from_confidence(c)
    k = math.log10(delta)
    if abs(k - round(k)) < 1e-9:
        head = join("1 − 10", tag("sup", f"−{-round(k)}" if k < 0 else str(round(k))))
    else:
        head = escape(f"1 − {delta:.3g}")
    if not exact:
        return head
    return join(head, " ", tag("span", f"({c:.12g})", class_="muted"))


def dataset_digest(statement: Mapping[str, Any]) -> str:
    subject = statement.get("subject")
    for s in subject if isinstance(subject, list) else []:
        if isinstance(s, Mapping) and s.get("name") == "dataset":
            return g6(value_at(s, "digest.sha256"))
    return "not recorded"
