"""Derivative estimation from logs against the exact ẋ of the built-in systems.

Logs a few identification runs of each system (certify.control.systems ``log_runs``: tracking loop
plus
multisine, 4 s each) at several sample rates and measurement-noise levels, estimates ẋ the two
ways the library does (certify.model.derivatives) and compares with the exact ẋ = f(x) + g u at the
samples. Printed per case, side by side:

* ``savgol``: Savitzky–Golay with the plug-in window (``w``: the windows chosen per state),
  RMS error at the window centres, relative to the RMS of ẋ; ``pred/act``: the rule's
  predicted RMS error over the actual one (noise and leading bias; the GP's noise_std);
* ``sg edge``: RMS error of the filter's ``interp`` edges (the half windows the library trims)
  over the interior's;
* ``spline``: the GCV smoothing spline's relative RMS error at every sample, and ``sp edge``
  its error in the first and last 5 samples over the interior's (the library keeps them).

    .venv/bin/python benchmarks/derivatives.py            # 3 systems × 5 rates × 4 noise levels
    .venv/bin/python benchmarks/derivatives.py --quick    # a smoke run of a few seconds
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.signal

from certify.control.systems import SYSTEMS, LoggedRun
from certify.model import derivatives as d

EDGE = 5


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def savgol_errors(logs: tuple[LoggedRun, ...]) -> tuple[list[int], float, float, float]:
    """(windows, relative RMS error at centres, predicted / actual, edge / interior)."""
    dt = float(logs[0].t[1] - logs[0].t[0])
    n = logs[0].x.shape[1]
    interior, edge, exact, windows, predicted = [], [], [], [], []
    for j in range(n):
        choice = d.choose_window([r.x[:, j] for r in logs], [dt] * len(logs), 2)
        w, h = choice.window, (choice.window - 1) // 2
        windows.append(w)
        predicted.append(choice.rms_error)
        for r in logs:
            full = scipy.signal.savgol_filter(r.x[:, j], w, 2, deriv=1, delta=dt, mode="interp")
            err = full - r.xdot_true[:, j]
            interior.append(err[h : len(err) - h])
            edge.append(np.r_[err[:h], err[len(err) - h :]])
            exact.append(r.xdot_true[:, j])
    inner = _rms(np.concatenate(interior))
    actual = np.sqrt(np.mean(np.square(np.concatenate(interior))))
    pred = float(np.sqrt(np.mean(np.square(predicted))))
    return (
        windows,
        inner / _rms(np.concatenate(exact)),
        pred / actual,
        _rms(np.concatenate(edge)) / inner,
    )


def spline_errors(logs: tuple[LoggedRun, ...]) -> tuple[float, float]:
    """(relative RMS error at every sample, edge / interior) of the GCV smoothing spline."""
    interior, edge, exact = [], [], []
    for r in logs:
        err = d.spline_derivative(r.t, r.x) - r.xdot_true
        interior.append(err[EDGE:-EDGE].ravel())
        edge.append(np.r_[err[:EDGE], err[-EDGE:]].ravel())
        exact.append(r.xdot_true.ravel())
    inner = _rms(np.concatenate(interior))
    every = _rms(np.concatenate([*interior, *edge]))
    return every / _rms(np.concatenate(exact)), _rms(np.concatenate(edge)) / inner


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="logged runs per case")
    ap.add_argument("--quick", action="store_true", help="one system, 2 rates × 2 noise levels")
    args = ap.parse_args(argv)
    names = sorted(SYSTEMS)
    rates: tuple[float, ...] = (25.0, 50.0, 100.0, 200.0, 400.0)
    noises: tuple[float, ...] = (0.0, 1e-3, 1e-2, 5e-2)
    if args.quick:
        names, rates, noises, args.runs = ["paper"], (50.0, 100.0), (0.0, 1e-2), 2
    print("relative RMS error of the estimated xdot against the exact f(x) + g u")
    print(
        f"{'system':<18}{'Hz':>5}{'noise':>7}  {'w (savgol)':<12}{'savgol':>9}{'pred/act':>9}"
        f"{'sg edge':>8}{'spline':>9}{'sp edge':>8}"
    )
    t0 = time.perf_counter()
    for name in names:
        system = SYSTEMS[name]
        for rate in rates:
            for noise in noises:
                logs = system.log_runs(
                    args.runs, seed=7, sample_rate=rate, noise_std=noise, min_samples=40
                )
                w, sg, ratio, sg_edge = savgol_errors(logs)
                sp, sp_edge = spline_errors(logs)
                print(
                    f"{name:<18}{rate:>5g}{noise:>7g}  {','.join(map(str, w)):<12}{sg:>9.2e}"
                    f"{ratio:>9.2f}{sg_edge:>8.1f}{sp:>9.2e}{sp_edge:>8.1f}"
                )
    print(f"time {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
