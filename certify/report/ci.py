"""CI views of a certificate's checks (:mod:`certify.statement.checks`): a JUnit XML file (one
test case per check) and a Markdown summary for ``$GITHUB_STEP_SUMMARY``.

Both are thin writers over a :class:`~certify.statement.checks.Checks`; neither decides
anything. The JUnit file follows the common Jenkins/Ant shape that CI servers read:
``testsuites > testsuite > testcase`` with a ``failure`` or ``skipped`` child.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from certify.statement.checks import Checks

SUITE = "certify"

_MARK = {"passed": "✅ passed", "failed": "❌ failed", "skipped": "⏭️ skipped"}


def junit_xml(
    checks: Checks,
    command: str,
    *,
    certificate_sha256: str | None = None,
    timestamp: str | None = None,
) -> bytes:
    """The JUnit XML document (UTF-8 bytes) of ``checks`` run by ``certify <command>``."""
    counts = {
        "tests": str(len(checks.checks)),
        "failures": str(sum(c.status == "failed" for c in checks.checks)),
        "errors": "0",
        "skipped": str(sum(c.status == "skipped" for c in checks.checks)),
    }
    root = ET.Element("testsuites", {"name": SUITE, **counts})
    attrs = {"name": f"{SUITE} {command}", **counts, "time": "0"}
    if timestamp:
        attrs["timestamp"] = timestamp
    suite = ET.SubElement(root, "testsuite", attrs)
    props = ET.SubElement(suite, "properties")
    for name, value in (
        ("verdict", checks.verdict),
        ("certificate.sha256", certificate_sha256),
        ("min_probability", checks.min_probability),
        ("min_confidence", checks.min_confidence),
    ):
        if value is not None:
            ET.SubElement(props, "property", {"name": name, "value": str(value)})
    for c in checks.checks:
        case = ET.SubElement(
            suite, "testcase", {"classname": f"{SUITE}.{command}", "name": c.name, "time": "0"}
        )
        if c.status == "failed":
            kind = "gate" if c.gating else "report"
            ET.SubElement(case, "failure", {"message": c.message, "type": kind}).text = c.message
        elif c.status == "skipped":
            ET.SubElement(case, "skipped", {"message": c.message})
        else:
            ET.SubElement(case, "system-out").text = c.message
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


def write_junit(path: str | Path, document: bytes) -> Path:
    """Write the JUnit file (its folder created), through a temporary name."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(document)
    tmp.replace(out)
    return out


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _numbers(values: Any) -> list[str]:
    return [f"{float(v):.6g}" for v in values] if isinstance(values, list) else []


def _output_rows(predicate: Mapping[str, Any]) -> list[str]:
    """One table row per output i: its probability interval, confidence, β_i, band_i, T."""
    pb = predicate.get("probabilistic_bound", {})
    per = pb.get("per_dimension") or []
    beta, band = _numbers(pb.get("beta")), _numbers(pb.get("band"))
    reach = predicate.get("controller", {}).get("reach_time")
    reach_text = "—" if reach is None else f"{float(reach):.6g} s"
    conf = f"{float(pb['confidence']):.12g}" if "confidence" in pb else "—"

    def interval(iv: Any) -> str:
        return f"[{float(iv[0]):.6f}, {float(iv[1]):.6f}]" if isinstance(iv, list) else "—"

    rows = []
    for i in range(max(len(beta), len(per))):
        iv = per[i].get("interval") if i < len(per) and isinstance(per[i], Mapping) else None
        b = beta[i] if i < len(beta) else "—"
        w = band[i] if i < len(band) else "—"
        rows.append(f"| {i + 1} | {interval(iv)} | {conf} | {b} | {w} | {reach_text} |")
    rows.append(
        f"| all | {interval(pb.get('interval'))} | {conf} | {', '.join(beta) or '—'} | "
        f"{', '.join(band) or '—'} | {reach_text} |"
    )
    return rows


def markdown_summary(
    checks: Checks,
    command: str,
    statement: Mapping[str, Any] | None,
    *,
    certificate_sha256: str | None = None,
) -> str:
    """The step summary: the verdict, per output the numbers of the guarantee, the checks."""
    mark = "✅" if checks.passed else "❌"
    lines = [f"### {mark} certify {command}: {checks.verdict}", ""]
    if certificate_sha256:
        lines += [f"Certificate `sha256:{certificate_sha256}`", ""]
    if statement is not None and "probabilistic_bound" in statement.get("predicate", {}):
        lines += [
            "| output | probability (certified interval) | confidence | β | band β·σ̄ | "
            "reach time |",
            "|---|---|---|---|---|---|",
            *_output_rows(statement["predicate"]),
            "",
        ]
    lines += ["| check | result | detail |", "|---|---|---|"]
    lines += [f"| {c.name} | {_MARK[c.status]} | {_cell(c.message)} |" for c in checks.checks]
    return "\n".join(lines) + "\n\n"


def append_step_summary(path: str | Path, text: str) -> None:
    """Append ``text`` to the step summary file (GitHub appends every step's)."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(text)
