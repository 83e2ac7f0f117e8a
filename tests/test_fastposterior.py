"""The validation's μ and σ at large N (issue 26, certify/bounds/fastposterior.py).

Against a long-double reference of σ² (``certify.bounds.fieldlaw``'s extended law, an independent
dense computation) and against the exact float64 path; μ is the exact path's, bit for bit.
"""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest
from specs import paper_spec

from certify.bounds import fastposterior, fieldlaw, weightspace
from certify.control.systems import get_system
from certify.model import gp
from certify.pipeline import certify
from certify.statement import certificate


def _model(N: int, noise: float = 0.01) -> tuple[gp.GPModel, np.ndarray]:
    paper = get_system("paper")
    X, Y = paper.generate_dataset(N, seed=1)
    hyper = [gp.Hyperparameters(116.96, (2.72, 85.18)), gp.Hyperparameters(44.04, (2.45, 116.9))]
    posts = tuple(gp.GPPosterior.condition(X, Y[:, i], h, noise) for i, h in enumerate(hyper))
    return gp.GPModel(posts), np.asarray(paper.state, dtype=float)


def test_sigma_is_within_its_gap_of_long_double_and_mu_is_the_exact_paths() -> None:
    model, box = _model(1200)
    fast = fastposterior.fast_model(model, box)
    assert all(isinstance(o, fastposterior.FastOutput) for o in fast.outputs)
    rng = np.random.default_rng(0)
    X = np.asarray(model.outputs[0].X)
    Q = np.concatenate(
        [rng.uniform(box[:, 0], box[:, 1], (150, 2)), X[:80] + 1e-5 * rng.standard_normal((80, 2))]
    )
    mu, sd = fast.mean_std(Q)
    mu0, sd0 = model.mean_std(Q)
    np.testing.assert_array_equal(mu, mu0)
    for i, post in enumerate(model.outputs):
        out = fast.outputs[i]
        assert isinstance(out, fastposterior.FastOutput)
        assert 0 < out.worst <= fastposterior.DEVIATION_MAX
        ref = np.asarray(fieldlaw.posterior_law(post, Q, "extended").SJ[:, 0, 0], dtype=float)
        # the sandwich: σ_low² ≤ σ² ≤ σ_low² (1 + gap), up to the float64 rounding level η
        eta = weightspace.LOW_RANK_ROUNDING
        rel = sd[:, i] ** 2 / ref - 1
        assert np.all(rel <= eta), float(rel.max())
        assert np.all(rel >= -out.worst - eta), float(rel.min())
        # and it is no less accurate than the float64 exact path
        assert np.max(np.abs(rel)) <= max(1e-6, np.max(np.abs(sd0[:, i] ** 2 / ref - 1)))
    assert "low-rank σ for 2 of 2 outputs" in fast.describe()


def test_few_points_keep_the_exact_path() -> None:
    model, box = _model(60)
    fast = fastposterior.fast_model(model, box)
    assert all(isinstance(o, gp.GPPosterior) for o in fast.outputs)
    assert fast.describe() == "exact"
    Q = np.random.default_rng(1).uniform(-5, 5, (20, 2))
    for a, b in zip(fast.mean_std(Q), model.mean_std(Q), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("N", [420])
def test_a_large_box_certificate_records_its_low_rank_law(N: int) -> None:
    """Paper plant, N rows, box domain: both the box bound and the validation go low-rank
    (rank ≈ 86 ≤ N/4), the certificate says so, matches the schema and its bound is a
    probability below the grid's upper end."""
    spec = paper_spec(
        N, 3, restarts=0, beta=4.0, realizations=400, grid=15, mc_seed=2, domain="box", starts=1
    )
    r = certify(spec)
    pred = r.predicate
    schema = json.loads(certificate.SCHEMA_PATH.read_text(encoding="utf-8"))
    jsonschema.validate(r.statement, schema, cls=jsonschema.Draft202012Validator)
    lb = pred["probabilistic_bound"]["lower_bound"]
    for k in lb["kac_rice"]:
        assert k["precision_nodes"].get("low_rank", 0) > 0
        lr = k["low_rank"]
        assert 0 < lr["rank"] <= N / 4 and lr["kappa"] > 1 and lr["epsilon"] > 0
    assert lb["rigour"]["low_rank_rounding"] == "estimate"
    assert pred["validation"]["gp_evaluation"].startswith("low-rank σ for 2 of 2 outputs")
    lo, hi = pred["probabilistic_bound"]["interval"]
    assert 0 <= lo <= hi <= 1
