"""Held-out calibration of the certified band (spec ``validation.holdout``, issue 24 §4).

A seeded fraction of the data rows is held out, the GP is refitted on the rest with the same
fit options (the caller's ``refit``), and at the held-out points, per output i,

    covered_i = #{ |y_i − μ_i(x)| ≤ β_i √(σ_i(x)² + σ_n,i²) }

is compared with the *nominal* level 2Φ(β_i) − 1: the certificate's β_i holds the band
|f_i − μ_i| ≤ β_i σ_i on all of X at once (a sup-over-X probability), so at any one point the
band holds with at least the pointwise Gaussian probability 2Φ(β_i) − 1 of a noisy observation
y = f(x) + ε whose predictive variance is σ_i(x)² + σ_n,i². The empirical coverage gets an exact
two-sided Clopper–Pearson interval at :data:`CONFIDENCE`; the output is ``ok`` when the interval's
upper end reaches the nominal level (its coverage is not clearly below it). The standardized
residuals z = (y − μ)/√(σ² + σ_n²) are summarized by their mean, sd, max |z| and the quantiles
at the plotting positions (k + ½)/:data:`QUANTILES` (a QQ plot against N(0, 1)).

The held-out rows: ``numpy.random.default_rng(seed).permutation(N)[:⌊fraction · N⌋]``, sorted.
Pure: the refit is a callable, so this module fits nothing itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.special
from numpy.typing import NDArray

from certify.bounds import stats
from certify.model.gp import Check, GPModel

__all__ = [
    "CONFIDENCE",
    "QUANTILES",
    "SPLIT_RULE",
    "Calibration",
    "OutputCalibration",
    "calibrate",
    "clopper_pearson",
    "holdout_count",
    "holdout_rows",
    "nominal_level",
    "output_calibration",
    "quantile_levels",
]

Array = NDArray[np.float64]
#: Refit(x_train, y_train) → the model the held-out points are predicted with.
Refit = Callable[[Array, Array], GPModel]

#: Confidence of the two-sided Clopper–Pearson interval of each output's coverage.
CONFIDENCE = 0.95
#: Quantiles of z recorded (plotting positions (k + 1/2) / QUANTILES, k = 0..QUANTILES-1).
QUANTILES = 21
SPLIT_RULE = (
    "held-out rows = sorted(numpy.random.default_rng(validation.seed).permutation(N)"
    "[:floor(holdout * N)]); the GP is refitted on the other rows with the same gp options"
)


@dataclass(frozen=True)
class OutputCalibration:
    """One output's coverage at the held-out points and its standardized residuals."""

    nominal: float
    covered: int
    n: int
    interval: tuple[float, float]
    z_mean: float
    z_sd: float
    z_max_abs: float
    z_quantiles: tuple[float, ...]

    @property
    def coverage(self) -> float:
        return self.covered / self.n

    @property
    def ok(self) -> bool:
        """The coverage is not clearly below the nominal level."""
        return self.interval[1] >= self.nominal


@dataclass(frozen=True)
class Calibration:
    """The held-out calibration of one certification (all outputs)."""

    holdout: float
    seed: int
    rows: tuple[int, ...]
    rows_total: int
    confidence: float
    beta: tuple[float, ...]
    outputs: tuple[OutputCalibration, ...]

    @property
    def ok(self) -> bool:
        return all(o.ok for o in self.outputs)

    def warnings(self) -> tuple[str, ...]:
        """One sentence per output whose coverage is clearly below its nominal level."""
        return tuple(
            f"calibration of output {i}: {o.covered}/{o.n} held-out points ({o.coverage:.3g}) "
            f"inside beta*sqrt(sigma^2 + noise_std^2), clearly below the nominal "
            f"{o.nominal:.4g} ({self.confidence:.0%} Clopper-Pearson interval "
            f"[{o.interval[0]:.3g}, {o.interval[1]:.3g}]); the model may be misspecified: check "
            "noise_std and the fitted lengthscales, or give more data"
            for i, o in enumerate(self.outputs)
            if not o.ok
        )


def holdout_count(N: int, fraction: float) -> int:
    """How many of N rows are held out: ⌊fraction · N⌋."""
    return math.floor(fraction * N)


def holdout_rows(N: int, fraction: float, seed: int) -> np.ndarray:
    """The held-out row indices (sorted), see :data:`SPLIT_RULE`."""
    k = holdout_count(N, fraction)
    return np.sort(np.random.default_rng(seed).permutation(N)[:k])


def nominal_level(beta: float) -> float:
    """2Φ(β) − 1 = erf(β/√2): the pointwise probability of |N(0, 1)| ≤ β."""
    return float(scipy.special.erf(beta / math.sqrt(2.0)))


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact two-sided interval of a binomial proportion (certify.bounds.stats)."""
    ci = stats.clopper_pearson(k, n, confidence)
    return ci.lo, ci.hi


def quantile_levels() -> tuple[float, ...]:
    return tuple((k + 0.5) / QUANTILES for k in range(QUANTILES))


def output_calibration(
    y: Array, mu: Array, sd: Array, beta: float, confidence: float = CONFIDENCE
) -> OutputCalibration:
    """Coverage of |y − μ| ≤ β·sd (sd = √(σ² + σ_n²)) and the summary of z = (y − μ)/sd."""
    resid = np.asarray(y, dtype=float) - np.asarray(mu, dtype=float)
    sd = np.maximum(np.asarray(sd, dtype=float), np.finfo(float).tiny)
    z = resid / sd
    covered = int(np.count_nonzero(np.abs(resid) <= beta * sd))
    n = len(z)
    return OutputCalibration(
        nominal=nominal_level(beta),
        covered=covered,
        n=n,
        interval=clopper_pearson(covered, n, confidence),
        z_mean=float(np.mean(z)),
        z_sd=float(np.std(z, ddof=1)) if n > 1 else 0.0,
        z_max_abs=float(np.max(np.abs(z))),
        z_quantiles=tuple(float(q) for q in np.quantile(z, quantile_levels())),
    )


def calibrate(
    X: Array,
    Y: Array,
    beta: Sequence[float],
    fraction: float,
    seed: int,
    refit: Refit,
    *,
    confidence: float = CONFIDENCE,
    check: Check | None = None,
) -> Calibration:
    """Hold out ``fraction`` of the rows (seeded), refit on the rest, check the band per output."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float).reshape(len(X), -1)
    N = len(X)
    held = holdout_rows(N, fraction, seed)
    if len(held) == 0 or len(held) == N:
        raise ValueError(f"validation.holdout {fraction} of {N} rows leaves no held-out rows")
    train = np.setdiff1d(np.arange(N), held)
    model = refit(X[train], Y[train])
    if check is not None:
        check()
    outputs = []
    for i, post in enumerate(model.outputs):
        mu, sigma = post.mean_std(X[held])
        sd = np.sqrt(sigma**2 + post.noise_std**2)
        outputs.append(output_calibration(Y[held, i], mu, sd, float(beta[i]), confidence))
    return Calibration(
        holdout=float(fraction),
        seed=int(seed),
        rows=tuple(int(r) for r in held),
        rows_total=N,
        confidence=confidence,
        beta=tuple(float(b) for b in beta),
        outputs=tuple(outputs),
    )
