"""Shared fixtures: the paper's case study (PAPER_NOTES §5) on a small deterministic dataset."""

from __future__ import annotations

import numpy as np
import pytest


def paper_f(x: np.ndarray) -> np.ndarray:
    """f of the paper's case study: f1 = x1 + (cos x1 − 1) x2, f2 = −s(x1) + x2."""
    s = 1.0 / (1.0 + np.exp(-2.0 * x[:, 0])) - 0.5
    return np.stack([x[:, 0] + (np.cos(x[:, 0]) - 1.0) * x[:, 1], -s + x[:, 1]], axis=1)


@pytest.fixture(scope="session")
def paper_data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    X = rng.uniform(-5.0, 5.0, size=(50, 2))
    Y = paper_f(X) + 0.01 * rng.standard_normal((50, 2))
    return X, Y


PAPER_BOX = np.array([[-5.0, 5.0], [-5.0, 5.0]])
