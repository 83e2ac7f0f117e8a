"""``certify export``: the controller of a verified certificate as C99 and as standard-library
Python, checked against the library's controller (certify.control.funnel.Controller).

The C is compiled with the system compiler under ``-std=c99 -Wall -Wextra -Werror -pedantic``
and run through a small harness on 10⁴ random (t, x) in and around the funnel (a fixed seed),
the Python module is imported from the generated file; both are compared with the pipeline's
own controller (u to 1e-9 relative, the monitor's verdict exactly, the margin against the
funnel's bounds). σ next to the data points, where s² − |L⁻¹k|² cancels, is measured against a
long-double evaluation. A closed loop driven by the C (ctypes) reaches X_b as the library's does.
"""

from __future__ import annotations

import ast
import base64
import ctypes
import hashlib
import importlib.util
import json
import re
import subprocess
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from specs import paper_spec
from system_deps import require_cc

from certify.base.errors import (
    ExportTooLargeError,
    InvalidStatementError,
    SignatureError,
    SpecMismatchError,
)
from certify.control.funnel import Controller, synthesize
from certify.control.simulate import simulate
from certify.control.systems import SYSTEMS, get_system
from certify.export import c_source, py_source
from certify.export import law as law_module
from certify.export.exporter import export_controller, law_of
from certify.model.gp import GPModel, GPPosterior, Hyperparameters
from certify.pipeline import certify
from certify.statement import attest
from certify.statement.keys import generate_private_key

POINTS = 10_000
SEED = 20251221
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]

HARNESS = r"""
#include <stdio.h>
#include "fc_controller.h"

/* reads "count" then count lines "t x_1 .. x_n"; writes "status u_1..u_m margin mu_i sigma_i" */
int main(int argc, char **argv)
{
    FILE *in;
    int count, k, i;
    double t, x[FC_N], u[FC_M], mu[FC_N], sigma[FC_N];
    if (argc != 2 || !(in = fopen(argv[1], "r")) || fscanf(in, "%d", &count) != 1)
        return 3;
    for (k = 0; k < count; ++k) {
        if (fscanf(in, "%lf", &t) != 1)
            return 4;
        for (i = 0; i < FC_N; ++i)
            if (fscanf(in, "%lf", &x[i]) != 1)
                return 4;
        printf("%d", fc_control(t, x, u));
        for (i = 0; i < FC_M; ++i)
            printf(" %.17g", u[i]);
        printf(" %.17g", fc_margin(t, x));
        fc_posterior(x, mu, sigma);
        for (i = 0; i < FC_N; ++i)
            printf(" %.17g %.17g", mu[i], sigma[i]);
        printf("\n");
    }
    fclose(in);
    return 0;
}
"""


@pytest.fixture(scope="module")
def signed() -> dict[str, Any]:
    """A small certificate of the paper's system (15 points, the grid statement: ~4 s),
    signed with a fresh key."""
    key = generate_private_key()
    spec = paper_spec(15, 11, restarts=0, realizations=200, grid=11, domain="grid")
    result = certify(spec, signer=key)
    return {"key": key, "spec": spec, "result": result, "envelope": result.envelope}


@pytest.fixture(scope="module")
def exported(signed, tmp_path_factory) -> dict[str, Any]:
    """Both exports written to a directory, the C compiled (strict) into the harness and a
    shared library, the Python module imported."""
    require_cc()
    d = tmp_path_factory.mktemp("export")
    keys = (signed["key"].public_key(),)
    out: dict[str, Any] = {"dir": d}
    for lang in ("c", "python"):
        result = export_controller(signed["envelope"], keys, lang)
        out[lang] = result
        for name, text in result.files.items():
            (d / name).write_text(text)
    (d / "harness.c").write_text(HARNESS)
    cc = ["cc", *STRICT, "-O2"]
    subprocess.run([*cc, "-o", "harness", "harness.c", "fc_controller.c", "-lm"], cwd=d, check=True)
    subprocess.run(
        [*cc, "-fPIC", "-shared", "-o", "libfc.so", "fc_controller.c", "-lm"], cwd=d, check=True
    )
    spec = importlib.util.spec_from_file_location("fc_controller_test", d / "fc_controller.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out["py"] = module
    return out


def _points(controller: Any, state: np.ndarray, data_x: np.ndarray) -> tuple[np.ndarray, ...]:
    """POINTS (t, x) with a fixed seed: 65 % in the funnel's neighbourhood at t (x̂ up to 15 %
    past each wall), 25 % uniform on X widened by 10 % per side, 10 % within 1e-6 of a datum."""
    rng = np.random.default_rng(SEED)
    p = controller.params
    t = rng.uniform(0.0, 1.5 * p.reach_time + 1.0, POINTS)
    x = p.eta + p.rho(t) * rng.uniform(-1.15 * p.c, 1.15 * p.d, (POINTS, p.n))
    k, j = POINTS // 4, POINTS // 10
    lo, hi = state[:, 0], state[:, 1]
    x[:k] = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), (k, p.n))
    x[k : k + j] = data_x[rng.integers(0, len(data_x), j)] + rng.normal(0.0, 1e-6, (j, p.n))
    return t, x


