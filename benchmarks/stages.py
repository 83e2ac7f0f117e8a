"""Timings of the pipeline's cheaper stages, the figures quoted in the issue notes.

Prints: GP fit (N points, 5 restarts, both outputs of the case study), σ̄ over the box,
the Lipschitz estimate at the N limit, closed-loop validation of the case study (3 plants ×
21 starts, boundary layer and pure sign), and signing / verifying its certificate.

    .venv/bin/python benchmarks/stages.py [--fit-points 1000]
    .venv/bin/python benchmarks/stages.py --quick      # a smoke run of a few seconds
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from certify.bounds.rkhs import estimate_lipschitz, sigma_bars
from certify.control.funnel import Controller, synthesize
from certify.control.simulate import validate
from certify.control.systems import get_system
from certify.model.gp import fit_model
from certify.pipeline import certify
from certify.statement import attest
from certify.statement.certificate import validation_section
from certify.statement.keys import generate_private_key


def timed(fn: Callable[[], Any], repeat: int = 1) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit-points", type=int, default=1000)
    ap.add_argument("--lipschitz-points", type=int, default=5000)
    ap.add_argument("--starts", type=int, default=16, help="validation starts per plant")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="100 fit points, 2 starts, 1 repeat")
    args = ap.parse_args(argv)
    if args.quick:
        args.fit_points, args.lipschitz_points, args.starts, args.repeat = 100, 500, 2, 1
    paper = get_system("paper")

    x, y = paper.generate_dataset(args.fit_points, seed=1)
    t, model = timed(lambda: fit_model(x, y, 0.01, restarts=5, box_width=np.array([10.0, 10.0])))
    print(f"GP fit, N = {args.fit_points}, 5 restarts, 2 outputs: {t:.2f} s")
    t, _ = timed(lambda: sigma_bars(model, paper.state))
    print(f"sigma_bar over the box, N = {args.fit_points}: {t:.2f} s")

    X = np.random.default_rng(0).uniform(-1, 1, (args.lipschitz_points, 6))
    t, _ = timed(lambda: estimate_lipschitz(X, np.sin(X[:, :2]), 0.01))
    print(f"Lipschitz estimate, N = {args.lipschitz_points}, n = 6, 2 outputs: {t:.2f} s")

    x, y = paper.generate_dataset(50, seed=0)
    model = fit_model(x, y, 0.01, restarts=5, box_width=np.array([10.0, 10.0]))
    for phi, label in ((None, "boundary layer (default)"), (np.zeros(2), "pure sign")):
        p = synthesize(paper.initial, paper.target, beta=np.array([3.0, 3.0]), g=paper.g,
                       boundary_layer=phi)  # fmt: skip
        c = Controller(p, model)
        t, r = timed(
            functools.partial(
                validate,
                c,
                model,
                initial=paper.initial,
                target=paper.target,
                truth=paper.f,
                k=args.starts,
                t_final=2.0 if args.quick else None,
            ),
            repeat=args.repeat,
        )
        d = validation_section(r).to_json()
        print(f"validation, case study, {label}: {t:.2f} s "
              f"({d['trajectories']} trajectories, {d['reached']} reached)")  # fmt: skip

    grid = [21, 21] if args.quick else [41, 41]
    spec = paper.spec(N=50, seed=0, montecarlo={"realizations": 2000, "grid": grid})
    statement = certify(spec).statement
    key = generate_private_key()
    size = len(attest.canonical_json(statement))
    t_sign, env = timed(lambda: attest.sign_statement(statement, key), repeat=5 * args.repeat)
    t_verify, _ = timed(
        lambda: attest.verify_envelope(env, [key.public_key()]), repeat=5 * args.repeat
    )
    print(f"sign a {size / 1024:.0f} KiB statement: {1e3 * t_sign:.1f} ms; "
          f"verify: {1e3 * t_verify:.1f} ms")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
