"""Sequential Monte-Carlo for CI gates (issue 13), all figures in one run:

1. the case study (PAPER_NOTES §5, published hyperparameters, 101×101 grid, confidence
   1 − 10⁻¹⁰, a common β at which P(E(β)) ≈ 0.99 like the paper's, read off a pilot run with
   another seed): realizations and time to a decision for the gates p = 0.98 and 0.999
   against the fixed 10⁶ run, same seed, same machine, one after the other, in the grid domain
   (the grid CS decides both sides) and in the box domain (the Kac–Rice box lower end at β
   decides the pass side, the grid CS's upper end the fail side);
2. the width of the confidence sequence against the fixed-n Clopper–Pearson interval at the
   same n and δ (goal: ≤ 1.3× at n = 10⁶, δ = 10⁻¹⁰);
3. average stopping time on Bernoulli streams (true p = 0.995, gate 0.98, δ = 10⁻¹⁰);
4. coverage at a stopping time, δ = 10⁻² and 10⁻³: the rate at which the interval at the
   stopping time misses p, against the same rule on peeked Clopper–Pearson intervals.

    .venv/bin/python benchmarks/sequential.py [--realizations 1000000] [--streams 20000] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np
import scipy.stats
from joblib.externals.loky import get_reusable_executor

from certify.bounds.confseq import confidence_sequence, decide, log_mixture
from certify.bounds.stats import clopper_pearson
from certify.control.systems import get_system
from certify.pipeline import certify
from certify.statement.sequential import StopRule, replay

PUBLISHED = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]
CONFIDENCE = 1 - 1e-10


def case_study(
    realizations: int,
    gate: float | None,
    beta: float,
    seed: int = 0,
    domain: str = "grid",
    grid: int = 101,
) -> dict[str, Any]:
    mc: dict[str, Any] = {
        "realizations": realizations,
        "confidence": CONFIDENCE,
        "grid": [grid, grid],
        "seed": seed,
        "domain": domain,
    }
    if gate is not None:
        mc["stop"] = {"min_probability": gate}
    spec = get_system("paper").spec(
        N=50,
        seed=0,
        gp={"hyperparameters": PUBLISHED},
        bound={"beta": [beta, beta]},
        montecarlo=mc,
        validation={"starts": 4},
    )
    get_reusable_executor().shutdown(wait=True)  # every run starts its workers, as in CI
    t0 = time.perf_counter()
    r = certify(spec)
    total = time.perf_counter() - t0
    pb = r.predicate["probabilistic_bound"]
    return {
        "gate": gate,
        "domain": domain,
        "decision": pb.get("decision", "-"),
        "realizations": pb["realizations"],
        "successes": pb["successes"],
        "interval": pb["interval"],
        "montecarlo_s": r.timings["montecarlo"],
        "factor_s": r.montecarlo.factor_seconds,
        "total_s": total,
        "T": r.montecarlo.T,
        "beta": pb["beta"],
    }


def widths() -> list[dict[str, float]]:
    rows = []
    for n in (10**4, 10**5, 10**6):
        for phat in (0.5, 0.9, 0.99, 0.999):
            k = round(phat * n)
            cs, cp = confidence_sequence(k, n, CONFIDENCE), clopper_pearson(k, n, CONFIDENCE)
            rows.append(
                {
                    "n": n,
                    "p_hat": phat,
                    "cs_width": cs.hi - cs.lo,
                    "cp_width": cp.hi - cp.lo,
                    "ratio": (cs.hi - cs.lo) / (cp.hi - cp.lo),
                }
            )
    return rows


def bernoulli_stopping(p: float, gate: float, streams: int, seed: int) -> dict[str, float]:
    """The production rule (replay, chunks of 128) on Bernoulli(p) streams."""
    rng = np.random.default_rng(seed)
    ns, decisions = [], []
    for _ in range(streams):
        x = (rng.random(40_000) >= p).astype(float)[:, None]  # T = 0 ≤ β = 0.5 is a success
        s = replay(x, [0.5], StopRule(gate, CONFIDENCE, len(x)))
        ns.append(s.drawn)
        decisions.append(s.decision)
    ns_arr = np.asarray(ns)
    return {
        "p": p,
        "gate": gate,
        "streams": streams,
        "mean_n": float(ns_arr.mean()),
        "median_n": float(np.median(ns_arr)),
        "p90_n": float(np.quantile(ns_arr, 0.9)),
        "passed": decisions.count("pass") / streams,
    }


def coverage(delta: float, gate: float, streams: int, seed: int) -> dict[str, float]:
    """Miss rate at the stopping time (Bernoulli p = 0.9, boundaries every 25, cap 4000)."""
    p, every, n_max = 0.9, 25, 4000
    rng = np.random.default_rng(seed)
    level = math.log(2 / delta)
    ns = np.arange(every, n_max + 1, every)
    miss_cs = miss_cp = stopped = 0
    for a in range(0, streams, 2000):
        b = min(streams, a + 2000)
        x = rng.random((b - a, n_max)) < p
        ks = np.cumsum(x, axis=1)[:, ns - 1]
        # the CS rule (the screen is exactly where the CS decides; checked below at τ)
        dec = (log_mixture(ks, ns, gate) >= level) | (log_mixture(ns - ks, ns, 1 - gate) >= level)
        dec[:, -1] = True
        j = np.argmax(dec, axis=1)
        for i, jj in enumerate(j):
            ci = confidence_sequence(int(ks[i, jj]), int(ns[jj]), 1 - delta)
            if jj < len(ns) - 1:
                stopped += 1
                assert decide(ci.lo, ci.hi, gate) != "continue"
            miss_cs += p not in ci
        # the same rule on peeked Clopper–Pearson intervals (unsound)
        lo = scipy.stats.beta.ppf(delta / 2, ks, ns - ks + 1)
        hi = np.where(
            ks == ns, 1.0, scipy.stats.beta.isf(delta / 2, ks + 1, np.maximum(ns - ks, 1))
        )
        dec = (lo >= gate) | (hi < gate)
        dec[:, -1] = True
        j = np.argmax(dec, axis=1)
        r = np.arange(len(j))
        miss_cp += int(np.sum((lo[r, j] > p) | (hi[r, j] < p)))
    return {
        "delta": delta,
        "gate": gate,
        "streams": streams,
        "stopped_early": stopped / streams,
        "miss_cs": miss_cs / streams,
        "miss_peeking_cp": miss_cp / streams,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realizations", type=int, default=1_000_000)
    ap.add_argument("--streams", type=int, default=20_000)
    ap.add_argument("--quick", action="store_true", help="a smoke run of a few seconds")
    args = ap.parse_args()
    grid, pilot_n, bern = 101, 20_000, 400
    gates: tuple[float, ...] = (0.98, 0.999)
    if args.quick:
        args.realizations, args.streams, grid, pilot_n, bern = 4000, 400, 21, 2000, 20
        gates = (0.98,)
    out: dict[str, Any] = {}

    pilot = case_study(pilot_n, None, 1.0, seed=1, grid=grid)["T"].max(axis=1)
    beta = float(np.quantile(pilot, 0.99))
    print(
        f"1. case study, grid {grid}x{grid}, confidence 1 - 1e-10, common beta = {beta:.4f} (pilot)"
    )
    fixed = case_study(args.realizations, None, beta, grid=grid)
    rows = [fixed] + [
        case_study(args.realizations, g, beta, domain=d, grid=grid)
        for d in ("grid", "box")
        for g in gates
    ]
    print(
        f"   {'run':<18} {'decision':<9} {'realizations':>12} {'MC s':>8} {'factor s':>8} "
        f"{'total s':>8}  interval"
    )
    for r in rows:
        name = "fixed" if r["gate"] is None else f"{r['domain']} gate {r['gate']}"
        lo, hi = r["interval"]
        print(
            f"   {name:<18} {r['decision']:<9} {r['realizations']:>12} {r['montecarlo_s']:>8.2f} "
            f"{r['factor_s']:>8.2f} {r['total_s']:>8.2f}  [{lo:.6f}, {hi:.6f}]"
        )
    for r in rows[1:]:
        n = r["realizations"]
        np.testing.assert_array_equal(r["T"], fixed["T"][:n])  # an exact prefix of the fixed run
        if r["domain"] == "grid":  # the box domain decides its pass side on the Kac–Rice end
            rule = StopRule(r["gate"], CONFIDENCE, args.realizations)
            again = replay(fixed["T"], r["beta"], rule)
            decided = "undecided" if again.decision == "continue" else again.decision
            assert again.drawn == n and decided == r["decision"]
        print(
            f"   {r['domain']} gate {r['gate']}: {fixed['realizations'] / n:.0f}x fewer "
            "realizations, "
            f"Monte-Carlo {fixed['montecarlo_s'] / r['montecarlo_s']:.1f}x faster, "
            f"whole certification {fixed['total_s'] / r['total_s']:.1f}x faster; "
            f"rows = first {n} of the fixed run"
        )
    out["case_study"] = [{k: v for k, v in r.items() if k not in ("T",)} for r in rows]

    print("\n2. width: confidence sequence / Clopper-Pearson at the same n, delta = 1e-10")
    out["widths"] = widths()
    for w in out["widths"]:
        print(
            f"   n = {w['n']:>8}  p_hat = {w['p_hat']:<6} CS {w['cs_width']:.3e}  "
            f"CP {w['cp_width']:.3e}  ratio {w['ratio']:.3f}"
        )
    at = [w["ratio"] for w in out["widths"] if w["n"] == 10**6]
    print(f"   n = 10^6: ratio {min(at):.3f} .. {max(at):.3f} (goal <= 1.3)")

    print("\n3. stopping time on Bernoulli streams, delta = 1e-10, chunks of 128")
    out["stopping"] = [
        bernoulli_stopping(0.995, 0.98, bern, 1),
        bernoulli_stopping(0.99, 0.999, bern, 2),
    ]
    for s in out["stopping"]:
        print(
            f"   p = {s['p']}, gate {s['gate']}: mean n {s['mean_n']:.0f}, "
            f"median {s['median_n']:.0f}, 90% {s['p90_n']:.0f}, passed {s['passed']:.3f} "
            f"({s['streams']} streams)"
        )

    print("\n4. coverage at the stopping time (p = 0.9; looks every 25 up to 4000)")
    out["coverage"] = [
        coverage(d, g, args.streams, seed)
        for seed, (d, g) in enumerate(((1e-2, 0.9), (1e-3, 0.9), (1e-2, 0.88), (1e-3, 0.88)))
    ]
    for c in out["coverage"]:
        print(
            f"   delta {c['delta']:<6} gate {c['gate']:<5} stopped early {c['stopped_early']:.3f}  "
            f"miss CS {c['miss_cs']:.5f}  miss peeking CP {c['miss_peeking_cp']:.5f}  "
            f"({c['streams']} streams)"
        )
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
