"""The one entry point: bound modes, digests, refusals, and the sections of the contract."""

from __future__ import annotations

import hashlib
import json

import jsonschema
import numpy as np
import pytest
import rfc8785
from specs import pipeline_spec as spec
from specs import system_spec

from certify.base.errors import InfeasibleError, SpecError
from certify.bounds import stats
from certify.pipeline import certify
from certify.statement import attest, certificate
from certify.statement.keys import generate_private_key

KEY = generate_private_key()


@pytest.fixture(scope="module")
def band_result():
    return certify(spec(bound={"band": [0.5, 0.5]}), signer=KEY)


def test_contract_sections_and_digests(band_result):
    st = band_result.statement
    pred = st["predicate"]
    # every contract field, typed: the published JSON Schema, checked by an independent validator
    schema = json.loads(certificate.SCHEMA_PATH.read_text(encoding="utf-8"))
    jsonschema.validate(st, schema, cls=jsonschema.Draft202012Validator)
    data = band_result.problem.data.source
    digest = hashlib.sha256(rfc8785.dumps(data)).hexdigest()
    assert st["subject"][0]["digest"]["sha256"] == digest
    assert (
        pred["spec_digest"] == hashlib.sha256(rfc8785.dumps(band_result.problem.spec)).hexdigest()
    )
    pb = pred["probabilistic_bound"]
    assert pb["grid"] == [21, 21] and pb["seed"] == 2 and pb["bound_mode"] == "band"


def test_envelope_verifies_and_matches_statement(band_result):
    verified = attest.verify_envelope(band_result.envelope, [KEY.public_key()])
    assert verified.statement == band_result.statement


def test_band_mode_beta_is_band_over_sigma_bar(band_result):
    pb = band_result.predicate["probabilistic_bound"]
    for i, dim in enumerate(band_result.predicate["gp"]["dimensions"]):
        assert pb["beta"][i] == pytest.approx(0.5 / dim["sigma_bar"], rel=1e-12)
    # the reported count is the count of realizations inside the band, recomputed from T
    T = band_result.montecarlo.T
    assert pb["successes"] == int(np.all(T <= np.array(pb["beta"]), axis=1).sum())
    assert band_result.predicate["controller"]["beta"] == pb["beta"]


GRID = {"realizations": 3000, "grid": [21, 21], "seed": 2, "domain": "grid"}


def test_probability_mode_certifies_p():
    r = certify(spec(bound={"probability": 0.9}, montecarlo=GRID))
    pb = r.predicate["probabilistic_bound"]
    assert len(set(pb["beta"])) == 1  # one common β
    assert pb["interval"][0] >= 0.9
    # smallest: one realization fewer inside would not certify 0.9
    k = pb["successes"]
    assert stats.clopper_pearson(k - 1, pb["realizations"], pb["confidence"]).lo < 0.9


def test_unreachable_probability_is_an_error_naming_the_field():
    """On the grid, S = 3000 cannot certify 0.9999 at any outcome: refused before any work."""
    with pytest.raises(SpecError, match=r"bound\.probability") as e:
        certify(spec(bound={"probability": 0.9999}, montecarlo=GRID))
    assert [p.field for p in e.value.problems] == ["montecarlo.realizations"]
    assert "use at least 237179 realizations" in str(e.value)


def test_box_probability_mode_certifies_p_on_the_box_with_the_smallest_beta():
    """The box lower end needs no sample, so 0.9999 is reachable with 3000 realizations."""
    r = certify(spec(bound={"probability": 0.9999}))
    pb = r.predicate["probabilistic_bound"]
    assert pb["domain"] == "box" and len(set(pb["beta"])) == 1
    assert pb["interval"][0] >= 0.9999
    beta = pb["beta"][0]
    assert r.box.lower([beta * (1 - 1e-6)] * 2) < 0.9999 <= r.box.lower([beta] * 2)
    assert pb["interval"][1] == pb["grid_interval"][1]
    assert pb["probability_search"]["domain"] == "box"


