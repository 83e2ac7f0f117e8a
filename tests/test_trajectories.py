"""Trajectories as data: the JSON and CSV forms, their errors (run and row named), strict
types, ``data_shape``, the certificate's record, and every built-in system certified from
logs alone (μ close to f, the certificate verifies, the true plant stays in the funnel)."""

from __future__ import annotations

import copy
import itertools
import warnings
from dataclasses import replace

import numpy as np
import pytest
from specs import system_spec

from certify.base.errors import ConvergenceWarning, SpecError
from certify.bounds.montecarlo import grid_points
from certify.control.systems import SYSTEMS
from certify.pipeline import certify
from certify.statement import attest
from certify.statement.keys import generate_private_key
from certify.statement.spec import parse_spec
from certify.statement.spec_data import data_shape
from certify.statement.spec_problem import DataShape
from certify.statement.spec_tables import parse_trajectory_csv, trajectory_csv


def runs_json(k: int = 3, L: int = 80, dt: float = 0.01) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for r in range(k):
        t = 1.0 + np.arange(L) * dt
        x = np.stack([2 * np.sin(t + r), 2 * np.cos(3 * t + r)], axis=1)
        x += 0.001 * rng.standard_normal(x.shape)
        u = 0.1 * rng.standard_normal((L, 2))
        out.append({"t": t.tolist(), "x": x.tolist(), "u": u.tolist()})
    return out


def spec_with(data: dict) -> dict:
    spec = system_spec("paper", 5, 0)
    spec["data"] = data
    spec["noise_std"] = 0.05
    return spec


def problems(spec: dict) -> list[tuple[str, str]]:
    with pytest.raises(SpecError) as e:
        parse_spec(spec)
    return [(p.field, p.message) for p in e.value.problems]


