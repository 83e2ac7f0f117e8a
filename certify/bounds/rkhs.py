"""σ̄ over the box and the deterministic RKHS bound of Lemmas 4–5 (docs/method.md §2–3)."""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from certify.base.deadline import Poll
from certify.model.gp import GPModel, GPPosterior
from certify.model.grid import grid_points

Array = NDArray[np.float64]

#: Points of the σ̄ scan grid (product over axes), before local polishing.
SCAN_POINTS = 20_000
#: Points per block of the scan (a stop poll between blocks: about 0.2 s each at N = 3000).
#: σ at a point does not depend on the block it is computed in (measured bitwise equal).
SCAN_BLOCK = 512
#: Number of best scan points polished by bounded L-BFGS-B.
POLISH_STARTS = 8


@dataclass(frozen=True)
class SigmaBar:
    """σ̄_i = max_{x∈X} σ_i(x) of one output, with where it is attained."""

    value: float
    argmax: tuple[float, ...]
    scan_max: float
    scan_grid: tuple[int, ...]
    #: L-BFGS-B's verdict on the polish run that gave ``value`` (True when the scan's own
    #: maximum was not improved on).
    polish_converged: bool = True
    polish_message: str = ""


def sigma_bar(
    post: GPPosterior, box: Array, scan_points: int = SCAN_POINTS, check: Poll | None = None
) -> SigmaBar:
    """Maximise σ over the continuous box: grid scan, then polish the best candidates.

    The scan alone is a lower bound; bounded L-BFGS-B on −σ²(x) with its analytic gradient
    from the best scan points (and from the data-free corners) refines it. The result is the
    largest value seen, so it is never below the scan's maximum. ``check`` (a stop poll) runs
    after every block of scan points and in every polish step.
    """
    poll = check or (lambda: None)
    box = np.asarray(box, dtype=float)
    n = len(box)
    G = max(3, math.floor(scan_points ** (1.0 / n) + 1e-9))
    counts = (G,) * n
    P = grid_points(box, counts)
    var = np.empty(len(P))
    for a in range(0, len(P), SCAN_BLOCK):
        poll()
        var[a : a + SCAN_BLOCK] = post.var(P[a : a + SCAN_BLOCK])
    order = np.argsort(var)[::-1]
    starts = [P[j] for j in order[:POLISH_STARTS]]
    starts += [np.array(c) for c in itertools.islice(itertools.product(*box), 2 ** min(n, 4))]
    best_v, best_x = float(var[order[0]]), P[order[0]]
    converged, message = True, "the scan maximum was not improved on"

    def negvar(x: Array) -> tuple[float, Array]:
        poll()
        v, dv = post.var_grad(x)
        return -v, -dv

    for x0 in starts:
        res = scipy.optimize.minimize(negvar, x0, jac=True, method="L-BFGS-B", bounds=box)
        x = np.clip(res.x, box[:, 0], box[:, 1])
        v = float(post.var(x[None, :])[0])  # re-evaluated the same way as everywhere else
        if v > best_v:
            best_v, best_x = v, x
            converged, message = bool(res.success), str(res.message)
    return SigmaBar(
        value=math.sqrt(max(best_v, 0.0)),
        argmax=tuple(float(v) for v in best_x),
        scan_max=math.sqrt(max(float(var[order[0]]), 0.0)),
        scan_grid=counts,
        polish_converged=converged,
        polish_message=message,
    )


def sigma_bars(model: GPModel, box: Array, check: Poll | None = None) -> tuple[SigmaBar, ...]:
    return tuple(sigma_bar(o, box, check=check) for o in model.outputs)


# --------------------------------------------------------------------------------------------
# Lemmas 4–5


def kernel_derivative_sup(post: GPPosterior) -> float:
    """‖∂k/∂x‖_∞ of the SE kernel: s² e^{−1/2} / min_j l_j (docs/method.md §3)."""
    return post.hyper.signal_std**2 * math.exp(-0.5) / min(post.hyper.lengthscales)


def rkhs_norm_bound(L: float, post: GPPosterior) -> float:
    """Lemma 4: ‖f_i‖_k ≤ B_i = L_i / sqrt(2 ‖∂k_i/∂x‖_∞)."""
    return L / math.sqrt(2.0 * kernel_derivative_sup(post))


def beta_tilde_radicand(B: float, post: GPPosterior) -> float:
    """Lemma 5 radicand: B_i² − y_iᵀ (K_i + σ_f² I)⁻¹ y_i + N (inf, never OverflowError, when
    B² exceeds float64)."""
    return B * B - post.quad_y() + len(post.y)


