"""``certify``: the command-line shell over :mod:`certify.pipeline` (see README.md, CLI).

Data goes to stdout (``--json`` for machine output), messages to stderr. Exit codes: 0 ok,
1 below the requested probability (or, for ``replay``, a number out of tolerance), 2 bad
input (a spec that is not the certificate's too), 3 bad signature, 4 service unreachable.
Library errors are mapped to exit codes in :func:`exit_code_for` and nowhere else.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from certify.base import jsonio
from certify.base.errors import (
    CanceledError,
    CertifyError,
    ConvergenceWarning,
    InfeasibleError,
    JSONInputError,
    KeyLoadError,
    MalformedJSONError,
    ModelError,
    SignatureError,
    SpecError,
    StageError,
)

EXIT_OK, EXIT_BELOW, EXIT_INPUT, EXIT_SIGNATURE, EXIT_UNREACHABLE = 0, 1, 2, 3, 4


class BelowThresholdError(CertifyError):
    """The certified lower bound is below ``--min-probability``."""


class NotReproducedError(CertifyError):
    """``certify replay``: a recomputed number is outside its tolerance (exit 1, the family of
    "the certificate does not meet the check")."""


class CertificateFileError(CertifyError, ValueError):
    """The CERT argument is not a readable JSON file (bad input, exit 2; not a spec error)."""


def exit_code_for(err: BaseException) -> int:
    """The one mapping from library errors to exit codes."""
    if isinstance(err, BelowThresholdError | NotReproducedError):
        return EXIT_BELOW
    if isinstance(err, SignatureError):
        return EXIT_SIGNATURE
    bad_input = (
        SpecError,
        CertificateFileError,
        InfeasibleError,
        ModelError,
        KeyLoadError,
        JSONInputError,
        StageError,
    )
    if isinstance(err, (*bad_input, CanceledError)):
        return EXIT_INPUT
    try:
        from certify.sdk.client import ServiceUnavailableError

        if isinstance(err, ServiceUnavailableError):
            return EXIT_UNREACHABLE
    except ImportError:  # pragma: no cover - the SDK ships with the package
        pass
    return EXIT_INPUT


# --------------------------------------------------------------------------------------------
# Output


class Console:
    """stderr messages with optional colour (NO_COLOR honoured) and GitHub annotations."""

    def __init__(self, stream: TextIO = sys.stderr) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.color = self.tty and "NO_COLOR" not in os.environ
        self.github = os.environ.get("GITHUB_ACTIONS") == "true"
        self._last = 0.0
        self._open_line = False

    def _paint(self, text: str, code: str) -> str:
        return f"\033[{code}m{text}\033[0m" if self.color else text

    def info(self, text: str) -> None:
        self._end_line()
        print(text, file=self.stream)

    def warn(self, text: str) -> None:
        self._end_line()
        print(self._paint("warning: ", "33") + text, file=self.stream)

    def error(self, text: str) -> None:
        self._end_line()
        print(self._paint("error: ", "31;1") + text, file=self.stream)
        if self.github:
            # GitHub workflow command; newlines must be escaped as %0A.
            esc = text.replace("%", "%25").replace("\r", "%0D").replace("\n", "%0A")
            print(f"::error title=certify::{esc}", file=self.stream)

    def progress(self, stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self._last < 0.1 and done < total:
                return
            pct = 100.0 * done / total if total else 100.0
            print(f"\r{stage:>10} {pct:5.1f}% ({done}/{total})", end="", file=self.stream)
            self.stream.flush()
            self._open_line = True
        elif done == 0:
            print(f"{stage} ...", file=self.stream)
        self._last = now

    def _end_line(self) -> None:
        if self._open_line:
            print(file=self.stream)
            self._open_line = False


def _dump(obj: Any) -> str:
    return json.dumps(obj, indent=2, sort_keys=False)


def summary_lines(statement: Mapping[str, Any], keyid: str | None = None) -> list[str]:
    """A human summary of the guarantee of a statement."""
    p = statement["predicate"]
    pb, ctrl = p["probabilistic_bound"], p["controller"]
    from certify.bounds.stats import ConfidenceInterval, round_outward

    # shown rounded outward: the printed interval always contains the certified one
    shown = round_outward(ConfidenceInterval(*pb["interval"]), 6)
    lo, hi = shown.lo, shown.hi
    lines = []
    if keyid:
        lines.append(f"signature   valid (keyid {keyid[:16]}…)")
    from certify.statement import lower

    method = lower.REGISTRY.get(str(pb.get("domain", "grid")))  # the lower-bound method
    where = "on the grid" if method is None else method.where
    lines += [
        f"event       |f_i(x) - mu_i(x)| <= beta_i sigma_i(x) for all x {where}, all i",
        f"beta        {', '.join(f'{b:.6g}' for b in pb['beta'])}"
        f"  (band {', '.join(f'{b:.6g}' for b in pb['band'])})",
        f"probability [{lo:.6f}, {hi:.6f}]  ({pb['successes']}/{pb['realizations']} realizations)",
        f"confidence  {pb['confidence']:.12g}",
    ]
    lines += [] if method is None else method.summary_lines(pb)
    lines += [
        f"grid        {'x'.join(map(str, pb['grid']))} over X, seed {pb['seed']}",
        f"reach time  T = {ctrl['reach_time']:.6g} s  (every start in X_a is in X_b by T)",
    ]
    if "decision" in pb:
        rule = pb.get("stopping_rule", {})
        lines.insert(
            len(lines) - 2,
            f"decision    {pb['decision']} for P >= {pb['min_probability']:g} after "
            f"{pb['realizations']} of at most {rule.get('max_realizations', '?')} realizations "
            "(anytime-valid confidence sequence)",
        )
    det = p.get("deterministic_bound", {})
    if "beta_tilde_sigma_bar" in det:
        lines.append(
            "rkhs bound  beta_tilde*sigma_bar = "
            + ", ".join(f"{v:.6g}" for v in det["beta_tilde_sigma_bar"])
            + f" ({det['lipschitz_source']} L)"
        )
    elif "error" in det:
        lines.append(f"rkhs bound  not available: {det['error']}")
    v = p.get("validation")
    if v:
        lines.append(
            f"simulation  {v['reached']}/{v['trajectories']} reached X_b, "
            f"{v['funnel_violations']} funnel violations, max |u| {v['max_abs_u']:.4g}"
        )
    return lines


# --------------------------------------------------------------------------------------------
# Commands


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


def _seconds(text: str) -> float:
    """``--timeout``: a positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, not {text}")
    return value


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
            _dump(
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
    return _gate_exit(result.statement, console)


def _gate_exit(statement: Mapping[str, Any], console: Console) -> int:
    """run/submit with ``montecarlo.stop``: exit 1 unless the sequential decision is pass."""
    if "decision" not in statement["predicate"]["probabilistic_bound"]:
        return EXIT_OK
    message = gate_failure(statement, None)
    if message is None:
        return EXIT_OK
    console.error(message)
    return exit_code_for(BelowThresholdError(message))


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
        print(_dump(summary))
    return EXIT_OK


def _verification_keys(key: str | None) -> Any:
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
        return (load_public_key(path),)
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


def cmd_verify(args: argparse.Namespace, console: Console) -> int:
    from certify.base.stack import summary
    from certify.statement import attest

    raw = _read_certificate(args.cert)
    verified = attest.verify_envelope(raw, _verification_keys(args.key))
    _require_sections(verified.statement)
    statement = verified.statement
    lo = float(statement["predicate"]["probabilistic_bound"]["interval"][0])
    gate = args.min_probability
    message = None if gate is None else gate_failure(statement, gate)
    ok = message is None
    if message is not None:
        console.error(message)
    code = EXIT_OK if ok else exit_code_for(BelowThresholdError(message))
    if args.json:
        doc = {
            "valid": True,
            "keyid": verified.keyid,
            "meets_min_probability": ok,
            "min_probability": args.min_probability,
            "lower_bound": lo,
            "exit_code": code,
            # the numerical stack that computed it (issue 20; absent from older certificates)
            "software": statement["predicate"].get("software"),
            "stack": summary(statement["predicate"].get("software") or {}),
            "statement": statement,
        }
        if message:
            doc["error"], doc["message"] = "BelowThresholdError", message
        print(_dump(doc))
    else:
        print("\n".join(summary_lines(statement, verified.keyid)))
        print(f"stack       {summary(statement['predicate'].get('software') or {})}")
    return code


def replay_lines(doc: Mapping[str, Any]) -> list[str]:
    """``certify replay``'s text: the verdict, both stacks, then a table of what differed."""
    from certify.base.stack import summary

    stacks = doc["stacks"]
    moved = ", ".join(doc["stack_differences"]) or "none"
    lines = [
        f"replay      {'REPRODUCED' if doc['reproduced'] else 'NOT REPRODUCED'}: "
        f"{doc['compared']} numbers compared, {doc['differed']} differ, {doc['failed']} out of "
        f"tolerance ({doc['skipped']} timings and texts not compared)",
        f"original    {summary(stacks['original'])}",
        f"replay      {summary(stacks['replay'])}",
        f"stack       {'same' if doc['same_stack'] else 'different'} (fields that differ: {moved})",
        f"montecarlo  {doc['montecarlo_rule']}",
        *(f"not compared {note}" for note in doc.get("not_replayed", ())),
        "tolerances  "
        + ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in
                    doc["tolerances"].items()),
    ]  # fmt: skip
    rows = doc["rows"]
    if not rows:
        return [*lines, "", "every number is identical"]

    def num(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.10g}"
        return "—" if v is None else str(v)[:24]

    table = [("quantity", "rule", "original", "replayed", "rel diff", "tolerance", "")]
    table += [
        (
            r["path"],
            r["rule"],
            num(r["original"]),
            num(r["replayed"]),
            "—" if r["rel_diff"] is None else f"{r['rel_diff']:.2e}",
            "—" if r["tolerance"] is None else f"{r['tolerance']:.0e}",
            "ok" if r["ok"] else "OUT",
        )
        for r in rows
    ]
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    lines.append("")
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
              for row in table]  # fmt: skip
    return lines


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
    keys = _verification_keys(args.key)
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
        print(_dump({**doc, "exit_code": code}))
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
    keys = _verification_keys(args.key) if args.key else None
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
            _dump(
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
        print(_dump(info))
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
            attest.verify_envelope(raw, _verification_keys(args.key)).statement
            if args.key
            else attest.statement_from_envelope(raw)
        )
    else:
        statement = obj
    paths = plot_statement(statement, Path(args.out))
    if args.json:
        print(_dump({"figures": [str(p) for p in paths]}))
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
        print(_dump({"job": done.job_id, "statement": done.statement}))
    else:
        print("\n".join(summary_lines(done.statement, done.keyid)))
    return _gate_exit(done.statement, console)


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


