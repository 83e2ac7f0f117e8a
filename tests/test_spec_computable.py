"""A spec that validates is computable (issue 12, class 1): hypothesis over the spec's numeric
fields with boundary values (huge and tiny finite floats, 0, −0, negatives, subnormals, huge
integers, wrong JSON types). Either ``parse_spec`` raises SpecError naming a field, or the
spec is in every documented range and the real pipeline finishes on it (small sizes), with a
result or a named library error — never a StageError or any other exception."""

from __future__ import annotations

import math
import re
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from spec_strategies import apply, base, counts, leaves, mutations, numbers, wrong_types

from certify.base.errors import InfeasibleError, ModelError, SpecError
from certify.control.funnel import synthesize
from certify.control.simulate import validate
from certify.pipeline import certify
from certify.statement import spec_ranges
from certify.statement.spec import parse_spec
from certify.statement.spec_schema import Spec


def documented_range(path: str) -> spec_ranges.NumberRange | None:
    for rng in spec_ranges.RANGES:
        pattern = re.escape(rng.field).replace(r"\[\*\]", r"\[\d+\]")
        if re.fullmatch(pattern, path):
            return rng
    return None


def is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def finite(v: float) -> bool:
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an int beyond float64
        return False


def top_level(field: str) -> str:
    return re.split(r"[.\[ ]", field, maxsplit=1)[0]


def check_parse(path: str, value: Any) -> Any:
    """parse_spec on the base spec with one field changed: refused naming a real field (the
    changed one when its value breaks a documented range or its JSON type), or accepted with
    every written number in its documented range."""
    spec = apply(base(), path, value)
    written = leaves(path, value)
    broken = [
        p
        for p, v in written
        if not is_number(v)
        or not finite(v)
        or ((r := documented_range(p)) is not None and not r.contains(v))
    ]
    try:
        problem = parse_spec(spec)
    except SpecError as e:
        assert e.problems
        for p in e.problems:
            assert p.message and top_level(p.field) in {*Spec.model_fields, "spec"}, p
        if broken:
            fields = [p.field for p in e.problems]
            prefix = path.split("[")[0] if path.startswith(("data.", "sets.", "system.")) else path
            # the field itself, an entry of it, or (for null) the section that misses it
            assert any(f.startswith(prefix) or prefix.startswith(f) for f in fields), (
                broken,
                fields,
            )
        return None
    assert not broken, f"accepted out of its documented range: {broken}"
    return problem


@settings(
    max_examples=250,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(st.one_of(mutations(numbers, counts), mutations(wrong_types, wrong_types)))
def test_parse_spec_refuses_by_field_or_accepts_only_documented_ranges(mutation) -> None:
    check_parse(*mutation)


#: Values inside the ranges, at their edges: what passes must run.
INSIDE = st.sampled_from([1e-40, 1e-39, 1e-20, 1e-9, 1e-3, 0.25, 0.999, 2.0, 40.0, 1e20, 1e40])
CHEAP = st.sampled_from([0, 1, 2, 3, 35, 64, 200])


def run(spec_or_problem: Any) -> str:
    """The real pipeline: a result, or a named error that says why (never StageError)."""
    t0 = time.monotonic()
    try:
        certify(spec_or_problem)
        outcome = "certified"
    except (InfeasibleError, ModelError) as e:
        outcome = type(e).__name__
    assert time.monotonic() - t0 < 120
    return outcome


@pytest.mark.timeout(300)
@settings(
    max_examples=3,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(mutations(INSIDE, CHEAP))
@example(("rkhs.lipschitz", [1e40, 1e40]))  # B² ≈ 1e80 · l/s²: finite
@example(("funnel.rho_inf_fraction", 0.999999))  # T ≈ 31 s: the longest horizon here
def test_an_accepted_spec_is_computable(mutation) -> None:
    problem = check_parse(*mutation)
    if problem is not None:
        run(problem)


def test_the_step_bound_of_the_horizon_rule_bounds_the_simulator() -> None:
    """funnel.integration_steps (what the HORIZON relation counts) is ≥ the steps the real
    validation takes, for the pure sign (fixed step) and the boundary layer (adaptive)."""
    from certify.control.funnel import Controller, integration_steps
    from certify.model.gp import fit_model

    spec = base()
    problem = parse_spec(spec)
    model = fit_model(problem.data.x, problem.data.y, problem.noise_std)
    for layer in (None, [0.0, 0.0]):
        params = synthesize(
            problem.sets.initial,
            problem.sets.target,
            beta=np.full(2, 3.0),
            g=problem.system.g,
            decay=np.asarray([1.0, 1.5]),
            rho_inf_fraction=0.5,
            boundary_layer=layer,
        )
        result = validate(
            Controller(params, model),
            model,
            initial=problem.sets.initial,
            target=problem.sets.target,
            k=0,
        )
        taken = max(len(r.t) - 1 for r in result.trajectories)
        assert 0 < taken <= integration_steps(params)


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("funnel.decay", [1e300, 1e300], "funnel.decay[0]"),
        ("funnel.decay", [1e-300, 1e-300], "funnel.decay[0]"),
        ("funnel.decay", [1e-3, 1e-3], "funnel.decay"),  # T ≈ 2300 s: 345 000 steps
        ("funnel.rho_inf_fraction", 1e-300, "funnel.rho_inf_fraction"),  # loop gain 6e300/s
        ("validation.starts", 1000, "validation.starts"),  # fine alone, see the next line
        ("noise_std", 1e300, "noise_std"),
        ("rkhs.lipschitz", [1e300, 1.0], "rkhs.lipschitz[0]"),
        ("montecarlo.realizations", 1, "montecarlo.realizations"),
        ("montecarlo.realizations", 9, "montecarlo.realizations"),  # < log2(2/δ) = 10.97
        ("sets.state[0][1]", 1e36, None),  # a wide box is computable
        ("sets.state[0][1]", 1e39, "sets.state[0]"),  # beyond the fit's lengthscale range
        ("sets.target[0][0]", 2.9999999999, "funnel.rho_inf_fraction"),  # ρ∞ ≈ 1e-10
        (
            "gp.hyperparameters",
            [{"signal_std": 1.0, "lengthscales": [1e-3, 1.0]}] * 2,
            "gp.hyperparameters[0].lengthscales[0]",  # below Δ/37 = 1.67/37
        ),
        (
            "gp.hyperparameters",
            [{"signal_std": 1.0, "lengthscales": [1e6, 1.0]}] * 2,
            "gp.hyperparameters[0].lengthscales[0]",  # above 1e4 · width
        ),
        ("data.y[0][0]", 1e-300, None),  # a tiny value among ordinary ones is fine
    ],
)
def test_issue_examples_name_the_field(path: str, value: Any, field: str | None) -> None:
    spec = apply(base(), path, value)
    if path == "validation.starts":
        spec["funnel"]["decay"] = [0.02, 0.02]  # T ≈ 230 s, ≈ 35 000 steps × 3015 runs
    if field is None:
        parse_spec(spec)
        return
    with pytest.raises(SpecError) as e:
        parse_spec(spec)
    assert field in [p.field for p in e.value.problems], e.value
    assert all("fix: " in p.message for p in e.value.problems), e.value


