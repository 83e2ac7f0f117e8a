"""The box lower end resolves the σ-dips at the data points (issue 21, docs/box_bound.md §5).

Closed forms, invariants of the mesh, the floors' directions and the refusal. The end-to-end
comparison with an independent sampling reference is tests/test_box_reference.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
from specs import PAPER_HYPERPARAMETERS, paper_spec

from certify.base.errors import BoxBoundUnresolvedError
from certify.bounds import faceintegral, faces, fieldlaw, kacrice, xrule
from certify.model import gp


def _post(X: np.ndarray, y: np.ndarray, s: float, l: tuple[float, ...], noise: float):
    return gp.GPPosterior.condition(X, y, gp.Hyperparameters(s, l), noise)


def _interior(eb: kacrice.ExceedanceBound, beta: float) -> float:
    h = next(v for kind, v in eb.by_stratum if kind == "interior")
    return faces.chord_integral(eb.t, h, beta, np.zeros(1))


@pytest.mark.parametrize("n", [1, 2])
def test_isolated_point_tends_to_half_chi_square(n: int) -> None:
    """One data point, σ_n/s → 0: locally g(v) ≈ (σ₀z₀ + z·v)/√(σ₀² + |v|²), a field of rank
    n + 1 whose only local maximum is |(z₀, z)| when z₀ > 0. Given g = t and ∇g = 0 the field is
    determined, so Hadamard's inequality is tight and the interior Kac–Rice integral over a
    ball of radius R (σ₀ ≪ R ≪ l) tends to ½ P(χ²_{n+1} > β²)."""
    sigma0 = 1e-7
    R = 1e3 * sigma0
    post = _post(np.zeros((1, n)), np.zeros(1), 1.0, (1.0,) * n, sigma0)
    eb = kacrice.exceedance_bound(post, np.array([[-R, R]] * n), 2.5)
    for beta in (3.0, 4.0):
        exact = 0.5 * scipy.stats.chi2.sf(beta**2, n + 1)
        assert _interior(eb, beta) == pytest.approx(exact, rel=0.02)


def test_the_uniform_rule_is_blind_where_the_graded_one_sees(monkeypatch) -> None:
    """The issue's first case (9 points in [0, 10], l = 1, σ_n/s = 1e-5): peaks of width 1e-5
    between nodes 0.03 apart. The uniform rule alone (no anchors, no refinement) misses them and
    its fine-vs-coarse allowance does not notice — the blind spot; the graded mesh sees them."""
    X = np.linspace(0.5, 9.5, 9)[:, None]
    post = _post(X, np.sin(X[:, 0]), 1.0, (1.0,), 1e-5)
    box = np.array([[0.0, 10.0]])
    t = faces.t_grid(2.5)
    omega = faces.chord_weights(t, float(t[0]))
    none = xrule.Anchors(np.zeros((0, 1)), np.zeros((0, 1)))
    st = faces.strata(1)[0]
    monkeypatch.setattr(faceintegral, "ADAPT_ROUNDS", 0)
    monkeypatch.setattr(faceintegral, "UNRESOLVED_FRACTION", np.inf)
    blind = faceintegral.face_integral(post, box, st, 128, 3, t, none, omega, budget=10**6)
    monkeypatch.undo()
    seen = _interior(kacrice.exceedance_bound(post, box, 2.5), 3.5)
    zero = np.zeros(1)
    blind_total = faces.chord_integral(t, blind.value + blind.allowance, 3.5, zero)
    assert blind_total < 0.7 * seen
    # the peaks carry most of it: ≈ 9 × ½ P(χ²₂ > β²) of the whole
    assert seen > 9 * 0.5 * scipy.stats.chi2.sf(3.5**2, 2) * 0.9


def _tiles(cells: xrule.Cells, box: np.ndarray) -> bool:
    vol = float(np.sum(np.prod(2 * cells.half, axis=1)))
    return bool(np.isclose(vol, np.prod(box[:, 1] - box[:, 0]), rtol=1e-12))


def test_graded_mesh_tiles_the_face_and_meets_its_criterion() -> None:
    rng = np.random.default_rng(3)
    box = np.array([[0.0, 10.0], [-1.0, 1.0]])
    x = np.column_stack([rng.uniform(0, 10, 5), rng.uniform(-1, 1, 5)])
    width = np.column_stack([np.full(5, 1e-4), np.full(5, 3e-3)])  # anisotropic
    anchors = xrule.Anchors(x, width)
    cells = xrule.graded(xrule.uniform(box, (0, 1), 16), box, (0, 1), (), anchors, max_cells=10**6)
    assert _tiles(cells, box)
    # every cell meets half_j ≤ κ w_pj √(1 + |gap/w_p|²) for every anchor
    gap = np.maximum(np.abs(x[None] - cells.center[:, None]) - cells.half[:, None], 0) / width
    scale = xrule.KAPPA * np.sqrt(1 + np.sum(gap**2, axis=-1))
    assert np.all(cells.half[:, None, :] / width[None] <= scale[..., None] * (1 + 1e-12))
    # the wide axis is split less than the narrow one near the anchors
    assert np.min(cells.half[:, 1]) > 10 * np.min(cells.half[:, 0])


def test_graded_mesh_over_the_limit_is_refused_naming_the_point() -> None:
    box = np.array([[0.0, 1.0], [0.0, 1.0]])
    anchors = xrule.Anchors(np.array([[0.25, 0.5]]), np.array([[1e-9, 1e-9]]))
    with pytest.raises(BoxBoundUnresolvedError) as err:
        xrule.graded(xrule.uniform(box, (0, 1), 8), box, (0, 1), (), anchors, max_cells=200)
    text = str(err.value)
    assert "0.25, 0.5" in text and "montecarlo.domain" in text and "noise_std" in text


def test_face_anchor_outside_the_box_refines_the_face() -> None:
    """A data point just outside a face leaves its peak on that face."""
    box = np.array([[0.0, 1.0], [0.0, 1.0]])
    anchors = xrule.Anchors(np.array([[0.5, 1.0 + 1e-6]]), np.array([[1e-6, 1e-6]]))
    upper = ((1, 1),)
    face = xrule.graded(xrule.uniform(box, (0,), 64), box, (0,), upper, anchors, max_cells=10**5)
    lower = xrule.graded(
        xrule.uniform(box, (0,), 64), box, (0,), ((1, -1),), anchors, max_cells=10**5
    )
    assert xrule.smallest_half(face) <= xrule.KAPPA * np.sqrt(2) * 1e-6
    assert len(lower) == 64 and _tiles(face, box[[0]]) and _tiles(lower, box[[0]])


def test_small_noise_1d_is_conservative_against_a_much_finer_rule(monkeypatch) -> None:
    """9 points in [0, 10], l = 1, σ_n/s = 1e-5 (the issue's first case): the default rule plus
    its allowance is not below a rule five times finer around the data (κ = 0.1) on eight
    times the uniform cells, and within 0.2 % of it."""
    X = np.linspace(0.5, 9.5, 9)[:, None]
    post = _post(X, np.sin(X[:, 0]), 1.0, (1.0,), 1e-5)
    box = np.array([[0.0, 10.0]])
    eb = kacrice.exceedance_bound(post, box, 2.5)
    monkeypatch.setattr(xrule, "KAPPA", 0.1)
    fine = kacrice.exceedance_bound(post, box, 2.5, cells={1: 1024})
    for beta in (3.0, 3.5, 4.0):
        b, ref = eb.exceedance(beta), fine.exceedance(beta) - fine.allowance_at(beta)
        assert b >= ref
        assert b == pytest.approx(ref, rel=2e-3)


def _law(cov: np.ndarray, k: int, lam: np.ndarray) -> faces.StratumLaw:
    P, d = cov.shape[0], cov.shape[1]
    diag = cov[:, np.arange(k, d), np.arange(k, d)]
    return faces.StratumLaw(
        density=np.ones(P),
        lam=lam,
        cov=cov,
        k=k,
        drop=diag <= faces.VAR_FLOOR,
    )


def test_a_degenerate_indicator_is_dropped_not_floored() -> None:
    """E[V^- 1{Y ≥ 0}] with Var Y = 0 and V, Y correlated through nothing: the bound drops the
    indicator (≤ E[V^-]), never a floored variance whose P(Y ≥ 0) could go either way."""
    cov = np.array([[[0.3, 0.0], [0.0, 0.0]]])
    law = _law(cov, 1, np.array([[2.0]]))
    t = np.array([1.0, 2.0, 3.0])
    h = faces.h_values(law, t)
    v = faces.gs.neg_part_mean(-t * 2.0, np.sqrt(0.3))
    np.testing.assert_allclose(h[0], v, rtol=1e-12)
    # a healthy indicator halves it (independent, P(Y ≥ 0) = ½)
    cov2 = np.array([[[0.3, 0.0], [0.0, 1.0]]])
    np.testing.assert_allclose(faces.h_values(_law(cov2, 1, np.array([[2.0]])), t)[0], v / 2)


def test_the_floor_of_a_negative_part_only_raises_it() -> None:
    """Raising the variance of a (·)^- variable with its covariances kept is a mean-preserving
    spread of a convex factor: E[V₁^- V₂^-] does not decrease (docs/box_bound.md §4)."""
    t = np.array([3.0])
    lam = np.array([[1.5, 0.7]])
    base = np.array([[[0.2, 0.05], [0.05, 0.1]]])
    before = faces.h_values(_law(base, 2, lam), t)
    for eps in (1e-6, 0.01, 0.5):
        raised = base.copy()
        raised[0, 1, 1] += eps
        assert faces.h_values(_law(raised, 2, lam), t)[0, 0] >= before[0, 0]


def test_float64_rounding_bound_covers_the_true_rounding_error() -> None:
    """At data points with σ_n/s = 1e-6 the float64 σ² cancels s² against itself; the
    first-order bound is above |σ̂²(float64) − σ²(long double, refined)| at every point."""
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 5, (60, 2))
    post = _post(X, np.sin(X[:, 0]), 2.0, (0.8, 1.3), 2e-6)
    pts = np.concatenate([X[:20] + 1e-7, rng.uniform(0, 5, (20, 2))])
    f64 = fieldlaw.posterior_law(post, pts, "float64")
    ext = fieldlaw.posterior_law(post, pts, "extended")
    err = np.abs(np.asarray(f64.SJ[:, 0, 0] - ext.SJ[:, 0, 0], dtype=float))
    bound = f64.rounding * np.asarray(f64.SJ[:, 0, 0], dtype=float)
    assert np.all(bound >= err)
    assert np.all(ext.rounding == 0)


def test_ill_conditioned_float64_nodes_are_recomputed_or_refused(monkeypatch) -> None:
    """No silent loss of precision: with extended precision switched off for the blocks, the
    small-noise nodes are recomputed in long double and counted; forced float64 is refused."""
    X = np.linspace(0.5, 9.5, 9)[:, None]
    post = _post(X, np.sin(X[:, 0]), 1.0, (1.0,), 1e-6)
    box = np.array([[0.0, 10.0]])
    monkeypatch.setattr(fieldlaw, "EXTENDED_WORK_LIMIT", 0.0)
    eb = kacrice.exceedance_bound(post, box, 3.0)
    nodes = eb.precision_nodes()
    assert eb.precision == "mixed" and nodes["extended"] > 0 and nodes["float64"] > 0
    assert sum(nodes.values()) == eb.nodes
    assert eb.summary(3.5).max_float64_rounding <= faceintegral.FLOAT64_ROUNDING_MAX
    with pytest.raises(BoxBoundUnresolvedError, match="float64"):
        kacrice.exceedance_bound(post, box, 3.0, precision="float64")


def test_rigour_names_what_stays_an_estimate() -> None:
    assert kacrice.rigour(2) == {
        "kac_rice_inequality": "bound",
        "t_integral": "bound",
        "closed_forms": "bound",
        "x_integral": "estimate",
        "overall": "estimate",
    }
    assert kacrice.rigour(3)["inner_quadrature"] == "estimate"


def test_a_mesh_over_the_node_limit_is_refused(monkeypatch) -> None:
    rng = np.random.default_rng(1)
    X = rng.uniform(0, 10, (30, 2))
    post = _post(X, np.sin(X[:, 0]), 1.0, (10 / 6, 10 / 6), 1e-6)
    monkeypatch.setattr(kacrice, "MAX_NODES", 20_000)
    with pytest.raises(BoxBoundUnresolvedError, match="peak of width"):
        kacrice.exceedance_bound(post, np.array([[0.0, 10.0], [0.0, 10.0]]), 3.0)


def test_certify_refuses_an_unresolvable_box_bound_with_its_problem(monkeypatch) -> None:
    """End to end: a spec whose σ-dips need more cells than the limit is refused with
    box-bound-unresolved (422 problem+json, CLI exit 2), never signed from a coarser rule."""
    import joblib

    from certify.cli_output import EXIT_INPUT, exit_code_for
    from certify.pipeline import certify
    from service.problems import problem_for

    spec = paper_spec(
        30,
        3,
        beta=4.0,
        mc_seed=2,
        domain="box",
        starts=1,
        noise_std=1e-6,
        gp={"hyperparameters": PAPER_HYPERPARAMETERS},
    )
    monkeypatch.setattr(kacrice, "MAX_NODES", 30_000)
    with joblib.parallel_config(backend="threading"), pytest.raises(BoxBoundUnresolvedError) as e:
        certify(spec)
    assert "peak of width" in str(e.value) and "montecarlo.domain" in str(e.value)
    body = problem_for(e.value).to_dict("/certify")
    assert body["status"] == 422 and body["type"].endswith("/box-bound-unresolved")
    assert exit_code_for(e.value) == EXIT_INPUT


def test_three_variable_stratum_at_a_data_point_keeps_its_mass() -> None:
    """At a node on a data point the means −tλ_j dwarf the fluctuations (z0 = tλ3/s3 ≈ 10⁵):
    E[V1^- V2^- V3^-] → ∏ tλ_j. The inner rule once spanned [−9, z0] and returned 0 there."""
    lam = np.array([[3e4, 5e4, 8e4]])
    cov = np.diag([0.02, 0.03, 0.05])[None] + 0.004
    t = np.array([3.0, 4.0])
    h = faces.h_values(_law(cov, 3, lam), t)
    np.testing.assert_allclose(h[0], np.prod(t[:, None] * lam, axis=1), rtol=1e-3)
    assert np.all(h[0] >= np.prod(t[:, None] * lam, axis=1))  # Jensen: E[∏ X^-] ≥ ∏ E X^- here
