"""Issue 25, items 2 and 3: the checks of a certificate as CI reads them (a JUnit file, the
GitHub step summary), the composite action, and the signed verification summary attestation.

The certificates here are real ones (ECDSA P-256 over DSSE's PAE) of a small hand-written
predicate with every section the checks read, so ``certify verify`` runs in process in
milliseconds; the JUnit file is read back with ``xml.etree`` and the VSA checked by the project's
verifier, by securesystemslib and by a PAE written out here with ``cryptography``.
"""

from __future__ import annotations

import base64
import copy
import hashlib
import json
import re
import xml.etree.ElementTree as ET
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from securesystemslib.dsse import Envelope as SslEnvelope
from securesystemslib.exceptions import VerificationError
from securesystemslib.signer import SSlibKey

from certify.base.canonical import canonical_json
from certify.base.errors import RevokedKeyError, SignatureMismatchError
from certify.cli import main
from certify.statement import attest, keys
from certify.statement.checks import (
    CALIBRATION_MISSING,
    CHECK_NAMES,
    SignatureStatus,
    certificate_checks,
    gate_failure,
)
from certify.statement.vsa import SubjectMismatchError, verify_vsa

DATA = {"x": [[-4.1, 2.0], [0.5, -1.25]], "y": [[0.3, -1.2], [1e-7, 3.0]]}
SPEC = {"version": 1, "data": DATA, "noise_std": 0.01, "bound": {"beta": [3.0, 3.0]}}
LOWER = 0.8812345
URI = "https://ci.example/builds/7/certificate.dsse.json"


def predicate(**changes: Any) -> dict[str, Any]:
    """A predicate with every section the checks and the summaries read (numbers made up, the
    shapes those of a real certificate); ``changes`` replace whole sections."""
    pred: dict[str, Any] = {
        "gp": {"dimensions": [{"sigma_bar": 0.9}, {"sigma_bar": 0.6}]},
        "probabilistic_bound": {
            "beta": [3.0, 3.0],
            "band": [2.7, 1.8],
            "interval": [LOWER, 0.93],
            "per_dimension": [
                {"successes": 1900, "interval": [0.91, 0.96]},
                {"successes": 1880, "interval": [0.90, 0.95]},
            ],
            "successes": 1830,
            "realizations": 2000,
            "confidence": 0.9999999999,
            "estimate": 0.915,
            "method": "clopper-pearson on the grid",
            "grid": [21, 21],
            "seed": 1,
            "scenario_beta": [4.1, 4.4],
        },
        "deterministic_bound": {"error": "radicand <= 0"},
        "controller": {"reach_time": 4.605170185988092, "rho0": [1.0, 1.0]},
        "model": {"kind": "gp"},
        "validation": {"trajectories": 14, "reached": 14, "funnel_violations": 0, "max_abs_u": 9.2},
    }
    pred.update(changes)
    return pred


