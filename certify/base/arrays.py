"""Small array helpers shared by the immutable results (no other certify imports)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Array", "frozen_array", "polled_dot"]

#: Columns per product of :func:`polled_dot`.
POLL_COLUMNS = 256

Array = NDArray[np.float64]


def frozen_array(a: ArrayLike) -> Array:
    """A read-only float copy: the arrays of the immutable results."""
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def polled_dot(A: np.ndarray, B: np.ndarray, check: Callable[[], None] | None) -> np.ndarray:
    """``A @ B`` (2-D), ``POLL_COLUMNS`` columns of B at a time with ``check()`` before each.

    For the long-double products (no BLAS: seconds each at N in the hundreds) that must stay
    stoppable. Every entry is the same dot product over the same inner index in the same
    order as in one ``np.dot``, so the result is bitwise the same."""
    if check is None or B.shape[1] <= POLL_COLUMNS:
        if check is not None:
            check()
        return np.dot(A, B)
    out = np.empty((A.shape[0], B.shape[1]), dtype=np.result_type(A, B))
    for c in range(0, B.shape[1], POLL_COLUMNS):
        check()
        out[:, c : c + POLL_COLUMNS] = np.dot(A, B[:, c : c + POLL_COLUMNS])
    return out
