"""What ``certify`` tells its user: the exit codes, the one mapping of library errors to them
(:func:`exit_code_for`), the stderr :class:`Console`, and the text of a certificate's guarantee
and of a replay.

Imports only the standard library and :mod:`certify.base` at import time; the statement's
lower-bound registry and the stack summary are imported where used.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Mapping
from typing import Any, TextIO

from certify.base.errors import (
    CanceledError,
    CertifyError,
    InfeasibleError,
    JSONInputError,
    KeyLoadError,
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


def dump_json(obj: Any) -> str:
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
