"""Long-double-accurate matrix products from float64 GEMMs (error-free splitting).

``A @ x`` with A in long double (N × N) and x in float64 is the residual of the iterative
refinement in :mod:`certify.bounds.fieldlaw`. numpy has no BLAS for long double: its loop runs at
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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["SLICES", "SplitMatrix", "ld_matmul", "slice_bits"]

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


@dataclass(frozen=True, eq=False)
class SplitMatrix:
    """A long-double matrix cut once into its slices, for many products (module docstring).

    The slices are stored exactly in float32 (each entry is an integer of at most β + 1 ≤ 24
    bits times 2^(−iβ) ≥ 2^−126), the remainder (≤ 2^(−Sβ) of the row scale) rounded to
    float32 (a relative 2^−24 of a term already below 2^−60): N² · 4 (S + 1) bytes, the size of
    the long-double matrix itself for S = 3.
    """

    slices: tuple[NDArray[np.float32], ...]
    rest: NDArray[np.float32]
    scale: NDArray[np.float64]  # (M, 1): the row scales e_r
    beta: int

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.rest.shape[0]), int(self.rest.shape[1]))

    @classmethod
    def of(cls, A: NDArray[np.longdouble]) -> SplitMatrix:
        """Split A in row blocks (long-double temporaries of ROW_BLOCK rows only)."""
        return cls.from_rows(lambda rows: A[rows], *A.shape)

    @classmethod
    def from_rows(
        cls, rows_of: Callable[[slice], NDArray[np.longdouble]], M: int, N: int
    ) -> SplitMatrix:
        """Split the (M, N) matrix whose rows ``rows_of(slice)`` returns, ROW_BLOCK at a time
        (the whole long-double matrix never exists)."""
        beta = slice_bits(N)
        slices = [np.empty((M, N), dtype=np.float32) for _ in range(SLICES)]
        rest = np.empty((M, N), dtype=np.float32)
        scale = np.empty((M, 1))
        for a in range(0, M, ROW_BLOCK):
            blk = np.asarray(rows_of(slice(a, a + ROW_BLOCK)), dtype=LD)
            ea = _scale(blk, axis=1)
            parts, r = _split(blk / ea, beta, SLICES)
            for out, part in zip(slices, parts, strict=True):
                out[a : a + ROW_BLOCK] = part  # exact: at most β + 1 bits
            rest[a : a + ROW_BLOCK] = r
            scale[a : a + ROW_BLOCK] = ea
        return cls(tuple(slices), rest, scale, beta)


def ld_matmul(
    A: NDArray[np.longdouble] | SplitMatrix,
    x: NDArray[np.float64] | NDArray[np.longdouble],
    check: Callable[[], None] | None = None,
) -> NDArray[np.longdouble]:
    """``A @ x`` (A long double (M, N) or its :class:`SplitMatrix`, x float64 or long double
    (N, R)) to long-double accuracy (module docstring), in row blocks of A with ``check()``
    before each. A long-double x is cut into the same S slices as a float64 one (S β ≥ 60 bits
    of its 64, the rest in the remainder), so it costs no more GEMMs."""
    S = A if isinstance(A, SplitMatrix) else SplitMatrix.of(A)
    M = S.shape[0]
    if np.asarray(x).dtype != LD:
        x = np.asarray(x, dtype=np.float64)
    ex = _scale(x, axis=0)  # (1, R)
    xn = x / ex  # exact: a power-of-two scaling
    xs, rx = _split(xn, S.beta, SLICES)
    xn64 = np.asarray(xn, dtype=np.float64)  # against A's remainder (≤ 2^(−Sβ)): float64 is ample
    rx64 = np.asarray(rx, dtype=np.float64)
    has_rx = bool(np.any(rx64))
    # smallest terms first: the long-double sum of the exact slice products
    terms = sorted(((i, j) for i in range(SLICES) for j in range(SLICES)), key=lambda p: -sum(p))
    out = np.empty((M, x.shape[1]), dtype=LD)
    for a in range(0, M, ROW_BLOCK):
        if check is not None:
            check()
        rows = slice(a, a + ROW_BLOCK)
        As = [np.asarray(sl[rows], dtype=np.float64) for sl in S.slices]
        acc = np.asarray(np.asarray(S.rest[rows], dtype=np.float64) @ xn64, dtype=LD)
        if has_rx:  # remainder of x (tiny) against A to float64 accuracy
            acc += sum(As[1:], As[0]) @ rx64
        for i, j in terms:
            acc += As[i] @ xs[j]
        out[rows] = acc * S.scale[rows].astype(LD) * ex.astype(LD)
    return out
