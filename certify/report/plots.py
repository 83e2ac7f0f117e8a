"""Figures of the paper, as PNG files (matplotlib, Agg backend).

* Fig. 1 — :func:`figure_model`: each true f_i and GP mean μ_i over a 2-D slice of X, the GP
  surfaces coloured by max_i σ_i(x).
* Fig. 2 — :func:`figure_trajectories`: closed-loop trajectories in a coordinate plane, with X_a,
  X_b and the limit funnel η + [−c ρ∞, d ρ∞] drawn.
* Fig. 3 — :func:`figure_funnel`: each x_i(t) between the funnel's bounds η_i − c_i ρ_i(t) (dashed)
  and η_i + d_i ρ_i(t) (solid).
* :func:`figure_probability`: empirical P(max_x |g_i(x)| ≤ β) against a common β, per dimension
  and jointly, from the Monte-Carlo sup statistics.

For n > 2, Fig. 1 and Fig. 2 are drawn for the coordinate planes (x_i, x_{i+1}); Fig. 1 fixes the
other coordinates at η (or at the centre of X). Every function returns the paths it wrote.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import cm
from matplotlib.colors import Normalize
from matplotlib.patches import Rectangle
from numpy.typing import ArrayLike, NDArray

from certify.control.funnel import FunnelParameters, Model
from certify.control.simulate import Trajectory

Array = NDArray[np.float64]
Drift = Callable[[Array], Array]

DPI = 130
PLANT_STYLE = {
    "truth": {"color": "tab:blue", "ls": "-"},
    "mean": {"color": "tab:green", "ls": "-"},
    "adversarial": {"color": "tab:orange", "ls": "--"},
}


def slice_pairs(n: int) -> list[tuple[int, int]]:
    """The coordinate planes drawn: (0, 1) for n ≤ 2, else (i, i + 1) for every i."""
    return [(0, 1)] if n <= 2 else [(i, i + 1) for i in range(n - 1)]


def _suffix(path: Path, pair: tuple[int, int], n: int) -> Path:
    if n <= 2:
        return path
    return path.with_name(f"{path.stem}_x{pair[0] + 1}x{pair[1] + 1}{path.suffix}")


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def slice_grid(
    state: Array, pair: tuple[int, int], at: Array, resolution: int
) -> tuple[Array, Array, Array]:
    """Grid of the plane ``pair`` of X with the other coordinates fixed at ``at``: (A, B, X)."""
    i, j = pair
    a = np.linspace(state[i, 0], state[i, 1], resolution)
    b = np.linspace(state[j, 0], state[j, 1], resolution)
    A, B = np.meshgrid(a, b)
    X = np.tile(np.asarray(at, dtype=float), (A.size, 1))
    X[:, i], X[:, j] = A.ravel(), B.ravel()
    return A, B, X


def figure_model(
    path: str | Path,
    model: Model,
    state: ArrayLike,
    *,
    truth: Drift | None = None,
    at: ArrayLike | None = None,
    resolution: int = 41,
) -> list[Path]:
    """Fig. 1: f_i (if known) and μ_i over X; the GP surfaces' colour is max_i σ_i(x)."""
    S = np.asarray(state, dtype=float)
    n = len(S)
    centre = S.mean(axis=1) if at is None else np.asarray(at, dtype=float)
    out = []
    for pair in slice_pairs(n):
        A, B, X = slice_grid(S, pair, centre, resolution)
        mu, sigma = model.mean_std(X)
        smax = np.max(sigma, axis=1).reshape(A.shape)
        F = truth(X) if truth is not None else None
        cols = 2 if F is not None else 1
        fig = plt.figure(figsize=(5.2 * cols, 4.2 * n))
        norm = Normalize(vmin=float(smax.min()), vmax=float(max(smax.max(), smax.min() + 1e-12)))
        lab = [f"$x_{pair[0] + 1}$", f"$x_{pair[1] + 1}$"]
        for i in range(n):
            panels: list[tuple[str, Array, Array | None]] = []
            if F is not None:
                panels.append((f"(a) original $f_{i + 1}(x)$", F[:, i].reshape(A.shape), None))
            panels.append(
                (
                    f"({'b' if F is not None else 'a'}) GP mean $\\mu_{i + 1}(x)$",
                    mu[:, i].reshape(A.shape),
                    smax,
                )
            )
            for k, (title, Z, colour) in enumerate(panels):
                ax = fig.add_subplot(n, cols, i * cols + k + 1, projection="3d")
                if colour is None:
                    ax.plot_surface(A, B, Z, cmap="viridis", linewidth=0, antialiased=True)
                else:
                    ax.plot_surface(
                        A,
                        B,
                        Z,
                        facecolors=cm.jet(norm(colour)),
                        linewidth=0,
                        antialiased=True,
                        shade=False,
                    )
                ax.set_xlabel(lab[0])
                ax.set_ylabel(lab[1])
                ax.set_title(title, fontsize=10)
                ax.view_init(elev=25, azim=-60)
        mappable = cm.ScalarMappable(norm=norm, cmap="jet")
        fig.colorbar(mappable, ax=fig.axes, shrink=0.6, pad=0.08, label=r"$\max_i \sigma_i(x)$")
        if n > 2:
            fixed = ", ".join(f"$x_{k + 1}$ = {centre[k]:.3g}" for k in range(n) if k not in pair)
            fig.suptitle(f"slice at {fixed}", fontsize=10)
        out.append(_save(fig, _suffix(Path(path), pair, n)))
    return out


