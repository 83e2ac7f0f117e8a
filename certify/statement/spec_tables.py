"""The tabular forms of a spec's data: ``data.csv`` text and trajectory runs.

:func:`parse_csv` reads the array forms' CSV (x1..xn with y1..yn, or xdot1..xdotn and u1..um);
:func:`parse_trajectory_csv` and :func:`trajectory_csv` read and write the trajectory form
(run,t,x1..xn,u1..um). A :class:`TrajectoryTable` holds runs of either encoding and names a
problem of one of its rows in the words of that encoding (the JSON index, or the CSV line).
Errors cite line and column numbers, never the values.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from certify.base.errors import ArgumentError, FieldProblem, SpecError
from certify.model.derivatives import Run, RunIssue
from certify.statement import spec_ranges

__all__ = [
    "TrajectoryTable",
    "check_trajectory_ranges",
    "is_trajectory_csv",
    "parse_csv",
    "parse_trajectory_csv",
    "table_runs",
    "trajectory_csv",
    "trajectory_table",
]

#: The CSV forms' headers: numbered column groups, and the trajectory form's two named columns.
_CSV_GROUPS = ("x", "y", "xdot", "u")
_CSV_NAMED = ("run", "t")
_CSV_FORMS = (
    "name the columns x1..xn then y1..yn (or xdot1..xdotn and u1..um; or run,t,x1..xn,u1..um "
    "for trajectories)"
)


#: A UTF-8 byte-order mark as text: spreadsheet programs write it at the start of "CSV UTF-8"
#: files; it is not part of the first column's name, so every CSV reader here drops it.
BOM = "\ufeff"


def _csv_text(text: str) -> str:
    """``text`` without a leading byte-order mark and surrounding blank space."""
    return text.removeprefix(BOM).strip()


def _csv_rows(text: str) -> list[list[str]]:
    """The rows of CSV text; a malformed line is named by its number, never quoted.

    Errors of the CSV forms cite line and column numbers, never the values: the text may come
    from a file the user did not mean to share (see :mod:`certify.base.userfiles`)."""
    reader = csv.reader(io.StringIO(_csv_text(text)))
    try:
        rows = list(reader)
    except csv.Error as e:
        # csv's messages are fixed wordings ("line contains NUL", "field larger than ...")
        raise SpecError(
            FieldProblem("data.csv", f"line {reader.line_num} is not valid CSV ({e})")
        ) from None
    if len(rows) < 2:
        raise SpecError(FieldProblem("data.csv", "needs a header row and at least one data row"))
    return rows


def _csv_groups(header: list[str]) -> dict[str, list[int]]:
    """Column indices per group (x, y, xdot, u in numbered order; run and t alone)."""
    groups: dict[str, list[int]] = {}
    for j, h in enumerate(header):
        if h in _CSV_NAMED:
            if h in groups:
                raise SpecError(FieldProblem("data.csv", f"header column '{h}' appears twice"))
            groups[h] = [j]
            continue
        prefix = h.rstrip("0123456789")
        if prefix not in _CSV_GROUPS or prefix == h or not h.isascii():
            raise SpecError(
                FieldProblem(
                    "data.csv",
                    f"header (line 1) column {j + 1} is not x<i>, y<i>, xdot<i>, u<i>, run or t; "
                    + _CSV_FORMS,
                )
            )
        groups.setdefault(prefix, []).append(j)
    for prefix, cols in groups.items():
        if prefix in _CSV_NAMED:
            continue
        # columns may come in any order; each group must be exactly <prefix>1..<prefix>k
        # (the names are checked above to be <prefix><digits>: quoting them shows no data)
        index = {int(header[j][len(prefix) :]): j for j in cols}
        if sorted(index) != list(range(1, len(cols) + 1)) or len(index) != len(cols):
            names = ", ".join(header[j] for j in cols)
            raise SpecError(
                FieldProblem(
                    "data.csv",
                    f"columns {names} must be numbered {prefix}1..{prefix}{len(cols)} without "
                    "gaps or repeats",
                )
            )
        groups[prefix] = [index[i] for i in range(1, len(cols) + 1)]
    return groups


def _csv_header(rows: list[list[str]]) -> list[str]:
    return [h.strip().lower() for h in rows[0]]


def is_trajectory_csv(text: str) -> bool:
    """A CSV whose header names a ``run`` or ``t`` column is the trajectory form."""
    first = next(csv.reader(io.StringIO(_csv_text(text))), [])
    return any(h.strip().lower() in _CSV_NAMED for h in first)


def _csv_values(row: list[str], width: int, line: int, skip: int | None = None) -> list[float]:
    """The numbers of one CSV line (column ``skip``, a label, reads as NaN); a SpecError
    naming the line otherwise."""
    if len(row) != width:
        raise SpecError(
            FieldProblem("data.csv", f"line {line} has {len(row)} values, the header has {width}")
        )
    values = []
    for j, c in enumerate(row):
        try:
            values.append(math.nan if j == skip else float(c))
        except ValueError:
            raise SpecError(
                FieldProblem("data.csv", f"line {line} column {j + 1} is not a number")
            ) from None
    return values


def parse_csv(text: str) -> dict[str, list[list[float]]]:
    """CSV with a header row x1..xn and either y1..yn or xdot1..xdotn, u1..um → array form."""
    rows = _csv_rows(text)
    header = _csv_header(rows)
    groups = _csv_groups(header)
    if any(k in groups for k in _CSV_NAMED):
        raise SpecError(
            FieldProblem("data.csv", "run and t columns are the trajectory form: run,t,x..,u..")
        )
    if "y" in groups and ("xdot" in groups or "u" in groups):
        raise SpecError(FieldProblem("data.csv", "give y columns, or xdot and u, not both"))
    out: dict[str, list[list[float]]] = {k: [] for k in groups}
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        values = _csv_values(row, len(header), line)
        for col, v in enumerate(values, start=1):
            if not math.isfinite(v):
                raise SpecError(
                    FieldProblem(
                        "data.csv", f"line {line} column {col} is NaN/inf; give finite numbers"
                    )
                )
        for k, cols in groups.items():
            out[k].append([values[j] for j in cols])
    return out


# --------------------------------------------------------------------------------------------
# Trajectories: runs of (t, x, u), from JSON or CSV (certify.statement.spec_data estimates ẋ)


@dataclass(frozen=True)
class TrajectoryTable:
    """Runs in the JSON form, with what names a row of one in a problem: for CSV the run's
    label and the line of each of its rows (None for the JSON form, named by index)."""

    runs: tuple[Mapping[str, list[Any]], ...]
    labels: tuple[str, ...] | None = None
    lines: tuple[tuple[int, ...], ...] | None = None

    def problem(self, issue: RunIssue) -> FieldProblem:
        """The FieldProblem of a run's issue, in the words of the form the runs came in."""
        if self.labels is None or self.lines is None:
            field = f"data.trajectories[{issue.run}].{issue.column}"
            if issue.row is None:
                return FieldProblem(field, issue.message)
            return FieldProblem(field, f"row {issue.row}: {issue.message}")
        label = self.labels[issue.run]
        if issue.row is None:
            return FieldProblem("data.csv", f"run {label!r} ({issue.column}): {issue.message}")
        line = self.lines[issue.run][issue.row]
        return FieldProblem(
            "data.csv",
            f"line {line} (run {label!r}, row {issue.row}, {issue.column}): {issue.message}",
        )

    @property
    def input_field(self) -> str:
        return "data.csv" if self.lines is not None else "data.trajectories[0].u"


