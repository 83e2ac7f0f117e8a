"""The handlers of ``certify``'s subcommands (run, demo, verify, verify-vsa, replay, report,
keygen, plot, submit, serve) and what they share: the signing and verification keys, the
certificate file, the gate (its checks: :mod:`certify.statement.checks`; their CI outputs:
:mod:`certify.cli_ci`).

Each handler takes the parsed arguments and the :class:`~certify.cli_output.Console` and returns
an exit code; a library error propagates to :func:`certify.cli.main`, which maps it. Everything
heavier than :mod:`certify.base` is imported inside the handler that needs it (``certify serve``
imports the service only when it runs).
"""

from __future__ import annotations

import argparse
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from certify.base import jsonio
from certify.base.errors import ConvergenceWarning, KeyLoadError, MalformedJSONError
from certify.cli_output import (
    EXIT_INPUT,
    EXIT_OK,
    BelowThresholdError,
    CertificateFileError,
    Console,
    NotReproducedError,
    dump_json,
    exit_code_for,
    replay_lines,
    summary_lines,
)


def _signer(key: str | None) -> Any:
    import warnings

    from certify.config import Settings
    from certify.statement.keys import DevKeyWarning, dev_signing_key, load_private_key

    settings = Settings()
    path = key or (str(settings.signing_key) if settings.signing_key else None)
    if path:
        return load_private_key(path)
    # dev_signing_key logs (and warns) that a development key is in use
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DevKeyWarning)
        signing = dev_signing_key(settings.data_dir)
    return signing


def _run_options(args: argparse.Namespace) -> Any:
    from certify.pipeline import RunOptions

    return RunOptions(n_jobs=getattr(args, "jobs", None))


def with_stop(spec: Mapping[str, Any], min_probability: float | None) -> dict[str, Any]:
    """``--min-probability P`` on run/submit: the spec with ``montecarlo.stop`` set to P."""
    if min_probability is None:
        return dict(spec)
    mc = spec.get("montecarlo", {})
    if not isinstance(mc, Mapping):
        return dict(spec)  # the spec's own validation names the field
    return {**spec, "montecarlo": {**mc, "stop": {"min_probability": min_probability}}}


def cmd_run(args: argparse.Namespace, console: Console) -> int:
    from certify.pipeline import certify
    from certify.statement.spec import load_spec_file

    spec = with_stop(load_spec_file(args.spec), args.min_probability)
    signer = _signer(args.key)
    from certify.base.deadline import Checkpoint
    from certify.config import Settings
    from certify.daskrun import backend_for

    settings = Settings()
    with backend_for(args.dask or settings.dask_scheduler), warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # shown below, once, as warnings
        result = certify(
            spec,
            signer=signer,
            progress=console.progress,
            options=_run_options(args),
            limits=settings.limits(),
            checkpoint=Checkpoint.within(args.timeout),
        )
    from certify.statement.attest import write_certificate_files

    paths = {
        k: str(v)
        for k, v in write_certificate_files(args.out, result.statement, result.envelope).items()
    }
    if args.report:
        paths["report"] = str(_report_beside(args.out, result.envelope, (signer.public_key(),)))
    from certify.base.runstats import stage_lines, stages_json

    if args.json:
        print(
            dump_json(
                {
                    "files": paths,
                    "statement": result.statement,
                    "warnings": result.warnings,
                    "stages": stages_json(result.stages),
                }
            )
        )
    else:
        print("\n".join(summary_lines(result.statement)))
        print("\n".join(stage_lines(result.stages)))
        console.info(f"wrote {', '.join(paths.values())}")
    for note in result.warnings:
        console.warn(note)
    sig = _signed_by(result.envelope, signer.public_key(), "the signing key of this run")
    return _gate_exit(args, "run", result.statement, result.envelope, sig, console)


def _signed_by(envelope: Mapping[str, Any] | None, key: Any, against: str) -> Any:
    """The signature check of an envelope just made, against the key that made it."""
    from certify.base.errors import SignatureError
    from certify.statement import attest
    from certify.statement.checks import SignatureStatus

    if envelope is None:
        return SignatureStatus(False, against=against, error="the certificate is unsigned")
    try:
        keyid = attest.verify_envelope(envelope, [key]).keyid
    except SignatureError as e:
        return SignatureStatus(False, against=against, error=str(e))
    return SignatureStatus(True, keyid=keyid, against=against)


