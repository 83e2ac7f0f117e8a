"""Long-double-accurate matrix products from float64 GEMMs (error-free splitting).

``A @ x`` with A in long double (N × N) and x in float64 is the residual of the iterative
refinement in :mod:`certify.fieldlaw`. numpy has no BLAS for long double: its loop runs at
well under 1 G multiply-adds per second, two orders of magnitude below a float64 GEMM. Here
the product is split into float64 GEMMs that are *exact* (Ozaki, Ogita, Oishi & Rump, Numer.
Algorithms 59, 2012):

- each row of A is scaled by a power of two e_r ≥ max_k |A_rk| and cut into ``S`` slices
  A = e_r (A_1 + A_2 + … + A_S) + R_A, where A_i holds integers times 2^(−iβ) of at most β
  bits (|A_i| ≤ 2^(−(i−1)β)); each column of x likewise into ``S`` slices and R_x;
- with 2β + ⌈log₂ N⌉ ≤ 53, every product A_i X_j is a sum of N integers times 2^(−(i+j)β)
  below 2^53 of that unit, so every partial sum of every GEMM is exact in float64 whatever
  the order or blocking of the BLAS (threads do not change a bit);
- the slice products are summed in long double (S² + 2 roundings of 2^−64 each), and the
  remainders R_A x and A R_x (|R| ≤ 2^(−Sβ) of the scale) add in float64.

So |computed − A x| ≤ (S² + 2) 2^−64 |A||x| + γ_N 2^(−Sβ)(e_r ‖x‖ + ‖A‖ e_x): at the level
of a long-double dot product (γ_N 2^−64 |A||x|, the standard bound), with S = 3 slices of
β = ⌊(53 − ⌈log₂ N⌉)/2⌋ ≥ 20 bits up to N = 8192. The cost is S² + 2 float64 GEMMs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

__all__ = ["SLICES", "ld_matmul", "slice_bits"]

LD = np.longdouble
#: Slices per operand (3 slices of ≥ 20 bits cover float64's 53 and most of long double's 64).
SLICES = 3
#: Rows of A per block (memory: ROW_BLOCK × N long doubles and S float64 slices of them).
ROW_BLOCK = 256


def slice_bits(N: int) -> int:
    """β: bits per slice with every GEMM of N-term sums of β-bit products exact in float64."""
    return (53 - max(1, math.ceil(math.log2(max(N, 2))))) // 2


def _scale(a: np.ndarray, axis: int) -> np.ndarray:
    """A power of two ≥ max |a| along ``axis`` (1 for an all-zero line), kept as that axis."""
    m = np.max(np.abs(a), axis=axis, keepdims=True)
    _, e = np.frexp(np.where(m > 0, m, 1).astype(np.float64))
    return np.ldexp(np.ones_like(e, dtype=np.float64), e)


def _split(r: np.ndarray, beta: int, count: int) -> tuple[list[NDArray[np.float64]], np.ndarray]:
    """Slices S_i (float64, integers times 2^(−iβ)) and the remainder of ``r`` (|r| ≤ 1).

    S_i = rint(r_{i−1} 2^{iβ}) 2^{−iβ} and r_i = r_{i−1} − S_i are exact (the difference is on
    r's own grid and smaller than r), so r = Σ S_i + r_count."""
    out = []
    for i in range(1, count + 1):
        s = np.ldexp(np.rint(np.ldexp(r, i * beta)), -i * beta)
        r = r - s
        out.append(np.asarray(s, dtype=np.float64))
    return out, r


def ld_matmul(
    A: NDArray[np.longdouble], x: NDArray[np.float64], check: Callable[[], None] | None = None
) -> NDArray[np.longdouble]:
    """``A @ x`` (A long double (M, N), x float64 (N, R)) to long-double accuracy (module
    docstring), in row blocks of A with ``check()`` before each."""
    M, N = A.shape
    beta = slice_bits(N)
    x = np.asarray(x, dtype=np.float64)
    ex = _scale(x, axis=0)  # (1, R)
    xs, rx = _split(x / ex, beta, SLICES)  # exact: a power-of-two scaling
    rx64 = np.asarray(rx, dtype=np.float64)
    has_rx = bool(np.any(rx64))
    out = np.empty((M, x.shape[1]), dtype=LD)
    for a in range(0, M, ROW_BLOCK):
        if check is not None:
            check()
        blk = np.asarray(A[a : a + ROW_BLOCK], dtype=LD)
        ea = _scale(blk, axis=1)  # (b, 1)
        As, ra = _split(blk / ea, beta, SLICES)
        # smallest terms first: the long-double sum of the exact slice products
        acc = np.zeros((len(blk), x.shape[1]), dtype=LD)
        terms = sorted(
            ((i, j) for i in range(SLICES) for j in range(SLICES)), key=lambda p: -(p[0] + p[1])
        )
        acc += np.asarray(ra, dtype=np.float64) @ (x / ex)  # remainder of A (tiny)
        if has_rx:
            acc += (blk / ea).astype(np.float64) @ rx64  # remainder of x (tiny)
        for i, j in terms:
            acc += As[i] @ xs[j]
        out[a : a + ROW_BLOCK] = acc * ea.astype(LD) * ex.astype(LD)
    return out
