"""Closed-loop integrators on the case study: why the pure sign law runs at a fixed step.

Validates the paper's case study controller (3 plants × k starts) three ways and prints the
wall time, the number of samples and the integrator each run used, side by side:

* boundary layer φ_i > 0: adaptive RK45 (rtol 1e-6, atol 1e-8, max_step 0.05), the default;
* pure sign (φ = 0, the paper's law): RK45 stages at a fixed step, the default for it;
* pure sign forced through error-controlled RK45 (``method="RK45"``), which keeps rejecting
  steps where the right-hand side jumps across x_i = η_i (the safety net may then redo a run
  at the fixed step: the ``integrator`` column says so).

    .venv/bin/python benchmarks/integrators.py [--starts 21] [--t-final 30]
    .venv/bin/python benchmarks/integrators.py --quick     # a smoke run of a few seconds
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from certify.control.funnel import Controller, synthesize
from certify.control.simulate import validate
from certify.control.systems import get_system
from certify.model.gp import fit_model


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=21, help="random starts per plant")
    ap.add_argument("--t-final", type=float, default=30.0, help="horizon of every run (s)")
    ap.add_argument("--quick", action="store_true", help="2 starts over a 2 s horizon")
    args = ap.parse_args(argv)
    if args.quick:
        args.starts, args.t_final = 2, 2.0
    paper = get_system("paper")
    x, y = paper.generate_dataset(50, seed=0)
    model = fit_model(x, y, 0.01, restarts=2, box_width=np.array([10.0, 10.0]))
    cases = (
        ("boundary layer, adaptive RK45", None, None),
        ("pure sign, fixed-step RK45", np.zeros(2), None),
        ("pure sign, error-controlled RK45", np.zeros(2), "RK45"),
    )
    print(f"case study, 3 plants × {args.starts} starts, horizon {args.t_final:g} s")
    print(f"{'law and integrator':<36}{'wall s':>8}{'samples':>9}{'ok':>5}  integrator used")
    for label, phi, method in cases:
        p = synthesize(
            paper.initial, paper.target, beta=np.array([3.0, 3.0]), g=paper.g, boundary_layer=phi
        )
        c = Controller(p, model)
        t0 = time.perf_counter()
        r = validate(
            c,
            model,
            initial=paper.initial,
            target=paper.target,
            truth=paper.f,
            k=args.starts,
            t_final=args.t_final,
            method=method,
        )
        wall = time.perf_counter() - t0
        samples = sum(len(tr.t) for tr in r.trajectories)
        used = sorted({tr.integrator for tr in r.trajectories})
        print(f"{label:<36}{wall:>8.2f}{samples:>9}{r.ok!s:>5}  {'; '.join(used)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
