"""Derivatives of logged trajectories: ẋ estimated from sampled states (docs/method.md §1).

A log holds runs of samples (t_k, x_k, u_k). The GP needs pairs (x, y = ẋ − g u), so ẋ must be
estimated from x. Two estimators, both from scipy:

* **Savitzky–Golay** (``scipy.signal.savgol_filter``, ``deriv=1``, ``delta=dt``) on uniformly
  sampled pieces: the derivative at the centre of a least-squares polynomial of order p fitted
  to a window of w samples. Only window centres are kept: the first and last (w − 1)/2 samples
  of each piece are **trimmed** (the filter's ``interp`` edges fit one polynomial to the end
  window and evaluate it off-centre, where its error is several times larger).
* **Smoothing spline** (``scipy.interpolate.make_smoothing_spline``, λ given or chosen by its
  GCV default) for non-uniform sampling; its derivative at every sample is kept.

The default method is Savitzky–Golay when every piece is uniform (each step within
``UNIFORM_TOLERANCE`` of the piece's median step), else the spline. A step longer than
``GAP_FACTOR`` times the run's median step is a **gap**: the run is split there into pieces,
each estimated on its own (no window spans a gap). Pieces too short for the estimator are
dropped and recorded; a whole run too short is an error, as are unsorted, repeated or
non-finite samples (:func:`run_issues`).

The Savitzky–Golay window, when not given, follows a plug-in rule (:func:`plug_in_window`):
the window minimising the predicted mean squared error of the derivative, its variance from the
measurement noise (estimated from third differences) through the exact filter coefficients and
its bias from the leading Taylor term, whose derivative is estimated by a pilot filter.

By default one derivative per window is kept (``stride`` = the window): the windows of kept
samples then do not overlap, so their errors are independent for white measurement noise, as
the GP's noise model assumes. ``x`` is kept as measured at the kept samples.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.interpolate
import scipy.signal
from numpy.typing import NDArray

from certify.base.errors import ArgumentError

__all__ = [
    "DEFAULT_POLYORDER",
    "GAP_FACTOR",
    "MAX_AUTO_WINDOW",
    "MIN_SPLINE_SAMPLES",
    "UNIFORM_TOLERANCE",
    "DerivativeRecord",
    "DerivativeRule",
    "Drop",
    "Estimate",
    "Piece",
    "Run",
    "RunIssue",
    "WindowChoice",
    "bias_coefficient",
    "choose_method",
    "choose_window",
    "estimate",
    "is_uniform",
    "noise_std",
    "noise_std_of_differences",
    "pieces",
    "plug_in_window",
    "run_issues",
    "savgol_derivative",
    "smallest_window",
    "spline_derivative",
]

Array = NDArray[np.float64]
Method = Literal["savgol", "spline"]
Column = Literal["t", "x", "u"]

#: A piece is uniformly sampled when every step is within this fraction of its median step.
UNIFORM_TOLERANCE = 1e-3
#: A step longer than this many median steps of its run is a gap: the run is split there.
GAP_FACTOR = 5.0
#: Savitzky–Golay polynomial order when not given (the derivative's bias is then O(h² x''')).
DEFAULT_POLYORDER = 2
#: The largest window the plug-in rule considers.
MAX_AUTO_WINDOW = 201
#: make_smoothing_spline needs at least five samples.
MIN_SPLINE_SAMPLES = 5
#: Normal consistency of the median absolute deviation: σ = MAD / Φ⁻¹(3/4).
_MAD_TO_STD = 1.482602218505602


@dataclass(frozen=True, eq=False)
class Run:
    """One logged run: times t (L,), states x (L×n) and inputs u (L×m), rows aligned."""

    t: Array
    x: Array
    u: Array

    @classmethod
    def of(cls, t: Sequence[float], x: Sequence[Sequence[float]], u: Sequence[Sequence[float]]):
        return cls(np.asarray(t, dtype=float), np.asarray(x, dtype=float), np.asarray(u, float))

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class RunIssue:
    """A problem with run ``run`` (its index), at sample ``row`` (None: the run as a whole) of
    column ``column``; the spec names it in its own words (JSON field or CSV line)."""

    run: int
    row: int | None
    column: Column
    message: str


@dataclass(frozen=True)
class DerivativeRule:
    """``data.derivative`` as asked: None fields are chosen (see the module's rules)."""

    method: Method | None = None
    window: int | None = None
    polyorder: int | None = None
    lam: float | None = None
    stride: int | None = None

    def polyorder_used(self) -> int:
        return DEFAULT_POLYORDER if self.polyorder is None else self.polyorder


@dataclass(frozen=True)
class Piece:
    """Samples ``start:stop`` of run ``run``: a stretch without gaps."""

    run: int
    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class Drop:
    """Samples not used, for one reason: how many, and from how many runs."""

    reason: str
    rows: int
    runs: int


@dataclass(frozen=True)
class DerivativeRecord:
    """What was done: the certificate's record of the estimation (no arrays)."""

    method: Method
    method_source: Literal["given", "default"]
    rows: int  # samples in
    points: int  # samples used (pairs for the GP)
    runs: int
    pieces: int
    drops: tuple[Drop, ...]
    stride: int
    gap_factor: float
    # Savitzky–Golay
    window: tuple[int, ...] | None = None  # per state
    window_source: Literal["given", "plug-in"] | None = None
    polyorder: int | None = None
    dt: tuple[float, float] | None = None  # least and largest sample period of the pieces
    measurement_noise_std: tuple[float, ...] | None = None  # estimated, per state
    derivative_error_std: tuple[float, ...] | None = None  # predicted RMS error, per state
    # spline
    lam: float | None = None
    lam_source: Literal["given", "gcv"] | None = None


@dataclass(frozen=True, eq=False)
class Estimate:
    """Pairs for the GP: states x (N×n), estimated ẋ (N×n), inputs u (N×m); and the record."""

    x: Array
    xdot: Array
    u: Array
    record: DerivativeRecord


# --------------------------------------------------------------------------------------------
# Checks and pieces


def run_issues(runs: Sequence[Run], rule: DerivativeRule) -> list[RunIssue]:
    """Every problem of the runs, each naming its run and row: shapes, non-finite values,
    timestamps not strictly increasing, a run too short for the estimator, and (with
    ``method: "savgol"``) a piece that is not uniformly sampled."""
    issues: list[RunIssue] = []
    if not runs:
        return [RunIssue(0, None, "t", "no runs: give at least one trajectory")]
    n, m = _usual_width([r.x for r in runs]), _usual_width([r.u for r in runs])
    for i, run in enumerate(runs):
        issues.extend(_shape_issues(i, run, n, m))
    if issues:
        return issues
    for i, run in enumerate(runs):
        found = _value_issues(i, run)
        issues.extend(found)
        if not found:
            issues.extend(_length_issues(i, run, rule))
    return issues or _piece_issues(runs, rule)


def _usual_width(arrays: Sequence[Array]) -> int:
    """The most common row length over the runs (the first run's on a tie): the odd run out
    is the one named."""
    widths = [a.shape[1] if a.ndim == 2 else -1 for a in arrays]
    return max(dict.fromkeys(widths), key=widths.count)


def _shape_issues(i: int, run: Run, n: int, m: int) -> list[RunIssue]:
    out = []
    L = len(run.t)
    if run.t.ndim != 1:
        out.append(RunIssue(i, None, "t", "must be a list of numbers (the sample times)"))
    arrays: tuple[tuple[Column, Array, int], ...] = (("x", run.x, n), ("u", run.u, m))
    for column, a, width in arrays:
        if a.ndim != 2 or a.shape[1] == 0:
            out.append(RunIssue(i, None, column, "must be a list of rows of equal length ≥ 1"))
        elif a.shape[0] != L:
            out.append(RunIssue(i, None, column, f"has {a.shape[0]} rows, t has {L}"))
        elif a.shape[1] != width:
            what = "states" if column == "x" else "inputs"
            out.append(
                RunIssue(i, None, column, f"rows have {a.shape[1]} {what}, the other runs {width}")
            )
    return out


def _value_issues(i: int, run: Run) -> list[RunIssue]:
    arrays: tuple[tuple[Column, Array], ...] = (("t", run.t), ("x", run.x), ("u", run.u))
    for column, a in arrays:
        bad = ~np.isfinite(a) if a.ndim == 1 else ~np.isfinite(a).all(axis=1)
        if bad.any():
            r = int(np.argmax(bad))
            return [RunIssue(i, r, column, "NaN or inf; remove the row or give a finite value")]
    steps = np.diff(run.t)
    bad = steps <= 0
    if bad.any():
        r = int(np.argmax(bad)) + 1
        word = "repeats" if steps[r - 1] == 0 else "is before"
        return [
            RunIssue(
                i,
                r,
                "t",
                f"t = {run.t[r]:.17g} {word} the previous sample's t = {run.t[r - 1]:.17g}; the "
                "samples of a run must be in strictly increasing time",
            )
        ]
    return []


def _length_issues(i: int, run: Run, rule: DerivativeRule) -> list[RunIssue]:
    need = smallest_window(rule)
    if len(run) >= need:
        return []
    return [
        RunIssue(
            i,
            None,
            "t",
            f"has {len(run)} samples; the derivative estimate needs at least {need} per run "
            f"({_need_reason(rule)})",
        )
    ]


def smallest_window(rule: DerivativeRule) -> int:
    """The fewest samples a piece needs under ``rule`` (whatever method is chosen)."""
    if rule.method == "spline":
        return MIN_SPLINE_SAMPLES
    if rule.window is not None:
        return rule.window
    p = rule.polyorder_used()
    q = _bias_order(p)
    # the plug-in rule's pilot estimates the q-th derivative with a window of q + 2 samples
    return max(_odd_above(p), _odd_above(q) + 2, MIN_SPLINE_SAMPLES)


def _need_reason(rule: DerivativeRule) -> str:
    if rule.method == "spline":
        return "scipy's smoothing spline"
    if rule.window is not None:
        return f"the Savitzky–Golay window {rule.window}"
    return "the smallest window of the plug-in rule"


def pieces(runs: Sequence[Run], gap_factor: float = GAP_FACTOR) -> list[Piece]:
    """Each run split at its gaps: steps longer than ``gap_factor`` × its median step."""
    out = []
    for i, run in enumerate(runs):
        steps = np.diff(run.t)
        if len(steps) == 0:
            out.append(Piece(i, 0, len(run)))
            continue
        cuts = np.flatnonzero(steps > gap_factor * float(np.median(steps))) + 1
        bounds = [0, *cuts.tolist(), len(run)]
        out.extend(Piece(i, a, b) for a, b in itertools.pairwise(bounds))
    return out


def is_uniform(t: Array, tolerance: float = UNIFORM_TOLERANCE) -> bool:
    """Every step within ``tolerance`` × the median step of it (one sample: uniform)."""
    steps = np.diff(t)
    if len(steps) == 0:
        return True
    med = float(np.median(steps))
    return bool(np.max(np.abs(steps - med)) <= tolerance * med)


def _first_nonuniform_row(t: Array, tolerance: float = UNIFORM_TOLERANCE) -> int:
    steps = np.diff(t)
    med = float(np.median(steps))
    return int(np.argmax(np.abs(steps - med) > tolerance * med)) + 1


def choose_method(runs: Sequence[Run], parts: Sequence[Piece]) -> Method:
    """The default: Savitzky–Golay when every piece is uniformly sampled, else the spline."""
    ok = all(is_uniform(runs[p.run].t[p.start : p.stop]) for p in parts if len(p) > 1)
    return "savgol" if ok else "spline"


# --------------------------------------------------------------------------------------------
# The estimators


def savgol_derivative(x: Array, dt: float, window: int, polyorder: int) -> Array:
    """ẋ at the window centres of a uniformly sampled x (L×k or L): the L − w + 1 samples
    (w − 1)/2 … L − 1 − (w − 1)/2, where the filter's ``interp`` edge mode plays no part."""
    half = (window - 1) // 2
    d = scipy.signal.savgol_filter(x, window, polyorder, deriv=1, delta=dt, axis=0, mode="interp")
    return np.asarray(d[half : len(x) - half], dtype=float)


def spline_derivative(t: Array, x: Array, lam: float | None = None) -> Array:
    """ẋ at every sample: the derivative of a smoothing cubic spline per column of x (L×k);
    ``lam`` is its penalty λ, None = chosen by generalised cross-validation (GCV)."""
    out = np.empty_like(x, dtype=float)
    for j in range(x.shape[1]):
        spl = scipy.interpolate.make_smoothing_spline(t, x[:, j], lam=lam)
        out[:, j] = spl.derivative()(t)
    return out


def noise_std(x: Array) -> float:
    """Measurement noise σ of a uniformly sampled signal (:func:`noise_std_of_differences`)."""
    return noise_std_of_differences(np.diff(np.asarray(x, dtype=float), n=3))


def noise_std_of_differences(d3: Array) -> float:
    """σ from third differences: white noise gives them variance 20 σ² (binomial coefficients
    1, 3, 3, 1) while a smooth signal adds only x⁽³⁾ dt³; the median absolute deviation keeps
    rare large signal values out (normal consistency factor 1.4826)."""
    if len(d3) == 0:
        return 0.0
    mad = float(np.median(np.abs(d3 - np.median(d3))))
    return _MAD_TO_STD * mad / math.sqrt(20.0)


def _bias_order(polyorder: int) -> int:
    """The Taylor order q whose term is the leading bias of a centred SG first derivative:
    the smallest odd order above p (even terms cancel in a symmetric window)."""
    return polyorder + 1 if polyorder % 2 == 0 else polyorder + 2


def _odd_above(k: int) -> int:
    """The smallest odd integer > k."""
    return k + 1 if k % 2 == 0 else k + 2


def bias_coefficient(window: int, polyorder: int) -> float:
    """B with SG-derivative bias ≈ B x⁽q⁾ dt^(q−1): the filter applied to k^q / q! (dt = 1)."""
    q = _bias_order(polyorder)
    half = (window - 1) // 2
    c = scipy.signal.savgol_coeffs(window, polyorder, deriv=1, delta=1.0, use="dot")
    k = np.arange(-half, half + 1, dtype=float)
    return float(c @ k**q / math.factorial(q))


def _noise_gain(window: int, polyorder: int, deriv: int) -> float:
    """‖c‖² of the SG coefficients at dt = 1: white noise σ² becomes σ² ‖c‖² / dt^(2 deriv)."""
    c = scipy.signal.savgol_coeffs(window, polyorder, deriv=deriv, delta=1.0, use="dot")
    return float(c @ c)


@dataclass(frozen=True)
class _Signal:
    """One state's uniformly sampled pieces, as the plug-in rule needs them."""

    pieces: tuple[Array, ...]
    dts: tuple[float, ...]


def _pilot_mean_square(sig: _Signal, sigma: float, q: int, top: int) -> float:
    """Mean of (x⁽q⁾)² over the pieces, by a pilot SG filter of order q: the shortest odd
    window whose mean square exceeds twice the noise it carries (σ² ‖c‖² / dt^2q, exact), with
    that noise subtracted; 0 when no window up to ``top`` gets there (a signal that smooth
    gives the derivative no bias visible above the noise)."""
    w = _odd_above(q) + 2 if _odd_above(q) + 2 <= top else _odd_above(q)
    best = 0.0
    while w <= top:
        gain = _noise_gain(w, q, q)
        total, noise, count = 0.0, 0.0, 0
        for xs, dt in zip(sig.pieces, sig.dts, strict=True):
            if len(xs) < w:
                continue
            half = (w - 1) // 2
            d = scipy.signal.savgol_filter(xs, w, q, deriv=q, delta=dt, mode="interp")
            d = d[half : len(xs) - half]
            total += float(d @ d)
            noise += len(d) * sigma**2 * gain / dt ** (2 * q)
            count += len(d)
        if count == 0:
            break
        best = max(total - noise, 0.0) / count
        if total >= 2.0 * noise:
            return best
        w += 2
    return best


@dataclass(frozen=True)
class WindowChoice:
    """One state's Savitzky–Golay window and its error model: σ the measurement noise,
    A the mean of (x⁽q⁾)², and the predicted RMS error of ẋ (noise and bias) at the window."""

    window: int
    sigma: float
    mean_square: float
    rms_error: float


def _top_window(lengths: Sequence[int]) -> int:
    top = min(MAX_AUTO_WINDOW, min(lengths))
    return top if top % 2 == 1 else top - 1


def _mse(w: int, p: int, sigma: float, A: float, L: Array, dt: Array) -> float:
    """Predicted mean squared error of ẋ over the pieces (weights L, periods dt) at window w."""
    q = _bias_order(p)
    bias2 = A * bias_coefficient(w, p) ** 2 * dt ** (2 * q - 2)
    noise = sigma**2 * _noise_gain(w, p, 1) / dt**2
    return float(np.sum(L * (bias2 + noise)) / np.sum(L))


def choose_window(
    sig_pieces: Sequence[Array], dts: Sequence[float], polyorder: int, window: int | None = None
) -> WindowChoice:
    """The plug-in rule: the SG window minimising the predicted mean squared error of ẋ over
    one state's pieces (or the given ``window``, with its predicted error).

    For a window w the error at a centre is bias + noise: bias ≈ B_w x⁽q⁾ dt^(q−1)
    (:func:`bias_coefficient`, q the leading odd order above p) and noise variance
    σ² ‖c_w‖² / dt² (the exact filter coefficients). Averaged over the samples of every piece,
    MSE(w) = Σ L [A B_w² dt^(2q−2) + σ² ‖c_w‖² / dt²] / Σ L with σ from the pooled third
    differences (:func:`noise_std_of_differences`) and A the mean of (x⁽q⁾)² from a pilot
    filter; w runs over the odd windows above p up to ``MAX_AUTO_WINDOW`` and the shortest piece.
    """
    p = polyorder
    lengths = [len(s) for s in sig_pieces]
    top, low = _top_window(lengths), _odd_above(p)
    if top < low:
        raise ArgumentError(f"pieces of {min(lengths)} samples are too short for order {p}")
    d3 = np.concatenate([np.diff(s, n=3) for s in sig_pieces if len(s) > 3] or [np.zeros(0)])
    sigma = noise_std_of_differences(d3)
    A = _pilot_mean_square(_Signal(tuple(sig_pieces), tuple(dts)), sigma, _bias_order(p), top)
    L, dt = np.asarray(lengths, dtype=float), np.asarray(dts, dtype=float)
    if window is not None:
        return WindowChoice(window, sigma, A, math.sqrt(_mse(window, p, sigma, A, L, dt)))
    best_w, best = low, math.inf
    for w in range(low, top + 1, 2):
        mse = _mse(w, p, sigma, A, L, dt)
        if mse < best * (1 - 1e-12):
            best_w, best = w, mse
    return WindowChoice(best_w, sigma, A, math.sqrt(best))


def plug_in_window(sig_pieces: Sequence[Array], dts: Sequence[float], polyorder: int) -> int:
    """The window of :func:`choose_window`'s plug-in rule."""
    return choose_window(sig_pieces, dts, polyorder).window


# --------------------------------------------------------------------------------------------
# The whole log


def _piece_issues(runs: Sequence[Run], rule: DerivativeRule) -> list[RunIssue]:
    """With ``method: "savgol"``: every piece uniformly sampled; every run keeps a piece."""
    issues: list[RunIssue] = []
    need = smallest_window(rule)
    parts = pieces(runs)
    for i in range(len(runs)):
        mine = [p for p in parts if p.run == i]
        if max(len(p) for p in mine) < need:
            where = ", ".join(str(p.start) for p in mine[1:])
            issues.append(
                RunIssue(
                    i,
                    None,
                    "t",
                    f"no stretch between gaps (steps > {GAP_FACTOR:g} × the median step; new "
                    f"stretches start at rows {where}) has the {need} samples the derivative "
                    f"estimate needs ({_need_reason(rule)})",
                )
            )
            continue
        if rule.method != "savgol":
            continue
        for p in mine:
            t = runs[i].t[p.start : p.stop]
            if len(p) >= need and not is_uniform(t):
                r = p.start + _first_nonuniform_row(t)
                step, med = t[r - p.start] - t[r - p.start - 1], float(np.median(np.diff(t)))
                issues.append(
                    RunIssue(
                        i,
                        r,
                        "t",
                        f"the step {step:.6g} differs from the median step {med:.6g} by more "
                        f"than {UNIFORM_TOLERANCE:g} of it: Savitzky–Golay needs uniform "
                        'sampling; use "method": "spline" (or leave the method out)',
                    )
                )
                break
    return issues


def estimate(runs: Sequence[Run], rule: DerivativeRule) -> Estimate:
    """ẋ at the kept samples of every run, and the record of what was done.

    The runs must have passed :func:`run_issues` (an :class:`ArgumentError` otherwise)."""
    if run_issues(runs, rule):
        raise ArgumentError("estimate: the runs have issues; check them with run_issues first")
    parts = pieces(runs)
    method: Method = rule.method or choose_method(runs, parts)
    need = smallest_window(DerivativeRule(method, rule.window, rule.polyorder))
    kept = [p for p in parts if len(p) >= need]
    short = [p for p in parts if len(p) < need]
    drops = []
    if short:
        drops.append(
            Drop(
                f"a stretch between gaps (steps > {GAP_FACTOR:g} × the run's median step) "
                f"shorter than the {need} samples the estimate needs",
                sum(len(p) for p in short),
                len({p.run for p in short}),
            )
        )
    if method == "savgol":
        return _savgol(runs, rule, kept, drops, parts)
    return _spline(runs, rule, kept, drops, parts)


def _common(runs: Sequence[Run], parts: Sequence[Piece], rule: DerivativeRule) -> dict:
    return {
        "method_source": "given" if rule.method is not None else "default",
        "rows": sum(len(r) for r in runs),
        "runs": len(runs),
        "pieces": len(parts),
        "gap_factor": GAP_FACTOR,
    }


def _savgol(
    runs: Sequence[Run],
    rule: DerivativeRule,
    kept: Sequence[Piece],
    drops: list[Drop],
    parts: Sequence[Piece],
) -> Estimate:
    p = rule.polyorder_used()
    n = runs[0].x.shape[1]
    xs = [runs[c.run].x[c.start : c.stop] for c in kept]
    dts = [float((runs[c.run].t[c.stop - 1] - runs[c.run].t[c.start]) / (len(c) - 1)) for c in kept]
    choices = [choose_window([x[:, j] for x in xs], dts, p, rule.window) for j in range(n)]
    windows = tuple(c.window for c in choices)
    H = (max(windows) - 1) // 2
    stride = rule.stride if rule.stride is not None else max(windows)
    out_x, out_d, out_u = [], [], []
    trimmed = thinned = 0
    for c, x, dt in zip(kept, xs, dts, strict=True):
        d = np.empty((len(c) - 2 * H, n))
        for j, w in enumerate(windows):
            off = H - (w - 1) // 2
            d[:, j] = savgol_derivative(x[:, j], dt, w, p)[off : len(d) + off]
        take = np.arange(0, len(d), stride)
        trimmed += 2 * H
        thinned += len(d) - len(take)
        out_x.append(x[H : len(c) - H][take])
        out_d.append(d[take])
        out_u.append(runs[c.run].u[c.start + H : c.stop - H][take])
    if trimmed:
        drops.append(
            Drop(
                f"edges: {H} samples (half the window) at each end of each stretch, where no "
                "centred window fits",
                trimmed,
                len({c.run for c in kept}),
            )
        )
    if thinned:
        drops.append(
            Drop(
                f"stride: one derivative kept per {stride} samples"
                + (" (windows of kept samples do not overlap)" if stride >= max(windows) else ""),
                thinned,
                len({c.run for c in kept}),
            )
        )
    record = DerivativeRecord(
        method="savgol",
        points=sum(len(a) for a in out_x),
        drops=tuple(drops),
        stride=stride,
        window=windows,
        window_source="given" if rule.window is not None else "plug-in",
        polyorder=p,
        dt=(min(dts), max(dts)),
        measurement_noise_std=tuple(c.sigma for c in choices),
        derivative_error_std=tuple(c.rms_error for c in choices),
        **_common(runs, parts, rule),
    )
    return Estimate(_stack(out_x), _stack(out_d), _stack(out_u), record)


def _spline(
    runs: Sequence[Run],
    rule: DerivativeRule,
    kept: Sequence[Piece],
    drops: list[Drop],
    parts: Sequence[Piece],
) -> Estimate:
    stride = rule.stride if rule.stride is not None else 1
    out_x, out_d, out_u = [], [], []
    thinned = 0
    for c in kept:
        run = runs[c.run]
        t, x = run.t[c.start : c.stop], run.x[c.start : c.stop]
        d = spline_derivative(t, x, rule.lam)
        take = np.arange(0, len(c), stride)
        thinned += len(c) - len(take)
        out_x.append(x[take])
        out_d.append(d[take])
        out_u.append(run.u[c.start : c.stop][take])
    if thinned:
        drops.append(Drop(f"stride: one derivative kept per {stride} samples", thinned, len(runs)))
    record = DerivativeRecord(
        method="spline",
        points=sum(len(a) for a in out_x),
        drops=tuple(drops),
        stride=stride,
        lam=rule.lam,
        lam_source="given" if rule.lam is not None else "gcv",
        **_common(runs, parts, rule),
    )
    return Estimate(_stack(out_x), _stack(out_d), _stack(out_u), record)


def _stack(parts: Sequence[Array]) -> Array:
    return np.ascontiguousarray(np.concatenate(parts, axis=0), dtype=float)
