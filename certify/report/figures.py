"""The report's figures as SVG, regenerated from a certificate's predicate alone.

The `model` section rebuilds μ and σ exactly and the `controller` section the funnel parameters
(:func:`certify.statement.certificate.controller_from_predicate`); with them:

* Fig. 1–3 are the figures of :mod:`certify.report.plots` (the same code as ``certify plot``), drawn
  from a fresh closed-loop simulation of the rebuilt controller;
* the probability curve re-samples the posterior on the certificate's grid with the
  certificate's seed (:func:`certify.bounds.montecarlo.sample_sup_statistics`). Up to
  :data:`RESAMPLE_LIMIT` realizations this repeats the certified run, so its count can be
  compared with the certificate's; above, the first ``RESAMPLE_LIMIT`` realizations of the
  same streams draw the curve, and only the certificate's own interval is the certified point.
* for a "box" certificate, Fig. 4 marks the certificate's box lower end (Kac–Rice) and its
  grid-only interval at the certified β. On request (``box_curve``, ``certify report
  --box-curve``) the box lower end is recomputed from the model section
  (:func:`certify.bounds.kacrice.box_bound` with the certificate's t-grid start and cells per axis,
  as
  the pipeline ran it, so it repeats the certified value, which the report checks) and drawn
  as a curve over β; that costs about what the certification's box bound cost
  (``benchmarks/report.py``). Only its value at the certified β is certified.

Every figure carries a text alternative with its key numbers (for screen readers and for
anyone reading the report without images).
"""

from __future__ import annotations

import contextlib
import re
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import ArrayLike, NDArray

from certify.bounds import faces, kacrice
from certify.bounds.montecarlo import CHUNK, sample_sup_statistics
from certify.bounds.stats import ConfidenceInterval, round_outward
from certify.control.funnel import Controller
from certify.control.simulate import ValidationResult, validate
from certify.model.gp import GPModel
from certify.report import plots
from certify.statement.certificate import controller_from_predicate

Array = NDArray[np.float64]

#: Realizations drawn again for the probability curve (a multiple of the sampler's chunk).
RESAMPLE_LIMIT = 32 * CHUNK
#: Random start states of X_a simulated for Fig. 2–3 (besides the corners and the centre).
RANDOM_STARTS = 8
#: Resolution of the model surfaces of Fig. 1 (points per axis).
MODEL_RESOLUTION = 31
_METADATA = re.compile(rb"<metadata>.*?</metadata>\s*", re.DOTALL)
#: pyplot and rcParams are process-global: one report draws at a time (the service renders
#: reports in its thread pool).
_DRAWING = threading.Lock()


@dataclass(frozen=True)
class Figure:
    """One figure of the report: ``svg`` is a complete SVG document (UTF-8 bytes)."""

    key: str
    title: str
    alt: str
    svg: bytes


@dataclass(frozen=True)
class Resample:
    """The re-sampled Monte-Carlo run behind the probability curve."""

    realizations: int
    successes: int
    certified_realizations: int
    certified_successes: int

    @property
    def repeats_certified_run(self) -> bool:
        """Whether every realization of the certificate was drawn again."""
        return self.realizations == self.certified_realizations


@dataclass(frozen=True, eq=False)
class BoxCurve:
    """The Kac–Rice box lower end recomputed from the model section (not a certified curve).

    ``bound`` evaluates Π_i max(0, 1 − 2 B_i(β_i)) at any β; it is exact from the t-grid start
    ``t_from`` on and a valid, looser bound below. ``certified`` is the certificate's own
    Kac–Rice value at its β (``lower_bound.candidates.kac_rice``), ``recomputed`` this one.
    """

    bound: kacrice.BoxBound
    beta: tuple[float, ...]
    t_from: tuple[float, ...]
    certified: float | None
    recomputed: float
    seconds: float

    @property
    def repeats_certified_value(self) -> bool:
        return self.certified is not None and abs(self.recomputed - self.certified) <= 1e-9


@dataclass(frozen=True)
class ReportFigures:
    figures: tuple[Figure, ...]
    resample: Resample | None
    validation: ValidationResult
    box_curve: BoxCurve | None = None


