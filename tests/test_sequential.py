"""Sequential Monte-Carlo: the engine stops on the rule and draws exactly a prefix of the run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats
from specs import paper_spec

from certify.bounds import confseq, stats
from certify.bounds.montecarlo import CHUNK, sample_sup_statistics
from certify.model.gp import Hyperparameters, fit_model
from certify.statement import sequential
from certify.statement.sequential import SequentialMonitor, StopRule, replay, sequential_bound

BOX = np.array([[-5.0, 5.0], [-5.0, 5.0]])
HYPER = [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]


@pytest.fixture(scope="module")
def model(paper_data):
    X, Y = paper_data
    return fit_model(X, Y, 0.01, HYPER)


@pytest.fixture(scope="module")
def full(model):
    """The fixed-size run every sequential run must be a prefix of."""
    return sample_sup_statistics(model, BOX, (15, 15), 12_000, 4, n_jobs=1)


def beta_for(T: np.ndarray, p: float) -> list[float]:
    """A common β at which the empirical success rate of the full run is ≈ p."""
    return [float(np.quantile(T.max(axis=1), p))] * T.shape[1]


@pytest.mark.parametrize("n_jobs,batch_size", [(1, None), (2, None), (2, 3 * CHUNK)])
def test_stopped_run_is_a_prefix_with_the_replayed_decision(model, full, n_jobs, batch_size):
    beta = beta_for(full.T, 0.995)
    rule = StopRule(0.98, 1 - 1e-6, 12_000)
    seen = []
    monitor = SequentialMonitor(rule, beta, on_update=seen.append)
    run = sample_sup_statistics(
        model, BOX, (15, 15), 12_000, 4, n_jobs=n_jobs, batch_size=batch_size, stop=monitor
    )
    expected = replay(full.T, beta, rule)
    assert expected.decision == "pass" and expected.drawn < 12_000  # it did stop early
    assert run.realizations == expected.drawn == len(run.T) and run.T.shape[1] == 2
    np.testing.assert_array_equal(run.T, full.T[: run.realizations])
    assert run.requested == 12_000
    assert monitor.state == expected and seen[-1] == expected
    bound = sequential_bound(run.T, beta, rule)
    assert bound.decision == "pass" and bound.interval.lo >= 0.98
    ok = np.all(run.T <= np.asarray(beta), axis=1)
    assert bound.successes == int(ok.sum())
    assert (
        bound.interval.to_list()
        == confseq.confidence_sequence(bound.successes, bound.realizations, 1 - 1e-6).to_list()
    )


def test_fail_and_undecided(full):
    T = full.T
    rule = StopRule(0.98, 1 - 1e-6, len(T))
    fail = replay(T, beta_for(T, 0.9), rule)
    assert fail.decision == "fail" and fail.interval.hi < 0.98 and fail.drawn % CHUNK == 0
    # a gate at the true rate cannot be decided: the rule runs to the cap
    undecided = sequential_bound(T, beta_for(T, 0.98), rule)
    assert undecided.decision == "undecided" and undecided.realizations == len(T)
    assert 0.98 in undecided.interval
    with pytest.raises(ValueError, match="stopped at"):
        sequential_bound(T, beta_for(T, 0.9), rule)  # the full run is not a stopped run


def test_screen_never_changes_a_decision():
    """The monitor's cheap screen against computing the CS at every boundary."""
    rng = np.random.default_rng(3)
    rule = StopRule(0.9, 1 - 1e-3, 4000, check_every=50)
    for p in (0.85, 0.9, 0.91, 0.93, 0.97):
        for _ in range(6):
            x = (rng.random(4000) >= p).astype(float)[:, None]  # success iff T = 0 ≤ β
            got = replay(x, [0.5], rule)
            k = np.cumsum(x[:, 0] == 0)
            for n in range(50, 4001, 50):
                want = sequential.evaluate(int(k[n - 1]), n, rule)
                if want.decision != "continue" or n == 4000:
                    break
            assert got == want


def test_boundaries_and_cap_that_are_not_multiples_of_the_chunk():
    rule = StopRule(0.5, 0.99, 1000, check_every=100)
    x = np.zeros((1000, 1))  # every row a success: pass as soon as the CS allows
    state = replay(x, [0.5], rule)
    assert state.drawn % 100 == 0 and state.decision == "pass"
    assert sequential.evaluate(state.drawn - 100, state.drawn - 100, rule).decision == "continue"
    capped = replay(np.ones((1000, 1)) * 0.4, [0.5], StopRule(0.999999, 0.99, 1000))
    assert capped.drawn == 1000 and capped.decision == "continue"


def test_scenario_statement_holds_at_the_stopping_time():
    conf = 1 - 1e-10
    for n, d in ((128, 1), (3000, 2), (10**6, 2)):
        j = math.ceil(n / CHUNK)
        dj = 1e-10 / (j * (j + 1))
        got = sequential.scenario_violation_anytime(n, conf, d, CHUNK)
        # Campi–Garatti: P(Bin(n, ε) ≤ d − 1) = δ_j at the j-th boundary
        assert scipy.stats.binom.cdf(d - 1, n, got) == pytest.approx(dj, rel=1e-8)
        assert got > stats.scenario_violation(n, conf, d)  # the price of the union bound