# --------------------------------------------------------------------------------------------


def _gate_option(s: argparse.ArgumentParser) -> None:
    """``--min-probability`` of run and submit: the sequential gate (sets montecarlo.stop)."""
    s.add_argument(
        "--min-probability",
        type=float,
        dest="min_probability",
        help="sequential gate: sets montecarlo.stop, stops once 'P >= this?' is decided; "
        "exit 1 on fail or undecided",
    )


def _common(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    sp.add_argument("--debug", action="store_true", help="print the traceback of an error")


def _demo_parser(sub: Any) -> None:
    s = sub.add_parser("demo", help="the paper's case study end to end")
    s.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    s.add_argument(
        "--trajectories",
        action="store_true",
        help="log noisy runs of the plant, write OUT/trajectories.csv and OUT/spec.json naming "
        "it, and certify from them (xdot estimated from the log)",
    )
    s.add_argument(
        "--runs", type=int, default=20, help="with --trajectories: runs logged (default 20)"
    )
    s.add_argument("--realizations", type=int, default=100_000, help="paper: 1000000")
    s.add_argument("--key", help="signing key PEM (default: CERTIFY_SIGNING_KEY or dev key)")
    s.add_argument("--jobs", type=int, help="Monte-Carlo worker processes")
    s.add_argument("--report", action="store_true", help="also write OUT/report.html")
    _common(s)
    s.set_defaults(func=cmd_demo)


def _run_parser(sub: Any) -> None:
    s = sub.add_parser("run", help="certify a spec locally")
    s.add_argument("spec", help="spec file (JSON or YAML)")
    s.add_argument("--out", default="out")
    s.add_argument("--key", help="signing key PEM (default: CERTIFY_SIGNING_KEY or dev key)")
    s.add_argument("--jobs", type=int, help="Monte-Carlo worker processes")
    s.add_argument("--dask", help="Dask scheduler address (default: CERTIFY_DASK_SCHEDULER)")
    s.add_argument("--report", action="store_true", help="also write OUT/report.html")
    s.add_argument(
        "--timeout",
        type=_seconds,
        metavar="SECONDS",
        help="stop with an error (exit 2) when the run takes longer (default: no limit)",
    )
    _gate_option(s)
    _common(s)
    s.set_defaults(func=cmd_run)


def _verify_parser(sub: Any) -> None:
    s = sub.add_parser("verify", help="verify a certificate")
    s.add_argument("cert")
    s.add_argument("--key", help="public key PEM or JWKS .json (default: configured key)")
    s.add_argument("--min-probability", type=float, dest="min_probability")
    _common(s)
    s.set_defaults(func=cmd_verify)


def _replay_parser(sub: Any) -> None:
    s = sub.add_parser(
        "replay", help="recompute a certificate from its spec and compare every number"
    )
    s.add_argument("cert")
    s.add_argument("--spec", help="the certificate's spec (default: spec.json beside CERT)")
    s.add_argument("--key", help="public key PEM or JWKS .json (default: configured key)")
    s.add_argument("--jobs", type=int, help="Monte-Carlo worker processes")
    s.add_argument(
        "--truth",
        metavar="SYSTEM",
        help="the built-in system whose true drift the certificate's validation simulated "
        "(certify demo: paper)",
    )
    s.add_argument(
        "--all", action="store_true", help="list every number, not only those that differ"
    )
    s.add_argument(
        "--timeout",
        type=_seconds,
        metavar="SECONDS",
        help="stop with an error (exit 2) when the recomputation takes longer",
    )
    _common(s)
    s.set_defaults(func=cmd_replay)


def _submit_parser(sub: Any) -> None:
    s = sub.add_parser("submit", help="certify through the service")
    s.add_argument("spec")
    s.add_argument("--server", required=True)
    s.add_argument("--token", help="bearer token (default: CERTIFY_TOKEN)")
    s.add_argument(
        "--inline",
        action="store_true",
        help="send the data inside the spec (default: upload it once as a dataset, refer by id)",
    )
    s.add_argument("--out", default="out")
    s.add_argument("--report", action="store_true", help="also write OUT/report.html")
    _gate_option(s)
    _common(s)
    s.set_defaults(func=cmd_submit)


def _report_parser(sub: Any) -> None:
    s = sub.add_parser("report", help="a self-contained HTML report of a certificate")
    s.add_argument("cert")
    s.add_argument("--key", help="public key PEM or JWKS .json (without: NOT verified)")
    s.add_argument("--min-probability", type=float, dest="min_probability")
    s.add_argument("--out", default="report.html")
    s.add_argument(
        "--box-curve",
        action="store_true",
        help="recompute the Kac–Rice box lower end over β for Fig. 4 (slow)",
    )
    _common(s)
    s.set_defaults(func=cmd_report)


def _serve_parser(sub: Any) -> None:
    s = sub.add_parser("serve", help="start the service")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--workers", type=int, default=None, help="concurrent jobs")
    s.add_argument("--no-auth", action="store_true", help="no tokens (loopback only)")
    s.set_defaults(func=cmd_serve)


def _keygen_parser(sub: Any) -> None:
    s = sub.add_parser("keygen", help="new ECDSA P-256 signing key")
    s.add_argument("--out", required=True)
    s.add_argument("--force", action="store_true", help="overwrite an existing key")
    _common(s)
    s.set_defaults(func=cmd_keygen)


def _plot_parser(sub: Any) -> None:
    s = sub.add_parser("plot", help="figures from a certificate")
    s.add_argument("cert")
    s.add_argument("--out", default="figures")
    s.add_argument("--key", help="verify with this public key first")
    _common(s)
    s.set_defaults(func=cmd_plot)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="certify", description="Monte-Carlo certification of GP-learned funnel controllers."
    )
    from certify import __version__

    p.add_argument("--version", action="version", version=f"certify {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (
        _demo_parser,
        _run_parser,
        _verify_parser,
        _replay_parser,
        _submit_parser,
        _report_parser,
        _serve_parser,
        _keygen_parser,
        _plot_parser,
    ):
        add(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    console = Console()
    func: Callable[[argparse.Namespace, Console], int] = args.func
    debug = bool(getattr(args, "debug", False))
    try:
        return func(args, console)
    except CertifyError as e:
        if debug:
            traceback.print_exc(file=sys.stderr)
        code = exit_code_for(e)
        problems = getattr(e, "problems", None)
        if problems:
            for prob in problems:
                console.error(str(prob))
        else:
            console.error(str(e))
        if getattr(args, "json", False):
            print(
                _dump(
                    {
                        "error": type(e).__name__,
                        "exit_code": code,
                        "message": str(e),
                        "problems": [
                            {"field": p.field, "message": p.message} for p in problems or ()
                        ],
                    }
                )
            )
        return code
    except KeyboardInterrupt:
        console.error("interrupted")
        return 130
    except OSError as e:
        if debug:
            traceback.print_exc(file=sys.stderr)
        console.error(f"{e.strerror or e}: {e.filename or ''}".rstrip(": "))
        return EXIT_INPUT
    except Exception as e:  # not a library error: report it plainly, never as exit 1
        if debug:
            traceback.print_exc(file=sys.stderr)
        hint = "" if debug else " (run with --debug for the traceback)"
        console.error(f"unexpected {type(e).__name__}: {e}{hint}")
        return EXIT_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