def _rect(ax: Any, box: Array, pair: tuple[int, int], **kw: Any) -> None:
    i, j = pair
    ax.add_patch(
        Rectangle((box[i, 0], box[j, 0]), box[i, 1] - box[i, 0], box[j, 1] - box[j, 0], **kw)
    )


def figure_trajectories(
    path: str | Path,
    trajectories: Sequence[Trajectory],
    params: FunnelParameters,
    state: ArrayLike,
) -> list[Path]:
    """Fig. 2: trajectories in the plane(s), X_a and X_b drawn, limit funnel dashed."""
    S = np.asarray(state, dtype=float)
    n = len(S)
    limit = np.stack(
        [params.eta - params.c * params.rho_inf, params.eta + params.d * params.rho_inf], 1
    )
    out = []
    for pair in slice_pairs(n):
        i, j = pair
        fig, ax = plt.subplots(figsize=(5.2, 5.0))
        _rect(ax, params.initial, pair, fc="tab:red", alpha=0.25, ec="tab:red", lw=1.5)
        _rect(ax, params.target, pair, fc="tab:green", alpha=0.25, ec="tab:green", lw=1.5)
        _rect(ax, limit, pair, fill=False, ec="k", ls="--", lw=1.0)
        ax.text(params.initial[i, 0], params.initial[j, 1], "$X_a$", va="bottom", fontsize=11)
        ax.text(params.target[i, 0], params.target[j, 1], "$X_b$", va="bottom", fontsize=11)
        seen: set[str] = set()
        for tr in trajectories:
            st = PLANT_STYLE.get(tr.plant, {"color": "tab:purple", "ls": "-"})
            label = None if tr.plant in seen else tr.plant
            seen.add(tr.plant)
            ax.plot(
                tr.x[:, i],
                tr.x[:, j],
                lw=1.0,
                alpha=0.8,
                label=label,
                color=st["color"],
                ls=st["ls"],
            )
            ax.plot(tr.x[0, i], tr.x[0, j], "o", ms=2.5, color=st["color"])
            if not tr.stayed_in_funnel:
                ax.plot(tr.x[-1, i], tr.x[-1, j], "rx", ms=8)
        ax.plot(params.eta[i], params.eta[j], "k+", ms=9, label=r"$\eta$")
        ax.set_xlim(*S[i])
        ax.set_ylim(*S[j])
        ax.set_xlabel(f"$x_{i + 1}$")
        ax.set_ylabel(f"$x_{j + 1}$")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        ax.set_title("closed-loop trajectories from $X_a$ to $X_b$", fontsize=10)
        out.append(_save(fig, _suffix(Path(path), pair, n)))
    return out