def _gate_exit(
    args: argparse.Namespace,
    command: str,
    statement: Mapping[str, Any],
    envelope: Mapping[str, Any] | None,
    signature: Any,
    console: Console,
) -> int:
    """run/submit: the CI outputs of the checks, then exit 1 when a gating check failed (with
    ``montecarlo.stop``: unless the sequential decision is pass)."""
    from certify.cli_ci import ci_outputs
    from certify.statement.attest import envelope_to_json
    from certify.statement.checks import certificate_checks

    checks = certificate_checks(
        statement, signature, require_calibrated=getattr(args, "require_calibrated", False)
    )
    # the bytes of certificate.dsse.json, as written
    cert = None if envelope is None else envelope_to_json(envelope).encode("utf-8")
    ci_outputs(args, command, checks, statement, cert, console)
    failed = checks.gate_failures
    if not failed:
        return EXIT_OK
    for c in failed:
        console.error(c.message)
    if any(c.name == "signature" for c in failed):
        from certify.base.errors import SignatureMismatchError

        return exit_code_for(SignatureMismatchError(failed[0].message))  # exit 3, as verify
    return exit_code_for(BelowThresholdError(failed[0].message))


def cmd_demo(args: argparse.Namespace, console: Console) -> int:
    from certify.demo import run_demo, run_trajectory_demo

    common = {
        "realizations": args.realizations,
        "signer": _signer(args.key),
        "progress": console.progress,
        "info": console.info,
        "options": _run_options(args),
    }
    if args.trajectories:
        summary = run_trajectory_demo(Path(args.out), runs=args.runs, **common)
    else:
        summary = run_demo(Path(args.out), **common)
    if args.report:
        from certify.statement.attest import CERTIFICATE_FILE
        from certify.statement.keys import load_public_key

        out = Path(args.out)
        envelope = jsonio.loads((out / CERTIFICATE_FILE).read_bytes())
        path = _report_beside(out, envelope, (load_public_key(out / "public-key.pem"),))
        summary["report"] = str(path)
        if not args.json:
            console.info(f"wrote {path}")
    if args.json:
        print(dump_json(summary))
    return EXIT_OK


def _verification_keys(key: str | None, revoked: list[str] | None = None) -> Any:
    """The keys ``--key`` names (a PEM, a JWKS .json, default the configured ones), with the key
    ids of each ``--revoked FILE`` revoked whatever the key source (e.g. a PEM key that a JWKS
    lists as revoked)."""
    from certify.statement.revocation import load_revocation_file

    ids = frozenset().union(*(load_revocation_file(p) for p in revoked or ()))
    return _given_keys(key).revoking(ids)


def _given_keys(key: str | None) -> Any:
    from certify.config import Settings
    from certify.statement.keys import (
        DEV_KEY_RELPATH,
        TrustedKeys,
        jwks_file_keys,
        load_public_key,
        load_retired_keys,
        load_revoked_keys,
    )

    if key:
        path = Path(key)
        if path.suffix.lower() == ".json":
            return jwks_file_keys(path)
        return TrustedKeys((load_public_key(path),))
    settings = Settings()
    if settings.signing_key:
        candidates = [settings.signing_key]
    else:
        candidates = [settings.data_dir / DEV_KEY_RELPATH]
    existing = [p for p in candidates if Path(p).exists()]
    if not existing:
        raise KeyLoadError(
            "no verification key: pass --key PUBLIC.pem (or a JWKS .json from GET /keys), or set "
            "CERTIFY_SIGNING_KEY"
        )
    return TrustedKeys(
        (load_public_key(existing[0]), *load_retired_keys(settings.data_dir)),
        load_revoked_keys(settings.data_dir),
    )