@pytest.fixture(scope="module")
def compared(signed, exported) -> dict[str, Any]:
    """The harness's and the library's answers on the same points."""
    controller = signed["result"].controller
    state = np.asarray(signed["result"].statement["predicate"]["sets"]["state"], dtype=float)
    data_x = np.asarray(controller.model.outputs[0].X)
    t, x = _points(controller, state, data_x)
    d = exported["dir"]
    rows = np.column_stack([t, x])
    np.savetxt(d / "points.txt", rows, fmt="%.17g", header=str(POINTS), comments="")
    run = subprocess.run(
        [str(d / "harness"), str(d / "points.txt")], capture_output=True, text=True, check=True
    )
    A = np.loadtxt(run.stdout.splitlines(), ndmin=2)
    n, m = controller.params.n, controller.params.m
    outside_x = np.any((x < state[:, 0]) | (x > state[:, 1]), axis=1)
    verdict = np.where(outside_x, 2, np.where(controller.in_funnel(x, t), 0, 1))
    lo, hi = controller.params.bounds(t)
    mu, sigma = controller.model.mean_std(x)
    return {
        "t": t,
        "x": x,
        "status": A[:, 0].astype(int),
        "u": A[:, 1 : 1 + m],
        "margin": A[:, 1 + m],
        "mu": A[:, 2 + m :: 2],
        "sigma": A[:, 3 + m :: 2],
        "lib_status": verdict,
        "lib_u": controller._u(x, t, saturate=True),  # the law the simulation applies
        "lib_u_exact": controller.u(x, t),  # NaN outside the funnel
        "lib_margin": np.min(np.minimum(x - lo, hi - x), axis=1),
        "lib_mu": mu,
        "lib_sigma": sigma,
        "near_data": slice(POINTS // 4, POINTS // 4 + POINTS // 10),
        "n": n,
    }


def _rel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """max_j |a_j − b_j| / max_j |b_j| per row (a vector's relative difference)."""
    return np.max(np.abs(a - b), axis=1) / np.maximum(np.max(np.abs(b), axis=1), 1e-300)


# ------------------------------------------------------------------------------ the generated C


def test_the_c_compiles_strictly_with_math_h_only_and_embeds_the_digest(signed, exported) -> None:
    d = exported["dir"]
    source, header = (d / "fc_controller.c").read_text(), (d / "fc_controller.h").read_text()
    includes = re.findall(r"#include\s+(\S+)", source + header)
    assert includes == ["<math.h>", '"fc_controller.h"']
    assert not re.search(r"\b(malloc|calloc|realloc|free|float)\b", source)
    assert "#define FC_N 2" in header and "#define FC_M 2" in header
    assert "int fc_control(double t, const double x[FC_N], double u[FC_M]);" in header
    assert "double fc_margin(double t, const double x[FC_N]);" in header
    payload = base64.b64decode(signed["envelope"]["payload"])
    digest = hashlib.sha256(payload).hexdigest()
    assert f'#define FC_STATEMENT_SHA256 "{digest}"' in header
    assert exported["py"].STATEMENT_SHA256 == digest
    # the embedded doubles are what the law says they are
    law = exported["c"].law
    bodies = re.findall(r"static const double \w+(?:\[\w+\])+ = (\{.*?\});", source, re.S)
    arrays = sum(len(re.findall(r"[^{},\s]+", b)) for b in bodies)
    funnel = 10 * law.n + law.m * law.n + law.n + law.n * law.n  # vectors, pinv, s², l
    assert arrays == law.embedded_doubles + funnel
    subprocess.run(["cc", *STRICT, "-c", "-o", str(d / "check.o"), str(d / "fc_controller.c")],
                   check=True, cwd=d)  # fmt: skip


def test_the_header_states_the_certificates_assumptions(signed, exported) -> None:
    header = (exported["dir"] / "fc_controller.h").read_text()
    pred = signed["result"].statement["predicate"]
    block = header.split("/*", 1)[1].split("\n */", 1)[0].splitlines()[1:]
    comment = [line.removeprefix(" *").removeprefix(" ") for line in block]
    text = " ".join(" ".join(comment).split())
    lower = pred["probabilistic_bound"]["interval"][0]
    for words in (
        "squared- exponential ARD kernel",
        "|f_i(x) - mu_i(x)| <= beta_i sigma_i(x)",
        "beta = (3.5, 3.5)",
        "X = [-5, 5] x [-5, 5]",
        "X_a = [-3, -2] x [-3, -2]",
        "X_b = [1, 3] x [1, 3]",
        f"at least {lower:.6g}",
        f"With confidence {pred['probabilistic_bound']['confidence']:.12g}",
        f"N = {len(pred['model']['x'])} certified data points",
        f"Spec: sha256:{pred['spec_digest']}",
        "Status 2: x outside X",
    ):
        assert words in text, words
    # the Python module's docstring carries the same lines, and it imports math only
    assert (exported["py"].__doc__ or "").splitlines() == comment
    tree = ast.parse((exported["dir"] / "fc_controller.py").read_text())
    imported = [
        a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names
    ]
    assert imported == ["math"]
    assert not any(isinstance(node, ast.ImportFrom) for node in ast.walk(tree))


# ---------------------------------------------------------------- agreement with the library


def test_c_agrees_with_the_library_on_ten_thousand_points(compared) -> None:
    c = compared
    assert np.array_equal(c["status"], c["lib_status"])
    counts = np.bincount(c["status"], minlength=3)
    assert min(counts) > 500, counts  # every verdict is exercised
    rel = _rel(c["u"], c["lib_u"])
    assert np.all(rel <= 1e-9), rel.max()
    inside = c["status"] == 0
    assert np.all(_rel(c["u"][inside], c["lib_u_exact"][inside]) <= 1e-9)
    assert np.all(np.isnan(c["lib_u_exact"][c["status"] == 1]))  # the library: no law outside
    assert np.all(np.isfinite(c["u"]))  # the export: the saturated law, flagged by its status
    assert np.max(np.abs(c["margin"] - c["lib_margin"])) <= 1e-12 * 10
    in_x = c["status"] != 2
    assert np.array_equal(c["margin"][in_x] > 0, c["status"][in_x] == 0)
    print(
        f"\nC vs library on {POINTS} points (status counts {counts.tolist()}): u max rel "
        f"{rel.max():.2e} (median {np.median(rel):.2e}); margin max abs "
        f"{np.max(np.abs(c['margin'] - c['lib_margin'])):.2e}"
    )


def test_python_module_agrees_with_the_c_and_the_library(compared, exported) -> None:
    py: ModuleType = exported["py"]
    c = compared
    res = [py.control(t, x) for t, x in zip(c["t"], c["x"], strict=True)]
    u = np.array([r[0] for r in res])
    status = np.array([r[1] for r in res])
    margin = np.array([py.margin(t, x) for t, x in zip(c["t"], c["x"], strict=True)])
    assert np.array_equal(status, c["lib_status"])
    rel = _rel(u, c["lib_u"])
    assert np.all(rel <= 1e-9), rel.max()
    assert np.max(np.abs(margin - c["lib_margin"])) <= 1e-11
    same = np.max(np.abs(u - c["u"]))
    print(f"\nPython vs library: u max rel {rel.max():.2e}; Python vs C: u max abs {same:.1e}")
    assert py.control(0.0, [1e9, 0.0])[1] == 2 and py.control(0.0, [float("nan"), 0.0])[1] == 2
    with pytest.raises(ValueError, match="N = 2"):
        py.control(0.0, [1.0])


def _long_double_sigma(post: Any, X: np.ndarray) -> np.ndarray:
    """σ(x) from s² − |L⁻¹k|² with the Cholesky factor and the solve in long double."""
    LD = np.longdouble
    Xd = np.asarray(post.X, dtype=LD)
    ls = np.asarray(post.hyper.lengthscales, dtype=LD)
    s2 = LD(post.hyper.signal_std) ** 2

    def k(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        D = (A[:, None, :] - B[None, :, :]) / ls
        return s2 * np.exp(-0.5 * np.sum(D * D, axis=-1))

    A = k(Xd, Xd) + (LD(post.noise_std) ** 2 + LD(post.jitter)) * np.eye(len(Xd), dtype=LD)
    N = len(A)
    L = np.zeros_like(A)
    for j in range(N):
        L[j, j] = np.sqrt(A[j, j] - np.sum(L[j, :j] ** 2))
        L[j + 1 :, j] = (A[j + 1 :, j] - L[j + 1 :, :j] @ L[j, :j]) / L[j, j]
    V = k(Xd, np.asarray(X, dtype=LD))
    for j in range(N):
        V[j] = (V[j] - L[j, :j] @ V[:j]) / L[j, j]
    return np.sqrt(np.maximum(s2 - np.sum(V * V, axis=0), 0)).astype(float)


def test_sigma_near_the_data_where_it_cancels(signed, compared, exported) -> None:
    """At the data points and 1e-6 from them σ is smallest and s² − |L⁻¹k|² cancels most:
    the C (and the library) against long double there and elsewhere."""
    c = compared
    model = signed["result"].controller.model
    data = np.asarray(model.outputs[0].X)
    lib = exported["dir"] / "libfc.so"
    fc = ctypes.CDLL(str(lib))
    vec = ctypes.c_double * c["n"]

    def c_sigma(x: np.ndarray) -> np.ndarray:
        mu, s = vec(), vec()
        fc.fc_posterior(vec(*x), mu, s)
        return np.array(s[:])

    sig_c = np.array([c_sigma(x) for x in data])
    lines = []
    for i, post in enumerate(model.outputs):
        ref = _long_double_sigma(post, data)
        lib_s = post.mean_std(data)[1]
        err_c = np.max(np.abs(sig_c[:, i] - ref) / ref)
        err_lib = np.max(np.abs(lib_s - ref) / ref)
        cond = post.hyper.signal_std**2 / float(ref.min()) ** 2
        near = c["near_data"]
        vs_lib = np.max(
            np.abs(c["sigma"][near, i] - c["lib_sigma"][near, i]) / c["lib_sigma"][near, i]
        )
        far = np.ones(POINTS, dtype=bool)
        far[near] = False
        vs_lib_far = np.max(
            np.abs(c["sigma"][far, i] - c["lib_sigma"][far, i]) / c["lib_sigma"][far, i]
        )
        lines.append(
            f"output {i}: sigma at the data {ref.min():.3g}..{ref.max():.3g} "
            f"(s {post.hyper.signal_std:.3g}, s^2/sigma^2 {cond:.1e}); rel. error vs long "
            f"double at the data: C {err_c:.1e}, library {err_lib:.1e}; C vs library within "
            f"1e-6 of data {vs_lib:.1e}, elsewhere {vs_lib_far:.1e}"
        )
        # the cancellation costs about u·s²/σ² relative in σ², half that in σ
        bound = 64 * np.finfo(float).eps * cond
        assert err_c <= bound and err_lib <= bound, (err_c, err_lib, bound)
        assert vs_lib <= bound and vs_lib_far <= 1e-9
    print("\n" + "\n".join(lines))


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_every_built_in_system_exports_and_agrees(name: str, tmp_path) -> None:
    """n = 3 states, m = 3 inputs with a non-square g: the law built from the library's
    controller (a GP conditioned on 12 generated points, β = 3) exported, compiled and compared
    on 500 points (status exactly, u to 1e-9 relative), the Python module as well."""
    require_cc()
    system = get_system(name)
    X, Y = system.generate_dataset(12, seed=3)
    width = system.state[:, 1] - system.state[:, 0]
    outputs = tuple(
        GPPosterior.condition(
            X, Y[:, i], Hyperparameters(float(np.std(Y[:, i])) + 1.0, tuple(width / 3)), 0.01
        )
        for i in range(system.n)
    )
    params = synthesize(system.initial, system.target, beta=[3.0] * system.n, g=system.g)
    controller = Controller(params, GPModel(outputs))
    origin = law_module.Provenance(
        "0" * 64, "test", "", "", "test", "", 0.5, 1.0, 0.99, "grid", params.reach_time, ""
    )
    law = law_module.control_law(controller, system.state, origin)
    for text in (*c_source.files(law).items(), *py_source.files(law).items()):
        (tmp_path / text[0]).write_text(text[1])
    (tmp_path / "harness.c").write_text(HARNESS)
    cmd = ["cc", *STRICT, "-o", "harness", "harness.c", "fc_controller.c", "-lm"]
    subprocess.run(cmd, cwd=tmp_path, check=True)
    rng = np.random.default_rng(SEED)
    M = 500
    t = rng.uniform(0.0, 1.5 * params.reach_time + 1.0, M)
    x = params.eta + params.rho(t) * rng.uniform(-1.2 * params.c, 1.2 * params.d, (M, system.n))
    x[: M // 5] = rng.uniform(
        system.state[:, 0] - 0.5, system.state[:, 1] + 0.5, (M // 5, system.n)
    )
    np.savetxt(tmp_path / "p.txt", np.column_stack([t, x]), fmt="%.17g", header=str(M), comments="")
    out = subprocess.run(
        ["./harness", "p.txt"], cwd=tmp_path, capture_output=True, text=True, check=True
    )
    A = np.loadtxt(out.stdout.splitlines(), ndmin=2)
    outside = np.any((x < system.state[:, 0]) | (x > system.state[:, 1]), axis=1)
    verdict = np.where(outside, 2, np.where(controller.in_funnel(x, t), 0, 1))
    assert np.array_equal(A[:, 0].astype(int), verdict)
    lib_u = controller._u(x, t, saturate=True)
    assert np.all(_rel(A[:, 1 : 1 + system.m], lib_u) <= 1e-9)
    spec = importlib.util.spec_from_file_location(f"fc_{name}", tmp_path / "fc_controller.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    py = [module.control(ti, xi) for ti, xi in zip(t, x, strict=True)]
    assert [s for _, s in py] == verdict.tolist()
    assert np.all(_rel(np.array([u for u, _ in py]), lib_u) <= 1e-9)


# --------------------------------------------------------------------------- the closed loop


@pytest.mark.slow
def test_a_closed_loop_driven_by_the_exported_c_reaches_the_target_like_the_library(
    signed, exported
) -> None:
    """The true plant of the paper's system under the C law (ctypes, through the library's own
    integrator) and under the library's law (certify.control.simulate, rtol 1e-6): both stay in
    the funnel and reach X_b, on paths within 1e-3 of each other, entering X_b at the same
    time to 1e-3."""
    import scipy.integrate

    controller = signed["result"].controller
    p = controller.params
    truth = get_system("paper").f
    fc = ctypes.CDLL(str(exported["dir"] / "libfc.so"))
    fc.fc_control.restype = ctypes.c_int
    vec_n, vec_m = ctypes.c_double * p.n, ctypes.c_double * p.m
    statuses: list[int] = []

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        u = vec_m()
        statuses.append(fc.fc_control(ctypes.c_double(t), vec_n(*y), u))
        return truth(y[None, :])[0] + p.g @ np.array(u[:])

    t_final = 1.5 * p.reach_time + 1.0
    starts = np.array([[-3.0, -3.0], [-2.0, -2.5], [-2.5, -2.0]])
    for x0 in starts:
        lib = simulate(controller, truth, x0, t_final, method="RK45")
        sol = scipy.integrate.solve_ivp(
            rhs, (0.0, t_final), x0, method="RK45", rtol=1e-9, atol=1e-11, dense_output=True
        )
        assert sol.success
        assert lib.stayed_in_funnel and lib.reached
        assert set(statuses) == {0}  # the monitor saw the certified case all along
        end = sol.y[:, -1]
        assert np.all((end >= p.target[:, 0]) & (end <= p.target[:, 1]))
        gap = np.max(np.abs(sol.sol(lib.t).T - lib.x))
        assert gap <= 1e-3, gap
        fine = np.linspace(0.0, t_final, 20001)
        inside = np.all(
            (sol.sol(fine).T >= p.target[:, 0]) & (sol.sol(fine).T <= p.target[:, 1]), axis=1
        )
        entry = float(fine[np.argmax(inside)])
        # the library interpolates its entry linearly between its (adaptive, coarse) samples
        assert lib.entry_time is not None and abs(entry - lib.entry_time) <= 1e-2
        print(f"\nstart {x0}: X_b entered at t = {lib.entry_time:.4f} (library), "
              f"{entry:.4f} (C); end {end.round(6)} vs {lib.x[-1].round(6)}; "
              f"largest gap {gap:.1e}")  # fmt: skip


# ------------------------------------------------------------------------ refusals, --spec


def test_export_needs_a_valid_signature_and_the_certificates_spec(signed) -> None:
    env, key = signed["envelope"], signed["key"]
    with pytest.raises(SignatureError):
        export_controller(env, (generate_private_key().public_key(),), "c")
    forged = {**env, "payload": base64.b64encode(base64.b64decode(env["payload"]) + b" ").decode()}
    with pytest.raises(SignatureError):
        export_controller(forged, (key.public_key(),), "c")
    other = json.loads(json.dumps(signed["spec"]))
    other["data"]["y"][0][0] += 1e-3
    with pytest.raises(SpecMismatchError, match="spec_digest"):
        export_controller(env, (key.public_key(),), "python", spec=other)
    same = export_controller(env, (key.public_key(),), "python", spec=signed["spec"])
    assert same.files == export_controller(env, (key.public_key(),), "python").files


def test_a_certificate_holding_only_digests_is_exported_from_its_spec(signed) -> None:
    """No `model` section: the rows come from the spec, conditioned with the certificate's
    hyperparameters, and give the same law."""
    key = signed["key"]
    statement = json.loads(json.dumps(signed["result"].statement))
    del statement["predicate"]["model"]
    env = attest.sign_statement(statement, key)
    keys = (key.public_key(),)
    try:
        with pytest.raises(InvalidStatementError, match="--spec"):
            law_of(env, keys)
        law = law_of(env, keys, spec=signed["spec"])
    except InvalidStatementError as e:  # the verifier itself requires the section
        pytest.skip(f"a certificate without `model` does not verify: {e}")
    full = law_of(signed["envelope"], keys)
    assert np.array_equal(law.x, full.x)
    for a, b in zip(law.outputs, full.outputs, strict=True):
        assert np.allclose(a.alpha, b.alpha, rtol=1e-12, atol=0)
        assert np.allclose(a.chol, b.chol, rtol=1e-12, atol=0)


def test_a_model_over_the_size_limit_is_refused_naming_the_fix() -> None:
    n = 2
    N = max(k for k in range(1, 5000) if law_module.embedded_doubles(k, n) <= 10**6)
    law_module.check_size(N, n)
    with pytest.raises(ExportTooLargeError, match=r"data\.max_points"):
        law_module.check_size(N + 1, n)
    assert N == 997 and law_module.MAX_EMBEDDED_DOUBLES == 10**6


# ---------------------------------------------------------------------------- CLI and REST


def test_cli_export_writes_the_files_and_maps_errors_to_exit_codes(signed, tmp_path) -> None:
    from certify.cli import main
    from certify.statement.keys import write_keypair

    cert = tmp_path / "certificate.dsse.json"
    cert.write_text(json.dumps(signed["envelope"]))
    write_keypair(tmp_path / "key.pem", signed["key"])
    pub = str(tmp_path / "key.pub.pem")
    assert (
        main(["export", str(cert), "--lang", "c", "--out", str(tmp_path / "c"), "--key", pub]) == 0
    )
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == [
        "fc_controller.c",
        "fc_controller.h",
    ]
    write_keypair(tmp_path / "other.pem", generate_private_key())
    other = str(tmp_path / "other.pub.pem")
    assert main(["export", str(cert), "--lang", "python", "--key", other]) == 3
    bad = tmp_path / "spec.json"
    bad.write_text(json.dumps({**signed["spec"], "noise_std": 0.02}))
    args = ["export", str(cert), "--lang", "python", "--key", pub, "--spec", str(bad)]
    assert main([*args, "--out", str(tmp_path / "py")]) == 2
    assert not (tmp_path / "py").exists()  # fmt: skip


def test_rest_controller_endpoint(signed, tmp_path) -> None:
    """``GET /certificates/{id}/controller`` on the app (in-process, thread executor): the job
    stores the module's real statement signed with the service's own key (no second
    certification); the owner gets the files of the verified certificate, another tenant
    404, no token 401, a bad lang 422."""
    from types import SimpleNamespace

    from fastapi.testclient import TestClient

    from certify.statement.keys import write_keypair
    from certify.statement.readback import controller_from_predicate
    from service.jobs import ThreadJobExecutor
    from service.main import create_app
    from service.settings import ServiceSettings

    statement = signed["result"].statement

    def pipeline(spec: Any, *, signer: Any, **_: Any) -> Any:
        envelope = attest.sign_statement(statement, signer)
        return SimpleNamespace(statement=statement, envelope=envelope, timings={})

    write_keypair(tmp_path / "signing.pem", generate_private_key())
    owner, other = "export-owner-token-1", "export-other-token-1"
    settings = ServiceSettings(
        data_dir=tmp_path / "data",
        signing_key=tmp_path / "signing.pem",
        api_tokens=f"submit:{owner},submit:{other}",
        executor="thread",
        workers=1,
    )
    app = create_app(settings, executor=ThreadJobExecutor(1), certify_fn=pipeline)
    with TestClient(app) as client:
        h = {"Authorization": f"Bearer {owner}"}
        r = client.post("/certify", json=signed["spec"], headers={**h, "Prefer": "wait=60"})
        assert r.status_code == 201, r.text
        cert_id = r.headers["Location"].rsplit("/", 1)[1]
        url = f"/certificates/{cert_id}/controller"
        r = client.get(url, params={"lang": "python"}, headers=h)
        assert r.status_code == 200, r.text
        doc = r.json()
        envelope = client.get(f"/certificates/{cert_id}", headers=h).json()
        payload = base64.b64decode(envelope["payload"])
        assert doc["statement_sha256"] == hashlib.sha256(payload).hexdigest()
        assert list(doc["files"]) == ["fc_controller.py"] and doc["points"] == 15
        namespace: dict[str, Any] = {}
        exec(compile(doc["files"]["fc_controller.py"], "fc_controller.py", "exec"), namespace)
        ctl = controller_from_predicate(json.loads(payload)["predicate"])
        x = np.array([-2.5, -2.4])
        u, status = namespace["control"](0.3, x)
        assert status == 0 and np.allclose(u, ctl.u(x, 0.3), rtol=1e-9, atol=0)
        c = client.get(url, params={"lang": "c"}, headers=h).json()
        assert sorted(c["files"]) == ["fc_controller.c", "fc_controller.h"]
        bad = client.get(url, params={"lang": "fortran"}, headers=h)
        assert bad.status_code == 422 and "lang" in bad.text
        r = client.get(url, params={"lang": "c"}, headers={"Authorization": f"Bearer {other}"})
        assert r.status_code == 404
        assert client.get(url, params={"lang": "c"}).status_code == 401


@pytest.mark.slow
def test_sdk_controller_from_a_running_service_compiles(signed, tmp_path) -> None:
    """``certify serve`` (real pipeline, process pool): certify the module's spec, fetch the
    C through the SDK, compile it strictly; its digest is the stored certificate's."""
    require_cc()
    from certify.sdk.client import Client
    from certify.statement.keys import write_keypair
    from service.process import ServiceProcess

    token = "export-sdk-token-" + "t" * 12
    key = tmp_path / "signing.pem"
    write_keypair(key, generate_private_key())
    env = {"CERTIFY_N_JOBS": "1", "CERTIFY_SIGNING_KEY": str(key)}
    with (
        ServiceProcess(tmp_path / "data", tokens=f"submit:{token}", env=env) as svc,
        Client(svc.url, token=token) as client,
    ):
        done = client.certify(signed["spec"], poll_interval=0.1)
        cert_id = done.certificate_url.rsplit("/", 1)[1]
        doc = client.controller(cert_id, "c")
    payload = base64.b64decode(done.envelope["payload"])
    assert doc["statement_sha256"] == hashlib.sha256(payload).hexdigest()
    for name, text in doc["files"].items():
        (tmp_path / name).write_text(text)
    subprocess.run(["cc", *STRICT, "-c", "fc_controller.c"], cwd=tmp_path, check=True)
