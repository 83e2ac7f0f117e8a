"""Closed-form Gaussian expectations used by the Kac–Rice bound (docs/box_bound.md §4).

Everything is vectorised over numpy arrays and written for upper bounds: where a closed form
degenerates (a correlation at ±1, a variance at 0) the functions return a quantity that is
never smaller than the exact one (each case says why).

Notation: ``X^- = max(−X, 0)``; ``φ``, ``Φ`` the standard normal density and distribution
function; ``Φ₂(a, b; r) = P(Z₁ ≤ a, Z₂ ≤ b)`` for standard normals with correlation r.
"""

from __future__ import annotations

import numpy as np
import scipy.special
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: |r| above this is treated as degenerate (closed forms divide by sqrt(1 − r²)).
R_MAX = 1.0 - 1e-9
#: h in Owen's formula is moved off 0 by this much (Φ₂ has slope ≤ φ(0) < 0.4 in h).
H_EPS = 1e-12

_SQRT2 = np.sqrt(2.0)
_INV_SQRT2PI = 1.0 / np.sqrt(2.0 * np.pi)


def phi(x: ArrayLike) -> Array:
    """Standard normal density."""
    x = np.asarray(x, dtype=float)
    return _INV_SQRT2PI * np.exp(-0.5 * x * x)


def Phi(x: ArrayLike) -> Array:
    """Standard normal distribution function (``scipy.special.ndtr``)."""
    return scipy.special.ndtr(np.asarray(x, dtype=float))


def Q(x: ArrayLike) -> Array:
    """Upper tail 1 − Φ(x), accurate in the tail."""
    return scipy.special.ndtr(-np.asarray(x, dtype=float))


def bvn_cdf(a: ArrayLike, b: ArrayLike, r: ArrayLike) -> Array:
    """Φ₂(a, b; r) by Owen's T function (Owen 1956, eq. 3.1).

    Φ₂(h, k; r) = ½Φ(h) + ½Φ(k) − T(h, α_h) − T(k, α_k) − ½·[hk < 0],
    α_h = (k − r h)/(h √(1−r²)), α_k = (h − r k)/(k √(1−r²)). ``|r| ≤ R_MAX`` is required.
    """
    h, k, r = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, b, r)))
    h = np.where(np.abs(h) < H_EPS, np.where(h < 0, -H_EPS, H_EPS), h)
    k = np.where(np.abs(k) < H_EPS, np.where(k < 0, -H_EPS, H_EPS), k)
    s = np.sqrt((1.0 - r) * (1.0 + r))
    ah = (k - r * h) / (h * s)
    ak = (h - r * k) / (k * s)
    out = (
        0.5 * Phi(h)
        + 0.5 * Phi(k)
        - scipy.special.owens_t(h, ah)
        - scipy.special.owens_t(k, ak)
        - 0.5 * (h * k < 0)
    )
    return np.clip(out, 0.0, np.minimum(Phi(h), Phi(k)))


def truncated_moments(
    a: ArrayLike, b: ArrayLike, r: ArrayLike
) -> tuple[Array, Array, Array, Array]:
    """Moments of standard bivariate normals on R = {Z₁ ≤ a, Z₂ ≤ b} (correlation r).

    Returns (P(R), E[Z₁ 1_R], E[Z₂ 1_R], E[Z₁Z₂ 1_R]); Rosenbaum (1961, J. R. Stat. Soc. B
    23, eqs. 2–4) for the region {Z > (h, k)}, mapped by Z → −Z:
      E[Z₁ 1_R]   = −φ(a) Φ((b − r a)/s) − r φ(b) Φ((a − r b)/s),
      E[Z₁Z₂ 1_R] = r P − r a φ(a) Φ((b − r a)/s) − r b φ(b) Φ((a − r b)/s) + s² φ₂(a, b; r),
    s = √(1 − r²), s² φ₂(a, b; r) = s/(2π) exp(−(a² − 2rab + b²)/(2s²)).
    """
    a, b, r = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, b, r)))
    s = np.sqrt((1.0 - r) * (1.0 + r))
    P = bvn_cdf(a, b, r)
    pa, pb = phi(a), phi(b)
    ca = Phi((b - r * a) / s)  # P(Z₂ ≤ b | Z₁ = a)
    cb = Phi((a - r * b) / s)
    EZ1 = -pa * ca - r * pb * cb
    EZ2 = -pb * cb - r * pa * ca
    quad = (a * a - 2.0 * r * a * b + b * b) / (2.0 * s * s)
    EZ12 = r * P - r * a * pa * ca - r * b * pb * cb + s / (2.0 * np.pi) * np.exp(-quad)
    return P, EZ1, EZ2, EZ12