def _verify_checks(args: argparse.Namespace, raw: bytes, console: Console) -> tuple[Any, Any]:
    """``certify verify``: the verified certificate and its checks. A signature that does not
    verify still gets its CI outputs and VSA (FAILED) before the error propagates (exit 3)."""
    from certify.base.errors import SignatureError
    from certify.cli_ci import ci_outputs, write_vsa
    from certify.statement import attest
    from certify.statement.checks import SignatureStatus, certificate_checks

    against = args.key or "the configured key"
    limits = {"min_probability": args.min_probability, "min_confidence": args.min_confidence}
    signer = _signer(args.vsa_key) if args.vsa else None  # a bad key: exit 2 before any output
    try:
        verified = attest.verify_envelope(raw, _verification_keys(args.key, args.revoked))
    except SignatureError as e:
        status = SignatureStatus(False, against=against, error=str(e))
        checks = certificate_checks(None, status, **limits)
        ci_outputs(args, "verify", checks, None, raw, console)
        if args.vsa:
            write_vsa(args, checks, raw, signer, console)
        raise
    _require_sections(verified.statement)
    checks = certificate_checks(
        verified.statement,
        SignatureStatus(True, keyid=verified.keyid, against=against),
        check_decision=False,  # as before: without --min-probability the decision is not gated
        require_calibrated=args.require_calibrated,
        **limits,
    )
    ci_outputs(args, "verify", checks, verified.statement, raw, console)
    if args.vsa:
        write_vsa(args, checks, raw, signer, console)
    return verified, checks


def cmd_verify(args: argparse.Namespace, console: Console) -> int:
    from certify.base.stack import summary

    raw = _read_certificate(args.cert)
    verified, checks = _verify_checks(args, raw, console)
    statement = verified.statement
    lo = float(statement["predicate"]["probabilistic_bound"]["interval"][0])
    probability = checks.by_name("probability")
    failed = checks.gate_failures
    for c in failed:
        console.error(c.message)
    code = exit_code_for(BelowThresholdError(failed[0].message)) if failed else EXIT_OK
    if args.json:
        doc = {
            "valid": True,
            "keyid": verified.keyid,
            "meets_min_probability": probability.status != "failed",
            "min_probability": args.min_probability,
            "min_confidence": args.min_confidence,
            "lower_bound": lo,
            "confidence": statement["predicate"]["probabilistic_bound"].get("confidence"),
            "exit_code": code,
            "checks": [c.to_json() for c in checks.checks],
            "verdict": checks.verdict,
            "junit": args.junit,
            "vsa": args.vsa,
            # the numerical stack that computed it (issue 20; absent from older certificates)
            "software": statement["predicate"].get("software"),
            "stack": summary(statement["predicate"].get("software") or {}),
            "statement": statement,
        }
        if failed:
            doc["error"], doc["message"] = "BelowThresholdError", failed[0].message
        print(dump_json(doc))
    else:
        print("\n".join(summary_lines(statement, verified.keyid)))
        print(f"stack       {summary(statement['predicate'].get('software') or {})}")
    return code


def cmd_verify_vsa(args: argparse.Namespace, console: Console) -> int:
    """``certify verify-vsa VSA [--key PEM|JWKS] [--cert CERT]``: 0 PASSED, 1 FAILED, 3 a bad
    signature or a VSA of another certificate than CERT, 2 bad input."""
    from certify.cli_ci import vsa_lines
    from certify.statement.vsa import verify_vsa

    raw = _read_certificate(args.vsa)
    cert = _read_certificate(args.cert) if args.cert else None
    v = verify_vsa(raw, _verification_keys(args.key, args.revoked), certificate=cert)
    code = EXIT_OK
    if v.result != "PASSED":
        checks = v.statement["predicate"].get("checks", [])
        failed = [str(c.get("name")) for c in checks if c.get("status") == "failed"]
        message = f"the VSA says FAILED (failed checks: {', '.join(failed) or 'not named'})"
        console.error(message)
        code = exit_code_for(BelowThresholdError(message))
    if args.json:
        doc = {
            "valid": True,
            "keyid": v.keyid,
            "verificationResult": v.result,
            "certificate_sha256": v.certificate_sha256,
            "certificate_checked": cert is not None,
            "exit_code": code,
            "statement": v.statement,
        }
        print(dump_json(doc))
    else:
        print("\n".join(vsa_lines(v, cert is not None)))
    return code


