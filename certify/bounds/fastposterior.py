"""μ(x) and σ(x) at large N for the closed-loop validation, from the low-rank prior (issue 26).

The validation evaluates μ and σ of every output in every right-hand-side call of the
integrator. The exact σ²(x) = s² − |L⁻¹k(X, x)|² reads the N × N factor L each time (N = 5000:
200 MB, 80–190 ms a call here; 258 s of a 446 s run at 20 000 rows). The low-rank law of
``certify.bounds.weightspace`` gives the value's variance directly,

    σ_low²(x) = ν |L_A⁻¹ φ(x)|²,   φ = L_PP⁻¹ k(P, x) (long-double accurate),

at r² per point whatever N, a sum of squares without the cancellation of s² (so it is also more
accurate than the float64 exact path next to data points, where s² − |v|² loses 10⁻⁶–10⁻⁵).
Its sandwich (certify/bounds/weightspace.py, the value entry) bounds the exact σ²:
σ_low² ≤ σ² ≤ σ_low² + (√R(x, x) + √(σ_low² λ_R/ν))². Where that relative gap exceeds
DEVIATION_MAX (or the low-rank prior does not pay) the exact σ is used. μ(x) = k(x, X)·α is
computed exactly (O(N)). The largest gap met is recorded (``validation.gp_evaluation``); the
validation is a closed-loop check, not part of the certified bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from certify.bounds import weightspace
from certify.bounds.splitdot import ld_matmul
from certify.model.gp import GPModel, GPPosterior
from certify.model.kernel import se_ard, se_of_differences

Array = NDArray[np.float64]
LD = np.longdouble

#: Largest relative gap of σ² accepted from the low-rank evaluation (the float64 exact path
#: itself is off by up to 2e-5 next to data points at N = 5000, against long double).
DEVIATION_MAX = 1e-4


@dataclass(eq=False)
class FastOutput:
    """One output's μ and σ through the low-rank identity (module docstring)."""

    post: GPPosterior
    prior: weightspace.LowRankPrior
    worst: float = 0.0  # the largest relative gap of σ² returned
    exact_points: int = 0  # points where the exact σ was used instead

    def mean_std(self, X: Array) -> tuple[Array, Array]:
        post, prior = self.post, self.prior
        mu = se_ard(post.X, X, post.hyper).T @ post.alpha  # as GPPosterior.mean_std
        l = np.asarray(post.hyper.lengthscales, dtype=LD)
        D = (np.asarray(X, dtype=LD)[:, None, :] - prior.pivots[None]) / l
        s2 = LD(post.hyper.signal_std) ** 2
        k = se_of_differences(D, s2)  # (M, r)
        phi = ld_matmul(prior.Linv, np.ascontiguousarray(k.T))  # (r, M)
        y = scipy.linalg.solve_triangular(prior.La, np.asarray(phi, dtype=np.float64), lower=True)
        var = prior.nu * np.sum(y * y, axis=0)
        u_ld = float(np.finfo(LD).eps) / 2
        Rxx = np.maximum(np.asarray(s2 - np.sum(phi * phi, axis=0), dtype=float), 0.0)
        Rxx += (len(prior.pivots) + 2) * u_ld * 2 * float(s2)
        gap = (np.sqrt(Rxx) + np.sqrt(var * prior.lambda_r / prior.nu)) ** 2
        dev = gap / np.maximum(var, 1e-300)
        bad = ~(dev <= DEVIATION_MAX)
        sigma = np.sqrt(np.maximum(var, 0.0))
        if np.any(bad):
            sigma[bad] = post.mean_std(X[bad])[1]
            self.exact_points += int(np.sum(bad))
        if np.any(~bad):
            self.worst = max(self.worst, float(np.max(dev[~bad])))
        return mu, sigma


@dataclass(eq=False)
class FastModel:
    """A GPModel's μ and σ with each output exact or through :class:`FastOutput`."""

    model: GPModel
    outputs: tuple[FastOutput | GPPosterior, ...]
    calls: list[int] = field(default_factory=lambda: [0])

    def mean_std(self, X: Array) -> tuple[Array, Array]:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        self.calls[0] += 1
        pairs = [o.mean_std(X) for o in self.outputs]
        return np.stack([p[0] for p in pairs], axis=1), np.stack([p[1] for p in pairs], axis=1)

    def describe(self) -> str:
        """How μ and σ were evaluated (the certificate's ``validation.gp_evaluation``)."""
        fast = [o for o in self.outputs if isinstance(o, FastOutput)]
        if not fast:
            return "exact"
        worst = max(o.worst for o in fast)
        exact = sum(o.exact_points for o in fast)
        return (
            f"low-rank σ for {len(fast)} of {len(self.outputs)} outputs (rank "
            f"{', '.join(str(o.prior.rank) for o in fast)}; relative gap of σ² to the exact "
            f"one ≤ {worst:.1e}, {exact} points evaluated exactly); μ exact"
        )


def fast_model(model: GPModel, box: Array) -> FastModel:
    """:class:`FastModel` for ``model`` on ``box`` (exact outputs where the low-rank prior of
    ``certify.bounds.weightspace`` does not pay)."""
    box = np.asarray(box, dtype=float)
    outs: list[FastOutput | GPPosterior] = []
    for post in model.outputs:
        prior = weightspace.build(post, box)
        outs.append(post if prior is None else FastOutput(post, prior))
    return FastModel(model, tuple(outs))