def trajectory_table(text: str) -> TrajectoryTable:
    """A CSV of header run,t,x1..xn,u1..um: each run's rows (contiguous or not) in file order."""
    rows = _csv_rows(text)
    header = _csv_header(rows)
    groups = _csv_groups(header)
    missing = [k for k in ("run", "t", "x", "u") if k not in groups]
    if missing or "y" in groups or "xdot" in groups:
        raise SpecError(
            FieldProblem(
                "data.csv",
                "a trajectory CSV has exactly the columns run,t,x1..xn,u1..um"
                + (f"; missing: {', '.join(missing)}" if missing else ""),
            )
        )
    by_run: dict[str, dict[str, list[Any]]] = {}
    lines: dict[str, list[int]] = {}
    jrun, jt = groups["run"][0], groups["t"][0]
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        values = _csv_values(row, len(header), line, skip=jrun)
        label = row[jrun].strip()
        if not label:
            raise SpecError(FieldProblem("data.csv", f"line {line} has an empty run label"))
        run = by_run.setdefault(label, {"t": [], "x": [], "u": []})
        run["t"].append(values[jt])
        run["x"].append([values[j] for j in groups["x"]])
        run["u"].append([values[j] for j in groups["u"]])
        lines.setdefault(label, []).append(line)
    if not by_run:
        raise SpecError(FieldProblem("data.csv", "needs at least one data row"))
    return TrajectoryTable(
        tuple(by_run.values()),
        tuple(by_run),
        tuple(tuple(lines[k]) for k in by_run),
    )


