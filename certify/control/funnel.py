"""Funnel controller of Theorem 1 (docs/method.md §4): its parameters and the law u(x, t).

Funnel, per dimension i (eqs. (8), (9))::

    −c_i ρ_i(t) < x_i(t) − η_i < d_i ρ_i(t),      ρ_i(t) = ρ_i0 e^{−ε_i t} + ρ_i∞.

Control law (eq. (13)), with ε̄ = max_i ε_i and e = x − η::

    u(x, t) = −gᵀ (g gᵀ)⁻¹ ( μ(x) + s(e) ∘ β σ(x) + ξ(x, ρ(t)) + ε̄ e ),

where s = sign(e) in the paper and s_i = clip(e_i/φ_i, −1, 1) with a boundary layer φ_i > 0
(ours; docs/controller.md proves the funnel is still kept when φ_i < min(c_i, d_i) ρ_i∞).

Where the paper is silent or slightly off, we decide (and say so in the result):

* ``construction[i]`` is ``"xi"`` (the paper's Ξ_i ≠ ∅ case: the funnel at t = 0 hugs X_a) when
  Ξ_i = X_ai ∩ X_bi has positive length, and ``"hull"`` (the Ξ_i = ∅ formulas, with the hull
  [min(X̲_ai, X̲_bi), max(X̄_ai, X̄_bi)]) otherwise. When Ξ_i is a single point the paper's choice
  η_i ∈ Ξ_i would put η_i on a face of X_a (c_i or d_i = 0, ξ undefined) or outside Int(X_b);
  the hull formulas are valid for every η_i ∈ Int(X_b) (then X̲_i < η_i < X̄_i, so c_i, d_i > 0,
  and the funnel at t = 0 covers the hull ⊇ X_ai), so we use them there.
* ρ_i∞ = fraction × ρ*_i with ρ*_i = min((η_i − X̲_bi)/c_i, (X̄_bi − η_i)/d_i), the largest
  value with η_i + [−c_i ρ_i∞, d_i ρ_i∞] ⊂ X_b.
* Reach time T_i = max(0, ln(ρ_i0 / (ρ*_i − ρ_i∞)) / ε_i): for t ≥ T_i the funnel's section i
  lies in [X̲_bi, X̄_bi]; T = max_i T_i (docs/method.md §4, "Reach time").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from certify.base.arrays import frozen_array
from certify.base.errors import ArgumentError, InfeasibleError

Array = NDArray[np.float64]

#: Default decay rate ε_i of every funnel (CONTRACT `funnel.decay`).
DEFAULT_DECAY = 0.5
#: Default ρ_i∞ as a fraction of its largest admissible value (CONTRACT `funnel.rho_inf_fraction`).
DEFAULT_RHO_INF_FRACTION = 0.5
#: Default boundary layer φ_i as a fraction of its strict upper limit min(c_i, d_i) ρ_i∞.
DEFAULT_BOUNDARY_LAYER_FRACTION = 0.5
#: Relative distance to the funnel's wall at which the simulation-only saturated ξ is clipped.
_SATURATION = 1e-12

LAW = "u = -g^T (g g^T)^-1 (mu(x) + s(x-eta) beta sigma(x) + xi(x, rho(t)) + eps_max (x-eta))"


@runtime_checkable
class Model(Protocol):
    """Anything that gives the GP posterior mean and standard deviation of the drift f."""

    def mean_std(self, X: Array) -> tuple[Array, Array]:
        """X of shape (M, n) → (μ, σ), both (M, n)."""
        ...


# --------------------------------------------------------------------------------------------
# Small pure functions named after the paper


def rho(t: ArrayLike, rho0: Array, rho_inf: Array, decay: Array) -> Array:
    """ρ_i(t) = ρ_i0 e^{−ε_i t} + ρ_i∞ (eq. (9)); t scalar → (n,), t (M,) → (M, n)."""
    t = np.asarray(t, dtype=float)
    return rho0 * np.exp(-decay * t[..., None]) + rho_inf


def transformation(xhat: Array, c: Array, d: Array) -> Array:
    """T_i(x̂) = ln( d_i (c_i + x̂) / (c_i (d_i − x̂)) ) (eq. (10)), x̂ ∈ (−c_i, d_i)."""
    return np.log(d * (c + xhat)) - np.log(c * (d - xhat))


def transformation_inverse(y: Array, c: Array, d: Array) -> Array:
    """x̂ = T_i⁻¹(y) = c_i d_i (eʸ − 1) / (d_i + c_i eʸ), the inverse of :func:`transformation`."""
    ey = np.exp(y)
    return c * d * (ey - 1.0) / (d + c * ey)


def xi_set(initial: Array, target: Array) -> tuple[Array, Array]:
    """Ξ_i = [X̲_ai, X̄_ai] ∩ [X̲_bi, X̄_bi] as (lower, upper); empty where lower > upper."""
    return np.maximum(initial[:, 0], target[:, 0]), np.minimum(initial[:, 1], target[:, 1])


def hull(initial: Array, target: Array) -> tuple[Array, Array]:
    """X̲_i = min(X̲_ai, X̲_bi), X̄_i = max(X̄_ai, X̄_bi) (Theorem 1, case Ξ_i = ∅)."""
    return np.minimum(initial[:, 0], target[:, 0]), np.maximum(initial[:, 1], target[:, 1])


def rho_star(eta: Array, c: Array, d: Array, target: Array) -> Array:
    """Largest ρ with η_i + [−c_i ρ, d_i ρ] ⊂ [X̲_bi, X̄_bi] (docs/method.md §4, reach time)."""
    return np.minimum((eta - target[:, 0]) / c, (target[:, 1] - eta) / d)


def reach_time(rho0: Array, rho_inf: Array, rho_star_: Array, decay: Array) -> Array:
    """T_i = max(0, ln(ρ_i0 / (ρ*_i − ρ_i∞)) / ε_i): ρ_i(t) ≤ ρ*_i for all t ≥ T_i."""
    return np.maximum(0.0, np.log(rho0 / (rho_star_ - rho_inf)) / decay)


def loop_gain(rho_inf: Array, c: Array, d: Array, decay: Array) -> float:
    """max_i J_i + ε̄ with J_i = ∂ξ_i/∂x_i = (1/ρ_i)(1/c_i + 1/d_i) at x̂ = 0, largest as
    ρ_i → ρ_i∞: the fastest rate of the closed loop near η (it sets the integrator's step)."""
    return float(np.max((1.0 / rho_inf) * (1.0 / c + 1.0 / d))) + float(np.max(decay))


def horizon(reach_time_: float) -> float:
    """1.5 T + 1: the simulated time, long enough to see X_b reached by T and kept afterwards."""
    return 1.5 * reach_time_ + 1.0


#: Largest step of the closed-loop integrator (certify.control.simulate: the fixed step of the pure
#: sign, and of the fallback of an adaptive run that crawls; the adaptive max_step is larger).
FIXED_STEP = 0.01


def integration_steps(p: FunnelParameters) -> float:
    """Steps of the fixed-step integrator over the horizon: horizon / min(FIXED_STEP, 1/gain).

    An upper bound on the steps of every path of :mod:`certify.control.simulate` (an adaptive run
    takes fewer, or falls back to exactly this), + 2 for the run's stop at T that splits it
    in two rounded-up segments; inf when T is not finite.
    """
    gain = loop_gain(p.rho_inf, p.c, p.d, p.decay)
    return horizon(p.reach_time) * max(1.0 / FIXED_STEP, gain) + 2.0


def pseudo_inverse(g: Array) -> Array:
    """gᵀ (g gᵀ)⁻¹ (m × n), the right inverse of a full-row-rank g used in eq. (13)."""
    return np.asarray(np.linalg.solve(g @ g.T, g).T, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Parameters


@dataclass(frozen=True, eq=False)
class FunnelParameters:
    """All constants of Theorem 1 for one reach task (immutable arrays, one entry per dimension)."""

    eta: Array
    rho0: Array
    rho_inf: Array
    decay: Array
    c: Array
    d: Array
    beta: Array
    g: Array
    boundary_layer: Array
    initial: Array
    target: Array
    rho_star: Array
    reach_time_per_dimension: Array
    xi_nonempty: tuple[bool, ...]
    construction: tuple[str, ...]
    rho_inf_fraction: float
    invariant_box: Array = field(repr=False)

    @property
    def n(self) -> int:
        return len(self.eta)

    @property
    def m(self) -> int:
        return self.g.shape[1]

    @property
    def decay_max(self) -> float:
        """ε̄ = max_i ε_i (Theorem 1)."""
        return float(np.max(self.decay))

    @property
    def reach_time(self) -> float:
        """T = max_i T_i: on E(β) every trajectory from X_a is in X_b for all t ≥ T."""
        return float(np.max(self.reach_time_per_dimension))

    def rho(self, t: ArrayLike) -> Array:
        return rho(t, self.rho0, self.rho_inf, self.decay)

    def bounds(self, t: ArrayLike) -> tuple[Array, Array]:
        """Lower and upper funnel bounds η_i − c_i ρ_i(t) and η_i + d_i ρ_i(t)."""
        r = self.rho(t)
        return self.eta - self.c * r, self.eta + self.d * r


def invariant_box(
    eta: Array,
    rho_at_0: Array,
    c: Array,
    d: Array,
    rho_inf: Array,
    phi: Array,
    initial: Array,
) -> Array:
    """A box that, on E(β), contains every trajectory from X_a for all t ≥ 0.

    docs/controller.md: |ξ_i(t)| never exceeds M_i = max(max_{x₀∈X_a} |ξ_i(x₀, 0)|, Ξ_i(φ)),
    where Ξ_i(φ) = max(|T_i(±φ_i/ρ_i∞)|) bounds |ξ_i| inside the boundary layer (0 for φ_i = 0).
    So x_i − η_i ∈ ρ_i(t)·[T_i⁻¹(−M_i), T_i⁻¹(M_i)] ⊂ ρ_i(0)·[T_i⁻¹(−M_i), T_i⁻¹(M_i)].
    The band E(β) is only known on X, so this box must lie in X for the guarantee to apply.
    """
    ends = (initial - eta[:, None]) / rho_at_0[:, None]  # x̂ at t = 0 at the ends of X_a
    M0 = np.max(np.abs(transformation(ends, c[:, None], d[:, None])), axis=1)
    # |x̂_i| < φ_i/ρ_i∞ inside the layer, < min(c_i, d_i) for an admissible φ_i
    layer = np.minimum(phi / rho_inf, np.minimum(c, d) * (1.0 - 1e-12))
    Mphi = np.where(
        phi > 0,
        np.maximum(np.abs(transformation(layer, c, d)), np.abs(transformation(-layer, c, d))),
        0.0,
    )
    M = np.maximum(M0, Mphi)
    lo = transformation_inverse(-M, c, d)
    hi = transformation_inverse(M, c, d)
    return np.stack([eta + rho_at_0 * lo, eta + rho_at_0 * hi], axis=1)


# --------------------------------------------------------------------------------------------
# Synthesis


def _vector(v: ArrayLike | None, n: int, default: float, name: str) -> Array:
    if v is None:
        return np.full(n, float(default))
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ArgumentError(f"{name}: give n = {n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ArgumentError(f"{name}: replace NaN/inf by finite numbers")
    return a


def _box(b: ArrayLike, name: str) -> Array:
    a = np.asarray(b, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)):
        raise ArgumentError(f"{name}: must be a finite list of intervals [lo, hi], one per axis")
    for i, (lo, hi) in enumerate(a):
        if lo > hi:
            raise ArgumentError(
                f"{name}[{i}]: interval [{lo:g}, {hi:g}] is reversed; write it as [lo, hi]"
            )
    return a


def _input_matrix(g: ArrayLike, n: int) -> Array:
    """g: a finite n × m matrix with g gᵀ positive definite (so eq. (13) exists)."""
    g_ = np.asarray(g, dtype=float)
    if g_.ndim != 2 or g_.shape[0] != n or not np.all(np.isfinite(g_)):
        raise ArgumentError(f"g: must be a finite n × m matrix with n = {n} rows")
    ev = np.linalg.eigvalsh(g_ @ g_.T)
    if ev[0] <= 1e-12 * max(float(ev[-1]), 1e-300):
        raise InfeasibleError(
            "system.g: g gᵀ is singular, so u = −gᵀ(g gᵀ)⁻¹(…) does not exist; g needs full row "
            f"rank n = {n} (m ≥ n inputs, every state actuated)"
        )
    return g_


def _check_rates(eps: Array, fraction: float, B: Array) -> None:
    """ε_i > 0, the ρ_i∞ fraction in (0, 1), and X_b of positive width on every axis."""
    for i in np.flatnonzero(eps <= 0).tolist():
        raise InfeasibleError(
            f"funnel.decay[{i}] = {eps[i]:g}: the decay rate ε_i must be > 0 (the funnel must "
            "shrink); use e.g. 0.5"
        )
    if not (math.isfinite(fraction) and 0.0 < fraction < 1.0):
        raise InfeasibleError(
            f"funnel.rho_inf_fraction = {fraction:g} must lie in (0, 1): ρ_i∞ must be positive "
            "and leave the limit funnel strictly inside X_b; use e.g. 0.5"
        )
    for i in range(len(B)):
        if not B[i, 0] < B[i, 1]:
            raise InfeasibleError(
                f"sets.target[{i}] = [{B[i, 0]:g}, {B[i, 1]:g}] has an empty interior, so no "
                "η ∈ Int(X_b) exists; give the target a positive width along every axis"
            )


def _centre(
    eta: ArrayLike | None,
    A: Array,
    B: Array,
    lo_xi: Array,
    hi_xi: Array,
    use_xi: NDArray[np.bool_],
) -> Array:
    """η (Theorem 1): default the centre of Ξ_i (Ξ_i of positive length) or of X_bi
    (otherwise); a given η must lie in Int(X_b), in Ξ_i where it is used, and off X_a's faces."""
    n = len(A)
    if eta is None:
        return np.where(use_xi, 0.5 * (lo_xi + hi_xi), 0.5 * (B[:, 0] + B[:, 1]))
    eta_ = _vector(eta, n, 0.0, "eta")
    for i in range(n):
        if not B[i, 0] < eta_[i] < B[i, 1]:
            raise InfeasibleError(
                f"funnel.eta[{i}] = {eta_[i]:g} is not in the interior of X_b along axis {i}, "
                f"({B[i, 0]:g}, {B[i, 1]:g}); choose η_i strictly inside, or null for the default"
            )
        if use_xi[i]:
            if not lo_xi[i] <= eta_[i] <= hi_xi[i]:
                raise InfeasibleError(
                    f"funnel.eta[{i}] = {eta_[i]:g}: X_a and X_b overlap along axis {i}, so "
                    f"Theorem 1 needs η_i ∈ Ξ_i = [{lo_xi[i]:g}, {hi_xi[i]:g}]; choose it there, "
                    "or null for its centre"
                )
            if not A[i, 0] < eta_[i] < A[i, 1]:
                which = "c" if eta_[i] <= A[i, 0] else "d"
                raise InfeasibleError(
                    f"funnel.eta[{i}] = {eta_[i]:g} lies on a face of X_a "
                    f"[{A[i, 0]:g}, {A[i, 1]:g}], so {which}_{i} = 0 and the transformation ξ_{i} "
                    f"is undefined; choose η_i strictly inside ({max(A[i, 0], lo_xi[i]):g}, "
                    f"{min(A[i, 1], hi_xi[i]):g}), or null for the centre of Ξ_{i}"
                )
    return eta_


def _widths(eta_: Array, lo: Array, hi: Array) -> tuple[Array, Array, Array]:
    """ρ_i0 = max(|η_i − lo_i|, |η_i − hi_i|), c_i = |η_i − lo_i|/ρ_i0, d_i = |η_i − hi_i|/ρ_i0
    (Theorem 1, both cases: [lo, hi] is X_ai where Ξ_i is used, else the hull)."""
    rho0_ = np.maximum(np.abs(eta_ - lo), np.abs(eta_ - hi))
    c_ = np.abs(eta_ - lo) / rho0_
    d_ = np.abs(eta_ - hi) / rho0_
    if np.any(c_ <= 0) or np.any(d_ <= 0) or np.any(rho0_ <= 0):  # unreachable by construction
        i = int(np.flatnonzero((c_ <= 0) | (d_ <= 0))[0])
        raise InfeasibleError(f"funnel.eta[{i}]: c_{i} or d_{i} is 0; move η_{i} inside X_a")
    return rho0_, c_, d_


def _layer(boundary_layer: ArrayLike | None, limit: Array) -> Array:
    """φ_i: default half its strict limit min(c_i, d_i) ρ_i∞ (docs/controller.md); 0 = sign."""
    if boundary_layer is None:
        return DEFAULT_BOUNDARY_LAYER_FRACTION * limit
    phi = _vector(boundary_layer, len(limit), 0.0, "boundary_layer")
    for i in range(len(limit)):
        if not 0.0 <= phi[i] < limit[i]:
            raise InfeasibleError(
                f"funnel.boundary_layer[{i}] = {phi[i]:g} must lie in [0, {limit[i]:.6g}) "
                f"= [0, min(c_{i}, d_{i}) ρ_{i}∞): a wider layer can let x leave the funnel "
                "(docs/controller.md); use a smaller value, 0 for the pure sign, or null"
            )
    return phi


def synthesize(
    initial: ArrayLike,
    target: ArrayLike,
    *,
    beta: ArrayLike,
    g: ArrayLike,
    decay: ArrayLike | None = None,
    rho_inf_fraction: float = DEFAULT_RHO_INF_FRACTION,
    eta: ArrayLike | None = None,
    boundary_layer: ArrayLike | None = None,
) -> FunnelParameters:
    """Parameters of Theorem 1 for reaching ``target`` (X_b) from ``initial`` (X_a).

    Raises InfeasibleError (message names the field and the fix) when no funnel exists with the
    given choices, ArgumentError for malformed arguments (shapes, NaN, reversed intervals).
    """
    A = _box(initial, "initial")
    B = _box(target, "target")
    n = len(A)
    if B.shape != (n, 2):
        raise ArgumentError(f"target: must have n = {n} intervals like initial")
    beta_ = _vector(beta, n, 0.0, "beta")
    if np.any(beta_ < 0):
        raise ArgumentError("beta: every β_i must be ≥ 0")
    g_ = _input_matrix(g, n)
    eps = _vector(decay, n, DEFAULT_DECAY, "decay")
    fraction = float(rho_inf_fraction)
    _check_rates(eps, fraction, B)

    lo_xi, hi_xi = xi_set(A, B)
    nonempty = lo_xi <= hi_xi
    use_xi = lo_xi < hi_xi  # Ξ_i of positive length: the paper's Ξ_i ≠ ∅ construction
    lo_h, hi_h = hull(A, B)
    eta_ = _centre(eta, A, B, lo_xi, hi_xi, use_xi)
    rho0_, c_, d_ = _widths(eta_, np.where(use_xi, A[:, 0], lo_h), np.where(use_xi, A[:, 1], hi_h))
    rs = rho_star(eta_, c_, d_, B)
    rho_inf_ = fraction * rs
    T = reach_time(rho0_, rho_inf_, rs, eps)
    phi = _layer(boundary_layer, np.minimum(c_, d_) * rho_inf_)

    inv = invariant_box(eta_, rho0_ + rho_inf_, c_, d_, rho_inf_, phi, A)
    return FunnelParameters(
        eta=frozen_array(eta_),
        rho0=frozen_array(rho0_),
        rho_inf=frozen_array(rho_inf_),
        decay=frozen_array(eps),
        c=frozen_array(c_),
        d=frozen_array(d_),
        beta=frozen_array(beta_),
        g=frozen_array(g_),
        boundary_layer=frozen_array(phi),
        initial=frozen_array(A),
        target=frozen_array(B),
        rho_star=frozen_array(rs),
        reach_time_per_dimension=frozen_array(T),
        xi_nonempty=tuple(bool(v) for v in nonempty),
        construction=tuple("xi" if v else "hull" for v in use_xi),
        rho_inf_fraction=fraction,
        invariant_box=frozen_array(inv),
    )


# --------------------------------------------------------------------------------------------
# The control law


@dataclass(frozen=True, eq=False)
class Controller:
    """u(x, t) of eq. (13) for given parameters and a model (μ, σ). Vectorised over states.

    ``x`` is (n,) or (M, n); ``t`` a scalar or (M,) (one time per state). Outputs keep the
    leading shape of ``x``.
    """

    params: FunnelParameters
    model: Model
    _pinv: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_pinv", frozen_array(pseudo_inverse(self.params.g)))

    # -- funnel ----------------------------------------------------------------------------
    def rho(self, t: ArrayLike) -> Array:
        return self.params.rho(t)

    def xhat(self, x: ArrayLike, t: ArrayLike) -> Array:
        """Modulated error x̂_i = (x_i − η_i) / ρ_i(t)."""
        x = np.asarray(x, dtype=float)
        return (x - self.params.eta) / self.rho(t)

    def margin(self, x: ArrayLike, t: ArrayLike) -> Array:
        """min_i min(x̂_i + c_i, d_i − x̂_i) / (c_i + d_i): > 0 exactly inside the funnel."""
        xh = self.xhat(x, t)
        p = self.params
        return np.min(np.minimum(xh + p.c, p.d - xh) / (p.c + p.d), axis=-1)

    def in_funnel(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.bool_] | bool:
        """Whether −c_i ρ_i(t) < x_i − η_i < d_i ρ_i(t) for every i (eq. (8))."""
        inside = self.margin(x, t) > 0
        return bool(inside) if np.ndim(inside) == 0 else inside

    def xi(self, x: ArrayLike, t: ArrayLike) -> Array:
        """Transformed error ξ_i = T_i(x̂_i) (eq. (10)); NaN outside the funnel."""
        xh = self.xhat(x, t)
        c, d = self.params.c, self.params.d
        inside = (xh > -c) & (xh < d)
        safe = np.where(inside, xh, 0.0)
        return np.where(inside, transformation(safe, c, d), np.nan)

    def _xi_saturated(self, x: Array, t: ArrayLike) -> Array:
        # Simulation only: x̂ clipped just inside the funnel so trial stages of an integrator
        # that overshoot the wall stay finite; the funnel-exit event stops the run there.
        xh = self.xhat(x, t)
        c, d = self.params.c, self.params.d
        xh = np.clip(xh, -c * (1 - _SATURATION), d * (1 - _SATURATION))
        return transformation(xh, c, d)

    def switching(self, x: ArrayLike) -> Array:
        """s(e): sign(e_i) where φ_i = 0 (paper), clip(e_i/φ_i, −1, 1) where φ_i > 0 (ours)."""
        e = np.asarray(x, dtype=float) - self.params.eta
        phi = self.params.boundary_layer
        layer = np.clip(e / np.where(phi > 0, phi, 1.0), -1.0, 1.0)
        return np.where(phi > 0, layer, np.sign(e))

    # -- control law -------------------------------------------------------------------------
    def _u(self, x: ArrayLike, t: ArrayLike, *, saturate: bool) -> Array:
        x = np.asarray(x, dtype=float)
        X = np.atleast_2d(x)
        mu, sigma = self.model.mean_std(X)
        xi = self._xi_saturated(X, t) if saturate else self.xi(X, t)
        p = self.params
        e = X - p.eta
        v = mu + self.switching(X) * p.beta * sigma + xi + p.decay_max * e  # eq. (13)
        U = -v @ self._pinv.T
        return U[0] if x.ndim == 1 else U

    def u(self, x: ArrayLike, t: ArrayLike) -> Array:
        """Control input of eq. (13): (m,) for x (n,), (M, m) for x (M, n); NaN outside."""
        return self._u(x, t, saturate=False)

    def __call__(self, x: ArrayLike, t: ArrayLike) -> Array:
        return self.u(x, t)

    # -- from a certificate -------------------------------------------------------------------


def controller_from_problem(
    initial: ArrayLike,
    target: ArrayLike,
    model: Model,
    *,
    beta: Sequence[float] | Array,
    g: ArrayLike,
    **funnel: Any,
) -> Controller:
    """Convenience: :func:`synthesize` then wrap with the model."""
    return Controller(synthesize(initial, target, beta=beta, g=g, **funnel), model)
