"""Shared fixtures: the paper's case study (docs/method.md §5) on a small deterministic dataset."""

from __future__ import annotations

import numpy as np
import pytest

from certify.control.systems import paper_f


def _thread_environment() -> dict[str, str | None]:
    import os

    from certify.base.stack import THREAD_ENV

    return {k: os.environ.get(k) for k in THREAD_ENV}


#: The thread and kernel variables as the session found them, before any test module (or what
#: it imports) ran.
_THREAD_ENV_AT_START = _thread_environment()


def _set_thread_environment(values: dict[str, str | None]) -> None:
    import os

    for k, v in values.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(autouse=True)
def _thread_environment_restored():
    """Every test starts and ends with the thread and kernel variables
    (certify.base.stack.THREAD_ENV)
    the session started with.

    Importing or starting Dask sets MKL_NUM_THREADS=1 and the like in this process's environment
    (distributed's pre-spawn environment), and a certificate records those variables as part of
    its numerical stack: a later test comparing stacks saw a "different" one.

    The BLAS thread count too: a Monte-Carlo task run in a thread of this process (a threading
    joblib backend, a Dask worker with processes=False) pins BLAS to one thread for good
    (certify.bounds.montecarlo._pin_one_blas_thread, by design), so every later certificate of
    the session was made with one thread (seen as a golden message's last digit and as replay
    tests finding "the same stack" under OPENBLAS_NUM_THREADS=1)."""
    _set_thread_environment(_THREAD_ENV_AT_START)
    _set_blas_threads(_BLAS_THREADS_AT_START)
    yield
    _set_thread_environment(_THREAD_ENV_AT_START)
    _set_blas_threads(_BLAS_THREADS_AT_START)


def _blas_threads() -> int:
    from threadpoolctl import threadpool_info

    return max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"), default=1)


def _set_blas_threads(n: int) -> None:
    from threadpoolctl import threadpool_limits

    if _blas_threads() != n:
        threadpool_limits(limits=n, user_api="blas")