def estimate_lipschitz(
    X: Array, Y: Array, noise_std: float | Sequence[float], block: int = 256
) -> Array:
    """Estimate L_i with |f_i(x) − f_i(x')| ≤ L_i sqrt(‖x − x'‖_∞) from data pairs.

    L̂_i = max over pairs of (|y_i − y_i'| − 4σ_f)₊ / sqrt(‖x − x'‖_∞): each difference is
    reduced by a 2σ_f noise allowance per point (``noise_std``: one σ_f, or one per output
    when it was learned per output). This is an empirical estimate (a sup over the
    sample, not over X), so the resulting β̃ is a heuristic, marked ``estimated`` in the
    certificate. ``Y`` is (N,) or (N, k); the pair distances are computed once for all
    outputs, ``block`` rows at a time (memory O(block · N · n), not O(N²)).
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    Y2 = Y[:, None] if Y.ndim == 1 else Y
    best = np.zeros(Y2.shape[1])
    noise = np.broadcast_to(np.asarray(noise_std, dtype=float), (Y2.shape[1],))
    for a in range(0, len(X), block):
        rows = slice(a, min(a + block, len(X)))
        d = np.max(np.abs(X[rows, None, :] - X[None, :, :]), axis=2)  # (b, N) ‖x − x'‖_∞
        ok = d > 0
        root = np.sqrt(np.where(ok, d, 1.0))
        for i in range(Y2.shape[1]):
            dy = np.maximum(np.abs(Y2[rows, i, None] - Y2[None, :, i]) - 4.0 * noise[i], 0.0)
            best[i] = max(best[i], float(np.max(np.where(ok, dy / root, 0.0))))
    return best[0] if Y.ndim == 1 else best


@dataclass(frozen=True)
class DeterministicBound:
    """The RKHS bound |f_i − μ_i| ≤ β̃_i σ_i of Lemma 5, or why it does not exist."""

    lipschitz: tuple[float, ...]
    lipschitz_source: str
    lipschitz_method: str | None
    rkhs_norm_bound: tuple[float, ...]
    radicand: tuple[float, ...]
    beta_tilde: tuple[float, ...] | None
    beta_tilde_sigma_bar: tuple[float, ...] | None
    error: str | None


ESTIMATE_METHOD = (
    "max over pairs of data points of (|y_i - y_i'| - 4 noise_std)_+ / sqrt(||x - x'||_inf); "
    "an empirical estimate from the sample, not a guaranteed constant"
)


def deterministic_bound(
    model: GPModel, sigma_bar_values: tuple[float, ...], lipschitz: tuple[float, ...] | None
) -> DeterministicBound:
    """Lemmas 4–5 for every output; L_i given, or estimated from the data when absent."""
    if lipschitz is None:
        first = model.outputs[0]
        Y = np.stack([o.y for o in model.outputs], axis=1)
        noise = [o.noise_std for o in model.outputs]  # per output (learned noise may differ)
        L = tuple(float(v) for v in estimate_lipschitz(first.X, Y, noise))
        source, method = "estimated", ESTIMATE_METHOD
    else:
        L, source, method = tuple(lipschitz), "given", None
    B = tuple(rkhs_norm_bound(Li, o) for Li, o in zip(L, model.outputs, strict=True))
    rad = tuple(beta_tilde_radicand(Bi, o) for Bi, o in zip(B, model.outputs, strict=True))
    bad = [i for i, r in enumerate(rad) if not r > 0]
    # an estimated L from two nearly equal inputs can be so large that B² overflows float64
    huge = [i for i, r in enumerate(rad) if r > 0 and not math.isfinite(r * sigma_bar_values[i])]
    if bad or huge:
        error = "; ".join(
            [
                f"output {i}: radicand B² − yᵀ(K + σ_f² I)⁻¹y + N = {rad[i]:.6g} ≤ 0, so "
                f"L = {L[i]:.6g} ({source}) is inconsistent with the data (Lemma 5); give a "
                "larger rkhs.lipschitz"
                for i in bad
            ]
            + [
                f"output {i}: B = {B[i]:.6g} from L = {L[i]:.6g} ({source}) is so large that B² "
                "(or β̃ σ̄) overflows float64 (the bound says nothing); give rkhs.lipschitz"
                for i in huge
            ]
        )
        shown = tuple(min(r, sys.float_info.max) for r in rad)  # JSON has no inf; see error
        return DeterministicBound(L, source, method, B, shown, None, None, error)
    bt = tuple(math.sqrt(r) for r in rad)  # Lemma 5
    return DeterministicBound(
        L,
        source,
        method,
        B,
        rad,
        bt,
        tuple(b * s for b, s in zip(bt, sigma_bar_values, strict=True)),
        None,
    )
