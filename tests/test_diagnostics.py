"""Convergence is reported: the fit's and the σ̄ polish's L-BFGS-B verdicts are recorded and
turned into warnings (scikit-learn's ConvergenceWarning), in the library, the CLI and the job."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from specs import paper_spec

from certify.base.errors import ConvergenceWarning
from certify.bounds.rkhs import SigmaBar, sigma_bar
from certify.diagnostics import convergence_warnings
from certify.model.gp import FitReport, Hyperparameters, fit_hyperparameters, fit_model_with_reports
from certify.pipeline import certify

H = Hyperparameters(1.0, (1.0, 1.0))


def linear_data(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """f_1 = x_1 ignores x_2: its x_2 lengthscale runs to the top of its search range."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5, 5, (30, 2))
    Y = np.stack([X[:, 0], np.sin(X[:, 1])], axis=1) + 0.01 * rng.standard_normal((30, 2))
    return X, Y


def test_the_fit_records_the_winning_runs_verdict() -> None:
    X, Y = linear_data()
    r = fit_hyperparameters(X, Y[:, 1], 0.01, box_width=np.array([10.0, 10.0]))
    # the same single L-BFGS-B run, repeated independently, gives the same verdict
    from certify.model.gp import initial_hyperparameters, log_marginal_likelihood, theta_bounds

    bounds = theta_bounds(X, Y[:, 1], np.array([10.0, 10.0]))
    lo, hi = np.array(bounds).T
    t0 = np.clip(initial_hyperparameters(X, Y[:, 1]).theta, lo, hi)
    scale = max(1.0, float(np.max(np.abs(log_marginal_likelihood(t0, X, Y[:, 1], 0.01)[1]))))

    def objective(theta):
        v, g = log_marginal_likelihood(theta, X, Y[:, 1], 0.01)
        return -v / scale, -g / scale

    res = scipy.optimize.minimize(objective, t0, jac=True, method="L-BFGS-B", bounds=bounds)
    assert r.converged == bool(res.success) and r.message == str(res.message)


def test_parameters_at_their_bound_are_named() -> None:
    X, Y = linear_data()
    _, fit = fit_model_with_reports(X, Y, 0.01, restarts=1, box_width=np.array([10.0, 10.0]))
    assert fit[0].at_bound == (False, False, True) and fit[1].at_bound == (False, True, False)
    notes = convergence_warnings(fit, [])
    assert [n.split(" ended")[0] for n in notes] == [
        "gp output 0: lengthscales[1]",  # f_1 = x_1 does not depend on x_2
        "gp output 1: lengthscales[0]",  # f_2 = sin x_2 does not depend on x_1
    ]
    assert all("increasing the bound may find a better value" in n for n in notes)


def test_a_fit_that_did_not_converge_says_so_and_given_hyperparameters_never_warn() -> None:
    stuck = FitReport(H, -1.0, 3, (False,) * 3, True, False, "ABNORMAL_TERMINATION_IN_LNSRCH")
    given = FitReport(H, -1.0, 0, (False,) * 3, False, False, "")
    notes = convergence_warnings([given, stuck], [])
    assert notes == (
        "gp output 1: L-BFGS-B stopped without converging (ABNORMAL_TERMINATION_IN_LNSRCH); "
        "the hyperparameters may not maximise the likelihood: raise gp.restarts or give "
        "gp.hyperparameters",
    )


def test_the_sigma_bar_polish_is_recorded_and_reported() -> None:
    X, Y = linear_data()
    model, _ = fit_model_with_reports(X, Y, 0.01, [H, H])
    s = sigma_bar(model.outputs[0], np.array([[-5.0, 5.0], [-5.0, 5.0]]))
    assert s.polish_converged and s.polish_message
    bad = SigmaBar(1.0, (0.0, 0.0), 0.9, (3, 3), False, "ABNORMAL")
    (note,) = convergence_warnings([], [s, bad])
    assert note.startswith("sigma_bar of output 1:") and "underestimated" in note


def test_the_pipeline_warns_and_keeps_the_warnings() -> None:
    X, Y = linear_data()
    spec = paper_spec(20, 1, beta=3.0, realizations=100, grid=11)
    spec["data"] = {"x": X.tolist(), "y": Y.tolist()}
    with pytest.warns(ConvergenceWarning, match="lengthscales"):
        result = certify(spec)
    assert result.warnings and "lengthscales[1]" in result.warnings[0]
    assert result.predicate["gp"]["dimensions"][0]["at_bound"] == [False, False, True]
