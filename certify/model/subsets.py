"""Which data rows the GP uses, for large datasets (docs: README "Large datasets").

Two rules, both seeded and deterministic (same rows, same seed → same choice):

* **Fit subset** (``gp.fit_points``): the hyperparameters (and a learned noise) are fitted on
  at most ``fit_points`` rows chosen by greedy farthest-point (maximin) selection on the
  standardized inputs z = (x − mean) / std (per axis): the first row is drawn with the seed,
  then each next row is the one farthest (Euclidean in z) from every row chosen so far. The
  posterior is then conditioned on every row (or on the reduced rows below). Cost O(N k n).
* **Reduction** (``data.max_points``): when even one O(N³) factorisation of the whole data is
  too much, the data are reduced to at most ``max_points`` rows by greedy maximum posterior
  variance: the next row is the one whose posterior variance, given noisy observations at the
  rows chosen so far, is largest. That is exactly the pivot order of the pivoted Cholesky
  factorisation of the kernel matrix ``K_sel + ρ² I`` (Harbrecht, Peters & Schneider 2012,
  Alg. 1; the residual diagonal after t pivots is ρ² plus the posterior variance given those
  t rows). ``K_sel`` is one kernel for all outputs: unit signal, per axis the smallest fitted
  lengthscale over the outputs, and ρ the smallest fitted noise-to-signal ratio σ_f / s over
  the outputs (the output that needs the data most decides). Ties are broken by a seeded
  random permutation of the rows. Because K_sel is numerically low-rank for the SE kernel,
  the greedy runs on its pivoted Cholesky G Gᵀ (residual ≤ max(10⁻³ ρ², 10⁻¹²), so the
  variances it compares are exact to that) in O(N k r) time and O(N r) memory when the rank
  r ≤ k / 4, else on the columns of K_sel + ρ² I in O(N k²) time and O(N k) memory.

The certificate records each rule, the rows chosen (sorted indices into the data as given)
and digests: ``indices_sha256`` of the canonical JSON of the sorted index list and, for the
reduction, ``rows_sha256`` of the canonical JSON ``{"x": rows, "y": rows}`` of the rows the
posterior was conditioned on, so a verifier can recompute μ and σ from exactly those rows.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certify.base.canonical import canonical_json
from certify.model.gp import (
    Check,
    FitReport,
    GPModel,
    Hyperparameters,
    condition_outputs,
    fit_outputs,
)
from certify.model.kernel import se_of_differences

Array = NDArray[np.float64]

#: Steps of a greedy loop between two stop polls (``check``: certify.base.deadline).
CANCEL_EVERY = 64

MAXIMIN_RULE = "maximin"
MAXIMIN_DESCRIPTION = (
    "greedy farthest-point (maximin) selection on the standardized inputs (x - mean) / std per "
    "axis: the first row drawn with the seed (numpy default_rng(seed).integers(N)), then "
    "repeatedly the row farthest (Euclidean) from all rows chosen so far; ties to the lower "
    "row index"
)
VARIANCE_RULE = "greedy_posterior_variance"
VARIANCE_DESCRIPTION = (
    "greedy maximum posterior variance = pivot order of the pivoted Cholesky factorisation of "
    "K_sel + rho^2 I over all rows, K_sel the SE kernel with unit signal and per axis the "
    "smallest fitted lengthscale over the outputs, rho the smallest fitted noise_std / "
    "signal_std over the outputs; ties broken by the seeded permutation "
    "numpy default_rng(seed).permutation(N)"
)


@dataclass(frozen=True)
class RowChoice:
    """Rows chosen from ``rows_in`` by ``rule`` (``indices`` sorted, into the data as given)."""

    rule: str
    description: str
    indices: tuple[int, ...]
    rows_in: int
    seed: int
    #: Reduction only: the largest posterior variance (in units of the selection kernel's
    #: unit signal variance) left at a row that was not chosen.
    max_residual_variance: float | None = None
    lengthscales: tuple[float, ...] | None = None
    noise_ratio: float | None = None

    @property
    def points(self) -> int:
        return len(self.indices)

    @property
    def indices_sha256(self) -> str:
        return indices_digest(self.indices)


def indices_digest(indices: Sequence[int]) -> str:
    """SHA-256 (hex) of the RFC 8785 canonical JSON of the sorted index list."""
    return hashlib.sha256(canonical_json(sorted(int(i) for i in indices))).hexdigest()


def rows_digest(x: Array, y: Array) -> str:
    """SHA-256 (hex) of the canonical JSON ``{"x": x rows, "y": y rows}`` (as in ``model``)."""
    obj = {"x": np.asarray(x, float).tolist(), "y": np.asarray(y, float).tolist()}
    return hashlib.sha256(canonical_json(obj)).hexdigest()


def _poll(check: Check | None, step: int, what: str) -> None:
    """Every CANCEL_EVERY steps of a loop, the stop poll (it raises CanceledError or
    TimedOutError; ``what`` names the loop for a reader of this code)."""
    if check is not None and step % CANCEL_EVERY == 0:
        check()


def standardize(X: Array) -> Array:
    """(x − mean) / std per axis (an axis with std 0 is only centred)."""
    X = np.asarray(X, dtype=float)
    sd = X.std(axis=0)
    return (X - X.mean(axis=0)) / np.where(sd > 0, sd, 1.0)


def maximin_subset(X: Array, k: int, seed: int, *, check: Check | None = None) -> RowChoice:
    """Greedy farthest-point selection of min(k, N) rows on the standardized inputs."""
    Z = standardize(X)
    N = len(Z)
    k = min(int(k), N)
    if k < 1:
        raise ValueError("k must be at least 1")
    first = int(np.random.default_rng(seed).integers(N))
    chosen = [first]
    d2 = np.sum((Z - Z[first]) ** 2, axis=1)  # squared distance to the nearest chosen row
    d2[first] = -np.inf
    for t in range(1, k):
        _poll(check, t, "the fit subset selection")
        p = int(np.argmax(d2))  # first maximum: ties to the lower index
        chosen.append(p)
        np.minimum(d2, np.sum((Z - Z[p]) ** 2, axis=1), out=d2)  # chosen rows stay −inf
        d2[p] = -np.inf
    return RowChoice(MAXIMIN_RULE, MAXIMIN_DESCRIPTION, tuple(sorted(chosen)), N, int(seed))


def selection_kernel(reports: Sequence[FitReport]) -> tuple[tuple[float, ...], float]:
    """(lengthscales, ρ) of the reduction's one kernel: per axis the smallest lengthscale over
    the outputs, ρ the smallest σ_f / s over the outputs."""
    ls = np.min([r.hyper.lengthscales for r in reports], axis=0)
    rho = min(r.noise_std / r.hyper.signal_std for r in reports)
    return tuple(float(v) for v in ls), float(rho)


def _order_exact(Z: Array, k: int, rho2: float, check: Check | None) -> tuple[list[int], float]:
    """Pivoted Cholesky of K_sel + ρ² I (columns on demand): O(N k²) time, O(N k) memory."""
    N = len(Z)
    d = np.full(N, 1.0 + rho2)  # residual diagonal of K_sel + ρ² I
    F = np.empty((k, N))
    chosen: list[int] = []
    for t in range(k):
        _poll(check, t, "the data reduction")
        p = int(np.argmax(d))
        col = se_of_differences(Z - Z[p], 1.0)
        col[p] += rho2
        f = (col - F[:t].T @ F[:t, p]) / math.sqrt(d[p])
        F[t] = f
        d -= f * f  # chosen rows stay −inf
        d[p] = -np.inf
        chosen.append(p)
    left = d[np.isfinite(d)]
    return chosen, float(max(left.max() - rho2, 0.0)) if left.size else 0.0


def prior_factor(
    Z: Array, tolerance: float, max_rank: int, check: Check | None = None
) -> tuple[Array, Array] | None:
    """Pivoted Cholesky ``K_sel ≈ G Gᵀ`` (unit-signal SE kernel on the scaled rows ``Z``) until
    every residual variance is ≤ ``tolerance``: (G (N, r), residuals), or None past max_rank."""
    N = len(Z)
    d = np.ones(N)
    G = np.empty((N, min(max_rank, 64)))
    k = 0
    while True:
        _poll(check, k, "the data reduction")
        p = int(np.argmax(d))
        if d[p] <= tolerance:
            return G[:, :k], np.maximum(d, 0.0)
        if k == max_rank:
            return None
        if k == G.shape[1]:
            G = np.concatenate([G, np.empty((N, min(max_rank, 2 * k) - k))], axis=1)
        col = se_of_differences(Z - Z[p], 1.0)
        f = (col - G[:, :k] @ G[p, :k]) / math.sqrt(d[p])
        G[:, k] = f
        d -= f * f
        d[p] = 0.0
        k += 1


def _order_low_rank(G: Array, k: int, rho2: float, check: Check | None) -> tuple[list[int], float]:
    """The same greedy for the kernel G Gᵀ (+ the residuals e, never reduced), in weight space:
    v_j = ρ² g_jᵀ B g_j + e_j, B = (ρ² I + Σ_chosen g gᵀ)⁻¹ updated by Sherman–Morrison, so
    v_j ← v_j − ρ² (g_jᵀ u)² / (1 + g_pᵀ u), u = B g_p. O(N r) per step."""
    r = G.shape[1]
    B = np.eye(r) / rho2
    # the prior variance ‖g_j‖² + e_j is 1 (unit signal): exactly 1, so ties stay ties
    v = np.ones(len(G))
    chosen: list[int] = []
    for t in range(k):
        _poll(check, t, "the data reduction")
        p = int(np.argmax(v))
        u = B @ G[p]
        c = 1.0 + G[p] @ u
        w = G @ u
        v -= rho2 * w * w / c  # chosen rows stay −inf
        B -= np.outer(u, u) / c
        v[p] = -np.inf
        chosen.append(p)
    left = v[np.isfinite(v)]
    return chosen, float(max(left.max(), 0.0)) if left.size else 0.0


#: Residual variance of the selection kernel's low-rank factor, relative to ρ² (floored at
#: SELECT_TOLERANCE_FLOOR, float64's reach): the greedy's variances are exact to that.
SELECT_TOLERANCE = 1e-3
SELECT_TOLERANCE_FLOOR = 1e-12


def greedy_variance_order(
    X: Array,
    k: int,
    lengthscales: Sequence[float],
    noise_ratio: float,
    seed: int,
    *,
    check: Check | None = None,
    method: str = "auto",
) -> tuple[list[int], float]:
    """Pivot order (rows of X, in the order chosen) of the pivoted Cholesky of K_sel + ρ² I,
    and the largest posterior variance left at an unchosen row (0 if every row is chosen).

    Works on the rows in the seeded permutation order, so ``argmax`` (first maximum) breaks
    ties by that permutation. ``method``: "exact" (columns of K_sel on demand, O(N k²)), or
    "low_rank": K_sel is numerically low-rank for the SE kernel, so with its pivoted Cholesky
    G Gᵀ (residual ≤ max(10⁻³ ρ², 10⁻¹²)) the same greedy runs in O(N k r); "auto" takes
    low_rank when r ≤ k / 4 and exact otherwise.
    """
    X = np.asarray(X, dtype=float)
    N = len(X)
    k = min(int(k), N)
    if method not in ("auto", "exact", "low_rank"):
        raise ValueError("method must be 'auto', 'exact' or 'low_rank'")
    perm = np.random.default_rng(seed).permutation(N)
    Z = X[perm] / np.asarray(lengthscales, dtype=float)
    rho2 = float(noise_ratio) ** 2
    factor = None
    if method != "exact":
        tol = max(SELECT_TOLERANCE * rho2, SELECT_TOLERANCE_FLOOR)
        factor = prior_factor(Z, tol, N if method == "low_rank" else k // 4, check)
    if factor is None:
        chosen, worst = _order_exact(Z, k, rho2, check)
    else:
        chosen, worst = _order_low_rank(factor[0], k, rho2, check)
    return [int(perm[p]) for p in chosen], worst


def reduce_rows(
    X: Array,
    k: int,
    reports: Sequence[FitReport],
    seed: int,
    *,
    check: Check | None = None,
) -> RowChoice:
    """The reduction of ``data.max_points``: min(k, N) rows by greedy posterior variance under
    the selection kernel of the fitted ``reports``."""
    ls, rho = selection_kernel(reports)
    order, worst = greedy_variance_order(X, k, ls, rho, seed, check=check)
    return RowChoice(
        VARIANCE_RULE,
        VARIANCE_DESCRIPTION,
        tuple(sorted(order)),
        len(X),
        int(seed),
        max_residual_variance=worst,
        lengthscales=ls,
        noise_ratio=rho,
    )


@dataclass(frozen=True, eq=False)
class ModelBuild:
    """The model and how its rows were chosen: ``fit_subset`` (None: fitted on every row, or
    nothing fitted), ``reduction`` (None: conditioned on every row)."""

    model: GPModel
    reports: tuple[FitReport, ...]
    fit_subset: RowChoice | None
    reduction: RowChoice | None


def build_model(
    X: Array,
    Y: Array,
    noise_std: float | None,
    hyperparameters: Sequence[Hyperparameters] | None,
    *,
    restarts: int,
    seed: int,
    box_width: Array | None,
    fit_points: int | None,
    max_points: int | None,
    check: Check | None = None,
) -> ModelBuild:
    """Fit on the maximin subset of at most ``fit_points`` rows, reduce to at most
    ``max_points`` rows by greedy posterior variance, condition on the rows kept.

    ``noise_std`` None learns σ_f per output; ``fit_points`` / ``max_points`` None: no limit.
    With rows ≤ both limits this is :func:`certify.model.gp.fit_model_with_reports` exactly.
    """
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float).reshape(len(X), -1)
    N = len(X)
    fits = hyperparameters is None or noise_std is None
    subset = None
    if fits and fit_points is not None and N > fit_points:
        subset = maximin_subset(X, fit_points, seed, check=check)
    rows = np.asarray(subset.indices) if subset is not None else slice(None)
    reports = fit_outputs(
        X[rows], Y[rows], noise_std, hyperparameters, restarts, seed, box_width, check
    )
    reduction = None
    if max_points is not None and N > max_points:
        reduction = reduce_rows(X, max_points, reports, seed, check=check)
    keep = np.asarray(reduction.indices) if reduction is not None else slice(None)
    model, reports = condition_outputs(X[keep], Y[keep], reports, check)
    return ModelBuild(model, reports, subset, reduction)
