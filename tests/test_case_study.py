"""The paper's case study (PAPER_NOTES §5) through `certify run`, published and fitted θ."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from certify.bounds import box_grid
from certify.gp import GPModel
from certify.systems import get_system

EXE = str(Path(sys.executable).parent / "certify")
PUBLISHED = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]


def run_case(tmp_path: Path, name: str, hyperparameters) -> dict:
    spec = get_system("paper").spec(
        N=50,
        seed=0,
        gp={"hyperparameters": hyperparameters, "restarts": 3},
        bound={"band": [0.04, 0.04]},
        montecarlo={"realizations": 2000, "grid": [41, 41], "seed": 0},
        validation={"starts": 2},
    )
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(spec))
    env = {**os.environ, "CERTIFY_DATA_DIR": str(tmp_path / "data")}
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
    model = GPModel.from_dict(pred["model"])
    _, sigma = model.mean_std(box_grid(np.array([[-5.0, 5.0], [-5.0, 5.0]]), (201, 201)))
    for i, dim in enumerate(pred["gp"]["dimensions"]):
        assert dim["sigma_bar"] >= sigma[:, i].max() * (1 - 1e-9)
        assert dim["sigma_bar"] <= sigma[:, i].max() * 1.05  # the grid is fine: close to it
        # the band of the paper: beta_i = 0.04 / sigma_bar_i
        pb = pred["probabilistic_bound"]
        assert pb["beta"][i] == pytest.approx(0.04 / dim["sigma_bar"], rel=1e-12)
        assert pb["band"][i] == pytest.approx(0.04, rel=1e-12)


def test_deterministic_section_present(both):
    for pred in both:
        det = pred["deterministic_bound"]
        assert det["lipschitz_source"] == "estimated"
        assert ("beta_tilde" in det) != ("error" in det)