def test_another_lower_end_changes_the_decision(full):
    T = full.T
    beta = beta_for(T, 0.995)
    rule = StopRule(0.98, 1 - 1e-6, len(T))
    bound = sequential_bound(T[: replay(T, beta, rule).drawn], beta, rule)
    lowered = sequential.with_lower(bound, 0.5)
    assert lowered.decision == "undecided" and lowered.interval.lo == 0.5
    assert lowered.interval.hi == bound.interval.hi
    clipped = sequential.with_lower(bound, 1.5)  # never above the valid upper end
    assert clipped.interval.lo == clipped.interval.hi == bound.interval.hi
    # and the same through the monitor: a box lower end of 0.5 never passes 0.98
    state = replay(T, beta, rule, lower=lambda ci: 0.5)
    assert state.drawn == len(T) and state.decision == "continue"


def test_stop_rule_rejects_bad_values():
    with pytest.raises(ValueError, match="min_probability"):
        StopRule(1.0, 0.99, 10)
    with pytest.raises(ValueError, match="confidence"):
        StopRule(0.9, 0.2, 10)


# --------------------------------------------------------------------------------------------
# spec and pipeline


def gate_spec(**mc) -> dict:

    return paper_spec(
        30,
        3,
        beta=None,
        starts=1,
        bound={"band": [0.6, 1.5]},
        montecarlo={"realizations": 3000, "grid": [15, 15], "seed": 2, **mc},
    )


def test_spec_rejects_stop_with_probability_mode_and_bad_values():
    from certify.base.errors import SpecError
    from certify.statement.spec import parse_spec

    spec = gate_spec(stop={"min_probability": 0.9})
    assert parse_spec(spec).montecarlo.stop_min_probability == 0.9
    assert parse_spec(gate_spec()).montecarlo.stop_min_probability is None
    with pytest.raises(SpecError, match=r"montecarlo\.stop: cannot be combined with bound\.prob"):
        parse_spec({**spec, "bound": {"probability": 0.9}})
    # the confidence sequence needs > 1 − 2/e ≈ 0.264; every spec's floor of 0.5 (issue 23)
    # refuses 0.2 first
    with pytest.raises(SpecError, match=r"montecarlo\.confidence: 0\.2 is outside .*\[0\.5, 1\)"):
        parse_spec(gate_spec(stop={"min_probability": 0.9}, confidence=0.2))
    for bad in ({"min_probability": 1.0}, {"min_probability": "x"}, {}, {"p": 0.9}):
        with pytest.raises(SpecError, match=r"montecarlo\.stop"):
            parse_spec(gate_spec(stop=bad))


def test_pipeline_band_mode_stops_with_a_prefix_and_reports_the_running_interval():
    """The grid domain: the grid CS decides both sides."""
    from certify.pipeline import certify

    fixed = certify(gate_spec(domain="grid"))
    states: list = []
    seq = certify(
        gate_spec(stop={"min_probability": 0.5}, domain="grid"), on_sequential=states.append
    )
    pb = seq.predicate["probabilistic_bound"]
    n = pb["realizations"]
    assert pb["decision"] in ("pass", "fail") and n < 3000 and pb["max_realizations"] == 3000
    np.testing.assert_array_equal(seq.montecarlo.T, fixed.montecarlo.T[:n])
    assert pb["beta"] == fixed.predicate["probabilistic_bound"]["beta"]  # band → β before sampling
    assert (
        states
        and states[-1].drawn == n
        and [states[-1].lower, states[-1].interval.hi] == (pb["interval"])
    )
    ok = np.all(fixed.montecarlo.T[:n] <= np.asarray(pb["beta"]), axis=1)
    assert pb["successes"] == int(ok.sum())
    assert "confidence sequence" in pb["method"] and "stopping time" in seq.predicate["guarantee"]
    assert pb["bound_mode"] == "band" and pb["sampler"]["requested"] == 3000
    assert pb["domain"] == "grid" and "lower_bound" not in pb
    assert pb["stopping_rule"]["lower_end"] == "confidence_sequence"
    assert pb["grid_interval"] == pb["interval"]
    validate_statement(seq.statement)


def validate_statement(statement: dict) -> None:
    """Against the published JSON Schema (an independent validator) and the executable one."""
    import json

    import jsonschema

    from certify.statement import certificate

    schema = json.loads(certificate.SCHEMA_PATH.read_text(encoding="utf-8"))
    jsonschema.validate(statement, schema, cls=jsonschema.Draft202012Validator)
    certificate.parse_statement(statement)


# --------------------------------------------------------------------------------------------
# the box domain: the Kac–Rice lower end (at β, before sampling) decides the pass side


def box_spec(beta: float, **mc) -> dict:
    """On this model: box lower end ≈ 0.994 at β = 4.5 and ≈ 0.76 at β = 3.5, where the grid
    probability is ≈ 0.94."""
    return {**gate_spec(**mc), "bound": {"beta": [beta, beta]}}


