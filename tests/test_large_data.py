"""Issue 14 §2–3: learned noise, the fit subset and the data reduction (certify.model.subsets).

Independent references: scikit-learn's GaussianProcessRegressor (LML and optimum with a
WhiteKernel), a dense brute-force greedy for the pivoted-Cholesky selection, dense numpy for
the posterior on all rows, and the certificate read back by ``gp_model`` alone.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel
from specs import large_data_spec, merged, system_spec

from certify.base.deadline import Checkpoint
from certify.base.errors import CanceledError, InvalidStatementError, SpecError
from certify.bounds import correlation, covariance
from certify.bounds import montecarlo as mc
from certify.control.systems import paper_f
from certify.model import gp, subsets
from certify.model.gp import Hyperparameters
from certify.pipeline import certify
from certify.statement import attest, certificate
from certify.statement.keys import generate_private_key
from certify.statement.spec import Limits, parse_spec

KEY = generate_private_key()
GOLDEN = Path(__file__).with_name("data") / "given_noise_predicate.json"


def noisy(N: int, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5.0, 5.0, (N, 2))
    return X, paper_f(X) + noise * rng.standard_normal((N, 2))


# ------------------------------------------------------------------------------ learned noise


def test_lml_with_learned_noise_equals_sklearn_and_its_gradient_is_exact():
    X, Y = noisy(60, 0.05, 0)
    theta = np.array([1.2, 0.4, 1.8, math.log(0.03)])  # log s, log l1, log l2, log(σ_f/s)
    s, l1, l2 = np.exp(theta[:3])
    noise = s * math.exp(theta[3])
    lml, grad = gp.log_marginal_likelihood(theta, X, Y[:, 0], None)
    kernel = ConstantKernel(s**2, "fixed") * RBF([l1, l2], "fixed") + WhiteKernel(noise**2, "fixed")
    ref = GaussianProcessRegressor(kernel, alpha=0.0, optimizer=None).fit(X, Y[:, 0])
    assert lml == pytest.approx(ref.log_marginal_likelihood_value_, rel=1e-10)
    h = 1e-6
    fd = [
        (
            gp.log_marginal_likelihood(theta + h * e, X, Y[:, 0], None)[0]
            - gp.log_marginal_likelihood(theta - h * e, X, Y[:, 0], None)[0]
        )
        / (2 * h)
        for e in np.eye(4)
    ]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_learned_noise_optimum_matches_sklearn():
    X, Y = noisy(120, 0.1, 1)
    (r,) = gp.fit_outputs(X, Y[:, :1], None, restarts=2, seed=0, box_width=np.array([10, 10]))
    kernel = ConstantKernel(1.0, (1e-4, 1e6)) * RBF([1.0, 1.0], (1e-2, 1e4)) + WhiteKernel(
        1e-2, (1e-12, 1e2)
    )
    ref = GaussianProcessRegressor(kernel, alpha=0.0, n_restarts_optimizer=3, random_state=0)
    ref.fit(X, Y[:, 0])
    # at least as good an optimum, and the same one to optimiser precision
    assert r.fit_log_marginal_likelihood >= ref.log_marginal_likelihood_value_ - 1e-6
    assert r.fit_log_marginal_likelihood == pytest.approx(
        ref.log_marginal_likelihood_value_, abs=1e-3
    )
    assert r.noise_std == pytest.approx(math.sqrt(ref.kernel_.k2.noise_level), rel=1e-2)
    assert r.noise_fitted and len(r.at_bound) == 4


def test_learned_noise_recovers_the_true_level_within_its_interval():
    """Over 8 seeds the Laplace 95 % interval covers the true σ_f (two outputs, N = 150):
    at least 14 of 16 (a binomial(16, 0.95) count is ≥ 14 with probability 0.96), and the
    estimate is within 3 of its sds every time."""
    true = 0.05
    covered, total = 0, 0
    for seed in range(8):
        X, Y = noisy(150, true, 100 + seed)
        for r in gp.fit_outputs(X, Y, None, restarts=0, seed=seed, box_width=np.array([10, 10])):
            lo, hi = r.noise_interval
            covered += lo <= true <= hi
            total += 1
            assert abs(math.log(r.noise_std / true)) <= 3 * r.noise_log_sd
    assert covered >= total - 2, (covered, total)


def test_noise_learned_with_given_hyperparameters_only_moves_the_noise():
    X, Y = noisy(80, 0.02, 2)
    h = Hyperparameters(3.0, (2.0, 6.0))
    (r,) = gp.fit_outputs(X, Y[:, :1], None, [h], restarts=1)
    assert r.hyper == h and not r.fitted and r.noise_fitted
    assert r.at_bound[:3] == (False, False, False)
    # the optimum over σ_f alone: the derivative in log ρ vanishes there
    theta = np.append(h.theta, math.log(r.noise_std / h.signal_std))
    _, grad = gp.log_marginal_likelihood(theta, X, Y[:, 0], None)
    assert abs(grad[-1]) < 1e-3


def test_noise_std_accepts_a_number_or_exactly_fit():
    spec = system_spec("paper", 10, 0)
    assert parse_spec({**spec, "noise_std": "fit"}).noise_std == "fit"
    assert parse_spec({**spec, "noise_std": 0.02}).noise_std == 0.02
    for bad in ("0.01", "FIT", "auto", True, None, [0.01], -0.01, 0.0, float("nan")):
        with pytest.raises(SpecError) as e:
            parse_spec({**spec, "noise_std": bad})
        assert [p.field for p in e.value.problems] == ["noise_std"], bad


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("gp.fit_points", "1000"),
        ("gp.fit_points", 1000.0),
        ("gp.fit_points", True),
        ("gp.fit_points", 0),
        ("data.max_points", "5000"),
        ("data.max_points", 5000.0),
        ("data.max_points", False),
        ("data.max_points", -1),
    ],
)
def test_new_counts_are_never_coerced(path, value):
    spec = copy.deepcopy(system_spec("paper", 10, 0))
    section, key = path.split(".")
    spec[section] = {**(spec[section] or {}), key: value}
    with pytest.raises(SpecError) as e:
        parse_spec(spec)
    assert path in [p.field for p in e.value.problems]


def test_rows_beyond_the_model_limit_need_a_reduction():
    spec = system_spec("paper", 30, 0)
    tight = Limits(max_points=30, max_model_points=20)
    with pytest.raises(SpecError) as e:
        parse_spec(spec, tight)
    assert {p.field for p in e.value.problems} == {"data.max_points", "gp.fit_points"}
    assert "CERTIFY_MAX_MODEL_POINTS" in str(e.value)
    spec["data"]["max_points"] = 20
    spec["gp"] = {**spec["gp"], "fit_points": 20}
    assert parse_spec(spec, tight).data.max_points == 20
    assert Limits().max_points >= 20_000


# ------------------------------------------------------------------------------ subset rules


def test_maximin_subset_is_deterministic_and_space_filling():
    X = np.random.default_rng(3).normal(size=(2000, 2)) * [1.0, 30.0]
    a = subsets.maximin_subset(X, 100, seed=5)
    assert a == subsets.maximin_subset(X, 100, seed=5)
    assert a.indices != subsets.maximin_subset(X, 100, seed=6).indices
    assert len(set(a.indices)) == 100 and list(a.indices) == sorted(a.indices)
    Z = subsets.standardize(X)

    def min_gap(idx) -> float:
        P = Z[np.asarray(idx)]
        D = np.sqrt(((P[:, None] - P[None]) ** 2).sum(-1))
        return float(D[np.triu_indices(len(P), 1)].min())

    rng = np.random.default_rng(0)
    randoms = [min_gap(rng.choice(len(X), 100, replace=False)) for _ in range(20)]
    assert min_gap(a.indices) > max(randoms)


def dense_greedy(X, k, ls, rho, seed):
    """Brute force: at each step the unchosen row of largest posterior variance given noisy
    observations (noise ρ²) at the chosen rows, by a dense solve; ties by the permutation."""
    perm = np.random.default_rng(seed).permutation(len(X))
    Z = X[perm] / np.asarray(ls)
    K = np.exp(-0.5 * ((Z[:, None] - Z[None]) ** 2).sum(-1))
    chosen: list[int] = []
    for _ in range(k):
        if chosen:
            S = np.asarray(chosen)
            A = K[np.ix_(S, S)] + rho**2 * np.eye(len(S))
            var = 1.0 - np.einsum("ij,ji->i", K[:, S], np.linalg.solve(A, K[S, :]))
        else:
            var = np.ones(len(X))
        var[chosen] = -np.inf
        chosen.append(int(np.argmax(var)))
    return [int(perm[p]) for p in chosen]


def test_pivoted_cholesky_selection_equals_dense_greedy():
    X = np.random.default_rng(4).uniform(-3, 3, (150, 2))
    for ls, rho in (((1.0, 2.0), 0.05), ((0.5, 0.5), 1e-3), ((2.0, 3.0), 1e-4)):
        want = dense_greedy(X, 40, ls, rho, seed=1)
        for method in ("exact", "low_rank"):
            order, worst = subsets.greedy_variance_order(X, 40, ls, rho, seed=1, method=method)
            assert order == want, (ls, rho, method)
            assert 0 < worst < 1
    with pytest.raises(CanceledError):
        subsets.greedy_variance_order(
            X, 100, (1.0, 1.0), 0.1, 0, check=Checkpoint(lambda: True).poll("fit")
        )


def test_posterior_on_all_rows_after_a_subset_fit_equals_dense_numpy():
    X, Y = noisy(400, 0.02, 5)
    built = subsets.build_model(
        X, Y, 0.02, None, restarts=0, seed=0, box_width=None, fit_points=100, max_points=None
    )
    assert built.fit_subset is not None and built.fit_subset.points == 100
    assert built.reduction is None
    Xs = np.random.default_rng(6).uniform(-5, 5, (50, 2))
    for i, post in enumerate(built.model.outputs):
        assert len(post.X) == 400
        s, l = post.hyper.signal_std, np.asarray(post.hyper.lengthscales)

        def k(A, B, s=s, l=l):
            return s**2 * np.exp(-0.5 * (((A[:, None] - B[None]) / l) ** 2).sum(-1))

        A = k(X, X) + (0.02**2 + post.jitter) * np.eye(400)
        mu = k(Xs, X) @ np.linalg.solve(A, Y[:, i])
        var = s**2 - np.einsum("ij,ji->i", k(Xs, X), np.linalg.solve(A, k(X, Xs)))
        got_mu, got_sd = post.mean_std(Xs)
        np.testing.assert_allclose(got_mu, mu, rtol=1e-7, atol=1e-9 * np.abs(mu).max())
        np.testing.assert_allclose(got_sd**2, var, rtol=1e-5, atol=1e-12 * s**2)


# ------------------------------------------------------------------------------ Monte-Carlo factor


def long_double_cov(post, P):
    """Dense reference in long double: K_y, its Cholesky by plain loops, C = k_PP − VᵀV."""
    LD = np.longdouble
    l = np.asarray(post.hyper.lengthscales, LD)
    s2 = LD(post.hyper.signal_std) ** 2

    def k(A, B):
        D = (np.asarray(A, LD)[:, None, :] - np.asarray(B, LD)[None, :, :]) / l
        return s2 * np.exp(-np.sum(D * D, axis=-1) / 2)

    N = len(post.X)
    Ky = k(post.X, post.X) + LD(post.noise_std**2 + post.jitter) * np.eye(N, dtype=LD)
    L = np.zeros_like(Ky)
    for j in range(N):
        L[j, j] = np.sqrt(Ky[j, j] - L[j, :j] @ L[j, :j])
        L[j + 1 :, j] = (Ky[j + 1 :, j] - L[j + 1 :, :j] @ L[j, :j]) / L[j, j]
    B = k(post.X, P)
    V = np.zeros_like(B)
    for i in range(N):
        V[i] = (B[i] - L[i, :i] @ V[:i]) / L[i, i]
    return k(P, P) - V.T @ V


def test_low_rank_extended_covariance_is_as_accurate_as_long_double():
    """The large-N path (long-double low-rank prior factor) against a dense long-double
    reference, where float64 loses five digits (paper hyperparameters, σ_f = 0.01). The
    reference's own rounding is eps_LD·cond(K_y) ≈ 3·10⁻⁸ here; benchmarks/large_data.py
    compares against 128-bit ball arithmetic."""
    X, Y = noisy(300, 0.01, 8)
    model = gp.fit_model(X, Y, 0.01, [Hyperparameters(316.0, (2.9, 177.0))] * 2)
    post = model.outputs[0]
    P = mc.grid_points(np.array([[-5.0, 5.0], [-5.0, 5.0]]), [9, 9])
    C = long_double_cov(post, P)
    var = np.diag(C)
    low = covariance.covariance_source(post, P, "extended_low_rank")
    assert low.precision == "extended_low_rank" and 0 < low.rank < 300
    f64 = covariance.Float64Covariance(post, P)
    err_low = float(np.max(np.abs(low.var - var) / var))
    err_f64 = float(np.max(np.abs(f64.var - var.astype(float)) / var))
    assert err_low < 5e-8 and err_f64 > 100 * err_low
    scale = np.sqrt(np.outer(var, var))
    for p in (0, 40, 77):
        assert np.max(np.abs(low.column(p) - C[:, p]) / scale[:, p]) < 5e-8
    f = correlation.factor_correlation(post, P, 1e-8, precision="extended_low_rank")
    assert f.info.prior_rank == low.rank and f.info.tolerance_reached


# ------------------------------------------------------------------------------ certificates


#: A learned noise level, the GP fitted on 60 of the rows, the data reduced to 80 of 200.
REDUCED = {"noise_std": "fit", "gp": {"fit_points": 60}, "data": {"max_points": 80}}


@pytest.fixture(scope="module")
def reduced():
    s = merged(large_data_spec(), REDUCED)
    return certify(s, signer=KEY)


def test_certificate_with_learned_noise_and_reduced_data_verifies(reduced):
    st = reduced.statement
    schema = json.loads(certificate.SCHEMA_PATH.read_text(encoding="utf-8"))
    jsonschema.validate(st, schema, cls=jsonschema.Draft202012Validator)
    assert attest.verify_envelope(reduced.envelope, [KEY.public_key()]).statement == st
    pred = st["predicate"]
    g = pred["gp"]
    assert g["data_points"] == 200 and g["model_points"] == 80
    assert g["fit_subset"]["rule"] == "maximin" and g["fit_subset"]["points"] == 60
    red = g["reduction"]
    assert red["rule"] == "greedy_posterior_variance" and red["points"] == 80
    for i, dim in enumerate(g["dimensions"]):
        assert dim["noise_source"] == "fitted"
        lo, hi = dim["noise_std_interval"]
        assert lo < dim["noise_std"] < hi
        assert pred["model"]["outputs"][i]["noise_std"] == dim["noise_std"]
        assert reduced.model.outputs[i].noise_std == dim["noise_std"]
    # the verifier's side: the rows of `model` are the recorded rows of the data ...
    data = reduced.problem.data
    idx = np.asarray(red["indices"])
    np.testing.assert_array_equal(np.asarray(pred["model"]["x"]), data.x[idx])
    certificate.check_model_rows(pred)
    # ... and μ, σ rebuilt from the certificate alone equal the pipeline's
    rebuilt = certificate.controller_from_predicate(pred).model
    Z = np.random.default_rng(7).uniform(-5, 5, (100, 2))
    for a, b in zip(rebuilt.mean_std(Z), reduced.model.mean_std(Z), strict=True):
        np.testing.assert_array_equal(a, b)


def test_tampered_reduction_is_refused(reduced):
    pred = copy.deepcopy(reduced.predicate)
    pred["model"]["outputs"][0]["y"][0] += 1e-9
    with pytest.raises(InvalidStatementError, match="rows_sha256"):
        certificate.check_model_rows(pred)
    pred = copy.deepcopy(reduced.predicate)
    pred["gp"]["reduction"]["indices"][0] += 1
    with pytest.raises(InvalidStatementError):
        certificate.check_model_rows(pred)


def strip_new(obj):
    """The predicate without the fields this issue added (the numbers stay)."""
    if isinstance(obj, dict):
        drop = {"noise_source", "model_points"}
        return {k: strip_new(v) for k, v in obj.items() if k not in drop}
    if isinstance(obj, list):
        return [strip_new(v) for v in obj]
    return obj


def golden_numbers(pred) -> dict:
    return strip_new(
        {
            "gp": pred["gp"],
            "deterministic_bound": pred["deterministic_bound"],
            "model": pred["model"],
            "controller": {k: pred["controller"][k] for k in ("beta", "rho0", "rho_inf", "eta")},
            "probabilistic_bound": {
                k: pred["probabilistic_bound"][k]
                for k in ("beta", "successes", "interval", "scenario_beta", "per_dimension")
            },
        }
    )


def golden_rel_tolerance(model) -> float:
    """How far another BLAS kernel may move this certificate's floats: √n · u · κ(K + σ_f² I).

    Every float here comes through solves with an output's K + σ_f² I: the fit's LML and its
    gradient, σ̄, the posterior whose grid correlation the Monte-Carlo factors. A kernel
    (OpenBLAS SkylakeX, Haswell, Sandybridge, Nehalem, MKL, ...) changes only the rounding
    (summation order, FMA), and a backward-stable Cholesky solve turns rounding into a relative
    forward error of order u·κ (Higham, Accuracy and Stability, Thm 10.4), with a constant
    that grows like √n for rounding errors of random sign (Higham and Mary 2019; the worst
    case is ~n). L-BFGS-B takes the same accept/reject decisions under perturbations this
    small, so its end point, the fitted θ, moves by O(u·κ) as well, and so does everything
    downstream. Here κ ≈ 1.5e10 (output 0; 2e9 for output 1) and n = 200, so u·κ ≈ 1.7e-6 and
    the tolerance ≈ 2.4e-5. Measured against the golden file (written under SkylakeX), the
    largest relative deviation of any float: SkylakeX 0 (bitwise), Haswell (also what
    OPENBLAS_CORETYPE=Zen selects on this CPU) 1.8e-6, Sandybridge 1.3e-6, Nehalem 3.9e-6, each
    at scenario_beta[0] (the fitted s and l move by ≤ 7e-7); 2.2e-7 reported on an AMD EPYC.
    The old 1e-10 sat below all of them: only the golden file's own machine could pass."""
    u = float(np.finfo(np.float64).eps) / 2
    kappa = max(
        np.linalg.cond(gp.se_ard(o.X, o.X, o.hyper) + o.noise_std**2 * np.eye(len(o.X)))
        for o in model.outputs
    )
    return math.sqrt(len(model.outputs[0].X)) * u * kappa


