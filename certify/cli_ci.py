"""What ``certify run``, ``submit`` and ``verify`` leave for a CI job besides their exit code:
the JUnit file (``--junit FILE``), the Markdown step summary (appended to
``$GITHUB_STEP_SUMMARY`` when it is set) and, for ``verify``, the signed verification summary
attestation (``--vsa OUT``) and the text of ``certify verify-vsa``.

Thin: the checks are :func:`certify.statement.checks.certificate_checks`, the documents
:mod:`certify.report.ci` and :mod:`certify.statement.vsa`.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from certify.cli_output import Console

STEP_SUMMARY_ENV = "GITHUB_STEP_SUMMARY"


def ci_outputs(
    args: argparse.Namespace,
    command: str,
    checks: Any,
    statement: Mapping[str, Any] | None,
    certificate: bytes | None,
    console: Console,
) -> None:
    """Write the JUnit file (``args.junit``) and append the step summary (when
    ``$GITHUB_STEP_SUMMARY`` is set) for ``checks``. A step summary that cannot be written is a
    warning (it never changes the exit code); a JUnit file that cannot be written is an error."""
    from certify.report.ci import append_step_summary, junit_xml, markdown_summary, write_junit
    from certify.statement.vsa import certificate_digest

    digest = None if certificate is None else certificate_digest(certificate)
    junit = getattr(args, "junit", None)
    if junit:
        stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S")
        path = write_junit(
            junit, junit_xml(checks, command, certificate_sha256=digest, timestamp=stamp)
        )
        console.info(f"wrote {path} (JUnit, {len(checks.checks)} checks: {checks.verdict})")
    summary = os.environ.get(STEP_SUMMARY_ENV)
    if summary:
        try:
            append_step_summary(
                summary, markdown_summary(checks, command, statement, certificate_sha256=digest)
            )
        except OSError as e:
            console.warn(f"could not append to ${STEP_SUMMARY_ENV} ({summary}): {e.strerror or e}")


def write_vsa(
    args: argparse.Namespace, checks: Any, certificate: bytes, signer: Any, console: Console
) -> Path:
    """``certify verify --vsa OUT``: the signed VSA of this verification, written to OUT."""
    from certify.statement.attest import envelope_to_json
    from certify.statement.vsa import Policy, build_vsa, sign_vsa

    policy = Policy(
        min_probability=args.min_probability,
        min_confidence=args.min_confidence,
        require_calibrated=bool(getattr(args, "require_calibrated", False)),
    )
    statement = build_vsa(
        certificate=certificate,
        resource_uri=args.resource_uri or Path(args.cert).name,
        name=Path(args.cert).name,
        policy=policy,
        checks=checks,
    )
    out = Path(args.vsa)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(envelope_to_json(sign_vsa(statement, signer)), encoding="utf-8")
    tmp.replace(out)
    console.info(f"wrote {out} (verification summary attestation: {checks.verdict})")
    return out


def vsa_lines(verified: Any, certificate_checked: bool) -> list[str]:
    """``certify verify-vsa``'s text: signature, result, subject, policy, verifier."""
    pred = verified.statement["predicate"]
    checked = "" if certificate_checked else " (not compared: no --cert)"
    return [
        f"signature   valid (keyid {verified.keyid[:16]}…)",
        f"result      {verified.result} ({', '.join(pred['verifiedLevels'])})",
        f"certificate sha256:{verified.certificate_sha256} ({pred['resourceUri']}){checked}",
        f"policy      {pred['policy']['uri']} sha256:{pred['policy']['digest']['sha256']}",
        f"verified    {pred['timeVerified']} by {pred['verifier']['id']}",
    ]
