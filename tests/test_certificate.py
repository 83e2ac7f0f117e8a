"""The certificate's predicate is one executable schema, published as JSON Schema.

Certificates made by the pipeline are validated against the published file with an independent
validator (jsonschema), not by listing keys; the file is what the code generates; the schema
rejects what a verifier must reject; a certificate's controller rebuilds exactly.
"""

from __future__ import annotations

import copy
import json

import jsonschema
import numpy as np
import pytest
from specs import certificate_spec as small_spec

from certify.base.errors import InvalidStatementError
from certify.pipeline import certify
from certify.statement import certificate


@pytest.fixture(scope="module")
def published() -> dict:
    return json.loads(certificate.SCHEMA_PATH.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def statements() -> dict[str, dict]:
    return {
        "band": certify(small_spec(rkhs={"lipschitz": [100.0, 100.0]})).statement,
        "probability+rkhs": certify(
            small_spec(bound={"probability": 0.5}, rkhs={"lipschitz": [1e-6, 1e-6]})
        ).statement,
    }


def test_published_file_is_the_generated_schema(published) -> None:
    assert certificate.SCHEMA_PATH.read_text(encoding="utf-8") == certificate.json_schema_text()
    jsonschema.Draft202012Validator.check_schema(published)


def test_certificates_validate_against_the_published_schema(published, statements) -> None:
    validator = jsonschema.Draft202012Validator(published)
    for name, st in statements.items():
        errors = sorted(validator.iter_errors(st), key=str)
        assert not errors, (name, [e.message for e in errors[:3]])
        certificate.parse_statement(st)  # and against the executable schema
    # optional sections appear exactly when they apply
    band = statements["band"]["predicate"]
    prob = statements["probability+rkhs"]["predicate"]
    assert "probability_search" not in band["probabilistic_bound"]
    assert prob["probabilistic_bound"]["probability_search"]["reachable"] is True
    assert (
        "error" in prob["deterministic_bound"] and "beta_tilde" not in prob["deterministic_bound"]
    )
    assert (
        "error" not in band["deterministic_bound"] and "beta_tilde" in band["deterministic_bound"]
    )


@pytest.mark.parametrize(
    ("path", "change", "why"),
    [
        (("predicate", "probabilistic_bound"), lambda d: d.pop("interval"), "interval"),
        (("predicate", "probabilistic_bound"), lambda d: d.update(interval=[0.1]), "too short"),
        (("predicate", "deterministic_bound"), lambda d: d.update(lipschitz_source="guess"), ""),
        (("predicate", "controller"), lambda d: d.update(reach_time="soon"), "number"),
        (("predicate", "gp"), lambda d: d.update(unknown=1), "unknown"),
        (("predicate",), lambda d: d.pop("validation"), "validation"),
        ((), lambda d: d.update(predicateType="https://example.org/other"), ""),
        (("subject", 0, "digest"), lambda d: d.update(sha256="not-hex"), ""),
    ],
)
def test_the_schema_rejects_broken_certificates(published, statements, path, change, why) -> None:
    st = copy.deepcopy(statements["band"])
    node = st
    for p in path:
        node = node[p]
    change(node)
    errors = list(jsonschema.Draft202012Validator(published).iter_errors(st))
    assert errors and why in " ".join(e.message for e in errors)
    with pytest.raises(InvalidStatementError):
        certificate.parse_statement(st)


def test_controller_rebuilds_from_the_certificate_alone(statements) -> None:
    result = certify(small_spec())
    rebuilt = certificate.controller_from_predicate(
        json.loads(json.dumps(result.statement["predicate"]))
    )
    X = np.random.default_rng(0).uniform(-2.9, -2.1, (40, 2))
    np.testing.assert_array_equal(rebuilt.u(X, 0.3), result.controller.u(X, 0.3))
    mu, sigma = rebuilt.model.mean_std(X)
    mu0, sigma0 = result.model.mean_std(X)
    np.testing.assert_allclose(mu, mu0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sigma, sigma0, rtol=0, atol=1e-12)


def test_a_section_refuses_fields_it_does_not_declare() -> None:
    with pytest.raises(ValueError, match="extra"):
        certificate.SetsSection(state=[[0, 1]], initial=[[0, 1]], target=[[0, 1]], other=1)  # type: ignore[call-arg]
