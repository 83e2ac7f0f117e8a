"""Gaussian-process regression with a squared-exponential ARD kernel (docs/method.md §2).

One independent GP per output i, zero prior mean,
``k_i(x, x') = s_i² exp(−½ Σ_j (x_j − x'_j)² / l_ij²)``. The noise standard deviation σ_f is
either known (Assumption 2 of the paper; ``noise_std`` a number, never changed) or learned per
output (``noise_std: "fit"``, passed here as ``None``) as one more hyperparameter.
Hyperparameters θ = (log s, log l_1..l_n), plus log ρ with ρ = σ_f / s when the noise is
learned, are found by maximising the log marginal likelihood with L-BFGS-B in log space inside
finite bounds, first from a data-driven start and then from log-uniform restarts; the best wins.

The learned noise is parametrised relative to the signal, ρ = σ_f / s ∈ NOISE_RATIO_BOUNDS:
its lower end 10⁻⁵ keeps the Gram matrix K/s² + ρ² I at a smallest eigenvalue ≥ 10⁻¹⁰, so its
condition number is ≤ 1 + N·10¹⁰ (well inside float64's 10¹⁵ for the fit's N ≤ 10⁴), whatever s
is; the jitter ladder stays as the fallback. A noise that ends at that end is reported
(``at_bound``) like any other parameter.

Formulas cite Rasmussen & Williams, "Gaussian Processes for Machine Learning" (R&W).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from certify.base.errors import ModelError
from certify.model.kernel import se_ard, se_from_squared_distance

Array = NDArray[np.float64]

#: Points per block when evaluating the posterior at many points: at most one
#: (N × BLOCK) cross-kernel block exists at a time.
BLOCK = 2048
#: A stage's stop poll (certify.base.deadline.Poll): raises CanceledError or TimedOutError.
Check = Callable[[], None]
#: Jitter added to the diagonal, in units of the signal variance, tried in this order.
JITTER_LADDER = (0.0, 1e-12, 1e-10, 1e-8, 1e-6)
#: Search range of the learned noise-to-signal ratio ρ = σ_f / s (``noise_std: "fit"``).
NOISE_RATIO_BOUNDS = (1e-5, 1e3)
#: Start of the learned ratio ρ in the first (data-driven) start.
NOISE_RATIO_START = 0.1
#: Coarse-to-fine fit above COARSE_FIT_ROWS rows (docs/method.md §2): every start on a random
#: subset of max(COARSE_POINTS, rows // COARSE_FRACTION) rows; the distinct optima (COARSE_SAME
#: apart) within COARSE_MARGIN of the best subset LML are then optimised on all rows, stopping at
#: a gain below max(FINE_LML_TOL, FINE_ROUNDINGS · the LML's rounding, :func:`lml_rounding`).
COARSE_FIT_ROWS, COARSE_POINTS, COARSE_FRACTION, COARSE_SAME, COARSE_MARGIN = 500, 250, 4, 0.1, 10.0
FINE_ROUNDINGS, FINE_LML_TOL = 64.0, 1e-4


@dataclass(frozen=True)
class Hyperparameters:
    """SE-ARD hyperparameters of one output: signal std ``s`` and one lengthscale per input."""

    signal_std: float
    lengthscales: tuple[float, ...]

    def __post_init__(self) -> None:
        if not (np.isfinite(self.signal_std) and self.signal_std > 0):
            raise ValueError("signal_std must be a positive finite number")
        if not all(np.isfinite(l) and l > 0 for l in self.lengthscales):
            raise ValueError("lengthscales must be positive finite numbers")

    @property
    def theta(self) -> Array:
        """Log-space parameter vector (log s, log l_1, ..., log l_n)."""
        return np.log(np.array([self.signal_std, *self.lengthscales], dtype=float))

    @classmethod
    def from_theta(cls, theta: Array) -> Hyperparameters:
        e = np.exp(np.asarray(theta, dtype=float))
        return cls(float(e[0]), tuple(float(v) for v in e[1:]))


def _blocks(M: int) -> Iterator[slice]:
    for start in range(0, M, BLOCK):
        yield slice(start, min(start + BLOCK, M))


def cholesky_with_jitter(K: Array, scale: float, check: Check | None = None) -> tuple[Array, float]:
    """Lower Cholesky factor of ``K + jitter I`` with the smallest jitter of the ladder that works.

    ``scale`` is the signal variance, the unit of the jitter. Returns (L, jitter). Raises
    ModelError when even the largest jitter fails. ``check`` (a stop poll) runs before each try.
    """
    for rel in JITTER_LADDER:
        if check is not None:
            check()
        jitter = rel * scale
        try:
            L = scipy.linalg.cholesky(K + jitter * np.eye(len(K)), lower=True, check_finite=True)
        except (np.linalg.LinAlgError, ValueError):
            continue
        return L, jitter
    raise ModelError(
        "the kernel matrix K + σ_f² I is not positive definite even with a jitter of "
        f"{JITTER_LADDER[-1]:g}·s²: the data likely contain (near-)duplicate inputs with a very "
        "small noise_std. Remove duplicate rows of data.x, or raise noise_std to the real "
        "measurement noise."
    )


def squared_differences(X: Array) -> Array:
    """(x_j − x'_j)² for every pair and input j, shape (n, N, N): fixed during a fit."""
    X = np.asarray(X, dtype=float)
    return np.stack([(X[:, j, None] - X[None, :, j]) ** 2 for j in range(X.shape[1])])


def noise_variance(theta: Array, noise_std: float | None) -> float:
    """σ_f² of a parameter vector: the given one, or s² ρ² from θ's last entry log ρ."""
    if noise_std is not None:
        return float(noise_std) ** 2
    return float(np.exp(2.0 * (theta[0] + theta[-1])))  # σ_f = s ρ


def log_marginal_likelihood(
    theta: Array,
    X: Array,
    y: Array,
    noise_std: float | None,
    Dsq: Array | None = None,
    check: Check | None = None,
) -> tuple[float, Array]:
    """Log marginal likelihood and its gradient w.r.t. ``theta`` = (log s, log l[, log ρ]).

    R&W Alg. 2.1 for the value, R&W eq. 5.9 for the gradient. ``noise_std`` None: the noise is
    learned, θ ends with log ρ, ρ = σ_f / s. ``Dsq`` (from :func:`squared_differences`) may be
    passed to reuse the pair differences across the evaluations of one fit. Where
    K + σ_f² I is numerically singular (far corners of the bounds: huge s, lengthscales at
    both ends) the jitter ladder of :func:`cholesky_with_jitter` keeps the value finite, so a
    line search that probes there backs off along a real slope instead of meeting a flat
    wall; −inf only if that fails too. ``check`` (a stop poll) is called between the O(N²)
    and O(N³) steps: one evaluation takes seconds at N in the thousands.
    """
    poll = check or (lambda: None)
    n = X.shape[1]
    hyper = Hyperparameters.from_theta(theta[: n + 1])
    noise2 = noise_variance(theta, noise_std)
    N = len(X)

    def dsq(j: int) -> Array:
        return Dsq[j] if Dsq is not None else (X[:, j, None] - X[None, :, j]) ** 2

    l2 = np.asarray(hyper.lengthscales) ** 2
    r2: Array | int = 0
    for j in range(n):  # the same sum as sum(...), with a poll per input
        poll()
        r2 = r2 + dsq(j) / l2[j]
    poll()
    K = se_from_squared_distance(r2, hyper.signal_std**2)  # R&W eq. 5.1
    poll()
    Ky = K + noise2 * np.eye(N)
    poll()
    try:
        L, _ = cholesky_with_jitter(Ky, hyper.signal_std**2, check)
    except ModelError:
        return -np.inf, np.zeros_like(theta)
    poll()
    alpha = scipy.linalg.cho_solve((L, True), y)  # R&W Alg. 2.1, line 3
    lml = (
        -0.5 * y @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * N * np.log(2 * np.pi)
    )  # R&W Alg. 2.1, line 7 (eq. 2.30)
    poll()
    Kinv, info = scipy.linalg.lapack.dpotri(L, lower=1)  # (K + σ²I)⁻¹ from its factor
    if info != 0:
        return -np.inf, np.zeros_like(theta)
    poll()
    Kinv = np.tril(Kinv) + np.tril(Kinv, -1).T
    poll()
    WK = (np.outer(alpha, alpha) - Kinv) * K  # (ααᵀ − K⁻¹) ∘ K, R&W eq. 5.9
    poll()
    grad = np.empty_like(theta)
    grad[0] = np.sum(WK)  # ∂K/∂log s = 2K: ½ tr(W · 2K)
    for j in range(n):
        poll()
        # ∂K/∂log l_j = K ∘ D²_j / l_j²; numpy's sum, not a BLAS dot: no thread dependence
        grad[1 + j] = 0.5 * np.sum(WK * dsq(j)) / l2[j]
    if noise_std is None:
        # σ_f² = s² ρ²: ∂(σ_f² I)/∂log ρ = ∂(σ_f² I)/∂log s = 2σ_f² I, ½ tr(W · 2σ_f² I)
        trace_w = float(alpha @ alpha - np.trace(Kinv))
        grad[0] += noise2 * trace_w
        grad[-1] = noise2 * trace_w
    return float(lml), grad


@dataclass(frozen=True, eq=False)
class GPPosterior:
    """The posterior of one output given data (immutable)."""

    X: Array
    y: Array
    hyper: Hyperparameters
    noise_std: float
    jitter: float
    L: Array
    alpha: Array
    log_marginal_likelihood: float

    @classmethod
    def condition(
        cls,
        X: Array,
        y: Array,
        hyper: Hyperparameters,
        noise_std: float,
        check: Check | None = None,
    ) -> GPPosterior:
        X = np.ascontiguousarray(X, dtype=float)
        y = np.ascontiguousarray(y, dtype=float)
        N = len(X)
        Ky = se_ard(X, X, hyper) + noise_std**2 * np.eye(N)
        L, jitter = cholesky_with_jitter(Ky, hyper.signal_std**2, check)
        alpha = scipy.linalg.cho_solve((L, True), y)  # R&W Alg. 2.1, line 3
        lml = float(-0.5 * y @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * N * np.log(2 * np.pi))
        for a in (X, y, L, alpha):
            a.setflags(write=False)
        return cls(X, y, hyper, float(noise_std), jitter, L, alpha, lml)

    def _v(self, Xs: Array) -> tuple[Array, Array]:
        Ks = se_ard(self.X, Xs, self.hyper)  # (N, M) block
        v = scipy.linalg.solve_triangular(self.L, Ks, lower=True)  # R&W Alg. 2.1, line 5
        return Ks, v

    def mean(self, Xs: Array) -> Array:
        """Posterior mean μ(x) = k̄ᵀ (K + σ_f² I)⁻¹ y (R&W eq. 2.25), batched."""
        Xs = np.atleast_2d(np.asarray(Xs, dtype=float))
        out = np.empty(len(Xs))
        for s in _blocks(len(Xs)):
            out[s] = se_ard(Xs[s], self.X, self.hyper) @ self.alpha
        return out

    def var(self, Xs: Array) -> Array:
        """Posterior variance σ²(x) = k(x,x) − k̄ᵀ (K + σ_f² I)⁻¹ k̄ (R&W eq. 2.26), batched."""
        Xs = np.atleast_2d(np.asarray(Xs, dtype=float))
        out = np.empty(len(Xs))
        for s in _blocks(len(Xs)):
            _, v = self._v(Xs[s])
            out[s] = self.hyper.signal_std**2 - np.sum(v * v, axis=0)
        return np.maximum(out, 0.0)

    def std(self, Xs: Array) -> Array:
        return np.sqrt(self.var(Xs))

    def mean_std(self, Xs: Array) -> tuple[Array, Array]:
        """μ and σ together, one cross-kernel block at a time."""
        Xs = np.atleast_2d(np.asarray(Xs, dtype=float))
        mu, var = np.empty(len(Xs)), np.empty(len(Xs))
        for s in _blocks(len(Xs)):
            Ks, v = self._v(Xs[s])
            mu[s] = Ks.T @ self.alpha
            var[s] = self.hyper.signal_std**2 - np.sum(v * v, axis=0)
        return mu, np.sqrt(np.maximum(var, 0.0))

    def cov(self, A: Array, B: Array) -> Array:
        """Posterior covariance k(A,B) − k̄_Aᵀ (K + σ_f² I)⁻¹ k̄_B (R&W eq. 2.24)."""
        A = np.atleast_2d(np.asarray(A, dtype=float))
        B = np.atleast_2d(np.asarray(B, dtype=float))
        _, vA = self._v(A)
        _, vB = self._v(B)
        return se_ard(A, B, self.hyper) - vA.T @ vB

    def var_grad(self, x: Array) -> tuple[float, Array]:
        """σ²(x) and its gradient in x (used to polish the maximum of σ over the box)."""
        x = np.asarray(x, dtype=float)
        l2 = np.asarray(self.hyper.lengthscales) ** 2
        k = se_ard(x[None, :], self.X, self.hyper)[0]  # (N,)
        w = scipy.linalg.cho_solve((self.L, True), k)
        var = self.hyper.signal_std**2 - k @ w
        dk = -k[:, None] * (x[None, :] - self.X) / l2  # ∂k(x, X_j)/∂x
        return float(var), -2.0 * dk.T @ w

    def quad_y(self) -> float:
        """yᵀ (K + σ_f² I)⁻¹ y, the data term of Lemma 5."""
        return float(self.y @ self.alpha)


MODEL_FORMULA = (
    "k(x, x') = signal_std^2 exp(-1/2 sum_j (x_j - x'_j)^2 / lengthscales_j^2); "
    "A = K(x, x) + (noise_std^2 + jitter) I; mu(z) = k(z, x) A^-1 y; "
    "sigma(z)^2 = signal_std^2 - k(z, x) A^-1 k(x, z); one GP per output"
)


@dataclass(frozen=True, eq=False)
class GPModel:
    """n independent output GPs of the unknown drift f (one per state dimension)."""

    outputs: tuple[GPPosterior, ...]

    @property
    def n(self) -> int:
        return len(self.outputs)

    def mean_std(self, X: Array) -> tuple[Array, Array]:
        """μ(x) and σ(x) for X of shape (M, n): two (M, n) arrays."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        pairs = [o.mean_std(X) for o in self.outputs]
        return np.stack([p[0] for p in pairs], axis=1), np.stack([p[1] for p in pairs], axis=1)


def initial_hyperparameters(X: Array, y: Array) -> Hyperparameters:
    """Data-driven start: s = std of y, l_j = half the spread of inputs along j."""
    s = float(np.std(y)) or 1.0
    spread = np.ptp(X, axis=0)
    spread = np.where(spread > 0, spread, 1.0)
    return Hyperparameters(s, tuple(float(v) for v in 0.5 * spread))


def theta_bounds(
    X: Array, y: Array, box_width: Array | None = None, *, fit_noise: bool = False
) -> list[tuple[float, float]]:
    """Finite log-space bounds: s ∈ [1e-3, 1e4]·std(y); l_j ∈ [1e-3, 1e3]·width_j; with
    ``fit_noise`` also ρ = σ_f / s ∈ NOISE_RATIO_BOUNDS."""
    sy = float(np.std(y)) or 1.0
    w = np.ptp(X, axis=0) if box_width is None else np.asarray(box_width, float)
    w = np.where(w > 0, w, 1.0)
    out = [(np.log(1e-3 * sy), np.log(1e4 * sy))] + [
        (np.log(1e-3 * wj), np.log(1e3 * wj)) for wj in w
    ]
    if fit_noise:
        out.append((float(np.log(NOISE_RATIO_BOUNDS[0])), float(np.log(NOISE_RATIO_BOUNDS[1]))))
    return out


@dataclass(frozen=True)
class FitReport:
    """How one output's hyperparameters (and noise) were obtained."""

    hyper: Hyperparameters
    log_marginal_likelihood: float
    starts: int
    #: per log-parameter (log s, log l_1..l_n, and log ρ when the noise is learned)
    at_bound: tuple[bool, ...]
    fitted: bool
    #: L-BFGS-B's verdict on the start that won (``converged`` is its ``success``).
    converged: bool = True
    message: str = ""
    #: σ_f of this output's posterior: the given one, or the learned one.
    noise_std: float = math.nan
    noise_fitted: bool = False
    #: learned noise: Laplace standard deviation of log σ_f at the optimum (the inverse of the
    #: negative LML Hessian over the free log-parameters); None where it is not defined.
    noise_log_sd: float | None = None
    #: the LML the optimiser reached on the rows it was given (the fit subset, if any)
    fit_log_marginal_likelihood: float = math.nan
    #: a coarse-to-fine fit (more than COARSE_FIT_ROWS rows): the rows of its coarse stage
    coarse_points: int | None = None

    @property
    def noise_interval(self) -> tuple[float, float] | None:
        """Approximate 95 % interval of σ_f: exp(log σ̂_f ± 1.96 sd) (Laplace, log space)."""
        if self.noise_log_sd is None:
            return None
        half = 1.96 * self.noise_log_sd
        return (self.noise_std * math.exp(-half), self.noise_std * math.exp(half))


def _laplace_log_noise_sd(
    theta: Array, free: NDArray[np.bool_], value_grad: Callable[[Array], tuple[float, Array]]
) -> float | None:
    """sd of log σ_f = log s + log ρ under the Laplace approximation at the optimum ``theta``.

    The Hessian of the LML over the free coordinates is the central difference (step 10⁻⁴)
    of the analytic gradient; cov = (−H)⁻¹; Var log σ_f = eᵀ cov e, e = 1 at log s (if free)
    and log ρ. None when log ρ is not free or −H is not positive definite.
    """
    if not free[-1]:
        return None
    idx = np.flatnonzero(free)
    h = 1e-4
    H = np.empty((len(idx), len(idx)))
    for a, j in enumerate(idx):
        e = np.zeros_like(theta)
        e[j] = h
        _, gp_ = value_grad(theta + e)
        _, gm_ = value_grad(theta - e)
        H[a] = (gp_[idx] - gm_[idx]) / (2 * h)
    H = 0.5 * (H + H.T)
    try:
        C = scipy.linalg.cho_solve(scipy.linalg.cho_factor(-H), np.eye(len(idx)))
    except (np.linalg.LinAlgError, ValueError):
        return None
    e = np.array([1.0 if j in (0, len(theta) - 1) else 0.0 for j in idx])
    var = float(e @ C @ e)
    return math.sqrt(var) if var > 0 and math.isfinite(var) else None


@dataclass(frozen=True, eq=False)
class _Starts:
    """Where the optimiser starts and within which bounds (log space)."""

    starts: list[Array]
    lo: Array
    hi: Array
    movable: NDArray[np.bool_]  # False: a ``fixed`` coordinate
    bounds: list[tuple[float, float]]


def _fit_starts(
    X: Array,
    y: Array,
    fit_noise: bool,
    restarts: int,
    seed: int,
    box_width: Array | None,
    fixed: Hyperparameters | None,
) -> _Starts:
    """The data-driven start (clipped to the bounds) and ``restarts`` log-uniform ones."""
    bounds = theta_bounds(X, y, box_width, fit_noise=fit_noise)
    lo, hi = np.array(bounds).T
    rng = np.random.default_rng(seed)
    start = initial_hyperparameters(X, y).theta
    if fit_noise:
        start = np.append(start, np.log(NOISE_RATIO_START))
    movable = np.ones(len(lo), dtype=bool)
    if fixed is not None:
        if not fit_noise:
            raise ValueError("fixed hyperparameters leave nothing to fit with a given noise_std")
        lo[:-1] = hi[:-1] = start[:-1] = fixed.theta
        movable[:-1] = False
        bounds = list(zip(lo.tolist(), hi.tolist(), strict=True))
    theta0 = np.clip(start, lo, hi)
    # size= makes the draw an array to the type checker too (the same values as without it)
    starts = [theta0] + [rng.uniform(lo, hi, size=lo.shape) for _ in range(restarts)]
    return _Starts(starts, lo, hi, movable, bounds)


Objective = Callable[[Array, float], tuple[float, Array]]
ValueGrad = Callable[[Array], tuple[float, Array]]


def _objectives(
    X: Array, y: Array, noise_std: float | None, check: Check | None
) -> tuple[ValueGrad, Objective]:
    """The LML with its gradient on these rows, and the objective L-BFGS-B minimises: −LML
    divided by a scale (1e300 where the LML cannot be evaluated)."""
    # pair differences reused by every evaluation, unless they would take > 256 MB
    Dsq = squared_differences(X) if X.shape[1] * len(X) ** 2 <= 32e6 else None

    def value_grad(theta: Array) -> tuple[float, Array]:
        return log_marginal_likelihood(theta, X, y, noise_std, Dsq, check)

    def objective(theta: Array, scale: float) -> tuple[float, Array]:
        value, grad = value_grad(theta)
        if not np.isfinite(value):
            return 1e300, np.zeros_like(theta)
        return -value / scale, -grad / scale

    return value_grad, objective


def _optimise(
    t0: Array,
    st: _Starts,
    value_grad: ValueGrad,
    objective: Objective,
    lml_tol: float | None = None,
) -> tuple[float, Array, bool, str]:
    """L-BFGS-B from ``t0`` within the bounds: (−LML, θ, success, message) at its end.
    ``lml_tol``: stop once an iteration gains less LML than this (None: L-BFGS-B's default)."""
    # L-BFGS-B's first step is the whole (projected) gradient: with |∂LML/∂θ| in the
    # hundreds it jumps to a corner of the bounds and may stay in a bad local optimum
    # there. Dividing the objective by its initial gradient size makes that first step
    # at most 1 in log space; the optimum is unchanged.
    v0, g0 = value_grad(t0)
    g0 = g0[st.movable]
    scale = max(1.0, float(np.max(np.abs(g0)))) if np.all(np.isfinite(g0)) else 1.0
    options: dict[str, float] = {}
    if lml_tol is not None and np.isfinite(v0):
        # L-BFGS-B: (f_k − f_k+1) / max(|f_k|, |f_k+1|, 1) ≤ ftol, f = −LML / scale
        options["ftol"] = lml_tol / scale / max(abs(v0) / scale, 1.0)
    res = scipy.optimize.minimize(
        objective,
        t0,
        args=(scale,),
        jac=True,
        method="L-BFGS-B",
        bounds=st.bounds,
        options=options,
    )
    value, _ = value_grad(res.x)
    fun = -value if np.isfinite(value) else 1e300
    return fun, res.x, bool(res.success), str(res.message)


def _best_of_starts(
    st: _Starts, value_grad: ValueGrad, objective: Objective, lml_tol: float | None = None
) -> tuple[float, Array, bool, str]:
    """L-BFGS-B from every start; the best (−LML, θ, success, message)."""
    best: tuple[float, Array, bool, str] | None = None
    for t0 in st.starts:
        run = _optimise(t0, st, value_grad, objective, lml_tol)
        if best is None or run[0] < best[0]:
            best = run
    assert best is not None
    return best


def _coarse_starts(
    st: _Starts, X: Array, y: Array, noise_std: float | None, seed: int, check: Check | None
) -> tuple[_Starts, int]:
    """The coarse stage of a large fit: every start optimised on a maximin subset; the best
    optimum there and the distinct ones within COARSE_MARGIN of its LML are the starts on all
    rows (best first). Returns them and the subset's size."""
    k = max(COARSE_POINTS, len(X) // COARSE_FRACTION)
    idx = np.sort(np.random.default_rng(seed).choice(len(X), size=k, replace=False))
    value_grad, objective = _objectives(X[idx], y[idx], noise_std, check)
    runs = sorted((_optimise(t0, st, value_grad, objective) for t0 in st.starts), key=_first)
    kept: list[Array] = []
    for fun, theta, _, _ in runs:
        distinct = all(np.max(np.abs(theta - k)) > COARSE_SAME for k in kept)
        if fun < min(1e300, runs[0][0] + COARSE_MARGIN) and distinct:
            kept.append(theta)
    return dataclasses.replace(st, starts=kept or list(st.starts)), len(idx)


def lml_rounding(theta: Array, X: Array, y: Array, noise_std: float | None) -> float:
    """An estimate of the rounding of the LML value at θ: ε·κ̂·|yᵀα|, with κ̂ = (max L_ii /
    min L_ii)² standing for the condition number of K + σ_f² I (yᵀα's relative error is
    ~ε·cond). It only decides when the optimiser stops, never a bound."""
    n = X.shape[1]
    hyper = Hyperparameters.from_theta(theta[: n + 1])
    post = GPPosterior.condition(X, y, hyper, math.sqrt(noise_variance(theta, noise_std)))
    d = np.diag(post.L)
    return float(np.finfo(float).eps * (d.max() / d.min()) ** 2 * abs(y @ post.alpha))


def _first(run: tuple[float, Array, bool, str]) -> float:
    return run[0]


def fit_hyperparameters(
    X: Array,
    y: Array,
    noise_std: float | None,
    *,
    restarts: int = 0,
    seed: int = 0,
    box_width: Array | None = None,
    fixed: Hyperparameters | None = None,
    check: Check | None = None,
) -> FitReport:
    """Maximise the LML over θ with L-BFGS-B in log space (data-driven start + restarts).

    ``noise_std`` None learns σ_f (θ gains log ρ, ρ = σ_f / s). ``fixed``: given (s, l), kept
    as they are (their bounds collapse to the value), so only the noise is learned.
    ``check`` (a stop poll) is called inside every evaluation of the objective (see
    :func:`log_marginal_likelihood`): raising there ends the fit at once.
    """
    fit_noise = noise_std is None
    st = _fit_starts(X, y, fit_noise, restarts, seed, box_width, fixed)
    starts, lo, hi, movable = st.starts, st.lo, st.hi, st.movable
    value_grad, objective = _objectives(X, y, noise_std, check)
    coarse_points = None

    # One BLAS thread: the optimiser's path (hence θ, hence every later number) must not depend
    # on how many threads the process happens to have (a service worker vs the CLI).
    with threadpool_limits(limits=1, user_api="blas"):
        if fixed is None and len(X) > COARSE_FIT_ROWS:
            st, coarse_points = _coarse_starts(st, X, y, noise_std, seed, check)
        tol = None
        if coarse_points is not None:
            rounding = lml_rounding(st.starts[0], X, y, noise_std)
            tol = max(FINE_LML_TOL, FINE_ROUNDINGS * rounding)
        best = _best_of_starts(st, value_grad, objective, tol)
        theta = best[1]
        at_bound = tuple(
            bool(m and (np.isclose(t, a) or np.isclose(t, b)))
            for t, a, b, m in zip(theta, lo, hi, movable, strict=True)
        )
        log_sd = None
        if fit_noise and best[0] < 1e300:
            free = movable & ~np.array(at_bound)
            log_sd = _laplace_log_noise_sd(theta, free, value_grad)
    if best[0] >= 1e300:
        raise ModelError(
            "the log marginal likelihood could not be evaluated at any start: the kernel matrix "
            "is singular everywhere. Check data.x for duplicates and noise_std > 0."
        )
    n = X.shape[1]
    hyper = fixed if fixed is not None else Hyperparameters.from_theta(theta[: n + 1])
    return FitReport(
        hyper,
        -best[0],
        len(starts),
        at_bound,
        fixed is None,
        best[2],
        best[3],
        noise_std=math.sqrt(noise_variance(theta, noise_std)),
        noise_fitted=fit_noise,
        noise_log_sd=log_sd,
        fit_log_marginal_likelihood=-best[0],
        coarse_points=coarse_points,
    )


def fit_outputs(
    X: Array,
    Y: Array,
    noise_std: float | None,
    hyperparameters: Sequence[Hyperparameters] | None = None,
    restarts: int = 0,
    seed: int = 0,
    box_width: Array | None = None,
    check: Check | None = None,
) -> tuple[FitReport, ...]:
    """The hyperparameters (and with ``noise_std`` None the noise) of every output, from the
    rows given; nothing is conditioned here (see :func:`condition_outputs`). ``check`` (a
    stop poll) runs inside each fit."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float).reshape(len(X), -1)
    if hyperparameters is not None and len(hyperparameters) != Y.shape[1]:
        raise ValueError(f"need {Y.shape[1]} hyperparameter sets, got {len(hyperparameters)}")
    reports = []
    for i in range(Y.shape[1]):
        if hyperparameters is None or noise_std is None:
            r = fit_hyperparameters(
                X,
                Y[:, i],
                noise_std,
                restarts=restarts,
                seed=seed + i,
                box_width=box_width,
                fixed=None if hyperparameters is None else hyperparameters[i],
                check=check,
            )
        else:
            r = FitReport(
                hyperparameters[i],
                np.nan,
                0,
                (False,) * (X.shape[1] + 1),
                False,
                noise_std=float(noise_std),
            )
        reports.append(r)
    return tuple(reports)


def condition_outputs(
    X: Array, Y: Array, reports: Sequence[FitReport], check: Check | None = None
) -> tuple[GPModel, tuple[FitReport, ...]]:
    """Condition every output on the rows (X, Y) with its report's hyperparameters and noise.

    The reports come back with ``log_marginal_likelihood`` set to the one of the posterior
    actually used (on these rows, with its jitter, if any). ``check`` (a stop poll) runs
    around each posterior's factorization."""
    poll = check or (lambda: None)
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float).reshape(len(X), -1)
    out_reports, outputs = [], []
    for i, r in enumerate(reports):
        poll()
        post = GPPosterior.condition(X, Y[:, i], r.hyper, r.noise_std, check)
        poll()
        out_reports.append(
            dataclasses.replace(r, log_marginal_likelihood=post.log_marginal_likelihood)
        )
        outputs.append(post)
    return GPModel(tuple(outputs)), tuple(out_reports)


def fit_model(
    X: Array,
    Y: Array,
    noise_std: float | None,
    hyperparameters: Sequence[Hyperparameters] | None = None,
    restarts: int = 0,
    seed: int = 0,
    box_width: Array | None = None,
) -> GPModel:
    """One GP per column of Y; fixed hyperparameters if given, else fitted."""
    return fit_model_with_reports(X, Y, noise_std, hyperparameters, restarts, seed, box_width)[0]


def fit_model_with_reports(
    X: Array,
    Y: Array,
    noise_std: float | None,
    hyperparameters: Sequence[Hyperparameters] | None = None,
    restarts: int = 0,
    seed: int = 0,
    box_width: Array | None = None,
    check: Check | None = None,
) -> tuple[GPModel, tuple[FitReport, ...]]:
    """Fit on all rows, condition on all rows (:func:`fit_outputs`, :func:`condition_outputs`).

    ``noise_std`` None learns σ_f per output (with given ``hyperparameters``: only σ_f);
    ``check`` (a stop poll) runs inside the fit and around each posterior's factorization."""
    reports = fit_outputs(X, Y, noise_std, hyperparameters, restarts, seed, box_width, check)
    return condition_outputs(X, Y, reports, check)
