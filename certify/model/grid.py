"""The sampling grid of the state box X (CONTRACT ``montecarlo.grid``).

Its own small module so that σ̄ (:mod:`certify.bounds.rkhs`) and the Monte-Carlo engine both use the
same grid without one importing the other.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from certify.base.arrays import Array
from certify.base.errors import ArgumentError

__all__ = ["grid_points"]


def grid_points(state_box: ArrayLike, grid: Sequence[int]) -> Array:
    """Cartesian grid of the box: ``numpy.linspace(lo, hi, G)`` per axis, both ends included.

    Points are ordered like ``numpy.meshgrid(..., indexing="ij")`` flattened in C order (the
    last axis varies fastest). Shape (∏ G_j, n).
    """
    box = np.asarray(state_box, dtype=float)
    if box.ndim != 2 or box.shape[1] != 2:
        raise ArgumentError("state_box: must have shape (n, 2)")
    if not np.all(np.isfinite(box)) or np.any(box[:, 0] >= box[:, 1]):
        raise ArgumentError("state_box: every interval must be finite with lo < hi")
    G = [int(g) for g in grid]
    if len(G) != len(box) or any(g < 2 for g in G):
        raise ArgumentError(f"grid: need {len(box)} counts, each ≥ 2 (got {list(grid)})")
    axes = [np.linspace(lo, hi, g) for (lo, hi), g in zip(box, G, strict=True)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)
