"""The exported controller (``certify export``): per-call time and memory of the C and the Python
code against N, and how close σ(x) gets to a long-double evaluation at the data points, where
σ² = s² − |L⁻¹k|² cancels.

The paper's system with the paper's hyperparameters (s = 316 and 25.3: s²/σ_f² ≈ 10⁹, the
hardest cancellation of the built-in cases) on N generated points, its funnel at β = 3.5; the
law is built from the library's controller as ``certify export`` builds it from a certificate
(:func:`certify.export.law.control_law`), compiled with ``cc -O2`` under the strict flags.

    .venv/bin/python benchmarks/export.py [--quick]
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from certify.control.funnel import Controller, synthesize
from certify.control.systems import get_system
from certify.export import c_source, py_source
from certify.export.law import ControlLaw, Provenance, control_law
from certify.model.gp import GPModel, GPPosterior, Hyperparameters

STRICT = ["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
PAPER = [(316.0, (2.9, 177.0)), (25.3, (1.67, 50.5))]

TIMER = r"""
#include <stdio.h>
#include <time.h>
#include "fc_controller.h"

int main(void)
{
    double x[FC_N], u[FC_M], mu[FC_N], sigma[FC_N], acc = 0.0;
    long k, calls = 0;
    clock_t start = clock();
    int i;
    while (clock() - start < CLOCKS_PER_SEC / 2) {
        for (k = 0; k < 100; ++k, ++calls) {
            for (i = 0; i < FC_N; ++i)
                x[i] = -2.5 + 0.001 * (double)((calls * (i + 3)) % 1000);
            acc += fc_control(0.1, x, u) + u[0];
        }
    }
    printf("%.9g %ld %g\n", (double)(clock() - start) / CLOCKS_PER_SEC / calls, calls, acc);
    for (k = 0; k < FC_NDATA; ++k) {  /* sigma at the data points, read from stdin */
        for (i = 0; i < FC_N; ++i)
            if (scanf("%lf", &x[i]) != 1)
                return 0;
        fc_posterior(x, mu, sigma);
        fc_control(0.1, x, u);
        for (i = 0; i < FC_N; ++i)
            printf("%.17g ", sigma[i]);
        for (i = 0; i < FC_M; ++i)
            printf("%.17g ", u[i]);
        printf("\n");
    }
    return 0;
}
"""


def law(N: int, seed: int = 0) -> tuple[ControlLaw, Controller, GPModel]:
    system = get_system("paper")
    X, Y = system.generate_dataset(N, seed=seed)
    outputs = tuple(
        GPPosterior.condition(X, Y[:, i], Hyperparameters(s, ls), system.noise_std)
        for i, (s, ls) in enumerate(PAPER)
    )
    model = GPModel(outputs)
    params = synthesize(system.initial, system.target, beta=[3.5, 3.5], g=system.g)
    controller = Controller(params, model)
    origin = Provenance("0" * 64, "benchmark", "", "", "benchmark", "", 0.0, 1.0, 0.0, "grid",
                        params.reach_time, "")  # fmt: skip
    return control_law(controller, system.state, origin), controller, model


def long_double_sigma(post: GPPosterior, X: np.ndarray) -> np.ndarray:
    LD = np.longdouble
    Xd, ls = np.asarray(post.X, dtype=LD), np.asarray(post.hyper.lengthscales, dtype=LD)
    s2 = LD(post.hyper.signal_std) ** 2

    def k(A: Any, B: Any) -> Any:
        D = (A[:, None, :] - B[None, :, :]) / ls
        return s2 * np.exp(-0.5 * np.sum(D * D, axis=-1))

    A = k(Xd, Xd) + (LD(post.noise_std) ** 2 + LD(post.jitter)) * np.eye(len(Xd), dtype=LD)
    L = np.zeros_like(A)
    for j in range(len(A)):
        L[j, j] = np.sqrt(A[j, j] - np.sum(L[j, :j] ** 2))
        L[j + 1 :, j] = (A[j + 1 :, j] - L[j + 1 :, :j] @ L[j, :j]) / L[j, j]
    V = k(Xd, np.asarray(X, dtype=LD))
    for j in range(len(A)):
        V[j] = (V[j] - L[j, :j] @ V[:j]) / L[j, j]
    return np.sqrt(np.maximum(s2 - np.sum(V * V, axis=0), 0)).astype(float)


def python_call(module_text: str, repeats: int) -> float:
    namespace: dict[str, Any] = {}
    exec(compile(module_text, "fc_controller.py", "exec"), namespace)
    control = namespace["control"]
    t0 = time.perf_counter()
    for k in range(repeats):
        control(0.1, [-2.5 + 0.001 * k, -2.4])
    return (time.perf_counter() - t0) / repeats


def row(N: int, d: Path, sigma_check: bool) -> None:
    lw, controller, model = law(N)
    for name, text in c_source.files(lw).items():
        (d / name).write_text(text)
    (d / "timer.c").write_text(TIMER)
    subprocess.run([*STRICT, "-o", "timer", "timer.c", "fc_controller.c", "-lm"], cwd=d, check=True)
    data = np.asarray(model.outputs[0].X)
    stdin = "\n".join(" ".join(repr(float(v)) for v in x) for x in data)
    out = subprocess.run(
        [str(d / "timer")], input=stdin, capture_output=True, text=True, check=True
    )
    lines = out.stdout.splitlines()
    per_call = float(lines[0].split()[0])
    py = python_call(py_source.module(lw), 20 if N > 300 else 200)
    kb = lw.embedded_doubles * 8 / 1024
    print(f"N {N:5d}   C {per_call * 1e6:9.2f} us/call   Python {py * 1e3:9.2f} ms/call   "
          f"{lw.flops_per_call:9d} flops/call   {kb:8.1f} KiB static, {N * 8} B stack")  # fmt: skip
    if not sigma_check:
        return
    got = np.loadtxt(lines[1:], ndmin=2)
    sig_c, u_c = got[:, : lw.n], got[:, lw.n :]
    u_lib = controller._u(data, 0.1, saturate=True)
    rel_u = np.max(np.abs(u_c - u_lib), axis=1) / np.max(np.abs(u_lib), axis=1)
    print(f"   u at the data points (t = 0.1), C vs library: max relative {rel_u.max():.1e}")
    for i, post in enumerate(model.outputs):
        ref = long_double_sigma(post, data)
        lib = post.mean_std(data)[1]
        err_c = np.max(np.abs(sig_c[:, i] - ref) / ref)
        err_lib = np.max(np.abs(lib - ref) / ref)
        vs = np.max(np.abs(sig_c[:, i] - lib) / lib)
        cond = post.hyper.signal_std**2 / float(ref.min()) ** 2
        print(f"   output {i}: sigma at the data {ref.min():.3g}..{ref.max():.3g}, s^2/sigma^2 "
              f"{cond:.1e}: relative error vs long double C {err_c:.1e}, library {err_lib:.1e}; "
              f"C vs library {vs:.1e}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 50 only")
    args = ap.parse_args()
    sizes = [50] if args.quick else [50, 200, 500, 997]
    print("exported controller, paper's system and hyperparameters (cc -O2):")
    with tempfile.TemporaryDirectory() as tmp:
        for N in sizes:
            row(N, Path(tmp), sigma_check=N <= 200)


if __name__ == "__main__":
    main()