def figure_funnel(
    path: str | Path, trajectories: Sequence[Trajectory], params: FunnelParameters
) -> list[Path]:
    """Fig. 3: every x_i(t) with the funnel bounds η_i − c_i ρ_i(t) and η_i + d_i ρ_i(t)."""
    n = params.n
    t_end = max((float(tr.t[-1]) for tr in trajectories), default=1.5 * params.reach_time + 1)
    t = np.linspace(0.0, t_end, 400)
    lower, upper = params.bounds(t)
    fig, axes = plt.subplots(n, 1, figsize=(6.4, 2.6 * n), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        for tr in trajectories:
            ax.plot(tr.t, tr.x[:, i], color="tab:green", lw=0.8, alpha=0.6)
        ax.plot(t, upper[:, i], "k-", lw=1.4, label=r"$\eta_i + d_i\rho_i(t)$")
        ax.plot(t, lower[:, i], "k--", lw=1.4, label=r"$\eta_i - c_i\rho_i(t)$")
        for b in params.target[i]:
            ax.axhline(b, color="tab:gray", ls=":", lw=1.0)
        T = params.reach_time
        if 0 < T <= t_end:
            ax.axvline(T, color="tab:red", ls="-.", lw=1.0, label=f"T = {T:.3g}")
        ax.set_ylabel(f"$x_{i + 1}$")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t")
    fig.suptitle("trajectories (green) inside the funnel; dotted: $X_b$", fontsize=10)
    return [_save(fig, Path(path))]


def probability_curve(sup_stats: ArrayLike, betas: ArrayLike) -> tuple[Array, Array]:
    """Empirical P(max_x |g_i| ≤ β) per dimension (B, n) and jointly (B,) for each common β."""
    T = np.asarray(sup_stats, dtype=float)
    b = np.asarray(betas, dtype=float)
    per = np.mean(T[None, :, :] <= b[:, None, None], axis=1)
    joint = np.mean(np.all(T[None, :, :] <= b[:, None, None], axis=2), axis=1)
    return per, joint


def figure_probability(
    path: str | Path, sup_stats: ArrayLike, *, beta: ArrayLike | None = None, points: int = 200
) -> list[Path]:
    """P(E(β)) against a common β, per dimension and jointly, with 1 − P on a log scale."""
    T = np.asarray(sup_stats, dtype=float)
    S, n = T.shape
    betas = np.linspace(0.0, 1.05 * float(T.max()), points)
    per, joint = probability_curve(T, betas)
    fig, (ax, lx) = plt.subplots(1, 2, figsize=(10, 4))
    for i in range(n):
        ax.plot(betas, per[:, i], lw=1.2, label=f"dimension {i + 1}")
        lx.semilogy(betas, np.maximum(1 - per[:, i], 0.5 / S), lw=1.2)
    ax.plot(betas, joint, "k-", lw=2, label="joint (all i)")
    lx.semilogy(betas, np.maximum(1 - joint, 0.5 / S), "k-", lw=2)
    if beta is not None:
        for i, b in enumerate(np.atleast_1d(np.asarray(beta, dtype=float))):
            for a in (ax, lx):
                a.axvline(b, color=f"C{i}", ls=":", lw=1)
    ax.set_xlabel(r"$\beta$")
    ax.set_ylabel(r"empirical $P(\max_x |g_i(x)| \leq \beta)$")
    lx.set_xlabel(r"$\beta$")
    lx.set_ylabel(r"$1 - P$ (floor $1/(2S)$)")
    ax.legend(fontsize=8)
    for a in (ax, lx):
        a.grid(alpha=0.3)
    fig.suptitle(f"Monte-Carlo sup statistics, S = {S} realizations", fontsize=10)
    return [_save(fig, Path(path))]


def write_figures(
    out_dir: str | Path,
    *,
    model: Model,
    params: FunnelParameters,
    state: ArrayLike,
    trajectories: Sequence[Trajectory],
    truth: Drift | None = None,
    sup_stats: ArrayLike | None = None,
) -> list[Path]:
    """Write every figure into ``out_dir``; fig4 (probability) only with ``sup_stats``."""
    d = Path(out_dir)
    paths = figure_model(d / "fig1_model.png", model, state, truth=truth, at=params.eta)
    paths += figure_trajectories(d / "fig2_trajectories.png", trajectories, params, state)
    paths += figure_funnel(d / "fig3_funnel.png", trajectories, params)
    if sup_stats is not None:
        paths += figure_probability(d / "fig4_probability.png", sup_stats, beta=params.beta)
    return paths
