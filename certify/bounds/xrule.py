"""Where the x-integral of the Kac–Rice bound puts its nodes (docs/box_bound.md §5).

A face of the box (a :class:`certify.bounds.faces.Stratum`) is covered by cells, boxes in its free
coordinates, each with a tensor Gauss–Legendre rule. The mesh starts uniform and is refined

- *a priori* around every data point x_p in or near the box. There the posterior σ dips, and
  g = (f − μ)/σ has a peak whose width along axis j is w_pj = 1/sd(∂_j g(x_p)) (the local
  scale of a unit-variance field; ≈ (σ_n/s)·l_j when the noise is small next to the signal).
  In the coordinates u_j = (x_j − x_pj)/w_pj the local model g(u) ≈ (z₀ + z·u)/√(1 + |u|²)
  is isotropic, and the integrand (an algebraic function of u) varies on the scale √(1 + |u|²).
  A cell is split along axis j while its half-width there exceeds κ·w_pj·√(1 + |u_gap|²),
  u_gap the cell's distance to x_p in those coordinates, for some anchor p: a geometric mesh
  with O(log(cell/w_p)) levels of a few cells around each data point, split only along the
  axes that need it (anisotropic widths do not refine the wide axes);
- *a posteriori* (in certify.bounds.faceintegral), where a cell's rule and the rule on its
  children disagree most (certify.bounds.faceintegral decides which).

Pure geometry: nothing here evaluates the integrand.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certify.base.errors import BoxBoundUnresolvedError

Array = NDArray[np.float64]

#: A cell's half-width along axis j is at most KAPPA·w_pj·√(1 + |u_gap|²) (the local scale).
KAPPA = 1.0
#: Distances per block of the a-priori refinement (cells × anchors values at once).
BLOCK_VALUES = 2**22


@dataclass(frozen=True, eq=False)
class Cells:
    """Cells of one face: centres and half-widths in the face's free coordinates (C, k)."""

    center: Array
    half: Array

    def __len__(self) -> int:
        return len(self.center)

    @property
    def k(self) -> int:
        return int(self.center.shape[1])


@dataclass(frozen=True, eq=False)
class Anchors:
    """Data points whose σ-dips the mesh must resolve, with their peak widths w_pj."""

    x: Array  # (A, n)
    width: Array  # (A, n): w_pj = 1/sd(∂_j g(x_p))


def uniform(box: Array, free: tuple[int, ...], per_axis: int) -> Cells:
    """``per_axis`` equal cells along every free axis of the face."""
    k = len(free)
    if k == 0:
        return Cells(np.zeros((1, 0)), np.zeros((1, 0)))
    axes_c, axes_h = [], []
    for j in free:
        edges = np.linspace(box[j, 0], box[j, 1], per_axis + 1)
        axes_c.append(0.5 * (edges[:-1] + edges[1:]))
        axes_h.append(0.5 * np.diff(edges))
    c = np.stack([m.ravel() for m in np.meshgrid(*axes_c, indexing="ij")], axis=1)
    h = np.stack([m.ravel() for m in np.meshgrid(*axes_h, indexing="ij")], axis=1)
    return Cells(c, h)


_SIGNS: dict[int, Array] = {}


def _signs(k: int) -> Array:
    """The 2^k child offsets (±1 per axis), in a fixed order."""
    if k not in _SIGNS:
        _SIGNS[k] = np.array(list(itertools.product((-1.0, 1.0), repeat=k))).reshape(2**k, k)
    return _SIGNS[k]


def children(cells: Cells) -> Cells:
    """Each cell bisected along every free axis: 2^k children per cell, grouped by parent."""
    k = cells.k
    s = _signs(k)
    half = np.repeat(0.5 * cells.half, 2**k, axis=0)
    center = (cells.center[:, None, :] + 0.5 * cells.half[:, None, :] * s[None]).reshape(-1, k)
    return Cells(center, half)


def nodes(
    cells: Cells, box: Array, free: tuple[int, ...], fixed: tuple[tuple[int, int], ...], q: int
) -> tuple[Array, Array]:
    """Tensor Gauss–Legendre nodes (C·q^k, n) and weights, grouped by cell (q^k per cell)."""
    n = len(box)
    k = cells.k
    C = len(cells)
    if k == 0:
        x = np.empty((1, n))
        for j, side in fixed:
            x[0, j] = box[j, 0] if side < 0 else box[j, 1]
        return x, np.ones(1)
    z, w = np.polynomial.legendre.leggauss(q)
    zz = np.array(list(itertools.product(z, repeat=k)))  # (q^k, k)
    ww = np.prod(np.array(list(itertools.product(w, repeat=k))), axis=1)  # (q^k,)
    x = np.empty((C, len(zz), n))
    x[:, :, list(free)] = cells.center[:, None, :] + cells.half[:, None, :] * zz[None]
    for j, side in fixed:
        x[:, :, j] = box[j, 0] if side < 0 else box[j, 1]
    weights = np.prod(cells.half, axis=1)[:, None] * ww[None]
    return x.reshape(C * len(zz), n), weights.ravel()


