"""A verification summary attestation (SLSA VSA v1) of ``certify verify``: one small signed
document that says "this certificate (by digest) was checked against this policy and PASSED or
FAILED", so an admission step can trust it without re-running the checks.

It is an in-toto Statement v1 (https://in-toto.io/Statement/v1) of predicate type
https://slsa.dev/verification_summary/v1 whose subject is the certificate file (the SHA-256 of
its bytes, its ``uri``), wrapped in a DSSE envelope (payloadType application/vnd.in-toto+json)
and signed over DSSE's PAE with the project's ECDSA P-256 keys (:func:`attest.sign_payload`).

The policy is a small JSON document (:class:`Policy`: minimum probability, minimum confidence,
the predicate fields required and the checks evaluated); the VSA names it by ``uri`` and by the
SHA-256 of its RFC 8785 canonical JSON, and carries it in full under ``policy.content`` so the
digest can be recomputed. :func:`verify_vsa` checks a VSA's signature, its structure and, given
the certificate bytes, that the subject's digest is theirs.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal

from certify.base import jsonio
from certify.base.canonical import canonical_json
from certify.base.errors import InvalidStatementError, SignatureError
from certify.statement import attest
from certify.statement.checks import CHECK_NAMES, REQUIRED_FIELDS, Checks
from certify.statement.keys import KeyRing, PrivateKey

VSA_PREDICATE_TYPE = "https://slsa.dev/verification_summary/v1"
VERIFIER_ID = "https://funnel-certify.dev/verifier/certify-verify"
POLICY_URI = "https://funnel-certify.dev/policy/certificate/v1"
VSA_FILE = "vsa.dsse.json"
LEVEL_PREFIX = "FUNNEL_CERTIFY_"  # custom verifiedLevels (SLSA forbids custom "SLSA_" values)

_HEX64 = re.compile(r"[0-9a-f]{64}")

Result = Literal["PASSED", "FAILED"]


class SubjectMismatchError(SignatureError):
    """The VSA's subject digest is not the SHA-256 of the certificate given to check it with
    (an integrity failure, exit 3 like a bad signature)."""


@dataclass(frozen=True)
class Policy:
    """What ``certify verify`` checked: the thresholds given, the required predicate fields and
    the checks evaluated (every one must not fail for PASSED)."""

    min_probability: float | None = None
    min_confidence: float | None = None
    required_fields: tuple[str, ...] = REQUIRED_FIELDS
    checks: tuple[str, ...] = CHECK_NAMES
    #: ``--require-calibrated``: recorded only when given (the policy is otherwise unchanged)
    require_calibrated: bool = False

    def to_json(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "uri": POLICY_URI,
            "min_probability": self.min_probability,
            "min_confidence": self.min_confidence,
            "required_fields": list(self.required_fields),
            "checks": list(self.checks),
        }
        if self.require_calibrated:
            doc["require_calibrated"] = True
        return doc

    def digest(self) -> str:
        """Hex SHA-256 of the RFC 8785 canonical JSON of :meth:`to_json`."""
        return hashlib.sha256(canonical_json(self.to_json())).hexdigest()


def certificate_digest(certificate: bytes) -> str:
    """Hex SHA-256 of the certificate file's bytes, exactly as read (the VSA's subject)."""
    return hashlib.sha256(certificate).hexdigest()


def build_vsa(
    *,
    certificate: bytes,
    resource_uri: str,
    policy: Policy,
    checks: Checks,
    name: str = attest.CERTIFICATE_FILE,
    time_verified: datetime | None = None,
) -> dict[str, Any]:
    """The in-toto Statement v1 of a SLSA VSA v1 for the certificate bytes ``certificate``."""
    digest = {"sha256": certificate_digest(certificate)}
    result: Result = checks.verdict
    passed = [c.name for c in checks.checks if c.status == "passed"]
    levels = [LEVEL_PREFIX + n.upper() for n in passed] if result == "PASSED" else ["FAILED"]
    predicate = {
        "verifier": {"id": VERIFIER_ID, "version": {"funnel-certify": attest.software_version()}},
        "timeVerified": attest.rfc3339_utc(time_verified or datetime.now(UTC)),
        "resourceUri": resource_uri,
        "policy": {
            "uri": POLICY_URI,
            "digest": {"sha256": policy.digest()},
            "content": policy.to_json(),
        },
        "inputAttestations": [{"uri": resource_uri, "digest": digest}],
        "verificationResult": result,
        "verifiedLevels": levels,
        "checks": [c.to_json() for c in checks.checks],
    }
    statement = {
        "_type": attest.STATEMENT_TYPE,
        "subject": [{"name": name, "uri": resource_uri, "digest": digest}],
        "predicateType": VSA_PREDICATE_TYPE,
        "predicate": predicate,
    }
    return json.loads(canonical_json(statement))


def sign_vsa(statement: Mapping[str, Any], key: PrivateKey | KeyRing) -> dict[str, Any]:
    """The DSSE envelope of a VSA statement (checked first, so it always verifies)."""
    _check_vsa(statement)
    return attest.sign_payload(canonical_json(statement), key)


@dataclass(frozen=True)
class VerifiedVSA:
    """A VSA whose signature verified: the key that did, the statement, the result, the
    certificate digest it attests."""

    keyid: str
    statement: dict[str, Any]
    result: Result
    certificate_sha256: str


def _vsa_problem(statement: Any) -> str | None:
    """Why ``statement`` is not a VSA of ours, or None."""
    if not isinstance(statement, Mapping):
        return "the statement is not a JSON object"
    if statement.get("_type") != attest.STATEMENT_TYPE:
        return f"_type is {statement.get('_type')!r}, expected {attest.STATEMENT_TYPE!r}"
    if statement.get("predicateType") != VSA_PREDICATE_TYPE:
        return (
            f"predicateType is {statement.get('predicateType')!r}, expected {VSA_PREDICATE_TYPE!r}"
        )
    subject = statement.get("subject")
    if not (isinstance(subject, list) and len(subject) == 1 and isinstance(subject[0], Mapping)):
        return "subject must be a list of one resource descriptor (the certificate)"
    digest = subject[0].get("digest")
    if not (isinstance(digest, Mapping) and _HEX64.fullmatch(str(digest.get("sha256", "")))):
        return "subject[0].digest.sha256 must be 64 lowercase hex characters"
    pred = statement.get("predicate")
    if not isinstance(pred, Mapping):
        return "predicate must be a JSON object"
    for key in ("verifier", "timeVerified", "resourceUri", "policy", "verifiedLevels"):
        if key not in pred:
            return f"predicate.{key} is missing"
    if not isinstance(pred["verifier"], Mapping) or not isinstance(pred["verifier"].get("id"), str):
        return "predicate.verifier.id must be a string"
    if pred.get("verificationResult") not in ("PASSED", "FAILED"):
        return "predicate.verificationResult must be PASSED or FAILED"
    policy = pred["policy"]
    if isinstance(policy, Mapping) and "content" in policy:
        recomputed = hashlib.sha256(canonical_json(policy["content"])).hexdigest()
        digest = policy.get("digest")
        if not isinstance(digest, Mapping) or digest.get("sha256") != recomputed:
            return "predicate.policy.digest is not the SHA-256 of predicate.policy.content"
    return None


def _check_vsa(statement: Any) -> None:
    problem = _vsa_problem(statement)
    if problem:
        raise InvalidStatementError(f"not a {VSA_PREDICATE_TYPE} statement: {problem}")


def verify_vsa(
    envelope: str | bytes | Mapping[str, Any],
    public_keys: attest.KeySource,
    certificate: bytes | None = None,
    *,
    revoked: Iterable[str] = (),
) -> VerifiedVSA:
    """Verify a VSA's DSSE signature (the errors of :func:`attest.verify_payload`; ``revoked``:
    key ids the caller holds revoked, as for a certificate), then its statement
    (InvalidStatementError) and, given ``certificate`` (its bytes), that the subject is that
    certificate (:class:`SubjectMismatchError`)."""
    verified = attest.verify_payload(envelope, public_keys, what="VSA", revoked=revoked)
    try:
        statement = jsonio.loads(verified.payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidStatementError(f"the VSA's payload is not JSON: {exc}") from None
    _check_vsa(statement)
    digest = statement["subject"][0]["digest"]["sha256"]
    if certificate is not None and certificate_digest(certificate) != digest:
        raise SubjectMismatchError(
            f"the VSA attests the certificate with SHA-256 {digest}, not the given one "
            f"({certificate_digest(certificate)}): it summarises another certificate"
        )
    return VerifiedVSA(
        keyid=verified.keyid,
        statement=statement,
        result=statement["predicate"]["verificationResult"],
        certificate_sha256=digest,
    )