@pytest.fixture(scope="module")
def box_runs():
    from certify.pipeline import certify

    return {
        "pass": certify(box_spec(4.5, stop={"min_probability": 0.9})),
        "fail": certify(box_spec(3.5, stop={"min_probability": 0.99})),
        "undecided": certify(box_spec(3.5, stop={"min_probability": 0.85})),
        "grid-0.85": certify(box_spec(3.5, stop={"min_probability": 0.85}, domain="grid")),
    }


def test_box_gate_passes_on_the_kac_rice_lower_end_after_the_first_chunk(box_runs):
    from certify.bounds import kacrice
    from certify.bounds.boxstatement import box_t_min

    run = box_runs["pass"]
    full = box_runs["undecided"].montecarlo.T  # ran to the cap: all 3000 rows (T is β-free)
    pb = run.predicate["probabilistic_bound"]
    beta = [4.5, 4.5]
    # the box lower end, recomputed here from the model alone, does not depend on the sample
    box_lower = kacrice.box_bound(run.model, run.problem.sets.state, box_t_min(beta)).lower(beta)
    assert box_lower >= 0.9
    assert pb["decision"] == "pass" and pb["domain"] == "box"
    assert pb["realizations"] == CHUNK  # decided at the first boundary: one chunk is drawn
    k = pb["successes"]
    cs = confseq.confidence_sequence(k, CHUNK, run.problem.montecarlo.confidence)
    assert pb["grid_interval"] == cs.to_list()  # the grid CS at the stopping time
    assert pb["interval"] == [min(box_lower, cs.hi), cs.hi]
    assert pb["lower_bound"]["winner"] == "kac_rice" and len(pb["lower_bound"]["kac_rice"]) == 2
    assert pb["stopping_rule"]["lower_end"] == "kac_rice"
    assert "no split of δ" in pb["method"] and "confidence sequence:" in pb["method"]
    guarantee = run.predicate["guarantee"]
    assert "continuous box" in guarantee and "data-dependent stopping time" in guarantee
    assert "no split of delta" in guarantee and "(decision: pass)" in guarantee
    assert len(full) == 3000
    np.testing.assert_array_equal(run.montecarlo.T, full[:CHUNK])  # a prefix
    for d in pb["per_dimension"]:  # per output: box lower end, grid CS upper end
        assert d["interval"][1] == d["grid_interval"][1] and d["interval"][0] <= d["interval"][1]
    validate_statement(run.statement)


def test_box_gate_fails_early_on_the_grid_upper_end(box_runs):
    run = box_runs["fail"]
    pb = run.predicate["probabilistic_bound"]
    assert pb["decision"] == "fail" and pb["realizations"] < 3000
    assert pb["realizations"] % CHUNK == 0 and pb["sampler"]["requested"] == 3000
    lo, hi = pb["grid_interval"]
    assert hi < 0.99 and pb["interval"][1] == hi
    assert pb["interval"][0] == min(pb["lower_bound"]["candidates"]["kac_rice"], hi) < lo
    assert (
        confseq.confidence_sequence(pb["successes"], pb["realizations"], 1 - 1e-10).to_list()
        == pb["grid_interval"]
    )
    # the stopping time is the grid CS's own: replaying the fixed rows gives the same n
    rule = StopRule(0.99, run.problem.montecarlo.confidence, 3000)
    assert replay(run.montecarlo.T, pb["beta"], rule).drawn == pb["realizations"]
    validate_statement(run.statement)


def test_box_gate_never_passes_on_the_grid_lower_end(box_runs):
    """At β = 3.5 the grid CS alone passes 0.85 early; the box lower end (≈ 0.76) cannot, and
    the grid upper end stays above 0.85: undecided after the cap."""
    grid, box = (box_runs[k].predicate["probabilistic_bound"] for k in ("grid-0.85", "undecided"))
    assert grid["decision"] == "pass" and grid["realizations"] < 3000
    assert box["decision"] == "undecided" and box["realizations"] == 3000
    assert box["interval"][0] < 0.85 <= box["grid_interval"][0]
    assert "(decision: undecided)" in box_runs["undecided"].predicate["guarantee"]
    np.testing.assert_array_equal(
        box_runs["grid-0.85"].montecarlo.T,
        box_runs["undecided"].montecarlo.T[: grid["realizations"]],
    )
    validate_statement(box_runs["undecided"].statement)


def test_fixed_lower_screens_the_fail_side_only():
    """With a fixed lower end below p the monitor screens; above p it decides at once."""
    rng = np.random.default_rng(5)
    x = (rng.random(4000) >= 0.95).astype(float)[:, None]
    rule = StopRule(0.9, 1 - 1e-3, 4000, check_every=50)
    for value in (0.2, 0.95):
        fixed = sequential.FixedLower(value)
        got = replay(x, [0.5], rule, lower=fixed)
        k = np.cumsum(x[:, 0] == 0)
        for n in range(50, 4001, 50):
            want = sequential.evaluate(int(k[n - 1]), n, rule, fixed)
            if want.decision != "continue" or n == 4000:
                break
        assert got == want
    assert replay(x, [0.5], rule, lower=sequential.FixedLower(0.95)).drawn == 50