def graded(
    cells: Cells,
    box: Array,
    free: tuple[int, ...],
    fixed: tuple[tuple[int, int], ...],
    anchors: Anchors,
    *,
    max_cells: int,
    kappa: float | None = None,
) -> Cells:
    """Split cells along axis j until half_j ≤ κ w_pj √(1 + |u_gap|²) for every anchor p
    (module docstring).

    Raises :class:`BoxBoundUnresolvedError` when more than ``max_cells`` cells would be needed.
    """
    if cells.k == 0 or len(anchors.x) == 0:
        return cells
    kappa = KAPPA if kappa is None else kappa
    W = anchors.width
    perp2 = np.zeros(len(anchors.x))  # the distance normal to the face, fixed per anchor
    for j, side in fixed:
        b = box[j, 0] if side < 0 else box[j, 1]
        perp2 += ((anchors.x[:, j] - b) / W[:, j]) ** 2
    Wf = W[:, list(free)]
    xf = anchors.x[:, list(free)]
    done_c, done_h = [], []
    todo = cells
    while len(todo):
        # an anchor can ask for a split only where κ w_pj √(1 + perp²) < the largest half
        reach = kappa * np.sqrt(1 + perp2)[:, None] * Wf < np.max(todo.half, axis=0)[None]
        use = np.any(reach, axis=1)
        need = _needs(todo, xf[use], Wf[use], perp2[use], kappa)  # (C, k)
        split_any = np.any(need, axis=1)
        done_c.append(todo.center[~split_any])
        done_h.append(todo.half[~split_any])
        grow = np.sum(2.0 ** np.sum(need[split_any], axis=1))
        if sum(len(c) for c in done_c) + grow > max_cells:
            raise BoxBoundUnresolvedError(_unresolved(anchors, max_cells))
        todo = _split_axes(Cells(todo.center[split_any], todo.half[split_any]), need[split_any])
    return Cells(np.concatenate(done_c), np.concatenate(done_h))


def _needs(cells: Cells, xf: Array, Wf: Array, perp2: Array, kappa: float) -> NDArray[np.bool_]:
    """need[c, j]: some anchor asks cell c to be split along free axis j."""
    need = np.zeros(cells.center.shape, dtype=bool)
    if len(xf) == 0:
        return need
    step = max(1, BLOCK_VALUES // (len(xf) * cells.k))
    for a in range(0, len(cells), step):
        c, h = cells.center[a : a + step, None, :], cells.half[a : a + step, None, :]
        gap = np.maximum(np.abs(xf[None] - c) - h, 0.0) / Wf[None]  # (b, A, k)
        scale = kappa * np.sqrt(1.0 + perp2[None] + np.sum(gap * gap, axis=-1))  # (b, A)
        need[a : a + step] = np.any(h / Wf[None] > scale[..., None], axis=1)
    return need


def _split_axes(cells: Cells, need: NDArray[np.bool_]) -> Cells:
    """Bisect each cell along the axes marked in ``need`` (C, k)."""
    c, h, need = cells.center, cells.half, need
    for j in range(cells.k):
        m = need[:, j]
        if not np.any(m):
            continue
        hj = h[m].copy()
        hj[:, j] *= 0.5
        lo, hi = c[m].copy(), c[m].copy()
        lo[:, j] -= hj[:, j]
        hi[:, j] += hj[:, j]
        c = np.concatenate([c[~m], lo, hi])
        h = np.concatenate([h[~m], hj, hj])
        need = np.concatenate([need[~m], need[m], need[m]])
    return Cells(c, h)


def _unresolved(anchors: Anchors, max_cells: int) -> str:
    """The refusal's message: the narrowest peak, where it is, and the ways out."""
    i, j = np.unravel_index(int(np.argmin(anchors.width)), anchors.width.shape)
    where = ", ".join(f"{v:.6g}" for v in anchors.x[i])
    return (
        f"the box lower end cannot be resolved within {max_cells} cells per face: at the data "
        f"point ({where}) the normalized error has a peak of width {anchors.width[i, j]:.3g} "
        f"along axis {j} (the posterior σ dips there), which the x-quadrature must resolve. "
        "Fixes: montecarlo.domain = 'grid' (a statement on the grid only), a larger noise_std "
        "if the real noise is larger, or fewer data points near the box (data.max_points)."
    )


def smallest_half(cells: Cells) -> float:
    """The smallest half-width of any cell along any axis (for the certificate)."""
    if cells.k == 0 or len(cells) == 0:
        return math.inf
    return float(np.min(cells.half))
