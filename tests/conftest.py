"""Shared fixtures: the paper's case study (docs/method.md §5) on a small deterministic dataset."""

from __future__ import annotations

import numpy as np
import pytest

from certify.systems import paper_f


@pytest.fixture(scope="session")
def paper_data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    X = rng.uniform(-5.0, 5.0, size=(50, 2))
    Y = paper_f(X) + 0.01 * rng.standard_normal((50, 2))
    return X, Y


PAPER_BOX = np.array([[-5.0, 5.0], [-5.0, 5.0]])


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Every test skipped for want of Chromium or PostgreSQL reports one location (system_deps),
    so `pytest -ra` folds them into the one line naming the install, not one line a test."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and isinstance(report.longrepr, tuple):
        import system_deps

        path, line, reason = system_deps.skip_location(str(report.longrepr[2]))
        if path:
            report.longrepr = (path, line, reason)


# ------------------------------------------------------------------------ job stores (issue 16)


@pytest.fixture(scope="session")
def postgres():
    """A real PostgreSQL server on 127.0.0.1 for the whole session (service.store_pglocal).
    Missing binaries skip the test on a developer's machine and fail it in CI (system_deps)."""
    from system_deps import require_postgres

    from service.store_pglocal import LocalPostgres

    require_postgres()
    with LocalPostgres() as server:
        yield server


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path) -> str:
    """The URL of a new, empty store of each backend (a fresh database on the server)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'store.sqlite3'}"
    return request.getfixturevalue("postgres").create_database()