def test_json_trajectories_become_pairs_y_equals_xdot_minus_g_u():
    trajectories = runs_json()
    p = parse_spec(spec_with({"trajectories": trajectories}))
    rec = p.data.derivative
    assert rec is not None and rec.method == "savgol" and rec.runs == 3 and rec.rows == 240
    assert p.data.shape == DataShape("trajectories", 240, 2, 2)
    assert p.N == rec.points == len(p.data.x)
    # y + g u is the derivative of x (g = I here): 2 cos(t + r) and −6 sin(3t + r)
    run0 = np.asarray(trajectories[0]["x"])
    rows = [int(np.argmin(np.abs(run0 - x).sum(axis=1))) for x in p.data.x[: p.N // 3]]
    t = np.asarray(trajectories[0]["t"])[rows]
    u = np.asarray(trajectories[0]["u"])[rows]
    xdot = p.data.y[: len(rows)] + u
    np.testing.assert_allclose(xdot[:, 0], 2 * np.cos(t), atol=0.05)
    np.testing.assert_allclose(xdot[:, 1], -6 * np.sin(3 * t), atol=0.15)


def test_csv_and_json_give_the_identical_problem_in_any_row_order():
    trajectories = runs_json()
    labels = ["left", "b 2", "7"]
    text = trajectory_csv(trajectories, labels)
    lines = text.splitlines()
    # interleave the runs' rows: each run's rows stay in order, the runs are not contiguous
    by_run = [[ln for ln in lines[1:] if ln.startswith(f"{lab},")] for lab in labels]
    mixed = [lines[0], *itertools.chain.from_iterable(itertools.zip_longest(*by_run))]
    mixed_text = "\n".join(ln for ln in mixed if ln) + "\n"
    assert parse_trajectory_csv(mixed_text) == parse_trajectory_csv(text) == trajectories
    a = parse_spec(spec_with({"trajectories": trajectories}))
    b = parse_spec(spec_with({"csv": mixed_text}))
    np.testing.assert_array_equal(a.data.x, b.data.x)
    np.testing.assert_array_equal(a.data.y, b.data.y)
    assert a.data.derivative == b.data.derivative
    assert a.data.shape is not None and b.data.shape is not None
    assert replace(a.data.shape, encoding="csv") == b.data.shape
    # the digest is of what was sent: the two forms are different subjects
    assert attest.dataset_digest(a.data.source) == attest.dataset_digest(
        {"trajectories": trajectories}
    )
    assert attest.dataset_digest(b.data.source) == attest.dataset_digest({"csv": mixed_text})


def test_csv_file_through_data_file(tmp_path):
    import json

    from certify.statement.spec import load_spec_file

    trajectories = runs_json()
    (tmp_path / "log.csv").write_text(trajectory_csv(trajectories))
    spec = spec_with({"file": "log.csv", "derivative": {"method": "savgol", "window": 9}})
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    p = parse_spec(load_spec_file(tmp_path / "spec.json"))
    assert p.data.derivative is not None and p.data.derivative.window == (9, 9)


def with_run(trajectories: list[dict], i: int, **change) -> dict:
    out = copy.deepcopy(trajectories)
    out[i].update(change)
    return spec_with({"trajectories": out})


def test_json_errors_name_the_run_and_row():
    tr = runs_json()
    t = tr[2]["t"]
    dup = [*t[:17], t[16], *t[18:]]
    assert problems(with_run(tr, 2, t=dup))[0][0] == "data.trajectories[2].t"
    assert problems(with_run(tr, 2, t=dup))[0][1].startswith("row 17: ")
    assert "repeats" in problems(with_run(tr, 2, t=dup))[0][1]
    back = [*t[:17], t[15], *t[18:]]
    assert "row 17: " in problems(with_run(tr, 2, t=back))[0][1]
    assert "is before" in problems(with_run(tr, 2, t=back))[0][1]
    short = {k: tr[1][k][:5] for k in ("t", "x", "u")}
    field, msg = problems(with_run(tr, 1, **short))[0]
    assert field == "data.trajectories[1].t" and "has 5 samples" in msg
    ragged = copy.deepcopy(tr[0]["x"])
    ragged[3] = [*ragged[3], 0.0]
    field, msg = problems(with_run(tr, 0, x=ragged))[0]
    assert field == "data.trajectories[0].x" and msg.startswith("row 3: has 3 values")
    field, msg = problems(with_run(tr, 0, x=tr[0]["x"][:-1]))[0]
    assert field == "data.trajectories[0].x" and "79 rows, t has 80" in msg
    field, msg = problems(with_run(tr, 0, u=[r[:1] for r in tr[0]["u"]]))[0]
    assert field == "data.trajectories[0].u"
    uneven = [*t[:30], *(v + 0.003 for v in t[30:])]
    spec = with_run(tr, 2, t=uneven)
    spec["data"]["derivative"] = {"method": "savgol"}
    field, msg = problems(spec)[0]
    assert field == "data.trajectories[2].t" and msg.startswith("row 30: ") and "spline" in msg
    # every run's problem at once
    spec = with_run(tr, 0, t=dup)
    spec["data"]["trajectories"][2]["t"] = back
    assert [f for f, _ in problems(spec)] == ["data.trajectories[0].t", "data.trajectories[2].t"]


def test_system_inputs_must_match_g():
    spec = spec_with({"trajectories": runs_json()})
    spec["system"] = {"g": [[1.0, 0.0, 0.5], [0.0, 1.0, 0.5]]}  # m = 3, the runs log 2 inputs
    field, msg = problems(spec)[0]
    assert field == "data.trajectories[0].u" and "m = 3" in msg


def test_csv_errors_name_the_line_run_and_row():
    text = trajectory_csv(runs_json(), ["a", "b", "c"])
    lines = text.splitlines()
    line = 1 + 80 + 17 + 1  # run "b", row 17 is file line 99 (header is line 1)
    cells = lines[line - 1].split(",")
    cells[2] = "nan"
    bad = "\n".join([*lines[: line - 1], ",".join(cells), *lines[line:]])
    field, msg = problems(spec_with({"csv": bad}))[0]
    assert field == "data.csv" and msg.startswith(f"line {line} (run 'b', row 17, x): NaN")
    cells = lines[line - 1].split(",")
    cells[1] = lines[line - 2].split(",")[1]  # t repeats the previous row's
    dup = "\n".join([*lines[: line - 1], ",".join(cells), *lines[line:]])
    field, msg = problems(spec_with({"csv": dup}))[0]
    assert msg.startswith(f"line {line} (run 'b', row 17, t): ") and "repeats" in msg
    for text_, match in [
        ("run,t,x1,x2\nA,0,1,2\n", "missing: u"),
        ("run,t,x1,x2,u1,u2\n,0,1,2,0,0\n", "line 2 has an empty run label"),
        ("run,t,x1,x2,u1,u2\nA,0,1,zz,0,0\n", "line 2 column 4 is not a number"),
        ("run,t,t,x1,u1\nA,0,0,1,0\n", "appears twice"),
    ]:
        ((field, msg),) = problems(spec_with({"csv": text_}))
        assert field == "data.csv" and match in msg, msg
    short = "run,t,x1,x2,u1,u2\n" + "".join(f"r,{k / 10},0,0,0,0\n" for k in range(4))
    ((field, msg),) = problems(spec_with({"csv": short}))
    assert msg.startswith("run 'r' (t): has 4 samples")


@pytest.mark.parametrize(
    ("derivative", "where", "match"),
    [
        ({"method": "savgol", "window": True}, "data.derivative.window", "integer"),
        ({"method": "savgol", "window": "9"}, "data.derivative.window", "integer"),
        ({"method": "savgol", "window": 9.0}, "data.derivative.window", "integer"),
        ({"method": "savgol", "window": 8}, "data.derivative", "odd"),
        ({"method": "savgol", "window": 3, "polyorder": 3}, "data.derivative", "larger than"),
        ({"window": 9}, "data.derivative", '"method": "savgol"'),
        ({"lam": 1.0}, "data.derivative", '"method": "spline"'),
        ({"method": "spline", "lam": "1"}, "data.derivative.lam", "number"),
        ({"method": "spline", "lam": -1.0}, "data.derivative.lam", "greater"),
        ({"method": "fft"}, "data.derivative.method", "savgol"),
        ({"stride": 0}, "data.derivative.stride", "greater"),
        ({"stride": False}, "data.derivative.stride", "integer"),
    ],
)
def test_derivative_fields_are_strict(derivative, where, match):
    ((field, msg),) = problems(spec_with({"trajectories": runs_json(), "derivative": derivative}))
    assert field == where and match in msg, (field, msg)


def test_trajectory_numbers_are_not_coerced():
    tr = runs_json()
    tr[1]["t"][3] = "1.03"
    field, msg = problems(spec_with({"trajectories": tr}))[0]
    assert field == "data.trajectories[1].t[3]" and "number" in msg
    tr = runs_json()
    tr[0]["x"][2][1] = True
    assert problems(spec_with({"trajectories": tr}))[0][0] == "data.trajectories[0].x[2][1]"


def test_forms_do_not_mix_and_derivative_needs_trajectories():
    tr = runs_json()
    (field, msg), *_ = problems(spec_with({"trajectories": tr, "x": [[0.0, 0.0]]}))
    assert field == "data" and "trajectories" in msg
    spec = spec_with({"x": [[0.0, 0.0]], "y": [[0.0, 0.0]], "derivative": {"stride": 2}})
    assert "applies to trajectories" in problems(spec)[0][1]
    spec = spec_with({"csv": "x1,x2,y1,y2\n0,0,0,0\n", "derivative": {"stride": 2}})
    assert problems(spec)[0] == (
        "data.derivative",
        "applies to trajectories only; give data.trajectories or a CSV with columns "
        "run,t,x1..xn,u1..um, or remove data.derivative",
    )


def test_spline_method_and_its_record():
    tr = runs_json()
    p = parse_spec(spec_with({"trajectories": tr, "derivative": {"method": "spline"}}))
    rec = p.data.derivative
    assert rec is not None and rec.method == "spline" and rec.lam_source == "gcv"
    assert rec.points == rec.rows == 240 and rec.stride == 1  # the spline keeps every sample
    p = parse_spec(spec_with({"trajectories": tr, "derivative": {"method": "spline", "lam": 0.1}}))
    assert p.data.derivative is not None and p.data.derivative.lam == 0.1


def test_data_shape_of_every_form():
    tr = runs_json()
    assert data_shape({"trajectories": tr}) == DataShape("trajectories", 240, 2, 2)
    assert data_shape({"csv": trajectory_csv(tr)}) == DataShape("trajectories", 240, 2, 2, "csv")
    x = [[0.0, 1.0], [1.0, 2.0], [2.0, 0.0]]
    assert data_shape({"x": x, "y": x}) == DataShape("x_y", 3, 2, 0)
    assert data_shape({"x": x, "xdot": x, "u": [[0.0]] * 3}) == DataShape("x_xdot_u", 3, 2, 1)
    assert data_shape({"csv": "x1,y1\n0,1\n2,3\n"}) == DataShape("x_y", 2, 1, 0, "csv")
    with pytest.raises(SpecError) as e:
        data_shape({"trajectories": [{"t": [0.0, 0.0], "x": [[1.0], [2.0]], "u": [[0.0]] * 2}]})
    assert e.value.problems[0].field == "data.trajectories[0].t"
    with pytest.raises(SpecError) as e:
        data_shape({"trajectories": [{"t": ["0"], "x": [[1.0]], "u": [[0.0]]}]})
    assert e.value.problems[0].field == "data.trajectories[0].t[0]"
    # the shape of a full spec's data is the one parse_spec finds
    p = parse_spec(spec_with({"trajectories": tr}))
    assert p.data.shape == data_shape({"trajectories": tr})
    assert parse_spec(system_spec("paper", 7)).data.shape == DataShape("x_y", 7, 2, 0)


# --------------------------------------------------------------------------------------------
# Every built-in system from logs alone


#: Logged runs per system (fewer for the slow-to-leave, well-covered stable systems).
RUNS = {"paper": 16, "duffing_redundant": 8, "coupled3": 10}


@pytest.fixture(scope="module")
def key():
    return generate_private_key()


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_every_system_certified_from_logs_alone(name, key):
    s = SYSTEMS[name]
    logs = s.log_runs(RUNS[name], seed=1)
    probe = parse_spec(s.trajectory_spec(logs, noise_std=1.0))
    assert probe.data.derivative is not None
    noise = max(probe.data.derivative.derivative_error_std or ())
    spec = s.trajectory_spec(
        logs,
        noise_std=noise,
        bound={"beta": [3.0] * s.n},
        montecarlo={"realizations": 1000, "grid": [15] * s.n, "seed": 0, "domain": "grid"},
        validation={"starts": 6, "seed": 2},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = certify(spec, signer=key, truth=s.f)
    # the learned mean is close to the true drift over X (relative RMS error on a grid)
    G = grid_points(s.state, (21,) * s.n)
    mu, _ = result.model.mean_std(G)
    F = s.f(G)
    rel = np.sqrt(((mu - F) ** 2).mean(axis=0)) / np.sqrt((F**2).mean(axis=0))
    assert np.all(rel < 0.15), rel
    # the certificate verifies and records how ẋ was estimated from the logs
    assert result.envelope is not None
    verified = attest.verify_envelope(result.envelope, key.public_key())
    pred = verified.statement["predicate"]
    data = pred["data"]
    assert data["form"] == "trajectories" and data["runs"] == len(logs)
    assert data["rows"] == sum(len(r.t) for r in logs) and data["points"] == result.problem.N
    assert data["derivative"]["method"] == "savgol" and data["derivative"]["polyorder"] == 2
    assert sum(d["rows"] for d in data["dropped"]) == data["rows"] - data["points"]
    subject = verified.statement["subject"][0]["digest"]["sha256"]
    assert subject == attest.dataset_digest({"trajectories": [r.to_json() for r in logs]})
    # the true plant stays in the funnel and reaches X_b from random starts in X_a
    truth = pred["validation"]["plants"]["truth"]
    assert truth["funnel_violations"] == 0
    assert truth["reached_by_reach_time"] == truth["trajectories"] >= 6


def test_report_data_section_shows_the_derivative_method():
    from certify.report.sections import data_section
    from certify.statement.certificate import data_record_section

    p = parse_spec(spec_with({"trajectories": runs_json()}))
    record = data_record_section(p)
    assert record is not None
    pred = {"data": record.to_json()}
    html = data_section({"subject": []}, pred)
    import re

    assert re.search(r"Savitzky–Golay, window \d+, \d+ \(plug-in\), polynomial order 2", html)
    assert "sample period 0.01 s" in html
    assert "trimmed:" in html and "rows: stride: one derivative kept per" in html
    assert "trajectories" in html
    pairs = data_record_section(parse_spec(system_spec("paper", 7)))
    assert pairs is not None and pairs.to_json() == {"form": "x_y", "rows": 7, "points": 7}


def test_demo_trajectories_end_to_end(tmp_path):
    """`certify demo --trajectories`: the CSV and the spec naming it, a certificate that
    verifies, a summary that says where they are."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).parent / "certify")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env["CERTIFY_DATA_DIR"] = str(tmp_path / "data")
    out = tmp_path / "demo"
    args = ["demo", "--trajectories", "--runs", "8", "--realizations", "2000", "--json"]
    r = subprocess.run(
        [exe, *args, "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    csv_path, spec_path = out / "trajectories.csv", out / "spec.json"
    assert str(csv_path) in summary["files"] and str(spec_path) in summary["files"]
    assert f"log                {csv_path}" in r.stderr
    spec = json.loads(spec_path.read_text())
    assert spec["data"]["file"] == "trajectories.csv"
    header = csv_path.read_text().splitlines()[0]
    assert header == "run,t,x1,x2,u1,u2"
    assert summary["data"]["form"] == "trajectories" and summary["data"]["runs"] == 8
    assert summary["validation"]["funnel_violations"] == 0
    v = subprocess.run(
        [exe, "verify", str(out / "certificate.dsse.json"), "--key", str(out / "public-key.pem")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert v.returncode == 0, v.stderr
    statement = json.loads((out / "statement.json").read_text())
    assert statement["subject"][0]["digest"]["sha256"] == attest.dataset_digest(
        {"csv": csv_path.read_text(), "derivative": spec["data"]["derivative"]}
    )


def test_the_point_limit_names_the_trajectories():
    from certify.statement.spec import Limits

    with pytest.raises(SpecError) as e:
        parse_spec(spec_with({"trajectories": runs_json()}), Limits(max_points=3))
    (problem,) = e.value.problems
    assert problem.field == "data.trajectories" and "data.derivative.stride" in problem.message