def test_box_and_grid_statements_share_the_sample_and_the_upper_end():
    b = certify(spec(bound={"beta": [3.5, 3.5]}))
    g = certify(spec(bound={"beta": [3.5, 3.5]}, montecarlo=GRID))
    pb, pg = b.predicate["probabilistic_bound"], g.predicate["probabilistic_bound"]
    assert pb["grid_interval"] == pg["interval"] == pg["grid_interval"]
    assert pb["interval"][1] == pg["interval"][1]
    assert pb["successes"] == pg["successes"]
    lower = pb["lower_bound"]
    assert lower["winner"] == "kac_rice"
    assert pb["interval"][0] == pytest.approx(
        min(lower["candidates"]["kac_rice"], pg["interval"][1])
    )
    for d, kr in zip(pb["per_dimension"], lower["kac_rice"], strict=True):
        assert d["interval"][0] == pytest.approx(1 - kr["sup_abs_exceedance_bound"])
    assert "continuous box" in b.predicate["guarantee"]
    assert "grid points" in g.predicate["guarantee"]
    assert pg["domain"] == "grid" and "lower_bound" not in pg


def test_box_domain_is_refused_beyond_three_dimensions():
    from certify.statement.spec import parse_spec

    s = system_spec("paper", 20, 0)
    n = 4
    s["data"] = {"x": np.random.default_rng(0).uniform(-1, 1, (20, n)).tolist(),
                 "y": np.zeros((20, n)).tolist()}  # fmt: skip
    s["system"] = {"g": np.eye(n).tolist()}
    s["sets"] = {"state": [[-2, 2]] * n, "initial": [[-1, -0.5]] * n, "target": [[0.5, 1]] * n}
    s["bound"] = {"beta": [3.0] * n}
    s["funnel"] = {"decay": [0.5] * n}
    s["montecarlo"] = {"realizations": 100, "grid": [3] * n}
    with pytest.raises(SpecError, match=r"montecarlo\.domain.*\"grid\""):
        parse_spec(s)
    s["montecarlo"]["domain"] = "grid"
    assert parse_spec(s).montecarlo.domain == "grid"


def test_invariant_box_outside_state_is_refused():
    s = spec(bound={"beta": [3.0, 3.0]})
    s["sets"]["state"] = [[-3.0, 3.0], [-3.0, 3.0]]
    s["data"]["x"] = [[min(max(v, -3.0), 3.0) for v in row] for row in s["data"]["x"]]
    with pytest.raises(InfeasibleError, match=r"sets\.state\[\d\]"):
        certify(s)


def test_same_seed_same_certificate_numbers(band_result):
    again = certify(spec(bound={"band": [0.5, 0.5]}))
    a, b = band_result.predicate, again.predicate
    for key in ("gp", "probabilistic_bound", "deterministic_bound", "controller", "validation"):
        if key == "probabilistic_bound":
            a_, b_ = dict(a[key]), dict(b[key])
            a_.pop("sampler"), b_.pop("sampler")
            assert a_ == b_
        else:
            assert a[key] == b[key]


def test_infeasible_funnel_is_refused_before_any_work(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("fitted before the funnel was checked")

    monkeypatch.setattr("certify.pipeline.build_model", boom)
    s = spec(bound={"beta": [3.0, 3.0]})
    s["sets"]["state"] = [[-3.0, 3.0], [-3.0, 3.0]]
    s["data"]["x"] = [[min(max(v, -3.0), 3.0) for v in row] for row in s["data"]["x"]]
    with pytest.raises(InfeasibleError, match=r"sets\.state"):
        certify(s)


def test_montecarlo_seed_does_not_change_the_fit():
    # on the grid domain: the box bound's Kac-Rice stage is the same for both seeds and
    # plays no part in the fit or in T
    a = certify(spec(bound={"beta": [3.0, 3.0]}, montecarlo=GRID))
    s = spec(bound={"beta": [3.0, 3.0]}, montecarlo=GRID)
    s["montecarlo"]["seed"] = 99
    b = certify(s)
    assert a.predicate["gp"] == b.predicate["gp"]
    assert not np.array_equal(a.montecarlo.T, b.montecarlo.T)
