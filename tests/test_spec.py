"""Every validation rule of the contract rejects bad input and names the field and the fix."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from certify.base.errors import ArgumentError, SpecError
from certify.config import Settings
from certify.statement.spec import Limits, load_spec_file, parse_spec
from certify.statement.spec_problem import BandBound, BetaBound, ProbabilityBound


def base() -> dict:
    return {
        "version": 1,
        "data": {
            "x": [[0.0, 0.0], [1.0, 1.0], [-1.0, 2.0]],
            "y": [[0.0, 0.0], [1.0, 1.0], [2.0, 1.0]],
        },
        "noise_std": 0.01,
        "sets": {
            "state": [[-5, 5], [-5, 5]],
            "initial": [[-3, -2], [-3, -2]],
            "target": [[1, 3], [1, 3]],
        },
        "bound": {"band": [0.04, 0.04]},
    }


def with_(path: str, value, spec=None) -> dict:
    spec = copy.deepcopy(spec or base())
    *parents, last = path.split(".")
    node = spec
    for p in parents:
        node = node.setdefault(p, {})
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return spec


DELETE = object()


def fields_of(spec, limits=None) -> list[str]:
    with pytest.raises(SpecError) as e:
        parse_spec(spec, limits)
    for p in e.value.problems:
        assert p.message, p
    return [p.field for p in e.value.problems]


def test_valid_spec_defaults():
    p = parse_spec(base())
    assert p.n == 2 and p.m == 2 and p.N == 3
    assert p.montecarlo.grid == (101, 101)
    np.testing.assert_array_equal(p.system.g, np.eye(2))
    assert p.bound == BandBound((0.04, 0.04)) and p.bound.mode == "band"
    assert 0 < p.montecarlo.confidence < 1 and p.montecarlo.realizations > 0
    assert p.rkhs is None and p.gp.hyperparameters is None


@pytest.mark.parametrize(
    ("bound", "expected"),
    [
        ({"beta": [2.0, 3.0]}, BetaBound((2.0, 3.0))),
        ({"band": [0.1, 0.2]}, BandBound((0.1, 0.2))),
        ({"probability": 0.9}, ProbabilityBound(0.9)),
    ],
)
def test_bound_is_a_tagged_union(bound, expected):
    p = parse_spec(with_("bound", bound))
    assert p.bound == expected and type(p.bound) is type(expected)
    assert p.bound.mode == next(iter(bound))


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("sets.initial", [[-2, -3], [-3, -2]], "sets.initial[0]"),  # the paper's typo
        ("sets.target", [[1, 3], [3, 3]], "sets.target[1]"),
        ("sets.initial", [[-6, -2], [-3, -2]], "sets.initial[0]"),  # X_a ⊄ X
        ("sets.target", [[1, 3], [1, 7]], "sets.target[1]"),  # X_b ⊄ X
        ("sets.state", [[-5, 5]], "sets.state"),
        ("noise_std", float("nan"), "noise_std"),
        ("noise_std", float("inf"), "noise_std"),
        ("noise_std", 0.0, "noise_std"),
        ("noise_std", DELETE, "noise_std"),
        ("version", 2, "version"),
        ("version", True, "version"),  # issue 23: True == 1 in Python, not in the contract
        ("version", 1.0, "version"),
        ("version", "1", "version"),
        ("montecarlo.confidence", 5e-324, "montecarlo.confidence"),  # issue 23: the 0.5 floor
        ("montecarlo.confidence", 0.4999999, "montecarlo.confidence"),
        ("montecarlo.confidence", 1.0, "montecarlo.confidence"),
        ("montecarlo.confidence", 0.0, "montecarlo.confidence"),
        ("montecarlo.realizations", 0, "montecarlo.realizations"),
        ("montecarlo.realizations", -5, "montecarlo.realizations"),
        ("montecarlo.grid", [101], "montecarlo.grid"),
        ("montecarlo.grid", [1, 5], "montecarlo.grid[0]"),
        ("montecarlo.seed", -1, "montecarlo.seed"),
        ("gp.restarts", -1, "gp.restarts"),
        (
            "gp.hyperparameters",
            [{"signal_std": 1.0, "lengthscales": [1.0, 1.0]}],
            "gp.hyperparameters",
        ),
        (
            "gp.hyperparameters",
            [
                {"signal_std": 1.0, "lengthscales": [1.0]},
                {"signal_std": 1.0, "lengthscales": [1.0, 2.0]},
            ],
            "gp.hyperparameters[0].lengthscales",
        ),
        (
            "gp.hyperparameters",
            [
                {"signal_std": -1.0, "lengthscales": [1.0, 1]},
                {"signal_std": 1.0, "lengthscales": [1.0, 2.0]},
            ],
            "gp.hyperparameters[0].signal_std",
        ),
        ("bound", {"band": [0.04, 0.04], "beta": [2.0, 2.0]}, "bound"),
        ("bound", {}, "bound"),
        ("bound", {"band": [0.04]}, "bound.band"),
        ("bound", {"beta": [2.0, -1.0]}, "bound.beta[1]"),
        ("bound", {"probability": 1.5}, "bound.probability"),
        ("system.g", [[1, 0], [1, 0]], "system.g"),  # g gᵀ singular
        ("system.g", [[1, 0, 0]], "system.g"),  # wrong number of rows
        ("rkhs", {"lipschitz": [1.0]}, "rkhs.lipschitz"),
        ("rkhs", {"lipschitz": [1.0, 0.0]}, "rkhs.lipschitz[1]"),
        ("funnel.decay", [0.5], "funnel.decay"),
        ("funnel.decay", [0.5, -0.5], "funnel.decay[1]"),
        ("funnel.rho_inf_fraction", 1.0, "funnel.rho_inf_fraction"),
        ("funnel.eta", [2.0, 3.0], "funnel.eta[1]"),  # on the face of X_b, not interior
        ("funnel.eta", [0.0, 2.0], "funnel.eta[0]"),
        ("data.y", [[0.0, 0.0], [1.0, 1.0]], "data.y"),
        ("data.y", [[0.0, 0.0], [1.0, 1.0], [2.0]], "data.y"),
        ("data.x", [[0.0, float("nan")], [1.0, 1.0], [2.0, 1.0]], "data.x[0][1]"),
        ("data.y", DELETE, "data"),
        ("typo_field", 1, "typo_field"),
        ("noise_std", True, "noise_std"),  # a boolean is not a number
        ("montecarlo.seed", 2**53, "montecarlo.seed"),  # would not survive canonical JSON
        ("validation.seed", 2**60, "validation.seed"),
        ("gp.seed", -3, "gp.seed"),
        ("validation.starts", 10**9, "validation.starts"),
        ("data.xdot", [[0.0, 0.0]] * 3, "data"),  # y and xdot together
    ],
)
def test_rule_names_field(path, value, field):
    fields = fields_of(with_(path, value))
    assert field in fields, fields


def test_version_and_confidence_messages_name_the_field_and_the_range():
    with pytest.raises(SpecError, match=r"version: must be the integer 1, not bool True") as e:
        parse_spec(with_("version", True))
    assert [p.field for p in e.value.problems] == ["version"]
    with pytest.raises(SpecError, match=r"version: must be the integer 1, not float 1\.0"):
        parse_spec(with_("version", 1.0))
    floor = r"montecarlo\.confidence: 4\.94066e-324 is outside .*\[0\.5, 1\)"
    with pytest.raises(SpecError, match=floor):
        parse_spec(with_("montecarlo.confidence", 5e-324))
    assert parse_spec(with_("montecarlo.confidence", 0.5)).montecarlo.confidence == 0.5


def test_reversed_interval_is_never_swapped():
    with pytest.raises(SpecError, match=r"never swapped"):
        parse_spec(with_("sets.initial", [[-2, -3], [-3, -2]]))


def test_singular_g_message_says_fix():
    with pytest.raises(SpecError, match="full row rank"):
        parse_spec(with_("system.g", [[1, 2], [2, 4]]))


def test_limits_are_settings(monkeypatch):
    """Limits are a plain value the shells build from their settings (env CERTIFY_MAX_*)."""
    assert "data.x" in fields_of(base(), Limits(max_points=2))
    assert "montecarlo.realizations" in fields_of(
        with_("montecarlo.realizations", 1000), Limits(max_realizations=999)
    )
    assert "montecarlo.grid" in fields_of(base(), Limits(max_grid_points=10_000))
    assert "data.x" in fields_of(base(), Limits(max_dimension=1))
    monkeypatch.setenv("CERTIFY_MAX_POINTS", "2")
    assert Limits().max_points == 20_000  # the library reads no environment
    parse_spec(base())
    assert Settings().limits() == Limits(max_points=2)
    assert "data.x" in fields_of(base(), Settings().limits())


def test_every_limit_names_its_field_and_setting():
    spec = with_(
        "gp.restarts", 9, with_("validation.starts", 9, with_("system.g", [[1, 0, 0], [0, 1, 0]]))
    )
    spec = with_("montecarlo.grid", [4, 4], spec)
    tight = Limits(
        max_points=2,
        max_dimension=1,
        max_inputs=2,
        max_realizations=10,
        max_grid_points=15,
        max_restarts=8,
        max_validation_starts=8,
    )
    with pytest.raises(SpecError) as e:
        parse_spec(spec, tight)
    got = {(p.field, p.message.rsplit("CERTIFY_", 1)[-1].rstrip(")")) for p in e.value.problems}
    assert got == {
        ("data.x", "MAX_DIMENSION"),
        ("data.x", "MAX_POINTS"),
        ("system.g", "MAX_INPUTS"),
        ("gp.restarts", "MAX_RESTARTS"),
        ("montecarlo.grid", "MAX_GRID_POINTS"),
        ("montecarlo.realizations", "MAX_REALIZATIONS"),
        ("validation.starts", "MAX_VALIDATION_STARTS"),
    }


def test_limits_refuse_nonsense():
    with pytest.raises(ArgumentError, match="max_points"):
        Limits(max_points=0)


def test_xdot_u_form_gives_y():
    g = [[1.0, 0.0, 1.0], [0.0, 2.0, 0.0]]
    x = [[0.0, 0.0], [1.0, 1.0]]
    u = [[1.0, 2.0, 3.0], [0.5, 0.0, -1.0]]
    xdot = [[5.0, 6.0], [1.0, 1.0]]
    p = parse_spec(with_("data", {"x": x, "xdot": xdot, "u": u}, with_("system.g", g)))
    np.testing.assert_allclose(p.data.y, np.array(xdot) - np.array(u) @ np.array(g).T)
    assert "data.u" in fields_of(
        with_("data", {"x": x, "xdot": xdot, "u": [[1.0, 2.0]] * 2}, with_("system.g", g))
    )


def test_csv_data_equals_arrays(tmp_path):
    text = "x1,x2,y1,y2\n0,0,0,0\n1,1,1,1\n-1,2,2,1\n"
    a, b = parse_spec(base()), parse_spec(with_("data", {"csv": text}))
    np.testing.assert_array_equal(a.data.x, b.data.x)
    np.testing.assert_array_equal(a.data.y, b.data.y)
    (tmp_path / "d.csv").write_text(text)
    spec = with_("data", {"file": "d.csv"})
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    c = parse_spec(load_spec_file(tmp_path / "spec.json"))
    np.testing.assert_array_equal(a.data.y, c.data.y)


def test_csv_with_a_utf8_byte_order_mark_reads_as_without(tmp_path):
    # issue 23: the BOM was read as part of "x1" and the header refused as if misnamed
    import codecs

    from certify.sdk.core import load_data

    text = "x1,x2,y1,y2\n0,0,0,0\n1,1,1,1\n-1,2,2,1\n"
    plain = parse_spec(with_("data", {"csv": text}))
    (tmp_path / "d.csv").write_bytes(codecs.BOM_UTF8 + text.encode())
    (tmp_path / "spec.json").write_text(json.dumps(with_("data", {"file": "d.csv"})))
    loaded = load_spec_file(tmp_path / "spec.json")
    assert loaded["data"] == {"csv": text}  # the file's BOM is dropped as it is read
    inline = parse_spec(with_("data", {"csv": "\ufeff" + text}))  # a BOM inside JSON text
    via_sdk = parse_spec(with_("data", load_data(tmp_path / "d.csv")))
    for other in (parse_spec(loaded), inline, via_sdk):
        np.testing.assert_array_equal(plain.data.x, other.data.x)
        np.testing.assert_array_equal(plain.data.y, other.data.y)
    # a spec file saved with a BOM reads too
    (tmp_path / "bom.json").write_bytes(codecs.BOM_UTF8 + json.dumps(base()).encode())
    assert parse_spec(load_spec_file(tmp_path / "bom.json")).N == plain.N


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("x1,x2,z1,y2\n0,0,0,0\n", "column 3"),
        ("x1,x2,y1,y2\n0,0,0\n", "line 2"),
        ("x1,x2,y1,y2\n0,0,a,0\n", "line 2 column 3"),
        ("x1,x2,y1,y2\n0,0,nan,0\n", "line 2 column 3 is NaN"),
        ("x1,x2,y1,y2\n0,0,\x00,0\n", "line 2 column 3 is not a number"),
        ("x1,x2,y1,y2\n0,0,0,0\n0,0,0," + "1" * 200_000 + "\n", "line 3 is not valid CSV"),
    ],
)
def test_csv_errors_name_line(text, match):
    with pytest.raises(SpecError, match=match) as e:
        parse_spec(with_("data", {"csv": text}))
    assert e.value.problems[0].field == "data.csv"


def test_yaml_spec(tmp_path):
    import yaml

    (tmp_path / "s.yaml").write_text(yaml.safe_dump(base()))
    assert parse_spec(load_spec_file(tmp_path / "s.yaml")).N == 3


def test_bad_spec_file_is_spec_error(tmp_path):
    (tmp_path / "s.json").write_text("{not json")
    with pytest.raises(SpecError, match="not valid JSON"):
        load_spec_file(tmp_path / "s.json")
    with pytest.raises(SpecError):
        load_spec_file(tmp_path / "missing.json")


def test_csv_columns_in_any_order_but_numbered_exactly():
    text = "x1,x2,y1,y2\n0,0,0,0\n1,1,1,1\n-1,2,2,1\n"
    swapped = "y2,x2,y1,x1\n0,0,0,0\n1,1,1,1\n1,2,2,-1\n"
    a = parse_spec(with_("data", {"csv": text}))
    b = parse_spec(with_("data", {"csv": swapped}))
    np.testing.assert_array_equal(a.data.x, b.data.x)
    np.testing.assert_array_equal(a.data.y, b.data.y)
    for bad in ("x1,x3,y1,y2\n0,0,0,0\n", "x1,x1,y1,y2\n0,0,0,0\n", "x1,x2,y1,y2,u1\n0,0,0,0,0\n"):
        with pytest.raises(SpecError) as e:
            parse_spec(with_("data", {"csv": bad}))
        assert e.value.problems[0].field == "data.csv"


def test_limit_messages_name_the_setting():
    with pytest.raises(SpecError, match="CERTIFY_MAX_REALIZATIONS"):
        parse_spec(with_("montecarlo.realizations", 1000), Limits(max_realizations=999))
    with pytest.raises(SpecError, match="CERTIFY_MAX_POINTS"):
        parse_spec(base(), Limits(max_points=2))
