"""Monte-Carlo engine: the factor against dense computations, exactness of the residual
shortcut, agreement with an exact dense sampler, determinism, cancellation and progress."""

from __future__ import annotations

import itertools
import math

import joblib
import numpy as np
import pytest
import scipy.stats

from certify.base.errors import ArgumentError, CanceledError
from certify.bounds import correlation, covariance
from certify.bounds import montecarlo as mc
from certify.bounds.stats import bound_for_beta
from certify.model.gp import GPModel, Hyperparameters, fit_model
from certify.statement.certificate import sampler_section

BOX = [[-5.0, 5.0], [-5.0, 5.0]]
PAPER_HYPER = [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]


def case_study_f(X: np.ndarray) -> np.ndarray:
    """f1 = x1 + (cos x1 − 1) x2, f2 = −s(x1) + x2, s(x) = 1/(1+e^{−2x}) − 0.5."""
    x1, x2 = X[:, 0], X[:, 1]
    s = 1.0 / (1.0 + np.exp(-2.0 * x1)) - 0.5
    return np.stack([x1 + (np.cos(x1) - 1.0) * x2, -s + x2], axis=1)


@pytest.fixture(scope="module")
def paper_model() -> GPModel:
    """50 uniform points in X, σ_f = 0.01, the paper's published hyperparameters."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-5, 5, (50, 2))
    Y = case_study_f(X) + 0.01 * rng.standard_normal((50, 2))
    return fit_model(X, Y, 0.01, PAPER_HYPER)


@pytest.fixture(scope="module")
def smooth_model() -> GPModel:
    """A well-conditioned model (s = 1, noise 0.1) where float64 covariances are accurate."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-5, 5, (30, 2))
    Y = np.sin(X) + 0.1 * rng.standard_normal((30, 2))
    return fit_model(X, Y, 0.1, [Hyperparameters(1.0, (1.5, 2.0))] * 2)


# ---------------------------------------------------------------------------------------------
# grid and covariance


def test_grid_points_are_the_linspace_product():
    box, G = [[-5.0, 5.0], [-1.0, 2.0]], [4, 3]
    P = mc.grid_points(box, G)
    ref = list(itertools.product(np.linspace(-5, 5, 4), np.linspace(-1, 2, 3)))
    np.testing.assert_array_equal(P, np.array(ref))
    with pytest.raises(ArgumentError):
        mc.grid_points([[1.0, 0.0], [0.0, 1.0]], [3, 3])
    with pytest.raises(ArgumentError):
        mc.grid_points(box, [3])
    with pytest.raises(ArgumentError):
        mc.grid_points(box, [1, 3])


def long_double_posterior_cov(post, P):
    """Independent reference: K_y, its Cholesky, and C = k(P,P) − k_Pᵀ K_y⁻¹ k_P, all in
    long double by plain loops (no refinement, no float64 factor)."""
    LD = np.longdouble
    l = np.asarray(post.hyper.lengthscales, LD)
    s2 = LD(post.hyper.signal_std) ** 2

    def k(A, B):
        D = (np.asarray(A, LD)[:, None, :] - np.asarray(B, LD)[None, :, :]) / l
        return s2 * np.exp(-np.sum(D * D, axis=-1) / 2)

    X = post.X
    N = len(X)
    Ky = k(X, X) + LD(post.noise_std**2 + post.jitter) * np.eye(N, dtype=LD)
    L = np.zeros_like(Ky)
    for j in range(N):
        L[j, j] = np.sqrt(Ky[j, j] - L[j, :j] @ L[j, :j])
        L[j + 1 :, j] = (Ky[j + 1 :, j] - L[j + 1 :, :j] @ L[j, :j]) / L[j, j]
    B = k(X, P)
    V = np.zeros_like(B)
    for i in range(N):  # forward substitution L V = B
        V[i] = (B[i] - L[i, :i] @ V[:i]) / L[i, i]
    return k(P, P) - V.T @ V