def test_an_unexpected_exception_in_a_stage_is_a_stage_error(monkeypatch) -> None:
    """The stage is the last one reported; the cause is kept; the shells map it once."""
    from certify import pipeline
    from certify.base.errors import StageError
    from certify.cli_output import EXIT_INPUT, exit_code_for
    from service.problems import problem_for

    def broken(*args: Any, **kw: Any) -> Any:
        return 1.0 / 0.0

    monkeypatch.setattr(pipeline, "build_model", broken)
    seen: list[str] = []
    with pytest.raises(StageError) as e:
        certify(base(), progress=lambda stage, done, total: seen.append(stage))
    assert e.value.stage == seen[-1] == "fit"
    assert isinstance(e.value.__cause__, ZeroDivisionError)
    assert "ZeroDivisionError" not in str(e.value) and "division by zero" in e.value.reason
    p = problem_for(e.value)
    assert (p.status, p.slug, p.extra["stage"]) == (422, "stage-failed", "fit")
    assert exit_code_for(e.value) == EXIT_INPUT

    def refuse(stage: str, done: int, total: int) -> None:  # the caller's own error
        raise KeyError(stage)

    with pytest.raises(KeyError):
        certify(base(), progress=refuse)


def test_readme_table_is_generated_from_the_ranges() -> None:
    """README.md's ranges are the data parse_spec checks (python tools/spec_ranges.py)."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    block = readme.split("<!-- spec-ranges:begin -->\n", 1)[1].split("<!-- spec-ranges:end -->")[0]
    assert block == spec_ranges.markdown_table()
    documented = {r.field for r in spec_ranges.RANGES}
    assert {"noise_std", "funnel.decay[*]", "montecarlo.realizations"} <= documented


def numeric_fields(model: type, prefix: str = "") -> set[str]:
    """Dotted patterns ([*] for list entries) of every int/float field of a pydantic model."""
    import typing

    from pydantic import BaseModel

    out: set[str] = set()

    def walk(tp: Any, path: str) -> None:
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin is typing.Annotated:
            walk(args[0], path)
        elif origin is list:
            walk(args[0], f"{path}[*]")
        elif origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
            for a in args:
                walk(a, path)
        elif isinstance(tp, type) and issubclass(tp, BaseModel):
            for name, f in tp.model_fields.items():
                walk(f.annotation, f"{path}.{name}" if path else name)
        elif tp in (int, float):
            out.add(path)

    walk(model, prefix)
    return out


def test_every_numeric_field_of_the_spec_has_a_documented_range() -> None:
    documented = {r.field for r in spec_ranges.RANGES}
    assert numeric_fields(Spec) - {"version"} <= documented, numeric_fields(Spec) - documented
