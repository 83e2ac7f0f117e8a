"""What a certificate report costs: time of each part and size of the page, side by side.

For the case study on a 21×21 and on the paper's 101×101 grid (the demo's), prints the time
to rebuild the model and re-simulate, to draw Fig. 1–3, to re-sample the posterior for the
probability curve, to recompute the Kac–Rice box lower end for it, and to render the whole
page, beside the certification itself; then the page's size and each figure's.

    .venv/bin/python benchmarks/report.py [--realizations 20000] [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from certify.control.simulate import validate
from certify.control.systems import get_system
from certify.model.gp import GPModel
from certify.pipeline import RunOptions, certify
from certify.report import figures as rf
from certify.report.render import Signature, render_report
from certify.statement.certificate import controller_from_predicate


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def case(grid: int, realizations: int, starts: int) -> None:
    spec = get_system("paper").spec(
        N=50,
        seed=0,
        gp={"restarts": 2},
        bound={"beta": [4.0, 4.0]},
        montecarlo={"realizations": realizations, "grid": [grid, grid], "seed": 0},
        validation={"starts": starts},
    )
    t_cert, result = timed(lambda: certify(spec, options=RunOptions(n_jobs=1)))
    pred = result.statement["predicate"]
    sets = pred["sets"]
    state = np.asarray(sets["state"])
    t_model, controller = timed(lambda: controller_from_predicate(pred))
    model = controller.model
    assert isinstance(model, GPModel)
    t_sim, run = timed(
        lambda: validate(
            controller,
            model,
            initial=np.asarray(sets["initial"]),
            target=np.asarray(sets["target"]),
            k=rf.RANDOM_STARTS,
        )
    )
    pb = pred["probabilistic_bound"]
    with rf.svg_rc(), tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        t_fig1, f1 = timed(lambda: rf.model_figures(controller, state, out))
        t_fig23, f23 = timed(lambda: rf.closed_loop_figures(controller, run, state, out))
        t_mc, (T, resample) = timed(lambda: rf.resample_sup_statistics(model, pb, state))
        t_box, curve = timed(lambda: rf.box_lower_curve(model, pb, state))
        t_fig4, f4 = timed(lambda: rf.probability_figure(T, pb, resample, out, curve))
    t_page, page = timed(lambda: render_report(result.statement, Signature(False)))
    again = resample.realizations
    print(f"\n{grid}x{grid} grid, {realizations} realizations (drawn again: {again}), "
          f"domain {pb['domain']}")  # fmt: skip
    rows = [
        ("certification (pipeline, 1 worker)", t_cert),
        ("  of which the Kac-Rice box bound", result.timings.get("box_bound", float("nan"))),
        ("report: model from the certificate", t_model),
        ("report: re-simulation for Fig. 2-3", t_sim),
        ("report: Fig. 1 (model surfaces)", t_fig1),
        ("report: Fig. 2-3 (trajectories, funnel)", t_fig23),
        ("report: re-sampling for Fig. 4", t_mc),
        ("report: Kac-Rice box curve for Fig. 4", t_box),
        ("report: Fig. 4 (probability curve)", t_fig4),
        ("report: whole page (render_report)", t_page),
    ]
    for label, t in rows:
        print(f"  {label:<42} {t:7.2f} s   {t / t_cert:6.2f} x certification")
    if curve is not None:
        print(f"  box lower end at the certified beta: recomputed {curve.recomputed:.9f}, "
              f"certificate {curve.certified:.9f}")  # fmt: skip
    print(f"  page: {len(page.encode()) / 1e6:.2f} MB; figures (SVG):", end="")
    for f in (*f1, *f23, f4):
        print(f" {f.key} {len(f.svg) / 1e3:.0f} kB", end=";")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realizations", type=int, default=20_000)
    ap.add_argument("--quick", action="store_true", help="one 21x21 case, 1000 realizations")
    args = ap.parse_args()
    if args.quick:
        case(21, 1000, 0)
        return
    for grid in (21, 101):
        case(grid, args.realizations, 8)


if __name__ == "__main__":
    main()