def assert_same(got, want, where="predicate", rel=1e-10):
    """Equal structure, equal integers and strings; floats equal to ``rel`` relative."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), where
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}", rel)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (a, b) in enumerate(zip(got, want, strict=True)):
            assert_same(a, b, f"{where}[{i}]", rel)
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=rel, abs=1e-300), where
    else:
        assert got == want, where


def test_a_given_noise_keeps_todays_certificate():
    """The golden numbers were written by main before this issue (85f5eff) for the same spec
    (tests/data/given_noise_predicate.json): a given noise_std gives the same certificate."""
    r = certify(large_data_spec())
    want = json.loads(GOLDEN.read_text(encoding="utf-8"))
    rel = golden_rel_tolerance(r.model)
    assert 1e-6 < rel < 1e-4  # the conditioning this tolerance was measured at (docstring)
    assert_same(golden_numbers(r.predicate), want, rel=rel)
    assert all(d["noise_source"] == "given" for d in r.predicate["gp"]["dimensions"])
    assert "noise_std" not in r.predicate["model"]["outputs"][0]


# ------------------------------------------------------------------------------ n_jobs


def test_every_stage_honours_n_jobs(monkeypatch):
    """RunOptions(n_jobs=1) on a box-domain run with learned noise and a reduction: no stage
    starts a worker process, every joblib.Parallel runs with one job, and the run summary says
    one process per stage (the box bound once ran its two outputs in two loky workers)."""
    import joblib
    import psutil

    from certify.pipeline import RunOptions

    used: list[int] = []
    call = joblib.Parallel.__call__

    def recording(self, iterable):
        used.append(int(joblib.effective_n_jobs(self.n_jobs)))
        return call(self, iterable)

    monkeypatch.setattr(joblib.Parallel, "__call__", recording)
    s = merged(large_data_spec(), REDUCED)
    s["montecarlo"]["domain"] = "box"
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    r = certify(s, options=RunOptions(n_jobs=1))
    started = {p.pid for p in me.children(recursive=True)} - before
    assert r.box is not None and len(r.model.outputs) == 2
    assert used, "the box bound of two outputs goes through joblib.Parallel"
    assert set(used) == {1}, f"a stage ran joblib with {used} jobs although n_jobs=1"
    assert not started, f"worker processes started: {sorted(started)}"
    assert {s.stage for s in r.stages} >= {"fit", "sigma_bar", "montecarlo", "box_bound"}
    assert all(s.processes == 1 for s in r.stages), r.stages
    assert r.box.workers == 1 and r.montecarlo.workers == 1
