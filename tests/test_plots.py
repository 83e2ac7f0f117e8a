"""Figures are written as real PNGs for n = 2 and n = 3, and the probability curve is the
empirical distribution of the sup statistics."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from certify.control.funnel import Controller, synthesize
from certify.control.simulate import validate
from certify.control.systems import SYSTEMS
from certify.report.plots import probability_curve, slice_grid, slice_pairs, write_figures

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class ExactModel:
    f: object

    def mean_std(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.atleast_2d(X)
        sigma = 0.02 + 0.01 * np.abs(np.sin(X))
        return self.f(X) + 0.3 * sigma * np.cos(X), sigma  # type: ignore[operator]


@pytest.mark.parametrize("name", ["paper", "coupled3"])
def test_all_figures_are_written(name: str, tmp_path: Path) -> None:
    s = SYSTEMS[name]
    model = ExactModel(s.f)
    p = synthesize(s.initial, s.target, beta=np.ones(s.n), g=s.g)
    res = validate(Controller(p, model), model, initial=s.initial, target=s.target, k=2)
    T = np.abs(np.random.default_rng(0).standard_normal((500, s.n))) + 0.5
    paths = write_figures(
        tmp_path, model=model, params=p, state=s.state, trajectories=res.trajectories,
        truth=s.f, sup_stats=T,
    )  # fmt: skip
    pairs = len(slice_pairs(s.n))
    assert len(paths) == 2 * pairs + 2  # fig1 and fig2 per plane, fig3, fig4
    assert len(set(paths)) == len(paths)
    for path in paths:
        assert path.exists() and path.parent == tmp_path
        assert path.read_bytes()[:8] == PNG_MAGIC
        img = matplotlib.image.imread(path)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05  # not a blank canvas
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)


def test_probability_curve_is_the_empirical_cdf() -> None:
    rng = np.random.default_rng(1)
    T = rng.gamma(3.0, 1.0, (1000, 3))
    betas = np.array([0.0, 1.0, 2.5, 4.0, 100.0])
    per, joint = probability_curve(T, betas)
    for k, b in enumerate(betas):
        for i in range(3):
            assert per[k, i] == sum(1 for v in T[:, i] if v <= b) / 1000
        assert joint[k] == sum(1 for row in T if max(row) <= b) / 1000
    assert per[0].tolist() == [0, 0, 0] and joint[-1] == 1.0
    assert np.all(joint <= per.min(axis=1))


def test_slices_fix_the_other_coordinates() -> None:
    assert slice_pairs(2) == [(0, 1)]
    assert slice_pairs(4) == [(0, 1), (1, 2), (2, 3)]
    state = np.array([[-1.0, 1.0], [0.0, 2.0], [5.0, 6.0]])
    A, B, X = slice_grid(state, (1, 2), np.array([0.3, 0.0, 0.0]), 5)
    np.testing.assert_array_equal(X[:, 2], B.ravel())
    assert X.shape == (25, 3)
    assert np.all(X[:, 0] == 0.3)
    np.testing.assert_array_equal(np.unique(X[:, 1]), np.linspace(0, 2, 5))
    np.testing.assert_array_equal(np.unique(X[:, 2]), np.linspace(5, 6, 5))
    np.testing.assert_array_equal(X[:, 1], A.ravel())
