"""The ``data`` section of a spec: every accepted data form, as the N×n arrays x and y.

The forms are x with y (y = f(x) + w), x with ẋ and u (y = ẋ − g u), and trajectories (runs of
t, x, u; ẋ is estimated by certify.model.derivatives), each inline (JSON) or as ``data.csv``
text (:mod:`certify.statement.spec_tables`). :func:`data_shape` validates a data object on its
own (the service's ``POST /datasets``); :func:`parse_data` and :func:`parse_data_section` are
the steps :func:`certify.statement.spec.parse_spec` takes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from pydantic import ValidationError

from certify.base.errors import FieldProblem, SpecError
from certify.model import derivatives
from certify.model.derivatives import DerivativeRecord, DerivativeRule, Run
from certify.statement import spec_ranges
from certify.statement.spec_problem import Array, DataEncoding, DataForm, DataSection, DataShape
from certify.statement.spec_schema import DataSpec, check_signable, matrix, problems_from
from certify.statement.spec_tables import (
    TrajectoryTable,
    check_trajectory_ranges,
    is_trajectory_csv,
    parse_csv,
    table_runs,
    trajectory_table,
)

__all__ = [
    "DATASET_NEEDS_SERVICE",
    "Parsed",
    "data_shape",
    "parse_data",
    "parse_data_section",
    "parse_inputs",
    "plain_arrays",
]


def _checked_runs(data: DataSpec, table: TrajectoryTable) -> tuple[list[Run], DerivativeRule]:
    """The table's runs and the derivative rule, or a SpecError naming every run issue."""
    rule = data.derivative.rule() if data.derivative is not None else DerivativeRule()
    runs, issues = table_runs(table)
    issues = issues or derivatives.run_issues(runs, rule)
    if issues:
        raise SpecError([table.problem(i) for i in issues])
    return runs, rule


def _table(data: DataSpec) -> TrajectoryTable | None:
    """The runs of the trajectory form (JSON or CSV); None for the other forms."""
    if data.trajectories is not None:
        return TrajectoryTable(tuple({"t": r.t, "x": r.x, "u": r.u} for r in data.trajectories))
    if data.csv is not None and is_trajectory_csv(data.csv):
        return trajectory_table(data.csv)
    if data.derivative is not None:
        raise SpecError(
            FieldProblem(
                "data.derivative",
                "applies to trajectories only; give data.trajectories or a CSV with columns "
                "run,t,x1..xn,u1..um, or remove data.derivative",
            )
        )
    return None


#: Why ``data.dataset`` cannot be certified by the library alone (``certify run``).
DATASET_NEEDS_SERVICE = (
    "refers to a dataset uploaded to a certify service, which only that service can resolve "
    "(it replaces the id by the data when the spec is submitted): certify through it with "
    "`certify submit SPEC --server URL`, or put the data itself in `data` (x and y, x, xdot "
    "and u, or csv)"
)


@dataclass(frozen=True, eq=False)
class Parsed:
    """The data of any form as arrays (x with y, or x with xdot and u), and what was sent:
    the form, its rows, and for trajectories the runs' table and the derivative estimate."""

    arrays: Mapping[str, Any]
    form: DataForm
    rows: int
    table: TrajectoryTable | None = None
    derivative: DerivativeRecord | None = None

    @property
    def field(self) -> str:
        """The field naming the data as a whole (in a size limit's problem)."""
        if self.table is None:
            return "data.x"
        return "data.csv" if self.table.lines is not None else "data.trajectories"


def parse_data(data: DataSpec) -> Parsed:
    """The data arrays of any form (inline arrays, CSV text, trajectories: ẋ estimated)."""
    if data.dataset is not None:
        raise SpecError(FieldProblem("data.dataset", DATASET_NEEDS_SERVICE))
    table = _table(data)
    if table is not None:
        check_trajectory_ranges(table)
        runs, rule = _checked_runs(data, table)
        est = derivatives.estimate(runs, rule)
        arrays: dict[str, Any] = {"x": est.x, "y": None, "xdot": est.xdot, "u": est.u}
        return Parsed(arrays, "trajectories", est.record.rows, table, est.record)
    if data.csv is None:
        arrays = {"x": data.x, "y": data.y, "xdot": data.xdot, "u": data.u}
    else:
        parsed = parse_csv(data.csv)
        arrays = {k: parsed.get(k) for k in ("x", "y", "xdot", "u")}
        if arrays["x"] is None or not (
            arrays["y"] is not None or (arrays["xdot"] is not None and arrays["u"] is not None)
        ):
            raise SpecError(
                FieldProblem("data.csv", "needs columns x1..xn and y1..yn (or xdot.., u..)")
            )
    form: DataForm = "x_y" if arrays["y"] is not None else "x_xdot_u"
    return Parsed(arrays, form, len(arrays["x"] or []))


def plain_arrays(arrays: Mapping[str, Any]) -> dict[str, Any]:
    """The data arrays as lists (the range checks read JSON-like values; trajectories give
    the estimated ẋ as numpy arrays)."""
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in arrays.items()}