def test_extended_covariance_matches_long_double_reference(paper_model):
    P = mc.grid_points(BOX, [12, 12])
    for post in paper_model.outputs:
        C_ref = long_double_posterior_cov(post, P)
        var_ref = np.diag(C_ref)
        cov = covariance.ExtendedCovariance(post, P)
        scale = np.sqrt(np.outer(var_ref, var_ref))
        assert np.max(np.abs(cov.var - var_ref) / var_ref) < 2e-8
        for p in (0, 17, 77, 143):
            col = cov.column(p)
            assert np.max(np.abs(col - C_ref[:, p]) / scale[:, p]) < 2e-8
        # float64 (the model's own formulas) agrees to its rounding level only
        assert np.max(np.abs(post.var(P) - var_ref.astype(float)) / var_ref) < 1e-4
        f64 = covariance.Float64Covariance(post, P)
        np.testing.assert_allclose(f64.column(17), post.cov(P, P[17:18])[:, 0], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# factor


def test_factor_reproduces_dense_correlation(smooth_model):
    P = mc.grid_points(BOX, [20, 20])
    tol = 1e-6
    for precision in ("extended", "float64"):
        for post in smooth_model.outputs:
            f = correlation.factor_correlation(post, P, tol, precision=precision)
            R = correlation.dense_correlation(post, P)
            S = f.correlation()
            np.testing.assert_allclose(np.diag(S), 1.0, rtol=0, atol=1e-12)
            E = R - f.F @ f.F.T  # the residual correlation the sampler replaces
            off = ~np.eye(len(P), dtype=bool)
            assert np.max(np.abs(R - S)[off]) <= tol + 1e-10
            bound = np.sqrt(np.outer(f.residual, f.residual))
            assert np.all(np.abs(E[off]) <= bound[off] + 1e-10)  # Cauchy–Schwarz, E ⪰ 0
            assert f.info.max_residual_variance <= tol and f.info.tolerance_reached
            assert f.info.precision == precision and 0 < f.rank < len(P)


def test_factor_of_paper_model_against_long_double_dense(paper_model):
    """At the paper's hyperparameters float64 is not accurate enough; long double is."""
    P = mc.grid_points(BOX, [12, 12])
    tol = 1e-8
    for post in paper_model.outputs:
        C = long_double_posterior_cov(post, P)
        s = np.sqrt(np.diag(C))
        R = (C / np.outer(s, s)).astype(float)
        f = correlation.factor_correlation(post, P, tol)
        S = f.correlation()
        np.testing.assert_allclose(np.diag(S), 1.0, rtol=0, atol=1e-12)
        off = ~np.eye(len(P), dtype=bool)
        assert np.max(np.abs(R - S)[off]) <= tol + 1e-9
        assert f.info.max_residual_variance <= f.info.tolerance
        assert f.info.sigma_rel_diff_vs_model < 1e-4


def test_residual_correlations_have_both_signs(paper_model):
    """Backs the documented caveat: the replaced residual is not non-negatively correlated,
    so Slepian's lemma does not make the independent residual conservative."""
    P = mc.grid_points(BOX, [15, 15])
    post = paper_model.outputs[0]
    f = correlation.factor_correlation(post, P, 1e-3)
    C = long_double_posterior_cov(post, P)
    s = np.sqrt(np.diag(C))
    E = (C / np.outer(s, s)).astype(float) - f.F @ f.F.T
    off = ~np.eye(len(P), dtype=bool)
    assert E[off].min() < -1e-6 and E[off].max() > 1e-6


def test_sampled_marginals_are_standard_normal(paper_model):
    P = mc.grid_points(BOX, [30, 30])
    S = 20000
    rng = np.random.default_rng(5)
    for post in paper_model.outputs:
        f = correlation.factor_correlation(post, P)
        row = np.sum(f.F * f.F, axis=1) + f.residual
        np.testing.assert_allclose(row, 1.0, rtol=0, atol=1e-12)  # exact unit variance
        G = f.sample(rng, S)
        assert np.max(np.abs(G.mean(axis=0))) < 5 / math.sqrt(S)
        assert np.max(np.abs(G.var(axis=0) - 1.0)) < 5 * math.sqrt(2 / S)


# ---------------------------------------------------------------------------------------------
# residual shortcut


@pytest.mark.parametrize("cut", [1.0, 2.5, mc.TAIL_CUT])
def test_residual_shortcut_is_exact_in_law(cut):
    """sup_abs_with_residual draws max_j |a_j + s_j e_j| exactly: compare with brute force."""
    rng = np.random.default_rng(7)
    M, Mp, reps = 50, 64, 4000  # 14 padding columns
    a = np.zeros(Mp)
    a[:M] = 2.0 + 0.05 * rng.standard_normal(M) * np.sign(rng.standard_normal(M))
    a[:M] *= np.sign(rng.standard_normal(M))
    s = np.zeros(Mp)
    s[:M] = rng.uniform(0.0, 0.2, M)
    A = np.tile(a, (reps, 1))
    T = mc.sup_abs_with_residual(A.copy(), s, float(s.max()), rng, cut, points=M)
    brute = np.max(np.abs(a[:M] + s[:M] * rng.standard_normal((reps, M))), axis=1)
    assert scipy.stats.ks_2samp(T, brute).pvalue > 1e-3
    assert abs(T.mean() - brute.mean()) < 4 * brute.std() / math.sqrt(reps / 2)


def test_tail_normal_is_the_conditioned_normal():
    rng = np.random.default_rng(8)
    cut = 1.5
    e = mc._tail_normal(rng, 20000, cut)
    assert np.all(np.abs(e) > cut)
    ref = rng.standard_normal(200000)
    ref = ref[np.abs(ref) > cut][:20000]
    assert scipy.stats.ks_2samp(e, ref).pvalue > 1e-3
    t = mc._truncated_normal(rng, 20000, cut)
    assert np.all(np.abs(t) <= cut)


# ---------------------------------------------------------------------------------------------
# against the exact dense sampler


def test_probability_agrees_with_exact_dense_sampler(paper_model):
    grid, S, conf = [30, 30], 20000, 1 - 1e-6
    dense = mc.sample_sup_statistics_dense(paper_model, BOX, grid, S, seed=11)
    ours = mc.sample_sup_statistics(paper_model, BOX, grid, S, seed=12, n_jobs=1).T
    prev = (-1, -1)
    for beta in (2.8, 3.1, 3.4, 3.8, 4.3):
        bd, bo = bound_for_beta(dense, beta, conf), bound_for_beta(ours, beta, conf)
        assert bd.interval.lo <= bo.interval.hi and bo.interval.lo <= bd.interval.hi
        assert bd.successes >= prev[0] and bo.successes >= prev[1]  # monotone in β
        prev = (bd.successes, bo.successes)
    assert 0.2 < bound_for_beta(ours, 2.8, conf).estimate < 0.8  # the range is informative
    for i in range(2):
        assert scipy.stats.ks_2samp(dense[:, i], ours[:, i]).pvalue > 1e-4


def float32_sup_change_bound(rank: int, max_residual_variance: float) -> float:
    """A bound of |T32 − T64| for one output, from float32 rounding alone (any BLAS kernel).

    Per realization the engine computes a = F z (F the (M, k) correlation factor, k its rank,
    z ~ N(0, I_k)), then T = max_j |a_j + s_j e_j| with s_j² the residual variance. In float32,
    z and F are rounded (relative error ≤ u = 2⁻²⁴ each) and the GEMM accumulates in float32:
    for any summation order, blocked, vectorised or fused (Higham, Accuracy and Stability,
    Thm 3.5 / §3.5), |â_j − a_j| ≤ (k + 2) u (|F| |z|)_j to first order. Row j of F has
    ‖F_j‖₂² = 1 − s_j² ≤ 1 (the correlation's unit diagonal), so (|F||z|)_j ≤ ‖z‖₂ by
    Cauchy–Schwarz, and ‖z‖₂ ≤ √k + 6 for all rows here (χ_k concentrates: P(‖z‖ > √k + t)
    ≤ e^(−t²/2), 1.5e-8 at t = 6; the seed fixes the draws). max_j |·| is 1-Lipschitz in the
    sup norm, so that bounds |ΔT| while both runs draw the same residual terms e. They need not:
    how many points can attain the max (and so how many e are drawn) is decided on â, and a
    point crossing that threshold shifts the later e of its chunk. Then each T is still within
    c·s_max of max_j |a_j| (|e| ≤ c = TAIL_CUT, bar a tail draw of probability < 1e-5 per
    realization), adding 2 c s_max. Measured here: ≤ 3.3e-6 (SkylakeX and Haswell kernels);
    1.04e-4 reported on an AMD EPYC (SkylakeX), where the residual term shifted: the round
    1e-4 this replaces sat inside that spread."""
    u32 = float(np.finfo(np.float32).eps) / 2
    rounding = (rank + 2) * u32 * (np.sqrt(rank) + 6.0)
    return rounding + 2.0 * mc.TAIL_CUT * np.sqrt(max_residual_variance)


def test_float32_product_does_not_change_T_materially(paper_model):
    a = mc.sample_sup_statistics(paper_model, BOX, [40, 40], 2048, 3, n_jobs=1, dtype="float32")
    b = mc.sample_sup_statistics(paper_model, BOX, [40, 40], 2048, 3, n_jobs=1, dtype="float64")
    assert a.dtype == "float32" and b.dtype == "float64"
    assert all(f.dtype == "float32" for f in a.factors)
    for i, (fa, fb) in enumerate(zip(a.factors, b.factors, strict=True)):
        assert fa.rank == fb.rank  # the factor is computed in float64 either way
        bound = float32_sup_change_bound(
            fa.rank, max(fa.max_residual_variance, fb.max_residual_variance)
        )
        assert bound < 2e-3  # "not materially": T ≈ 4.5 moves by < 0.05 %
        assert np.max(np.abs(a.T[:, i] - b.T[:, i])) <= bound, i
    for beta in (3.0, 3.5, 4.0):
        assert (
            abs(
                bound_for_beta(a.T, beta, 0.99).successes
                - bound_for_beta(b.T, beta, 0.99).successes
            )
            <= 1
        )


# ---------------------------------------------------------------------------------------------
# determinism, parallelism, cancellation, metadata


def test_identical_T_for_any_workers_and_batch_size(paper_model):
    def run(**kw):
        return mc.sample_sup_statistics(paper_model, BOX, [25, 25], 1000, 42, **kw).T

    ref = run(n_jobs=1, batch_size=128)
    np.testing.assert_array_equal(ref, run(n_jobs=2, batch_size=128))
    np.testing.assert_array_equal(ref, run(n_jobs=2, batch_size=300))
    np.testing.assert_array_equal(ref, run(n_jobs=1))
    with joblib.parallel_config(backend="threading", n_jobs=2):
        np.testing.assert_array_equal(ref, run())
    other = mc.sample_sup_statistics(paper_model, BOX, [25, 25], 1000, 43, n_jobs=1).T
    assert not np.array_equal(ref, other)


def test_progress_reaches_total_and_cancel_raises(paper_model):
    seen: list[tuple[int, int]] = []
    mc.sample_sup_statistics(
        paper_model,
        BOX,
        [20, 20],
        700,
        0,
        n_jobs=1,
        batch_size=128,
        progress=lambda d, t: seen.append((d, t)),
    )
    assert seen[0] == (0, 700) and seen[-1] == (700, 700)
    assert all(a[0] <= b[0] for a, b in itertools.pairwise(seen))
    assert len(seen) == 1 + math.ceil(700 / 128)

    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(CanceledError):
        mc.sample_sup_statistics(
            paper_model, BOX, [20, 20], 5000, 0, n_jobs=1, batch_size=128, cancel=cancel
        )
    with pytest.raises(CanceledError):
        mc.sample_sup_statistics(paper_model, BOX, [20, 20], 100, 0, cancel=lambda: True)


def test_result_metadata(paper_model):
    r = mc.sample_sup_statistics(paper_model, BOX, [20, 20], 300, 1, n_jobs=1)
    assert r.T.shape == (300, 2) and r.T.dtype == np.float64 and not r.T.flags.writeable
    assert r.flops == sum(2 * 400 * f.rank * 300 for f in r.factors)
    d = sampler_section(r).to_json()
    assert "T" not in d and d["grid"] == [20, 20] and d["seed"] == 1
    for f in d["factors"]:
        for key in ("method", "rank", "tolerance", "max_residual_variance", "dtype", "precision"):
            assert key in f
    assert "not guaranteed to be conservative" in d["residual"]
    with pytest.raises(ArgumentError):
        mc.sample_sup_statistics(paper_model, BOX, [20, 20], 0, 1)
    with pytest.raises(ArgumentError):
        mc.sample_sup_statistics(paper_model, BOX, [20, 20], 10, -1)


def test_worker_count_honours_an_outer_parallel_config():
    assert mc._resolve_workers(None, 1.0) == (1, 1)  # small work, no config: in-process
    assert mc._resolve_workers(None, 1e15)[1] == joblib.cpu_count()
    with joblib.parallel_config(n_jobs=3):
        assert mc._resolve_workers(None, 1.0) == (3, 3)
    with joblib.parallel_config(backend="threading"):
        assert mc._resolve_workers(None, 1.0) == (-1, joblib.cpu_count())
    assert mc._resolve_workers(2, 1.0) == (2, 2)


def test_runs_unchanged_on_a_dask_backend(paper_model):
    distributed = pytest.importorskip("distributed")
    ref = mc.sample_sup_statistics(paper_model, BOX, [20, 20], 600, 5, n_jobs=1).T
    with (
        distributed.Client(
            processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None
        ),
        joblib.parallel_config(backend="dask"),
    ):
        got = mc.sample_sup_statistics(paper_model, BOX, [20, 20], 600, 5, batch_size=128)
    np.testing.assert_array_equal(ref, got.T)