@pytest.fixture(scope="module")
def signed(tmp_path_factory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("ci")
    key = keys.generate_private_key()
    priv, pub = keys.write_keypair(d / "k.pem", key)

    def write(name: str, pred: dict[str, Any]) -> Path:
        path = d / name
        path.write_text(attest.envelope_to_json(attest.sign_statement(statement(pred), key)))
        return path

    return {
        "dir": d,
        "key": key,
        "priv": priv,
        "pub": pub,
        "cert": write("certificate.dsse.json", predicate()),
        "write": write,
    }


def junit(path: Path) -> ET.Element:
    """The one testsuite of a JUnit file, its counts checked against its test cases."""
    root = ET.parse(path).getroot()
    assert root.tag == "testsuites"
    (suite,) = root.findall("testsuite")
    cases = suite.findall("testcase")
    failures = [c for c in cases if c.find("failure") is not None]
    skipped = [c for c in cases if c.find("skipped") is not None]
    for element in (root, suite):
        assert int(element.get("tests", "-1")) == len(cases)
        assert int(element.get("failures", "-1")) == len(failures)
        assert int(element.get("skipped", "-1")) == len(skipped)
        assert element.get("errors") == "0"
    return suite


def cases(suite: ET.Element) -> dict[str, ET.Element]:
    return {c.get("name", ""): c for c in suite.findall("testcase")}


# --------------------------------------------------------------------------------------------
# The checks


def statement(pred: dict[str, Any]) -> dict[str, Any]:
    return attest.build_statement(data=DATA, spec=SPEC, predicate=pred)


def test_checks_are_the_gate_and_say_what_they_skipped() -> None:
    st = statement(predicate())
    ok = SignatureStatus(True, keyid="ab" * 32)
    passed = certificate_checks(st, ok, min_probability=LOWER)
    assert [c.name for c in passed.checks] == list(CHECK_NAMES) and passed.passed
    status = {c.name: c.status for c in passed.checks}
    assert status == {
        "probability": "passed",
        "confidence": "passed",  # a gate needs the spec's floor 0.5 (issue 23 §6)
        "calibration": "skipped",
        "validation": "passed",
        "fields": "passed",
        "signature": "passed",
    }
    assert passed.by_name("calibration").message == CALIBRATION_MISSING
    assert certificate_checks(st, ok).by_name("confidence").status == "skipped"  # no gate
    weak = copy.deepcopy(st)
    weak["predicate"]["probabilistic_bound"]["confidence"] = 0.4
    gated = certificate_checks(weak, ok, min_probability=LOWER)
    assert gated.by_name("confidence").status == "failed" and not gated.passed
    # the probability check fails exactly when the gate does, with the gate's message
    for p in (LOWER - 1e-9, LOWER, LOWER + 1e-9, 0.99):
        check = certificate_checks(st, ok, min_probability=p).by_name("probability")
        assert (check.status == "failed") is (gate_failure(st, p) is not None) is (p > LOWER)
        if check.status == "failed":
            assert check.message == gate_failure(st, p)
    # the other sections decide their own checks
    bad = statement(predicate(validation={"trajectories": 14, "reached": 13,
                                          "funnel_violations": 0}))  # fmt: skip
    assert certificate_checks(bad, ok).by_name("validation").status == "failed"
    calibrated = statement(predicate(calibration={"ok": False, "coverage": 0.7}))
    assert certificate_checks(calibrated, ok).by_name("calibration").status == "failed"
    missing = statement({k: v for k, v in predicate().items() if k != "model"})
    assert "model" in certificate_checks(missing, ok).by_name("fields").message
    assert not certificate_checks(missing, ok).gate_failures  # reported, not gated
    unverified = certificate_checks(st, SignatureStatus(False, error="changed"))
    assert [c.status for c in unverified.checks] == ["skipped"] * 5 + ["failed"]


# --------------------------------------------------------------------------------------------
# certify verify --junit, and the step summary


def test_verify_junit_pass_then_fail_as_the_gate(signed, tmp_path, monkeypatch, capsys) -> None:
    summary = tmp_path / "summary.md"
    summary.write_text("earlier step\n", encoding="utf-8")
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(summary))
    cert, pub = str(signed["cert"]), str(signed["pub"])
    ok = main(["verify", cert, "--key", pub, "--min-probability", f"{LOWER - 0.01}",
               "--junit", str(tmp_path / "ok.xml")])  # fmt: skip
    assert ok == 0
    suite = junit(tmp_path / "ok.xml")
    by = cases(suite)
    assert list(by) == list(CHECK_NAMES)
    assert suite.get("failures") == "0" and suite.get("skipped") == "1"  # calibration
    assert by["calibration"].find("skipped").get("message") == CALIBRATION_MISSING  # type: ignore[union-attr]
    digest = hashlib.sha256(signed["cert"].read_bytes()).hexdigest()
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["certificate.sha256"] == digest and props["verdict"] == "PASSED"

    capsys.readouterr()
    code = main(["verify", cert, "--key", pub, "--min-probability", f"{LOWER + 0.01}",
                 "--junit", str(tmp_path / "fail.xml"), "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert code == 1 == doc["exit_code"] and doc["meets_min_probability"] is False
    assert doc["verdict"] == "FAILED" and doc["junit"] == str(tmp_path / "fail.xml")
    suite = junit(tmp_path / "fail.xml")
    (failed,) = [c for c in suite.findall("testcase") if c.find("failure") is not None]
    assert failed.get("name") == "probability"
    failure = failed.find("failure")
    assert failure is not None and "below --min-probability" in failure.get("message", "")
    assert doc["checks"][0] == {"name": "probability", "status": "failed",
                                "message": failure.get("message")}  # fmt: skip

    text = summary.read_text(encoding="utf-8")
    assert text.startswith("earlier step\n")  # appended, never overwritten
    assert "certify verify: PASSED" in text and "certify verify: FAILED" in text
    rows = re.findall(r"^\| (1|2|all) \| (.*) \|$", text, re.M)
    assert [r[0] for r in rows] == ["1", "2", "all"] * 2
    first = rows[0][1].split(" | ")
    assert first == ["[0.910000, 0.960000]", "0.9999999999", "3", "2.7", "4.60517 s"]
    assert f"`sha256:{digest}`" in text


def test_verify_junit_of_a_bad_signature(signed, tmp_path) -> None:
    env = json.loads(signed["cert"].read_text())
    st = json.loads(base64.b64decode(env["payload"]))
    st["predicate"]["probabilistic_bound"]["interval"][0] = 0.999
    env["payload"] = base64.b64encode(json.dumps(st).encode()).decode()
    forged = tmp_path / "forged.json"
    forged.write_text(json.dumps(env))
    code = main(["verify", str(forged), "--key", str(signed["pub"]), "--junit",
                 str(tmp_path / "j.xml"), "--vsa", str(tmp_path / "vsa.json"),
                 "--vsa-key", str(signed["priv"])])  # fmt: skip
    assert code == 3
    by = cases(junit(tmp_path / "j.xml"))
    assert by["signature"].find("failure") is not None
    assert all(by[n].find("skipped") is not None for n in CHECK_NAMES[:-1])
    v = verify_vsa((tmp_path / "vsa.json").read_bytes(), [signed["key"].public_key()])
    assert v.result == "FAILED" and v.statement["predicate"]["verifiedLevels"] == ["FAILED"]
    assert v.certificate_sha256 == hashlib.sha256(forged.read_bytes()).hexdigest()


def test_a_sequential_decision_gates_verify_only_with_a_threshold(signed, tmp_path) -> None:
    pb = {**predicate()["probabilistic_bound"], "decision": "fail", "min_probability": 0.95}
    cert = str(signed["write"]("decided.json", predicate(probabilistic_bound=pb)))
    pub = str(signed["pub"])
    # as before issue 25: plain verify exits 0 on a 'fail' decision, with a threshold 1
    assert main(["verify", cert, "--key", pub, "--junit", str(tmp_path / "a.xml")]) == 0
    assert cases(junit(tmp_path / "a.xml"))["probability"].find("skipped") is not None
    code = main(["verify", cert, "--key", pub, "--min-probability", "0.5",
                 "--junit", str(tmp_path / "b.xml")])  # fmt: skip
    failure = cases(junit(tmp_path / "b.xml"))["probability"].find("failure")
    assert code == 1 and failure is not None and "decided 'fail'" in failure.get("message", "")
    # --min-confidence gates too
    code = main(["verify", cert, "--key", pub, "--min-confidence", "0.99999999999",
                 "--junit", str(tmp_path / "c.xml")])  # fmt: skip
    assert code == 1 and cases(junit(tmp_path / "c.xml"))["confidence"].find("failure") is not None


# --------------------------------------------------------------------------------------------
# The verification summary attestation


@pytest.fixture(scope="module")
def vsa(signed, tmp_path_factory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("vsa")
    out = d / "vsa.dsse.json"
    code = main(["verify", str(signed["cert"]), "--key", str(signed["pub"]), "--min-probability",
                 "0.8", "--vsa", str(out), "--vsa-key", str(signed["priv"]),
                 "--resource-uri", URI])  # fmt: skip
    assert code == 0
    env = json.loads(out.read_text())
    return {"path": out, "env": env, "statement": json.loads(base64.b64decode(env["payload"]))}


def test_vsa_is_an_in_toto_statement_of_the_slsa_vsa_type(signed, vsa) -> None:
    st, env = vsa["statement"], vsa["env"]
    assert env["payloadType"] == "application/vnd.in-toto+json"
    assert st["_type"] == "https://in-toto.io/Statement/v1"
    assert st["predicateType"] == "https://slsa.dev/verification_summary/v1"
    digest = hashlib.sha256(signed["cert"].read_bytes()).hexdigest()
    uri = URI
    assert st["subject"] == [{"name": "certificate.dsse.json", "uri": uri,
                              "digest": {"sha256": digest}}]  # fmt: skip
    pred = st["predicate"]
    assert pred["resourceUri"] == uri and pred["verificationResult"] == "PASSED"
    assert pred["inputAttestations"] == [{"uri": uri, "digest": {"sha256": digest}}]
    assert isinstance(pred["verifier"]["id"], str)
    assert datetime.fromisoformat(pred["timeVerified"]) <= datetime.now(UTC)
    policy = pred["policy"]
    assert policy["content"]["min_probability"] == 0.8
    assert "validation" in policy["content"]["required_fields"]
    assert (
        policy["digest"]["sha256"] == hashlib.sha256(canonical_json(policy["content"])).hexdigest()
    )
    assert not any(level.startswith("SLSA_") for level in pred["verifiedLevels"])
    assert "FUNNEL_CERTIFY_PROBABILITY" in pred["verifiedLevels"]


def test_vsa_verified_by_the_project_by_securesystemslib_and_by_hand(signed, vsa) -> None:
    key, env = signed["key"], vsa["env"]
    ours = verify_vsa(vsa["path"].read_bytes(), [key.public_key()], signed["cert"].read_bytes())
    assert ours.result == "PASSED" and ours.keyid == keys.keyid(key)
    assert ours.statement == vsa["statement"]
    # securesystemslib's DSSE verifier (its keyids differ from ours: give it ours)
    ssl_key = SSlibKey.from_crypto(key.public_key(), keyid=keys.keyid(key))
    assert list(SslEnvelope.from_dict(copy.deepcopy(env)).verify([ssl_key], 1)) == [keys.keyid(key)]
    # the DSSE v1 PAE written out from the spec, checked with cryptography alone
    payload = base64.b64decode(env["payload"])
    ptype = env["payloadType"].encode()
    pae = b"DSSEv1 " + b"%d " % len(ptype) + ptype + b" " + b"%d " % len(payload) + payload
    sig = base64.b64decode(env["signatures"][0]["sig"])
    key.public_key().verify(sig, pae, ec.ECDSA(hashes.SHA256()))  # raises if not


def test_tampered_vsa_is_rejected_everywhere(signed, vsa, tmp_path, capsys) -> None:
    key, env = signed["key"], vsa["env"]
    forged = copy.deepcopy(env)
    st = copy.deepcopy(vsa["statement"])
    st["predicate"]["policy"]["content"]["min_probability"] = 0.0
    st["predicate"]["policy"]["digest"]["sha256"] = hashlib.sha256(
        canonical_json(st["predicate"]["policy"]["content"])
    ).hexdigest()  # consistent, but not what was signed
    forged["payload"] = base64.b64encode(canonical_json(st)).decode()
    with pytest.raises(SignatureMismatchError, match="the VSA was changed"):
        verify_vsa(forged, [key.public_key()])
    ssl_key = SSlibKey.from_crypto(key.public_key(), keyid=keys.keyid(key))
    with pytest.raises(VerificationError):
        SslEnvelope.from_dict(copy.deepcopy(forged)).verify([ssl_key], 1)
    path = tmp_path / "forged-vsa.json"
    path.write_text(json.dumps(forged))
    assert main(["verify-vsa", str(path), "--key", str(signed["pub"])]) == 3
    # another key, and another certificate than the one attested
    other = keys.generate_private_key()
    with pytest.raises(SignatureMismatchError):
        verify_vsa(env, [other.public_key()])
    changed = signed["cert"].read_bytes().replace(b"\n", b"\n ", 1)
    with pytest.raises(SubjectMismatchError):
        verify_vsa(env, [key.public_key()], changed)
    (tmp_path / "changed.json").write_bytes(changed)
    code = main(["verify-vsa", str(vsa["path"]), "--key", str(signed["pub"]),
                 "--cert", str(tmp_path / "changed.json")])  # fmt: skip
    assert code == 3
    capsys.readouterr()
    code = main(["verify-vsa", str(vsa["path"]), "--key", str(signed["pub"]),
                 "--cert", str(signed["cert"]), "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["verificationResult"] == "PASSED" and doc["certificate_checked"]
    # a key the caller holds revoked does not verify a VSA either, whatever its source
    with pytest.raises(RevokedKeyError):
        verify_vsa(env, [key.public_key()], revoked=[keys.keyid(key.public_key())])
    code = main(["verify-vsa", str(vsa["path"]), "--key", str(signed["pub"]),
                 "--revoked", str(signed["pub"])])  # fmt: skip
    assert code == 3


def test_a_failed_verification_gives_a_failed_vsa_and_exit_1(signed, tmp_path) -> None:
    out = tmp_path / "vsa.json"
    code = main(["verify", str(signed["cert"]), "--key", str(signed["pub"]), "--min-probability",
                 "0.99", "--vsa", str(out), "--vsa-key", str(signed["priv"])])  # fmt: skip
    assert code == 1
    v = verify_vsa(out.read_bytes(), [signed["key"].public_key()], signed["cert"].read_bytes())
    assert v.result == "FAILED"
    failed = [c["name"] for c in v.statement["predicate"]["checks"] if c["status"] == "failed"]
    assert failed == ["probability"]
    assert main(["verify-vsa", str(out), "--key", str(signed["pub"])]) == 1


# --------------------------------------------------------------------------------------------
# certify submit --junit, through a real service


@pytest.mark.slow
def test_submit_junit_and_summary_through_the_service(tmp_path, monkeypatch) -> None:
    """The sequential gate through ``certify submit`` (P(E(β)) ≈ 0.5 at β = 2.7, gate 0.9):
    exit 1 as before, the JUnit file's probability case failed, the signature the service's."""
    from specs import paper_spec

    from service.process import ServiceProcess

    write_key = keys.generate_private_key()
    keys.write_keypair(tmp_path / "signing.pem", write_key)
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(paper_spec(30, 3, beta=2.7, mc_seed=1, starts=1)))
    summary = tmp_path / "summary.md"
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(summary))
    env = {"CERTIFY_N_JOBS": "1", "CERTIFY_SIGNING_KEY": str(tmp_path / "signing.pem")}
    with ServiceProcess(tmp_path / "data", tokens="submit:ci-token", env=env) as svc:
        code = main(["submit", str(spec), "--server", svc.url, "--token", "ci-token", "--inline",
                     "--out", str(tmp_path / "out"), "--min-probability", "0.9",
                     "--junit", str(tmp_path / "j.xml")])  # fmt: skip
    assert code == 1
    suite = junit(tmp_path / "j.xml")
    assert suite.get("name") == "certify submit"
    by = cases(suite)
    failure = by["probability"].find("failure")
    assert failure is not None and "decided 'fail'" in failure.get("message", "")
    out = by["signature"].find("system-out")
    assert out is not None and keys.keyid(write_key) in (out.text or "")
    digest = hashlib.sha256((tmp_path / "out" / "certificate.dsse.json").read_bytes()).hexdigest()
    text = summary.read_text(encoding="utf-8")
    assert "certify submit: FAILED" in text and digest in text