def data_shape(data: Any) -> DataShape:
    """Validate a spec's ``data`` object on its own and say what it holds.

    Every data form a spec accepts is recognised here, in one place; the checks are those of
    :func:`parse_spec` that need no other section (the ones against ``system.g``, ``sets`` and
    the size limits come when a spec uses the data); for trajectories every run issue is found
    but no ẋ is estimated. Raises :class:`SpecError` listing every problem, fields named
    ``data.*`` as in a spec. A ``data.dataset`` reference is no data: it raises too (only the
    service resolves it).
    """
    if not isinstance(data, Mapping):
        raise SpecError(FieldProblem("data", "must be a JSON object (e.g. with x and y)"))
    try:
        spec = DataSpec.model_validate(data)
    except ValidationError as e:
        raise SpecError(problems_from(e, ("data",))) from None
    check_signable(data, "data")
    if spec.dataset is not None:
        raise SpecError(FieldProblem("data.dataset", DATASET_NEEDS_SERVICE))
    encoding: DataEncoding = "csv" if spec.csv is not None else "json"
    table = _table(spec)
    if table is not None:
        check_trajectory_ranges(table)
        runs, _ = _checked_runs(spec, table)
        rows = sum(len(r) for r in runs)
        n, m = runs[0].x.shape[1], runs[0].u.shape[1]
        return DataShape("trajectories", rows, n, m, encoding)
    parsed = parse_data(spec)
    out_of_range = spec_ranges.range_problems({"data": parsed.arrays})  # as parse_spec will
    if out_of_range:
        raise SpecError(out_of_range)
    x = parse_inputs(parsed.arrays)
    N, n = x.shape
    problems: list[FieldProblem] = []
    parts = _outputs(parsed.arrays, N, n, None, problems)
    if problems:
        raise SpecError(problems)
    m = 0 if parsed.form == "x_y" else int(parts["u"].shape[1])
    return DataShape(parsed.form, N, n, m, encoding)


def _or_empty(rows: Any) -> Any:
    return [] if rows is None else rows


def parse_inputs(arrays: Mapping[str, list[list[float]] | None]) -> Array:
    """data.x as an N×n array; anything else is fatal (every later rule needs n)."""
    x, msg = matrix(_or_empty(arrays["x"]), "data.x", None)
    if msg:
        raise SpecError(FieldProblem("data.x", msg))
    if x.shape[1] == 0:
        raise SpecError(FieldProblem("data.x", "rows are empty; each row is one state x ∈ R^n"))
    return x


def _outputs(
    arrays: Mapping[str, list[list[float]] | None],
    N: int,
    n: int,
    m: int | None,
    problems: list[FieldProblem],
) -> dict[str, Array]:
    """data.y (N×n), or data.xdot (N×n) and data.u (N×m; m None: any one width) as arrays;
    each array's problem is appended, and a malformed array is left out of the result."""
    out: dict[str, Array] = {}
    names = ("y",) if arrays["y"] is not None else ("xdot", "u")
    for name in names:
        cols = m if name == "u" else n
        a, msg = matrix(arrays[name] or [], f"data.{name}", cols)
        if msg or len(a) != N:
            problems.append(
                FieldProblem(f"data.{name}", msg or f"has {len(a)} rows, data.x has {N}")
            )
        else:
            out[name] = a
    return out


def _data(
    arrays: Mapping[str, list[list[float]] | None],
    x: Array,
    g: Array,
    source: Mapping[str, Any],
    problems: list[FieldProblem],
) -> DataSection:
    """y directly, or y = ẋ − g u (docs/method.md §1); every array has N rows."""
    N, n = x.shape
    parts = _outputs(arrays, N, n, g.shape[1], problems)
    if "y" in parts:
        return DataSection(x, parts["y"], source)
    if "xdot" in parts and "u" in parts:
        return DataSection(x, parts["xdot"] - parts["u"] @ g.T, source)
    return DataSection(x, np.zeros((N, n)), source)  # a problem was appended


def _trajectory_data(
    parsed: Parsed, g: Array, source: Mapping[str, Any], problems: list[FieldProblem]
) -> DataSection:
    """y = ẋ − g u at the kept samples of the runs (docs/method.md §1)."""
    assert parsed.table is not None and parsed.derivative is not None
    x, xdot, u = (np.asarray(parsed.arrays[k], dtype=float) for k in ("x", "xdot", "u"))
    m = g.shape[1]
    y = xdot
    if u.shape[1] != m:
        problems.append(
            FieldProblem(
                parsed.table.input_field,
                f"u has {u.shape[1]} inputs per sample; system.g has m = {m} columns, one per "
                "input",
            )
        )
    else:
        y = xdot - u @ g.T
    encoding: DataEncoding = "csv" if parsed.table.lines is not None else "json"
    shape = DataShape("trajectories", parsed.rows, x.shape[1], u.shape[1], encoding)
    return DataSection(x, y, source, shape, parsed.derivative)


def parse_data_section(
    parsed: Parsed,
    x: Array,
    g: Array,
    spec: DataSpec,
    source: Mapping[str, Any],
    problems: list[FieldProblem],
) -> DataSection:
    """The ``data`` section of a spec whose system has input matrix g (problems appended)."""
    if parsed.table is not None:
        data = _trajectory_data(parsed, g, source, problems)
    else:
        data = _data(parsed.arrays, x, g, source, problems)
        m = 0 if parsed.form == "x_y" else g.shape[1]
        encoding: DataEncoding = "csv" if spec.csv is not None else "json"
        data = replace(data, shape=DataShape(parsed.form, parsed.rows, x.shape[1], m, encoding))
    return replace(data, max_points=spec.max_points)
