"""The certification spec of the public contract, and all of its validation.

``parse_spec(obj)`` turns a JSON/YAML object into an immutable :class:`Problem` or raises
:class:`~certify.base.errors.SpecError` listing every problem found, each with the dotted field and
the fix. Nothing is computed before a spec has passed here. Structural rules (types, finite
numbers, signs) are pydantic's, in strict mode (no JSON type is coerced); rules that relate
fields (shapes, boxes inside boxes, g gᵀ positive definite, limits) are checked afterwards so
each can name its exact field. The computable range of every numeric field and the relations
that keep a spec computable (horizon, lengthscales, realizations) are data in
:mod:`certify.statement.spec_ranges`, checked here too. Spec files are read by the one strict
parser, :mod:`certify.base.jsonio`.

This is the entry module; the spec's parts are modules of their own, lowest first:

- :mod:`~certify.statement.spec_problem`: the typed results (:class:`Problem`, its sections,
  :class:`Limits`, the defaults, the names of ``montecarlo.domain``);
- :mod:`~certify.statement.spec_schema`: the structure (pydantic :class:`Spec`) and its
  problems;
- :mod:`~certify.statement.spec_tables`: the CSV and trajectory forms of the data;
- :mod:`~certify.statement.spec_data`: the ``data`` section in every form, and ``data_shape``;
- :mod:`~certify.statement.spec_sections`: the other sections, the size limits and the
  relations between sections (beside the data, not above it).

Modules that need only the results import them from ``spec_problem``, so they sit below the
parser.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from certify.base import jsonio
from certify.base.errors import DuplicateKeyError, FieldProblem, JSONInputError, SpecError
from certify.base.userfiles import (
    MAX_DATA_FILE_BYTES,
    MAX_SPEC_FILE_BYTES,
    UserFileError,
    read_bounded_file,
    read_user_file,
)
from certify.statement import spec_ranges
from certify.statement.spec_data import (
    parse_data,
    parse_data_section,
    parse_inputs,
    plain_arrays,
)
from certify.statement.spec_problem import Limits, Problem
from certify.statement.spec_schema import Spec, check_signable, problems_from
from certify.statement.spec_sections import (
    computable_problems,
    limit_rules,
    parse_bound,
    parse_funnel,
    parse_gp,
    parse_montecarlo,
    parse_rkhs,
    parse_sets,
    parse_system,
    parse_validation,
    stop_problems,
)
from certify.statement.spec_tables import is_trajectory_csv, parse_csv, trajectory_table

__all__ = ["Limits", "Problem", "load_spec_file", "parse_spec"]


def parse_spec(obj: Any, limits: Limits | None = None) -> Problem:
    """Validate a spec object (already decoded JSON/YAML) into a :class:`Problem`.

    ``limits`` default to :class:`Limits`'s defaults; the shells pass their settings' limits.
    Every section is checked and every problem reported at once (except a data.x that gives
    no dimension n, which every other rule needs).
    """
    limits = limits if limits is not None else Limits()
    if not isinstance(obj, Mapping):
        raise SpecError(FieldProblem("spec", "must be a JSON object; see the spec in README.md"))
    try:
        spec = Spec.model_validate(obj)
    except ValidationError as e:
        raise SpecError(problems_from(e)) from None
    check_signable(obj)
    parsed = parse_data(spec.data)
    # every number in its computable range before any arithmetic on it
    # (certify.statement.spec_ranges)
    out_of_range = spec_ranges.range_problems(
        {**spec.model_dump(exclude={"data"}), "data": plain_arrays(parsed.arrays)}
    )
    if out_of_range:
        raise SpecError(out_of_range)
    x = parse_inputs(parsed.arrays)
    N, n = x.shape
    problems: list[FieldProblem] = []
    system = parse_system(spec.system, n, problems)
    data = parse_data_section(parsed, x, system.g, spec.data, obj["data"], problems)
    sets = parse_sets(spec.sets, x, problems)
    gp = parse_gp(spec.gp, n, problems)
    bound = parse_bound(spec.bound, n, problems)
    montecarlo = parse_montecarlo(spec.montecarlo, n, problems)
    rkhs = parse_rkhs(spec.rkhs, n, problems)
    funnel = parse_funnel(spec.funnel, sets.target, problems)
    validation = parse_validation(spec.validation, N, problems)
    problems.extend(stop_problems(spec))
    for rule in limit_rules(spec, n, N, system.g.shape[1], montecarlo.grid, parsed.field):
        problem = rule.check(limits)
        problems.extend([problem] if problem else [])
    if not problems:
        problems.extend(computable_problems(spec, data.y, sets, gp, montecarlo, funnel, system))
    if problems:
        raise SpecError(problems)
    return Problem(
        spec=dict(obj),
        data=data,
        system=system,
        noise_std=spec.noise_std,
        sets=sets,
        gp=gp,
        bound=bound,
        montecarlo=montecarlo,
        rkhs=rkhs,
        funnel=funnel,
        validation=validation,
    )


def _decode_text(raw: bytes, field: str, name: str) -> str:
    """UTF-8 text of a file (a leading byte-order mark, as spreadsheets write it, dropped);
    the error cites the byte offset, never the bytes."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SpecError(
            FieldProblem(
                field, f"{name} is not UTF-8 text (byte offset {e.start}); save it as UTF-8"
            )
        ) from None


def _parse_spec_text(text: str, yaml_form: bool, name: str) -> Any:
    """JSON or YAML by the one strict parser (certify.base.jsonio: duplicate keys, depth, size and
    NaN refused); errors give the line and column, never the text found there."""
    try:
        return jsonio.loads_yaml(text) if yaml_form else jsonio.loads(text)
    except DuplicateKeyError as e:
        raise SpecError(list(e.problems)) from None
    except JSONInputError as e:
        raise SpecError(FieldProblem("spec", f"{name} is not valid JSON/YAML: {e}")) from None


def load_spec_file(path: str | Path) -> dict[str, Any]:
    """Read a spec from JSON or YAML (at most ``MAX_SPEC_FILE_BYTES``).

    ``data: {file: "x.csv"}`` is read with :func:`certify.base.userfiles.read_user_file`: a regular
    file inside the spec's folder (no absolute path, no ``..``, no symlink out of it), at most
    ``MAX_DATA_FILE_BYTES``. Errors name the field and never quote the files' contents.
    """
    path = Path(path)
    try:
        raw = read_bounded_file(path, "spec", MAX_SPEC_FILE_BYTES)
    except UserFileError as e:
        raise SpecError(FieldProblem("spec", e.message)) from None
    text = _decode_text(raw, "spec", path.name)
    obj = _parse_spec_text(text, path.suffix.lower() in (".yaml", ".yml"), path.name)
    if isinstance(obj, dict) and isinstance(obj.get("data"), dict) and "file" in obj["data"]:
        data = dict(obj["data"])
        relative = data.pop("file")
        if "csv" in data:
            raise SpecError(FieldProblem("data.file", "give data.file or data.csv, not both"))
        content = read_user_file(path.parent, relative, "data.file", MAX_DATA_FILE_BYTES)
        data["csv"] = _decode_text(content, "data.file", repr(relative))
        try:  # the user wrote data.file: its problems are named so (with the file's lines)
            if is_trajectory_csv(data["csv"]):
                trajectory_table(data["csv"])
            else:
                parse_csv(data["csv"])
        except SpecError as e:
            raise SpecError(
                [FieldProblem("data.file", f"{relative!r}: {p.message}") for p in e.problems]
            ) from None
        obj = {**obj, "data": data}
    return obj
