"""The checks a CI gate reads off a certificate: one immutable result per check, computed by one
function (:func:`certificate_checks`) that the JUnit file, the step summary and the
verification summary attestation (:mod:`certify.statement.vsa`) all read.

The checks, in this order (:data:`CHECK_NAMES`):

- ``probability``: the certified lower bound is ≥ ``--min-probability`` and a sequential
  decision in the certificate is ``pass`` (:func:`gate_failure`, the gate ``certify run``,
  ``submit`` and ``verify`` exit 1 on); skipped when neither a threshold nor a decision exists;
- ``confidence``: the interval's confidence is ≥ ``--min-confidence`` (with a
  ``--min-probability`` and no ``--min-confidence``: ≥ 0.5, the spec's floor; skipped without
  either);
- ``calibration``: the certificate's held-out calibration section (spec ``validation.holdout``);
  skipped, saying so, while the certificate has none; with ``--require-calibrated`` it gates
  (exit 1), and a missing section then fails;
- ``validation``: the closed-loop simulation reached X_b from every start without leaving the
  funnel;
- ``fields``: the predicate carries every section the contract requires (:data:`REQUIRED_FIELDS`);
- ``signature``: the envelope's signature verified against the given key.

Which of them set the exit code is :data:`GATING_CHECKS` (the gate as before this module, plus
the new ``--min-confidence``); the others are reported, never turned into an exit code.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

Status = Literal["passed", "failed", "skipped"]

CHECK_NAMES = ("probability", "confidence", "calibration", "validation", "fields", "signature")

#: The checks whose failure makes ``certify run``/``submit``/``verify`` exit non-zero.
GATING_CHECKS = frozenset({"probability", "confidence", "signature"})

#: The predicate fields the contract requires (CONTRACT.md, "Predicate fields that must exist").
REQUIRED_FIELDS = (
    "spec_digest",
    "software",
    "created",
    "gp",
    "probabilistic_bound",
    "deterministic_bound",
    "controller",
    "model",
    "validation",
)

CALIBRATION_MISSING = (
    "the certificate has no calibration section (held-out calibration, spec "
    "validation.holdout): not checked"
)
CALIBRATION_REQUIRED = (
    "--require-calibrated: the certificate has no calibration section; fix: certify with the "
    "spec's validation.holdout set (e.g. 0.2)"
)


@dataclass(frozen=True)
class Check:
    """One check's outcome: its name (one of :data:`CHECK_NAMES`), status and a sentence."""

    name: str
    status: Status
    message: str
    #: gates although not in GATING_CHECKS (``calibration`` with ``--require-calibrated``)
    required: bool = False

    @property
    def gating(self) -> bool:
        return self.required or self.name in GATING_CHECKS

    def to_json(self) -> dict[str, str]:
        return {"name": self.name, "status": self.status, "message": self.message}


@dataclass(frozen=True)
class SignatureStatus:
    """What is known of the certificate's signature: verified by ``keyid`` against ``against``,
    or not, with the ``error`` that said so."""

    verified: bool
    keyid: str | None = None
    against: str = "the given key"
    error: str | None = None


@dataclass(frozen=True)
class Checks:
    """The checks of one certificate, in :data:`CHECK_NAMES` order."""

    checks: tuple[Check, ...]
    min_probability: float | None = None
    min_confidence: float | None = None

    @property
    def passed(self) -> bool:
        """No check failed (a skipped check does not fail)."""
        return all(c.status != "failed" for c in self.checks)

    @property
    def verdict(self) -> Literal["PASSED", "FAILED"]:
        return "PASSED" if self.passed else "FAILED"

    @property
    def gate_failures(self) -> tuple[Check, ...]:
        """The failed checks that set the exit code."""
        return tuple(c for c in self.checks if c.status == "failed" and c.gating)

    def by_name(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)


def gate_failure(statement: Mapping[str, Any], min_probability: float | None) -> str | None:
    """Why a certificate does not meet the gate, or None when it does.

    With a sequential decision in the certificate, only ``pass`` meets it (``fail`` and
    ``undecided`` do not); ``min_probability`` (if given) must also be ≤ the lower end.
    """
    pb = statement["predicate"]["probabilistic_bound"]
    lo = float(pb["interval"][0])
    decision = pb.get("decision")
    if decision is not None and decision != "pass":
        return (
            f"the sequential test decided '{decision}' for P >= {pb['min_probability']:g} after "
            f"{pb['realizations']} realizations (interval [{lo:.6f}, {pb['interval'][1]:.6f}])"
        )
    if min_probability is not None and lo < min_probability:
        return f"certified lower bound {lo:.6f} is below --min-probability {min_probability}"
    return None


def probability_check(
    statement: Mapping[str, Any], min_probability: float | None, *, check_decision: bool = True
) -> Check:
    """:func:`gate_failure` as a check. ``check_decision=False`` (``certify verify``): without
    ``min_probability`` the sequential decision is not checked either, as before this module."""
    pb = statement["predicate"]["probabilistic_bound"]
    lo = float(pb["interval"][0])
    decision = pb.get("decision") if check_decision or min_probability is not None else None
    if min_probability is None and decision is None:
        return Check(
            "probability",
            "skipped",
            f"no --min-probability given and no sequential decision: the certified lower bound "
            f"{lo:.6f} was not compared with a threshold",
        )
    failure = gate_failure(statement, min_probability)
    if failure is not None:
        return Check("probability", "failed", failure)
    threshold = min_probability if min_probability is not None else pb["min_probability"]
    said = "" if decision is None else f" (sequential decision '{decision}')"
    return Check(
        "probability",
        "passed",
        f"certified lower bound {lo:.6f} >= {threshold:g}{said}",
    )


