"""The certified interval on the continuous box (docs/box_bound.md §6).

The grid Monte-Carlo gives a Clopper–Pearson interval for P(E_grid(β)) ≥ P(E_box(β)): its
upper end is a valid upper confidence bound for the box event too (the box event is contained
in the grid event). The lower end for the box is the largest of the valid lower bounds at
hand — today the deterministic Kac–Rice bound (``certify.bounds.kacrice``), which needs no part of
the confidence budget — and the certificate says which one won. Should it exceed the grid's
upper end (which happens only when that end misses, probability ≤ δ/2), it is lowered to it:
lowering a lower bound keeps it valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from certify.bounds.kacrice import BoxBound, ExceedanceSummary
from certify.bounds.stats import ConfidenceInterval, ProbabilisticBound

LOWER_METHOD = (
    "Kac–Rice: P(sup_X |g_i| > β_i) ≤ 2 B_i(β_i), B_i = Σ over the open faces F of X (interior, "
    "faces, edges, corners) of ∫_F p_{∇_F g_i}(0) ∫_β^∞ φ(t) E[∏_j (−H_jj)^+ ∏_o 1{outward "
    "∂_o g_i ≥ 0} | g_i = t, ∇_F g_i = 0] dt dx, the expected number of local maxima of g_i on "
    "F above β_i with outward derivatives ≥ 0 (Hadamard's inequality in the eigenbasis of "
    "Cov(∇_F g_i)); lower end = Π_i max(0, 1 − 2 B_i(β_i)). Deterministic given the model: it "
    "uses none of the confidence budget. The t-integral is bounded above exactly (chords of a "
    "convex integrand, polynomial tail); the x-integral is Gauss–Legendre on a mesh graded "
    "around every data point down to the width of its σ-dip (kac_rice[i].mesh) and refined "
    "where a cell's rule and its children's disagree, plus Σ over cells of that disagreement "
    "(quadrature_allowance): an a-posteriori estimate, named in rigour. Proof: "
    "docs/box_bound.md."
)


@dataclass(frozen=True)
class BoxStatement:
    """[box lower, grid upper] with the grid-only interval and how the lower end was found."""

    interval: ConfidenceInterval
    grid_interval: ConfidenceInterval
    lower_candidates: dict[str, float]
    lower_winner: str
    per_dimension: tuple[ConfidenceInterval, ...]
    kac_rice: tuple[ExceedanceSummary, ...]
    clamped: bool

    @property
    def method(self) -> str:
        return (
            "Lower end: valid on the continuous box X (lower_bound.method; the largest valid "
            f"lower bound, here {self.lower_winner}). Upper end: the grid Monte-Carlo's, valid "
            "for the box because the box event is contained in the grid event."
        )


def box_statement(grid: ProbabilisticBound, kr: BoxBound) -> BoxStatement:
    """Combine the grid Monte-Carlo bound at β with the Kac–Rice bound at the same β."""
    beta = grid.beta
    candidates = {"kac_rice": kr.lower(beta)}
    winner = max(candidates, key=lambda k: candidates[k])
    lo = candidates[winner]
    hi = grid.interval.hi
    per = tuple(
        ConfidenceInterval(
            min(max(0.0, 1.0 - b.sup_abs_exceedance(u)), d.interval.hi), d.interval.hi
        )
        for b, u, d in zip(kr.outputs, beta, grid.per_dimension, strict=True)
    )
    return BoxStatement(
        interval=ConfidenceInterval(min(lo, hi), hi),
        grid_interval=grid.interval,
        lower_candidates=candidates,
        lower_winner=winner,
        per_dimension=per,
        kac_rice=tuple(b.summary(u) for b, u in zip(kr.outputs, beta, strict=True)),
        clamped=lo > hi,
    )


def box_t_min(beta: ArrayLike) -> float:
    """Where the Kac–Rice t-grid starts for the given β (just below the smallest)."""
    return float(np.min(np.asarray(beta, dtype=float)))