def svg_rc() -> contextlib.AbstractContextManager[Any]:
    """Fixed SVG ids and no date: the same certificate gives the same bytes."""
    return matplotlib.rc_context({"svg.hashsalt": "funnel-certify-report", "svg.fonttype": "path"})


def _box(rows: ArrayLike) -> str:
    rows = np.asarray(rows, dtype=float)
    return " × ".join(f"[{lo:g}, {hi:g}]" for lo, hi in rows)


def _read_svg(path: Path) -> bytes:
    # the metadata block holds a date and a URL; neither belongs in a self-contained report
    return _METADATA.sub(b"", path.read_bytes())


def _pair_label(pair: tuple[int, int], n: int) -> str:
    return "" if n <= 2 else f" (x{pair[0] + 1}, x{pair[1] + 1})"


def model_figures(controller: Controller, state: Array, out: Path) -> list[Figure]:
    """Fig. 1: μ_i over the plane(s) of X, coloured by max_i σ_i (from the model alone)."""
    n = controller.params.n
    paths = plots.figure_model(
        out / "fig1_model.svg",
        controller.model,
        state,
        at=controller.params.eta,
        resolution=MODEL_RESOLUTION,
    )
    figures = []
    for pair, path in zip(plots.slice_pairs(n), paths, strict=True):
        _A, _B, X = plots.slice_grid(state, pair, controller.params.eta, MODEL_RESOLUTION)
        mu, sigma = controller.model.mean_std(X)
        smax = sigma.max(axis=1)
        ranges = "; ".join(
            f"μ{i + 1} from {mu[:, i].min():.3g} to {mu[:, i].max():.3g}" for i in range(n)
        )
        figures.append(
            Figure(
                key="model",
                title=f"Fig. 1 — GP mean μ over X{_pair_label(pair, n)}, coloured by max σ",
                alt=(
                    f"Surfaces of the GP mean of each output over X = {_box(state)}"
                    f"{_pair_label(pair, n)}: "
                    f"{ranges}; the colour is max_i σ_i(x), from {smax.min():.3g} to "
                    f"{smax.max():.3g}."
                ),
                svg=_read_svg(path),
            )
        )
    return figures


def closed_loop_figures(
    controller: Controller, run: ValidationResult, state: Array, out: Path
) -> list[Figure]:
    """Fig. 2 (trajectories in the plane with X_a, X_b) and Fig. 3 (each state in its funnel)."""
    p = controller.params
    n = p.n
    runs = run.trajectories
    reached = sum(1 for r in runs if r.reached)
    kept = sum(1 for r in runs if r.stayed_in_funnel)
    last = max((r.entry_time for r in runs if r.entry_time is not None), default=float("nan"))
    counts = (
        f"{len(runs)} simulated trajectories ({', '.join(sorted({r.plant for r in runs}))} "
        f"plant) from X_a = {_box(p.initial)}: {reached} reach X_b = {_box(p.target)} "
        f"(the last at t = {last:.3g} s), {kept} stay inside the funnel"
    )
    figures = []
    paths = plots.figure_trajectories(out / "fig2_trajectories.svg", runs, p, state)
    for pair, path in zip(plots.slice_pairs(n), paths, strict=True):
        figures.append(
            Figure(
                key="trajectories",
                title=f"Fig. 2 — closed-loop trajectories{_pair_label(pair, n)}",
                alt=f"Trajectories in the plane{_pair_label(pair, n)}: {counts}; η = "
                f"({', '.join(f'{v:.4g}' for v in p.eta)}).",
                svg=_read_svg(path),
            )
        )
    (path,) = plots.figure_funnel(out / "fig3_funnel.svg", runs, p)
    figures.append(
        Figure(
            key="funnel",
            title="Fig. 3 — each state inside its funnel",
            alt=(
                f"Each state x_i(t) against the funnel bounds η_i − c_i ρ_i(t) and "
                f"η_i + d_i ρ_i(t): {counts}. The funnel lies inside X_b from the reach time "
                f"T = {p.reach_time:.4g} s."
            ),
            svg=_read_svg(path),
        )
    )
    return figures


