"""``certify``: the command-line shell over :mod:`certify.pipeline` (see README.md, CLI).

Data goes to stdout (``--json`` for machine output), messages to stderr. Exit codes: 0 ok,
1 below the requested probability (or, for ``replay``, a number out of tolerance), 2 bad
input (a spec that is not the certificate's too), 3 bad signature, 4 service unreachable.
Library errors are mapped to exit codes in :func:`certify.cli_output.exit_code_for` and
nowhere else.

The parser and :func:`main` (the console script); the handlers are in
:mod:`certify.cli_commands`, the exit codes and the text in :mod:`certify.cli_output`.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from certify.base.errors import CertifyError
from certify.cli_commands import (
    cmd_demo,
    cmd_keygen,
    cmd_plot,
    cmd_replay,
    cmd_report,
    cmd_run,
    cmd_serve,
    cmd_submit,
    cmd_verify,
    cmd_verify_vsa,
)
from certify.cli_export import DEFAULT_OUT, cmd_export
from certify.cli_output import EXIT_INPUT, Console, dump_json, exit_code_for


def _seconds(text: str) -> float:
    """``--timeout``: a positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, not {text}")
    return value


def _gate_option(s: argparse.ArgumentParser) -> None:
    """``--min-probability`` of run and submit: the sequential gate (sets montecarlo.stop)."""
    s.add_argument(
        "--min-probability",
        type=float,
        dest="min_probability",
        help="sequential gate: sets montecarlo.stop, stops once 'P >= this?' is decided; "
        "exit 1 on fail or undecided",
    )


def _calibrated_option(s: argparse.ArgumentParser) -> None:
    s.add_argument(
        "--require-calibrated",
        action="store_true",
        dest="require_calibrated",
        help="exit 1 unless the certificate has a calibration section (spec "
        "validation.holdout) whose coverage is not clearly below its nominal level",
    )


def _junit_option(s: argparse.ArgumentParser) -> None:
    s.add_argument(
        "--junit",
        metavar="FILE",
        help="also write the checks as a JUnit XML file (one test case per check); with "
        "GITHUB_STEP_SUMMARY set, a Markdown summary is appended to it in any case",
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
    _calibrated_option(s)
    _junit_option(s)
    _common(s)
    s.set_defaults(func=cmd_run)


def _revoked_option(s: Any) -> None:
    s.add_argument(
        "--revoked",
        action="append",
        metavar="FILE",
        help="refuse the keys this file revokes, whatever --key is: a JWKS (its status revoked "
        "entries), a PEM key, or key ids one per line (repeatable)",
    )


def _verify_parser(sub: Any) -> None:
    s = sub.add_parser("verify", help="verify a certificate")
    s.add_argument("cert")
    s.add_argument("--key", help="public key PEM or JWKS .json (default: configured key)")
    _revoked_option(s)
    s.add_argument(
        "--min-probability",
        type=float,
        dest="min_probability",
        help="exit 1 unless the certified lower bound is >= this",
    )
    s.add_argument(
        "--min-confidence",
        type=float,
        dest="min_confidence",
        help="exit 1 unless the interval's confidence is >= this (default with a gate: 0.5)",
    )
    _calibrated_option(s)
    _junit_option(s)
    s.add_argument(
        "--vsa",
        metavar="OUT",
        help="write a signed verification summary attestation (SLSA VSA v1, DSSE) to OUT",
    )
    s.add_argument(
        "--vsa-key",
        metavar="PEM",
        help="signing key of the VSA (default: CERTIFY_SIGNING_KEY or dev key)",
    )
    s.add_argument(
        "--resource-uri",
        metavar="URI",
        help="the certificate's URI in the VSA (default: its file name)",
    )
    _common(s)
    s.set_defaults(func=cmd_verify)


def _verify_vsa_parser(sub: Any) -> None:
    s = sub.add_parser(
        "verify-vsa", help="verify a verification summary attestation of certify verify --vsa"
    )
    s.add_argument("vsa")
    s.add_argument("--key", help="public key PEM or JWKS .json (default: configured key)")
    s.add_argument("--cert", help="the certificate: its SHA-256 must be the VSA's subject")
    _revoked_option(s)
    _common(s)
    s.set_defaults(func=cmd_verify_vsa)


def _replay_parser(sub: Any) -> None:
    s = sub.add_parser(
        "replay", help="recompute a certificate from its spec and compare every number"
    )
    s.add_argument("cert")
    s.add_argument("--spec", help="the certificate's spec (default: spec.json beside CERT)")
    s.add_argument("--key", help="public key PEM or JWKS .json (default: configured key)")
    _revoked_option(s)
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


def _export_parser(sub: Any) -> None:
    s = sub.add_parser(
        "export",
        help="the certified controller as C99 or Python code, with a runtime monitor",
        description="Generate the controller of a verified certificate (the signature is "
        "checked first) as C99 (fc_controller.h, fc_controller.c: fc_control, fc_margin) or "
        "as a standard-library Python module (fc_controller.py: control, margin), with the "
        "certificate's digest and assumptions in the header comment (docs/export.md).",
    )
    s.add_argument("cert")
    s.add_argument("--lang", required=True, choices=("c", "python"), help="the language")
    s.add_argument("--out", default=DEFAULT_OUT, help=f"directory (default: {DEFAULT_OUT}/)")
    s.add_argument(
        "--spec",
        help="the certificate's spec (its digest must match): supplies the data where the "
        "certificate holds only their digest",
    )
    s.add_argument("--key", help="public key PEM or JWKS .json (default: configured key)")
    _common(s)
    s.set_defaults(func=cmd_export)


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
    _calibrated_option(s)
    _junit_option(s)
    _common(s)
    s.set_defaults(func=cmd_submit)


def _report_parser(sub: Any) -> None:
    s = sub.add_parser("report", help="a self-contained HTML report of a certificate")
    s.add_argument("cert")
    s.add_argument("--key", help="public key PEM or JWKS .json (without: NOT verified)")
    _revoked_option(s)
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
    _revoked_option(s)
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
        _verify_vsa_parser,
        _replay_parser,
        _export_parser,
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
                dump_json(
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