def confidence_check(statement: Mapping[str, Any], min_confidence: float | None) -> Check:
    confidence = float(statement["predicate"]["probabilistic_bound"]["confidence"])
    if min_confidence is None:
        return Check(
            "confidence", "skipped", f"no --min-confidence given (confidence {confidence:.12g})"
        )
    if confidence < min_confidence:
        return Check(
            "confidence",
            "failed",
            f"the interval's confidence {confidence:.12g} is below --min-confidence "
            f"{min_confidence:.12g}",
        )
    return Check("confidence", "passed", f"confidence {confidence:.12g} >= {min_confidence:.12g}")


def calibration_check(statement: Mapping[str, Any], required: bool = False) -> Check:
    """The calibration section's own verdict (``ok``); skipped while there is none, failed
    then when ``required`` (``--require-calibrated``, which makes the check gate)."""
    section = statement["predicate"].get("calibration")
    if not isinstance(section, Mapping):
        if required:
            return Check("calibration", "failed", CALIBRATION_REQUIRED, required)
        return Check("calibration", "skipped", CALIBRATION_MISSING)
    ok = section.get("ok")
    if not isinstance(ok, bool):
        status: Status = "failed" if required else "skipped"
        return Check(
            "calibration", status, "the calibration section carries no verdict (ok)", required
        )
    outputs = section.get("outputs") or []
    detail = "; ".join(
        f"output {i}: {o.get('covered')}/{o.get('n')} held-out points in the band, interval "
        f"[{o['interval'][0]:.3g}, {o['interval'][1]:.3g}] vs nominal {o.get('nominal', 0):.4g}"
        for i, o in enumerate(outputs)
        if isinstance(o, Mapping) and isinstance(o.get("interval"), list)
    )
    if not ok:
        detail = f"coverage clearly below the nominal level: {detail}"
    return Check("calibration", "passed" if ok else "failed", detail or f"ok {ok}", required)


def validation_check(statement: Mapping[str, Any]) -> Check:
    """Every simulated start reached X_b and none left the funnel."""
    v = statement["predicate"].get("validation")
    if not isinstance(v, Mapping):
        return Check("validation", "failed", "the certificate has no validation section")
    try:
        reached, total = int(v["reached"]), int(v["trajectories"])
        violations = int(v["funnel_violations"])
    except (KeyError, TypeError, ValueError):
        return Check(
            "validation",
            "failed",
            "the validation section lacks reached, trajectories or funnel_violations",
        )
    text = f"{reached}/{total} trajectories reached X_b, {violations} funnel violations"
    ok = total > 0 and reached == total and violations == 0 and v.get("ok", True) is not False
    return Check("validation", "passed" if ok else "failed", text)


def fields_check(statement: Mapping[str, Any]) -> Check:
    missing = [k for k in REQUIRED_FIELDS if k not in statement["predicate"]]
    if missing:
        return Check("fields", "failed", f"the predicate has no {', '.join(missing)}")
    return Check("fields", "passed", f"all {len(REQUIRED_FIELDS)} required predicate fields")


def signature_check(signature: SignatureStatus) -> Check:
    if signature.verified:
        return Check(
            "signature", "passed", f"verified with keyid {signature.keyid} ({signature.against})"
        )
    return Check(
        "signature",
        "failed",
        f"not verified against {signature.against}: {signature.error or 'no signature checked'}",
    )


def certificate_checks(
    statement: Mapping[str, Any] | None,
    signature: SignatureStatus,
    *,
    min_probability: float | None = None,
    min_confidence: float | None = None,
    check_decision: bool = True,
    require_calibrated: bool = False,
) -> Checks:
    """Every check of :data:`CHECK_NAMES` on ``statement`` (None: its signature did not verify,
    so nothing it says is checked and the other checks are skipped). ``check_decision``: see
    :func:`probability_check`. With a ``min_probability`` and no ``min_confidence`` the
    confidence must still reach the spec's floor (CONFIDENCE_FLOOR, 0.5): a lower bound that
    holds with a probability below it proves nothing, however high (issue 23 §6).
    ``require_calibrated``: the calibration check gates (a missing section fails it)."""
    from certify.statement.spec_ranges import CONFIDENCE_FLOOR

    if min_confidence is None and min_probability is not None:
        min_confidence = CONFIDENCE_FLOOR
    if statement is None or not signature.verified:
        skipped = tuple(
            Check(name, "skipped", "not checked: the signature did not verify")
            for name in CHECK_NAMES[:-1]
        )
        checks = (*skipped, signature_check(signature))
    else:
        checks = (
            probability_check(statement, min_probability, check_decision=check_decision),
            confidence_check(statement, min_confidence),
            calibration_check(statement, require_calibrated),
            validation_check(statement),
            fields_check(statement),
            signature_check(signature),
        )
    return Checks(checks, min_probability, min_confidence)
