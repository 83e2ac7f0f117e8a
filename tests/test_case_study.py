"""The paper's case study (docs/method.md §5) through `certify run`, published and fitted θ."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from specs import paper_spec

from certify.bounds.montecarlo import grid_points
from certify.statement.certificate import gp_model

EXE = str(Path(sys.executable).parent / "certify")
PUBLISHED = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]


def run_case(tmp_path: Path, name: str, hyperparameters) -> dict:
    spec = paper_spec(
        50,
        0,
        beta=None,
        grid=41,
        starts=2,
        gp={"hyperparameters": hyperparameters, "restarts": 3},
        bound={"band": [0.04, 0.04]},
    )
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(spec))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env["CERTIFY_DATA_DIR"] = str(tmp_path / "data")
    r = subprocess.run(
        [EXE, "run", str(path), "--out", str(tmp_path / name)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return json.loads((tmp_path / name / "statement.json").read_text())["predicate"]


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    d = tmp_path_factory.mktemp("case")
    return run_case(d, "published", PUBLISHED), run_case(d, "fitted", None)


def test_dataset_is_fifty_points_from_runs(both):
    published, fitted = both
    assert published["gp"]["data_points"] == fitted["gp"]["data_points"] == 50
    x = np.asarray(published["model"]["x"])
    assert np.all(np.abs(x) <= 5.0)


def test_published_hyperparameters_are_used(both):
    published, _ = both
    assert published["gp"]["hyperparameters_source"] == "given"
    for dim, given in zip(published["gp"]["dimensions"], PUBLISHED, strict=True):
        assert dim["signal_std"] == given["signal_std"]
        assert dim["lengthscales"] == given["lengthscales"]


def test_fit_beats_published_likelihood_on_our_data(both):
    published, fitted = both
    assert fitted["gp"]["hyperparameters_source"] == "fitted"
    for a, b in zip(published["gp"]["dimensions"], fitted["gp"]["dimensions"], strict=True):
        assert b["log_marginal_likelihood"] >= a["log_marginal_likelihood"] - 1e-6


@pytest.mark.parametrize("which", [0, 1])
def test_sigma_bar_is_the_max_over_the_box(both, which):
    pred = both[which]
    model = gp_model(pred["model"])
    _, sigma = model.mean_std(grid_points(np.array([[-5.0, 5.0], [-5.0, 5.0]]), (201, 201)))
    for i, dim in enumerate(pred["gp"]["dimensions"]):
        assert dim["sigma_bar"] >= sigma[:, i].max() * (1 - 1e-9)
        assert dim["sigma_bar"] <= sigma[:, i].max() * 1.05  # the grid is fine: close to it
        # the band of the paper: beta_i = 0.04 / sigma_bar_i
        pb = pred["probabilistic_bound"]
        assert pb["beta"][i] == pytest.approx(0.04 / dim["sigma_bar"], rel=1e-12)
        assert pb["band"][i] == pytest.approx(0.04, rel=1e-12)


def test_deterministic_section_is_lemma_5_of_the_certified_model(both):
    """Recompute Lemmas 4–5 by hand from the certificate's own model section."""
    for pred in both:
        det = pred["deterministic_bound"]
        assert det["lipschitz_source"] == "estimated"
        model = pred["model"]
        X = np.asarray(model["x"])
        for i, out in enumerate(model["outputs"]):
            s, l = out["signal_std"], np.asarray(out["lengthscales"])
            D = ((X[:, None, :] - X[None, :, :]) / l) ** 2
            K = s**2 * np.exp(-0.5 * D.sum(axis=2)) + (
                model["noise_std"] ** 2 + out["jitter"]
            ) * np.eye(len(X))
            y = np.asarray(out["y"])
            B = det["lipschitz"][i] / np.sqrt(2 * s**2 * np.exp(-0.5) / l.min())
            radicand = B**2 - y @ np.linalg.solve(K, y) + len(y)
            assert det["rkhs_norm_bound"][i] == pytest.approx(B, rel=1e-10)
            assert det["radicand"][i] == pytest.approx(radicand, rel=1e-5, abs=1e-5 * len(y))
            if "beta_tilde" in det:
                assert det["beta_tilde"][i] == pytest.approx(np.sqrt(radicand), rel=1e-5)
            else:
                assert "radicand" in det["error"] and min(det["radicand"]) <= 0


@pytest.mark.parametrize("which", [0, 1])
def test_model_section_evaluates_independently(both, which):
    """μ and σ from the certificate's `model` with plain numpy (its stated formula) equal ours."""
    model = both[which]["model"]
    X = np.asarray(model["x"])
    Z = np.random.default_rng(4).uniform(-5, 5, (300, 2))
    mu, sigma = gp_model(model).mean_std(Z)
    for i, out in enumerate(model["outputs"]):
        s, l = out["signal_std"], np.asarray(out["lengthscales"])

        def k(A, B, s=s, l=l):
            return s**2 * np.exp(-0.5 * (((A[:, None, :] - B[None, :, :]) / l) ** 2).sum(axis=2))

        A = k(X, X) + (model["noise_std"] ** 2 + out["jitter"]) * np.eye(len(X))
        kz = k(Z, X)
        np.testing.assert_allclose(
            kz @ np.linalg.solve(A, out["y"]), mu[:, i], rtol=1e-6, atol=1e-6
        )
        var = s**2 - np.einsum("ij,ji->i", kz, np.linalg.solve(A, kz.T))
        np.testing.assert_allclose(np.sqrt(np.maximum(var, 0)), sigma[:, i], rtol=1e-3, atol=1e-4)