def _joint_curve(T: Array, beta: Array, scales: Array) -> tuple[Array, Array]:
    """Empirical P(max_x |g_i| ≤ s β_i for all i) and per output, for every scale s."""
    ok = T[None, :, :] <= scales[:, None, None] * beta[None, None, :]
    return ok.mean(axis=1), ok.all(axis=2).mean(axis=1)


def _complement_bar(a: Any, x: float, lo: float, hi: float, floor: float, color: str) -> None:
    """The interval [lo, hi] of P drawn as [1 − hi, 1 − lo] on the log axis (ends floored)."""
    ys = [max(1.0 - hi, 0.5 * floor), max(1.0 - lo, 0.5 * floor)]
    a.plot([x, x], ys, color=color, lw=3, solid_capstyle="butt")
    a.plot([x, x], ys, color=color, ls="none", marker="_", ms=10)


def probability_figure(
    T: Array,
    pb: Mapping[str, Any],
    resample: Resample,
    out: Path,
    box: BoxCurve | None = None,
) -> Figure:
    """Empirical P(E_grid(s β)) against the scale s of the certified β, the certified interval
    marked; for a "box" certificate also the grid-only interval and the recomputed Kac–Rice box
    lower end."""
    beta = np.asarray(pb["beta"], dtype=float)
    lo, hi = (float(v) for v in pb["interval"])
    grid_iv = pb.get("grid_interval") if box is not None else None
    common = bool(np.allclose(beta, beta[0]))
    top = max(1.6, 1.05 * float((T / beta[None, :]).max()))
    scales = np.linspace(0.0, top, 240)
    per, joint = _joint_curve(T, beta, scales)
    x = scales * beta[0] if common else scales
    x_cert = beta[0] if common else 1.0
    S = T.shape[0]
    floor = 0.5 / S
    fig, (ax, lx) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i in range(T.shape[1]):
        ax.plot(x, per[:, i], lw=1.1, color=f"C{i}", label=f"grid, output {i + 1} alone")
        lx.semilogy(x, np.maximum(1 - per[:, i], floor), lw=1.1, color=f"C{i}")
    ax.plot(x, joint, "k-", lw=2, label="grid, all outputs (re-sampled)")
    lx.semilogy(x, np.maximum(1 - joint, floor), "k-", lw=2)
    box_text = "" if box is None else _box_curve(ax, lx, box, beta, common, top)
    if grid_iv is not None:
        glo, ghi = (float(v) for v in grid_iv)
        xg = x_cert - 0.015 * float(x[-1] - x[0])  # just left of the certified bar
        ax.errorbar([xg], [(glo + ghi) / 2], yerr=[[(ghi - glo) / 2]], fmt="none",
                    ecolor="0.45", elinewidth=3, capsize=4, label="grid-only interval")  # fmt: skip
        _complement_bar(lx, xg, glo, ghi, floor, color="0.45")
    shown = round_outward(ConfidenceInterval(lo, hi), 4)  # a bound is never rounded inward
    where = "on the box" if grid_iv is not None else "on the grid"
    label = f"certified {where}: [{shown.lo:.4f}, {shown.hi:.4f}]"
    ax.errorbar([x_cert], [(lo + hi) / 2], yerr=[[(hi - lo) / 2]], fmt="none", ecolor="tab:red",
                elinewidth=3, capsize=5, label=label)  # fmt: skip
    ax.plot([x_cert], [lo], marker="^", color="tab:red", ms=8, ls="none",
            label="box lower end (Kac–Rice)" if grid_iv is not None else None)  # fmt: skip
    _complement_bar(lx, x_cert, lo, hi, floor, color="tab:red")
    lx.plot([x_cert], [max(1 - lo, floor)], marker="v", color="tab:red", ms=8, ls="none")
    lx.set_ylim(bottom=0.5 * floor)
    for a in (ax, lx):
        a.axvline(x_cert, color="tab:red", ls=":", lw=1)
        a.grid(alpha=0.3)
        a.set_xlabel(r"common $\beta$" if common else r"scale $s$ of the certified $\beta$")
    ax.set_ylabel(r"$P(E(\beta))$")
    lx.set_ylabel(r"$1 - P$ (floor $1/(2S)$)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7.5, loc="lower right")
    fig.suptitle(
        f"grid: re-sampled posterior, S = {S} realizations on the certificate's grid"
        + ("; box: Kac–Rice lower end from the model" if box is not None else ""),
        fontsize=10,
    )
    path = out / "fig4_probability.svg"
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return Figure(
        key="probability",
        title="Fig. 4 — probability of the event E(β) against β",
        alt=_probability_alt(beta, lo, hi, grid_iv, common, x_cert, resample, S, box_text),
        svg=_read_svg(path),
    )


def _box_curve(ax: Any, lx: Any, box: BoxCurve, beta: Array, common: bool, top: float) -> str:
    """The recomputed Kac–Rice box lower end on both panels; the words that describe it."""
    # exact from the t-grid start on (below it the bound is valid but loose: not drawn)
    s_from = max(t / b for t, b in zip(box.t_from, beta, strict=True))
    s_box = np.linspace(s_from, top, 160)
    p_box = np.array([box.bound.lower(s * beta) for s in s_box])
    x_box = s_box * beta[0] if common else s_box
    ax.plot(x_box, p_box, color="tab:purple", ls="--", lw=1.6,
            label="box lower end (Kac–Rice, recomputed)")  # fmt: skip
    # not floored: the bound is no sample, it may fall below 1/(2S) (the axis cuts it)
    lx.semilogy(x_box, 1 - p_box, color="tab:purple", ls="--", lw=1.6)
    return (
        f" The dashed curve is the Kac–Rice box lower end recomputed from the model section "
        f"for β from {s_from * beta[0] if common else s_from:.3g} on; at the certified β it "
        f"is {box.recomputed:.6f}"
        + (f" (the certificate: {box.certified:.6f})." if box.certified is not None else ".")
    )


def _probability_alt(
    beta: Array,
    lo: float,
    hi: float,
    grid_iv: Any,
    common: bool,
    x_cert: float,
    resample: Resample,
    S: int,
    box_text: str,
) -> str:
    """The text alternative of Fig. 4."""
    betas = ", ".join(f"{b:.4g}" for b in beta)
    full = round_outward(ConfidenceInterval(lo, hi), 6)
    certified = f"[{full.lo:.6f}, {full.hi:.6f}]"
    grid_words = ""
    if grid_iv is not None:
        g = round_outward(ConfidenceInterval(*(float(v) for v in grid_iv)), 6)
        grid_words = f" beside the grid-only interval [{g.lo:.6f}, {g.hi:.6f}]"
    return (
        f"Empirical probability that |f_i − μ_i| ≤ β_i σ_i on the grid for all outputs, "
        f"against {'the common β' if common else 'a scale s of the certified β'}, from "
        f"{resample.successes} of {S} re-sampled realizations at the certified β = ({betas}); "
        f"the certificate's interval {certified} is marked at "
        f"{'β' if common else 's'} = {x_cert:.4g}{grid_words}.{box_text}"
    )


def resample_sup_statistics(
    model: GPModel, pb: Mapping[str, Any], state: Array, limit: int = RESAMPLE_LIMIT
) -> tuple[Array, Resample]:
    """max_x |g_i| for min(S, limit) realizations with the certificate's grid, seed and dtype."""
    S = int(pb["realizations"])
    drawn = min(S, limit)
    dtype = str(pb.get("sampler", {}).get("dtype", "float32"))
    mc = sample_sup_statistics(
        model, state, list(pb["grid"]), drawn, int(pb["seed"]), n_jobs=1, dtype=dtype
    )
    T = np.asarray(mc.T, dtype=float)
    beta = np.asarray(pb["beta"], dtype=float)
    k = int(np.count_nonzero((T <= beta[None, :]).all(axis=1)))
    return T, Resample(drawn, k, S, int(pb["successes"]))


def box_lower_curve(model: GPModel, pb: Mapping[str, Any], state: Array) -> BoxCurve | None:
    """The Kac–Rice box lower end of a "box" certificate, recomputed from its model with the
    certificate's own t-grid start and cells per axis (None for a "grid" one)."""
    lb = pb.get("lower_bound")
    if pb.get("domain") != "box" or not isinstance(lb, Mapping):
        return None
    rows = lb["kac_rice"]
    n = len(model.outputs)
    if len(rows) != n:
        raise ValueError(f"lower_bound.kac_rice: {len(rows)} entries for {n} outputs")
    starts = {float(row["t_grid"]["from"]) for row in rows}
    cells_seen = {tuple(sorted(row["cells_per_axis"].items())) for row in rows}
    if len(starts) != 1 or len(cells_seen) != 1:
        raise ValueError(
            "lower_bound.kac_rice: the outputs record different t-grids or cells, which the "
            "pipeline never writes; the box curve is not recomputed"
        )
    (start,), (cells,) = starts, cells_seen
    t0 = time.perf_counter()
    # as the pipeline: every output a task with one BLAS thread; half a step above the recorded
    # start, which t_grid() floors back onto the same node
    bound = kacrice.box_bound(
        model, state, start + faces.T_STEP / 2, cells={int(k): int(v) for k, v in cells}
    )
    beta = tuple(float(b) for b in pb["beta"])
    certified = lb.get("candidates", {}).get("kac_rice")
    return BoxCurve(
        bound=bound,
        beta=beta,
        t_from=tuple(float(o.t[0]) for o in bound.outputs),
        certified=float(certified) if certified is not None else None,
        recomputed=bound.lower(beta),
        seconds=time.perf_counter() - t0,
    )


def calibration_figures(predicate: Mapping[str, Any], out: Path) -> list[Figure]:
    """The QQ plot of the held-out standardized residuals (none without ``calibration``)."""
    from certify.report.calibration_part import figure_qq

    c = predicate.get("calibration")
    if not isinstance(c, Mapping):
        return []
    path = figure_qq(out / "fig_calibration_qq.svg", c)
    return [
        Figure(
            key="calibration",
            title="QQ plot — held-out standardized residuals",
            alt="Quantiles of z = (y − μ)/√(σ² + σ_n²) at the held-out rows against the "
            "standard normal's, per output; on the dashed line z is N(0, 1).",
            svg=_read_svg(path),
        )
    ]


def report_figures(
    predicate: Mapping[str, Any],
    *,
    resample_limit: int = RESAMPLE_LIMIT,
    random_starts: int = RANDOM_STARTS,
    box_curve: bool = False,
) -> ReportFigures:
    """Every figure of the report, from the predicate's `model`, `controller` and `sets`.

    ``box_curve``: recompute the Kac–Rice box lower end of a "box" certificate over β for
    Fig. 4 (about as long as the certification's own box bound, seconds to tens of seconds:
    off by default, when Fig. 4 marks the certificate's box lower end at the certified β only).
    """
    controller = controller_from_predicate(predicate)
    model = controller.model
    if not isinstance(model, GPModel):  # controller_from_predicate rebuilds the GP itself
        raise TypeError(f"the controller's model is a {type(model).__name__}, not a GPModel")
    sets = predicate["sets"]
    state = np.asarray(sets["state"], dtype=float)
    run = validate(
        controller,
        controller.model,
        initial=np.asarray(sets["initial"], dtype=float),
        target=np.asarray(sets["target"], dtype=float),
        k=random_starts,
        seed=0,
    )
    pb = predicate["probabilistic_bound"]
    with _DRAWING, svg_rc(), tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        figures = model_figures(controller, state, out)
        figures += closed_loop_figures(controller, run, state, out)
        T, resample = resample_sup_statistics(model, pb, state, resample_limit)
        curve = box_lower_curve(model, pb, state) if box_curve else None
        figures.append(probability_figure(T, pb, resample, out, curve))
        figures += calibration_figures(predicate, out)
    return ReportFigures(tuple(figures), resample, run, curve)