#: BLAS threads as the session found them (numpy is imported above).
_BLAS_THREADS_AT_START = _blas_threads()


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
        "tests/test_cli_sequential.py",  # the same, with the sequential gate: ~3 min
        "tests/test_dask.py",  # Dask LocalClusters: ~2.5 min
        "tests/test_pipeline.py",  # end-to-end certifications: ~2.5 min
        "tests/test_report.py",  # certifies 2-d and 3-d systems to render them, browsers: ~4 min
        "tests/test_service_sequential.py",  # a service and `certify submit` subprocesses
        # single tests
        "tests/test_weightspace.py::"
        "test_the_inflated_low_rank_bound_covers_the_exact_bound_and_stays_close",
        "tests/test_weightspace.py::test_the_sandwich_holds_in_three_dimensions",
        "tests/test_fastposterior.py::test_a_large_box_certificate_records_its_low_rank_law[420]",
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
        "tests/test_files_and_keys.py::test_generated_paths_read_inside_or_are_refused_by_field",
        "tests/test_files_and_keys.py::test_key_status_rule_in_the_library_and_the_sdk",
        "tests/test_plots.py::test_all_figures_are_written",
        "tests/test_diagnostics.py::test_the_pipeline_warns_and_keeps_the_warnings",
        "tests/test_diagnostics.py::test_the_fit_records_the_winning_runs_verdict",
        "tests/test_deadline.py::test_cli_run_timeout_exits_2_naming_the_stage",
        "tests/test_deadline.py::test_every_stage_polls_inside_itself",
        "tests/test_deadline.py::"
        "test_a_horizon_beyond_the_step_budget_is_refused_before_integrating",
        "tests/test_deadline.py::test_relay_stops_tasks_in_other_processes_with_the_callers_reason",
        "tests/test_sequential.py::"
        "test_box_gate_passes_on_the_kac_rice_lower_end_after_the_first_chunk",
        "tests/test_sequential.py::test_stopped_run_is_a_prefix_with_the_replayed_decision",
        "tests/test_simulate.py::"
        "test_every_system_true_and_adversarial_plants_stay_in_funnel_and_reach",
        "tests/test_simulate.py::"
        "test_a_discontinuous_plant_does_not_make_the_adaptive_integrator_crawl",
        "tests/test_simulate.py::test_pure_sign_stays_in_the_funnel_and_stays_fast",
        "tests/test_simulate.py::test_pure_sign_adversarial_plant_converges_to_eta",
        "tests/test_service_stop.py::test_a_deaf_run_is_killed_and_the_single_worker_goes_on",
        "tests/test_service_stop.py::"
        "test_a_deaf_run_in_a_thread_is_recorded_timed_out_and_its_late_result_fenced",
        "tests/test_service_api.py::test_protected_endpoints_need_a_valid_token",
        "tests/test_spec_computable.py::"
        "test_parse_spec_refuses_by_field_or_accepts_only_documented_ranges",
        "tests/test_gp.py::test_lml_gradient_matches_finite_differences",
        "tests/test_jsonio.py::test_reads_every_json_document_as_the_standard_library_does",
        "tests/test_trajectories.py::test_demo_trajectories_end_to_end",
        "tests/test_trajectories.py::test_every_system_certified_from_logs_alone",
        "tests/test_spec_computable.py::test_an_accepted_spec_is_computable",
        "tests/test_spec_computable.py::"
        "test_the_step_bound_of_the_horizon_rule_bounds_the_simulator",
        "tests/test_store.py::test_a_lease_that_expires_during_a_postgres_outage_ends_in_a_rerun",
        "tests/test_store.py::test_a_replica_that_starts_before_its_database_waits_for_it",
        "tests/test_sequential.py::"
        "test_pipeline_band_mode_stops_with_a_prefix_and_reports_the_running_interval",
        "tests/test_store_failures.py::"
        "test_certify_serve_refuses_a_missing_store_with_a_clear_message",
        "tests/test_stats.py::test_beta_for_probability_covers_by_simulation",
        "tests/test_systems.py::test_closed_loop_with_a_gp_fitted_on_generated_data",
        "tests/test_large_data.py::test_a_given_noise_keeps_todays_certificate",
        "tests/test_large_data.py::test_learned_noise_optimum_matches_sklearn",
        "tests/test_large_data.py::test_certificate_with_learned_noise_and_reduced_data_verifies",
        "tests/test_large_data.py::test_tampered_reduction_is_refused",  # shares its fixture
        "tests/test_large_data.py::test_learned_noise_recovers_the_true_level_within_its_interval",
        "tests/test_large_data.py::test_posterior_on_all_rows_after_a_subset_fit_equals_dense_numpy",
        "tests/test_replay.py",  # recomputes certificates, subprocesses under other BLAS kernels
        # the box lower end against the independent reference (sampling on grid + clusters)
        "tests/test_box_reference.py::test_issue21_1d_nine_points_noise_1e5",
        "tests/test_box_reference.py::test_issue21_1d_nine_points_noise_1e4",
        "tests/test_box_reference.py::test_issue21_2d_lattice_6x6_noise_1e4",
        "tests/test_box_resolution.py::test_certify_refuses_an_unresolvable_box_bound_with_its_problem",
        # measured with `--durations=30` at load 6-8 (issue 22: the fast lane under 3 min)
        "tests/test_sequential.py::test_box_gate_fails_early_on_the_grid_upper_end",  # box_runs
        "tests/test_sequential.py::test_box_gate_never_passes_on_the_grid_lower_end",  # box_runs
        "tests/test_fastposterior.py::"
        "test_sigma_is_within_its_gap_of_long_double_and_mu_is_the_exact_paths",
        "tests/test_large_data.py::test_every_stage_honours_n_jobs",
        "tests/test_files_and_keys.py::test_revocation_wins_and_unknown_statuses_are_refused",
        "tests/test_runstats.py::test_certify_run_prints_the_stage_times",
        "tests/test_runstats.py::test_the_run_records_every_timed_stage",
        "tests/test_box_reference.py::test_stationary_prior_sup_between_rice_bounds",
        "tests/test_weightspace.py::test_the_sandwich_holds_against_the_exact_law",
        "tests/test_weightspace.py::test_the_inflation_covers_a_coarse_factor",
        "tests/test_weightspace.py::test_the_path_is_chosen_by_rank_against_the_data",
        "tests/test_systems.py::test_generated_data_lie_in_x_and_carry_the_stated_noise",
        "tests/test_box_resolution.py::test_isolated_point_tends_to_half_chi_square",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        # an entry names a file, a test (all its parameters) or one parametrized case
        test = item.nodeid.split("[")[0]
        if {item.nodeid, test, test.split("::")[0]} & SLOW:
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
    """A real PostgreSQL server on 127.0.0.1 for the whole session (service.store.pglocal).
    Missing binaries skip the test on a developer's machine and fail it in CI (system_deps)."""
    from system_deps import require_postgres

    from service.store.pglocal import LocalPostgres

    require_postgres()
    with LocalPostgres() as server:
        yield server


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path) -> str:
    """The URL of a new, empty store of each backend (a fresh database on the server)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'store.sqlite3'}"
    return request.getfixturevalue("postgres").create_database()