def neg_part_mean(m: ArrayLike, sd: ArrayLike) -> Array:
    """E[X^-] for X ~ N(m, sd²): with c = −m, E[(c + sd Z)^+] = c Φ(c/sd) + sd φ(c/sd)."""
    m, sd = np.asarray(m, dtype=float), np.asarray(sd, dtype=float)
    c = -m
    return c * Phi(c / sd) + sd * phi(c / sd)


def neg_part_second_moment(m: ArrayLike, sd: ArrayLike) -> Array:
    """E[(X^-)²] for X ~ N(m, sd²): (c² + sd²) Φ(c/sd) + c sd φ(c/sd), c = −m."""
    m, sd = np.asarray(m, dtype=float), np.asarray(sd, dtype=float)
    c = -m
    return (c * c + sd * sd) * Phi(c / sd) + c * sd * phi(c / sd)


def neg_neg_mean(m1: ArrayLike, s1: ArrayLike, m2: ArrayLike, s2: ArrayLike, r: ArrayLike) -> Array:
    """E[X₁^- X₂^-] for a bivariate normal (means m, standard deviations s, correlation r).

    X₁^- X₂^- = X₁X₂ on {X₁ ≤ 0, X₂ ≤ 0}; expanded with :func:`truncated_moments` at
    a = −m₁/s₁, b = −m₂/s₂. For |r| > R_MAX the Cauchy–Schwarz bound
    √(E[(X₁^-)²] E[(X₂^-)²]) is returned, which is never below the exact value.
    """
    m1, s1, m2, s2, r = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (m1, s1, m2, s2, r))
    )
    bad = np.abs(r) > R_MAX
    rc = np.where(bad, 0.0, r)
    a, b = -m1 / s1, -m2 / s2
    P, EZ1, EZ2, EZ12 = truncated_moments(a, b, rc)
    exact = m1 * m2 * P + m1 * s2 * EZ2 + m2 * s1 * EZ1 + s1 * s2 * EZ12
    exact = np.maximum(exact, 0.0)
    if np.any(bad):
        cs = np.sqrt(neg_part_second_moment(m1, s1) * neg_part_second_moment(m2, s2))
        exact = np.where(bad, cs, exact)
    return exact


def neg_part_times_positive(
    m: ArrayLike, s: ArrayLike, my: ArrayLike, sy: ArrayLike, r: ArrayLike
) -> Array:
    """E[X^- 1{Y ≥ 0}] for a bivariate normal (X: mean m, sd s; Y: mean my, sd sy; corr r).

    = E[X^-] − E[X^- 1{Y < 0}], and E[X^- 1{Y < 0}] = −(m P + s E[Z₁ 1_R]) at
    a = −m/s, b = −my/sy. For |r| > R_MAX, E[X^-] (the indicator dropped) is returned.
    """
    m, s, my, sy, r = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (m, s, my, sy, r)))
    bad = np.abs(r) > R_MAX
    rc = np.where(bad, 0.0, r)
    P, EZ1, _, _ = truncated_moments(-m / s, -my / sy, rc)
    total = neg_part_mean(m, s)
    out = total + (m * P + s * EZ1)
    return np.where(bad, total, np.clip(out, 0.0, total))


def orthant(R: ArrayLike) -> Array:
    """P(Y ≥ 0 componentwise) for centred normals with correlation matrices R (..., d, d), d ≤ 3.

    d = 1: ½; d = 2: ¼ + asin(r)/(2π); d = 3: ⅛ + (asin r₁₂ + asin r₁₃ + asin r₂₃)/(4π)
    (Sheppard; e.g. Tong, "The Multivariate Normal Distribution", eq. 8.4.6).
    """
    R = np.asarray(R, dtype=float)
    d = R.shape[-1]
    if d == 0:
        return np.ones(R.shape[:-2])
    if d == 1:
        return np.full(R.shape[:-2], 0.5)
    asin = np.arcsin(np.clip(R, -1.0, 1.0))
    if d == 2:
        return 0.25 + asin[..., 0, 1] / (2.0 * np.pi)
    if d == 3:
        return 0.125 + (asin[..., 0, 1] + asin[..., 0, 2] + asin[..., 1, 2]) / (4.0 * np.pi)
    raise ValueError("orthant probabilities are implemented for d ≤ 3")


def gauss_legendre(lo: float, hi: float, nodes: int) -> tuple[Array, Array]:
    """Gauss–Legendre nodes and weights on [lo, hi]."""
    z, w = np.polynomial.legendre.leggauss(nodes)
    half = 0.5 * (hi - lo)
    return lo + half * (z + 1.0), half * w


def normal_tail_moment(T: ArrayLike, power: int) -> Array:
    """∫_T^∞ t^m φ(t) dt for m = ``power`` ≥ 0 (recursion M_m = T^{m−1} φ(T) + (m−1) M_{m−2})."""
    T = np.asarray(T, dtype=float)
    M = [Q(T), phi(T)]
    for m in range(2, power + 1):
        M.append(T ** (m - 1) * phi(T) + (m - 1) * M[m - 2])
    return M[power]