def _spec_for_replay(cert: str, spec: str | None) -> dict[str, Any]:
    """``--spec``, else ``spec.json`` beside the certificate (as ``demo --trajectories``
    writes it)."""
    from certify.statement.spec import load_spec_file

    if spec is None:
        beside = Path(cert).parent / "spec.json"
        if not beside.is_file():
            raise CertificateFileError(
                f"replay needs the certificate's spec: give --spec SPEC (no {beside})"
            )
        spec = str(beside)
    return load_spec_file(spec)


def cmd_replay(args: argparse.Namespace, console: Console) -> int:
    from certify.base.deadline import Checkpoint
    from certify.config import Settings
    from certify.replay import replay

    raw = _read_certificate(args.cert)
    spec = _spec_for_replay(args.cert, args.spec)
    keys = _verification_keys(args.key, args.revoked)
    truth = None
    if args.truth:
        from certify.control.systems import get_system

        try:
            truth = get_system(args.truth).f
        except KeyError as e:
            raise CertificateFileError(f"--truth: {e.args[0]}") from None
    console.info("recomputing the certificate from its spec ...")
    result = replay(
        raw,
        spec,
        keys,
        options=_run_options(args),
        limits=Settings().limits(),
        checkpoint=Checkpoint.within(args.timeout),
        truth=truth,
    )
    for note in result.not_replayed:
        console.warn(f"not replayed: {note}")
    doc = result.to_json(all_rows=args.all)
    code = EXIT_OK
    if not result.reproduced:
        worst = ", ".join(c.path for c in result.failures[:5])
        message = f"not reproduced: {len(result.failures)} number(s) out of tolerance ({worst})"
        console.error(message)
        code = exit_code_for(NotReproducedError(message))
    if args.json:
        print(dump_json({**doc, "exit_code": code}))
    else:
        print("\n".join(replay_lines(doc)))
    return code


def _read_certificate(path: str) -> bytes:
    """The bytes of a certificate file (a regular file of at most MAX_CERTIFICATE_BYTES); not
    a file, too large or not strict JSON is bad input (exit 2).

    The one strict parser (certify.base.jsonio) decides, as for ``POST /verify``: a repeated key
    (DuplicateKeyError, naming its JSON path), too deep or too large is refused here too.
    """
    from certify.base.userfiles import MAX_CERTIFICATE_BYTES, UserFileError, read_bounded_file

    try:
        raw = read_bounded_file(path, "CERT", MAX_CERTIFICATE_BYTES)
    except UserFileError as e:
        raise CertificateFileError(str(e)) from None
    try:
        jsonio.loads(raw)
    except MalformedJSONError as e:
        raise CertificateFileError(
            f"CERT: {path} is not JSON ({e}); give a certificate.dsse.json"
        ) from None
    return raw


def _require_sections(statement: Mapping[str, Any]) -> None:
    """A validly signed statement must still carry the contract's sections to be summarised."""
    from certify.base.errors import InvalidStatementError

    pred = statement.get("predicate", {})
    missing = [k for k in ("probabilistic_bound", "controller") if k not in pred]
    if missing:
        raise InvalidStatementError(f"the statement has no {', '.join(missing)} section")


def _report_beside(out: str | Path, envelope: Any, keys: Any) -> Path:
    """``OUT/report.html`` of an envelope just written, its signature checked against ``keys``."""
    from certify.report.render import REPORT_FILE, read_certificate, report_for, write_report

    statement, sig = read_certificate(envelope, keys, against="the signing key of this run")
    return write_report(Path(out) / REPORT_FILE, report_for(statement, sig).html)


def cmd_report(args: argparse.Namespace, console: Console) -> int:
    from certify.bounds.stats import ConfidenceInterval
    from certify.report.render import lower_text, read_certificate, report_for, write_report

    raw = _read_certificate(args.cert)
    keys = _verification_keys(args.key, args.revoked) if args.key else None
    statement, sig = read_certificate(raw, keys, against=args.key)
    report = report_for(
        statement, sig, min_probability=args.min_probability, box_curve=args.box_curve
    )
    path = write_report(args.out, report.html)
    v = report.verdict
    code = exit_code_for(BelowThresholdError(v.status)) if v.status == "fail" else EXIT_OK
    if not sig.verified:
        console.warn("signature not verified (no --key): the report says so in red")
    if v.status == "fail":
        console.error(
            f"certified lower bound {lower_text(ConfidenceInterval(v.lower, 1.0))} is below "
            f"--min-probability {v.threshold}"
        )
    if args.json:
        print(
            dump_json(
                {
                    "report": str(path),
                    "verdict": v.status,
                    "lower_bound": v.lower,
                    "min_probability": v.threshold,
                    "signature": {"verified": sig.verified, "keyid": sig.keyid},
                    "exit_code": code,
                }
            )
        )
    else:
        console.info(
            f"wrote {path} ({v.label}, signature {'verified' if sig.verified else 'NOT verified'})"
        )
    return code


