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


#: What the fast lane (`pytest -m "not slow"`) leaves out besides the tests marked slow in their
#: own files: whole files (every test shares an expensive module fixture or starts `certify` in
#: a subprocess) and single tests (all their parameters), each ≥ 2.5 s on 2 shared cores
#: (`pytest --durations=40`). Kept here, one list, so the lane is decided in one place.
SLOW = frozenset(
    {
        # files
        "tests/test_case_study.py",  # the paper's case study, fitted and sampled: ~110 s
        "tests/test_certificate.py",  # certifies every built-in system for the schema: ~2 min
        "tests/test_cli.py",  # `certify` subprocesses (each imports the stack: 5-20 s)
        # single tests
        "tests/test_kacrice.py::test_box_lower_end_is_below_a_fine_grid_probability",
        "tests/test_kacrice.py::"
        "test_normalized_covariance_matches_finite_differences_of_the_correlation",
        "tests/test_kacrice.py::test_two_dimensional_count_against_the_expected_euler_characteristic",
        "tests/test_kacrice.py::test_neg_neg_mean_matches_double_integral",
        "tests/test_kacrice.py::test_a_flat_direction_reduces_to_the_one_dimensional_count",
        "tests/test_kacrice.py::test_neg_part_times_positive_matches_double_integral",
        "tests/test_kacrice.py::test_three_variable_strata_agree_with_more_inner_nodes",
        "tests/test_montecarlo.py::test_probability_agrees_with_exact_dense_sampler",
        "tests/test_montecarlo.py::test_sampled_marginals_are_standard_normal",
        "tests/test_montecarlo.py::test_identical_T_for_any_workers_and_batch_size",
        "tests/test_montecarlo.py::test_runs_unchanged_on_a_dask_backend",
        "tests/test_bounds.py::test_sigma_bar_matches_dense_search",
        "tests/test_bounds.py::test_sigma_bar_interior_maximum",
        "tests/test_confseq.py::test_interval_at_the_stopping_time_covers_p",
        "tests/test_large_data.py::test_a_given_noise_keeps_todays_certificate",
        "tests/test_large_data.py::test_learned_noise_optimum_matches_sklearn",
        "tests/test_large_data.py::test_certificate_with_learned_noise_and_reduced_data_verifies",
        "tests/test_large_data.py::test_tampered_reduction_is_refused",  # shares its fixture
        "tests/test_large_data.py::test_learned_noise_recovers_the_true_level_within_its_interval",
        "tests/test_large_data.py::test_posterior_on_all_rows_after_a_subset_fit_equals_dense_numpy",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        nodeid = item.nodeid.split("[")[0]
        if nodeid in SLOW or nodeid.split("::")[0] in SLOW:
            item.add_marker(pytest.mark.slow)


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