def parse_trajectory_csv(text: str) -> list[dict[str, list[Any]]]:
    """A CSV with header run,t,x1..xn,u1..um → the ``data.trajectories`` form: one entry per
    run label in order of first appearance, its rows in file order (they need not be
    contiguous)."""
    return [dict(r) for r in trajectory_table(text).runs]


def trajectory_csv(
    trajectories: Sequence[Mapping[str, Any]], labels: Sequence[str] | None = None
) -> str:
    """The CSV form (header run,t,x1..xn,u1..um) of trajectories {t, x, u}: the inverse of
    :func:`parse_trajectory_csv`; runs are labelled by ``labels`` (default 0, 1, …).
    Numbers are written with repr, so they read back exactly."""
    if not trajectories:
        raise ArgumentError("trajectory_csv: no trajectories")
    n, m = len(trajectories[0]["x"][0]), len(trajectories[0]["u"][0])
    names = [str(i) for i in range(len(trajectories))] if labels is None else list(labels)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["run", "t", *(f"x{i + 1}" for i in range(n)), *(f"u{i + 1}" for i in range(m))])
    for name, run in zip(names, trajectories, strict=True):
        for t, x, u in zip(run["t"], run["x"], run["u"], strict=True):
            w.writerow([name, repr(float(t)), *(repr(float(v)) for v in (*x, *u))])
    return out.getvalue()


def table_runs(table: TrajectoryTable) -> tuple[list[Run], list[RunIssue]]:
    """The table's runs as arrays; ragged or empty runs are issues naming run and row."""
    runs, issues = [], []
    for i, r in enumerate(table.runs):
        mine = []
        if not r["t"]:
            mine.append(RunIssue(i, None, "t", "is empty; a run needs samples"))
        columns: tuple[Literal["x", "u"], ...] = ("x", "u")
        for column in columns:
            rows = r[column]
            widths = [len(row) for row in rows]
            bad = [k for k, w in enumerate(widths) if w != widths[0]]
            if bad:
                k = bad[0]
                mine.append(
                    RunIssue(i, k, column, f"has {widths[k]} values, row 0 has {widths[0]}")
                )
        issues.extend(mine)
        if not mine:
            runs.append(Run.of(r["t"], r["x"], r["u"]))
    return runs, issues


_TRAJECTORY_ENTRY = re.compile(r"data\.trajectories\[(\d+)\]\.(t|x|u)\[(\d+)\]")


def check_trajectory_ranges(table: TrajectoryTable) -> None:
    """Every logged number in its computable range (certify.statement.spec_ranges) before any
    arithmetic on it; NaN/inf are left to the run checks, which name them as such."""

    def finite(rows: Any) -> Any:
        try:
            a = np.asarray(rows, dtype=float)
        except ValueError:  # ragged rows: the run checks name them; check the entries alone
            return [finite(r) for r in rows]
        return np.where(np.isfinite(a), a, 0.0).tolist() if a.size else rows

    runs = [{k: finite(r[k]) for k in ("t", "x", "u")} for r in table.runs]
    found = spec_ranges.range_problems({"data": {"trajectories": runs}})
    if not found:
        return
    if table.labels is None or table.lines is None:
        raise SpecError(found)
    out = []
    for p in found:  # in the CSV's words: its line, the run's label, the row in the run
        m = _TRAJECTORY_ENTRY.match(p.field)
        if m is None:
            out.append(FieldProblem("data.csv", p.message))
            continue
        run, column, row = int(m.group(1)), m.group(2), int(m.group(3))
        line = table.lines[run][row]
        where = f"line {line} (run {table.labels[run]!r}, row {row}, {column})"
        out.append(FieldProblem("data.csv", f"{where}: {p.message}"))
    raise SpecError(out)