def cmd_keygen(args: argparse.Namespace, console: Console) -> int:
    from certify.statement.keys import generate_private_key, keyid, write_keypair

    key = generate_private_key()
    priv, pub = write_keypair(args.out, key, overwrite=args.force)
    info = {"private_key": str(priv), "public_key": str(pub), "keyid": keyid(key)}
    if args.json:
        print(dump_json(info))
    else:
        print(f"keyid {info['keyid']}")
        console.info(f"wrote {priv} (private, 0600) and {pub} (public)")
    return EXIT_OK


def cmd_plot(args: argparse.Namespace, console: Console) -> int:
    from certify.demo import plot_statement
    from certify.statement import attest

    raw = _read_certificate(args.cert)
    obj = jsonio.loads(raw)
    if "payload" in obj:
        statement = (
            attest.verify_envelope(raw, _verification_keys(args.key, args.revoked)).statement
            if args.key
            else attest.statement_from_envelope(raw)
        )
    else:
        statement = obj
    paths = plot_statement(statement, Path(args.out))
    if args.json:
        print(dump_json({"figures": [str(p) for p in paths]}))
    else:
        console.info(f"wrote {len(paths)} figures to {args.out}")
    return EXIT_OK


def cmd_submit(args: argparse.Namespace, console: Console) -> int:
    from certify.sdk.client import Client
    from certify.statement.spec import load_spec_file

    spec = with_stop(load_spec_file(args.spec), args.min_probability)
    with Client(args.server, token=args.token or os.environ.get("CERTIFY_TOKEN")) as client:
        if not args.inline:
            spec = _by_reference(client, spec, console)
        done = client.certify(spec, wait=True, progress=console.progress)
    from certify.statement.attest import write_certificate_files

    write_certificate_files(args.out, done.statement, done.envelope)
    if args.report:
        from certify.report.render import REPORT_FILE, Signature, report_for, write_report

        # the SDK verified the envelope against the service's /keys (done.keyid)
        sig = Signature(True, keyid=done.keyid, against=f"{args.server}/keys")
        path = write_report(Path(args.out) / REPORT_FILE, report_for(done.statement, sig).html)
        console.info(f"wrote {path}")
    if args.json:
        print(dump_json({"job": done.job_id, "statement": done.statement}))
    else:
        print("\n".join(summary_lines(done.statement, done.keyid)))
    from certify.statement.checks import SignatureStatus

    # the SDK verified the envelope against the service's /keys
    status = SignatureStatus(True, keyid=done.keyid, against=f"{args.server}/keys")
    return _gate_exit(args, "submit", done.statement, done.envelope, status, console)


def _by_reference(client: Any, spec: dict[str, Any], console: Console) -> dict[str, Any]:
    """``spec`` with its data uploaded once (POST /datasets, idempotent) and referred to by id;
    inline as it was when the service has no datasets endpoint or this client's quota is full."""
    from certify.sdk.client import ConflictError, NotFoundError, RequestRejectedError

    try:
        return dict(client.with_dataset(spec))
    except (NotFoundError, RequestRejectedError) as e:
        if e.status not in (404, 405):
            raise
        console.info("the service has no /datasets endpoint; sending the data inline")
    except ConflictError as e:
        console.warn(f"{e}; sending the data inline")
    return spec


def cmd_serve(args: argparse.Namespace, console: Console) -> int:
    from service.main import serve
    from service.store.base import StoreRefusedError, StoreSchemaError

    try:
        serve(host=args.host, port=args.port, no_auth=args.no_auth, workers=args.workers)
    except (StoreRefusedError, StoreSchemaError) as e:  # missing, foreign or newer store
        console.error(f"refusing to start: {e}")
        return EXIT_INPUT
    return EXIT_OK
