"""The composite GitHub Action (``action.yml``, issue 25): linted against the Actions metadata
schema that check-jsonschema vendors (SchemaStore's github-action.json) and against the rules
of GitHub's metadata syntax that a schema cannot express, and its ``certify run`` step run by
bash as a runner would run it."""

from __future__ import annotations

import copy
import importlib.resources
import json
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml
from specs import paper_spec

ROOT = Path(__file__).resolve().parent.parent
ACTION = ROOT / "action.yml"
EXPRESSION = re.compile(r"\$\{\{\s*(.*?)\s*\}\}")


@pytest.fixture(scope="module")
def action() -> dict[str, Any]:
    doc = yaml.safe_load(ACTION.read_text(encoding="utf-8"))
    assert isinstance(doc, dict)
    return doc


@pytest.fixture(scope="module")
def schema() -> dict[str, Any]:
    vendor = importlib.resources.files("check_jsonschema.builtin_schemas.vendor")
    return json.loads((vendor / "github-actions.json").read_text(encoding="utf-8"))


def schema_errors(schema: dict[str, Any], doc: Any) -> list[str]:
    validator = jsonschema.Draft7Validator(schema)
    return [e.message for e in validator.iter_errors(doc)]


def test_check_jsonschema_lints_the_action() -> None:
    """The linter itself, as a developer runs it."""
    cmd = [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.github-actions"]
    r = subprocess.run([*cmd, str(ACTION)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_schema_has_teeth(action, schema) -> None:
    """The same schema in process: the action passes, and each broken copy fails."""
    assert schema_errors(schema, action) == []
    no_shell = copy.deepcopy(action)
    del next(s for s in no_shell["runs"]["steps"] if "run" in s)["shell"]
    not_composite = copy.deepcopy(action)
    not_composite["runs"]["using"] = "compost"
    no_name = {k: v for k, v in action.items() if k != "name"}
    for broken in (no_shell, not_composite, no_name):
        assert schema_errors(schema, broken), broken


def test_metadata_rules(action) -> None:
    """GitHub's metadata syntax for a composite action, rule by rule."""
    for key in ("name", "description", "runs"):
        assert isinstance(action.get(key), str | dict) and action[key], key
    runs = action["runs"]
    assert runs["using"] == "composite" and runs["steps"]
    ids = [s["id"] for s in runs["steps"] if "id" in s]
    assert len(ids) == len(set(ids))
    declared = set(action["inputs"])
    for name, spec in action["inputs"].items():
        assert spec.get("description"), f"input {name} has no description"
        if not spec.get("required"):
            assert "default" in spec, f"optional input {name} has no default"
    for step in runs["steps"]:
        assert ("run" in step) != ("uses" in step), step.get("name")
        if "run" in step:
            assert step.get("shell"), f"step {step.get('name')!r} runs without a shell"
            assert "${{" not in step["run"], "inputs reach scripts through env, never inlined"
    for value in action.get("outputs", {}).values():
        assert EXPRESSION.fullmatch(value["value"]) and value.get("description")
    # every ${{ inputs.x }} and ${{ steps.y }} names a declared input and an existing step
    for expr in EXPRESSION.findall(ACTION.read_text(encoding="utf-8")):
        for kind, name in re.findall(r"\b(inputs|steps)\.([A-Za-z0-9_-]+)", expr):
            assert name in (declared if kind == "inputs" else ids), f"{kind}.{name} undeclared"


def test_it_installs_from_the_lock_runs_with_junit_and_uploads(action) -> None:
    steps = action["runs"]["steps"]
    scripts = "\n".join(s.get("run", "") for s in steps)
    assert "--require-hashes" in scripts and "requirements.lock" in scripts
    run = next(s for s in steps if s.get("id") == "run")
    assert "certify" in run["run"] and "--junit" in run["run"]
    assert set(run["env"].values()) >= {
        "${{ inputs.spec }}",
        "${{ inputs.min-probability }}",
        "${{ inputs.key }}",
        "${{ inputs.out-dir }}",
    }
    (upload,) = [s for s in steps if str(s.get("uses", "")).startswith("actions/upload-artifact")]
    assert upload["uses"] == "actions/upload-artifact@v4"
    assert upload["if"] == "${{ always() }}"  # the certificate of a failed gate is uploaded too
    paths = upload["with"]["path"]
    for name in ("certificate.dsse.json", "report.html", "junit.xml"):
        assert name in paths
    for step in steps:
        if "run" in step:  # bash can parse every script
            r = subprocess.run(["bash", "-n"], input=step["run"], capture_output=True, text=True)
            assert r.returncode == 0, r.stderr


def _substitute(value: str, inputs: dict[str, str]) -> str:
    def one(m: re.Match[str]) -> str:
        kind, _, name = m.group(1).partition(".")
        assert kind == "inputs", m.group(0)
        return inputs[name]

    return EXPRESSION.sub(one, value)


@pytest.mark.slow
def test_the_run_step_gates_like_certify_run(action, tmp_path) -> None:
    """The ``certify run`` step's script under bash, its env from the inputs as the runner fills
    it: a spec whose sequential test fails (P(E(β)) ≈ 0.5 at β = 2.7, gate 0.9) exits 1 and
    leaves the certificate, the report and a JUnit file whose probability case failed."""
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(paper_spec(30, 3, beta=2.7, mc_seed=1, starts=1)))
    key = tmp_path / "k.pem"
    from certify.statement.keys import generate_private_key, write_keypair

    write_keypair(key, generate_private_key())
    defaults = {k: str(v.get("default", "")) for k, v in action["inputs"].items()}
    inputs = {**defaults, "spec": str(spec), "min-probability": "0.9", "key": str(key),
              "out-dir": str(tmp_path / "out")}  # fmt: skip
    step = next(s for s in action["runs"]["steps"] if s.get("id") == "run")
    outputs, summary = tmp_path / "github_output", tmp_path / "summary.md"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env.update({k: _substitute(v, inputs) for k, v in step["env"].items()})
    env.update(
        PATH=f"{Path(sys.executable).parent}:{env['PATH']}",
        GITHUB_OUTPUT=str(outputs),
        GITHUB_STEP_SUMMARY=str(summary),
        CERTIFY_DATA_DIR=str(tmp_path / "data"),
    )
    r = subprocess.run(["bash", "-e", "-c", step["run"]], env=env, capture_output=True,
                       text=True, cwd=tmp_path, timeout=600)  # fmt: skip
    assert r.returncode == 1, r.stderr
    assert "decided 'fail'" in r.stderr
    out = tmp_path / "out"
    for name in ("certificate.dsse.json", "statement.json", "report.html", "junit.xml"):
        assert (out / name).is_file(), name
    written = dict(line.split("=", 1) for line in outputs.read_text().splitlines())
    assert written == {"certificate": f"{out}/certificate.dsse.json", "junit": f"{out}/junit.xml"}
    suite = ET.parse(out / "junit.xml").getroot().find("testsuite")
    assert suite is not None and suite.get("name") == "certify run"
    failed = [c.get("name") for c in suite.iter("testcase") if c.find("failure") is not None]
    assert failed == ["probability"] and suite.get("failures") == "1"
    assert "certify run: FAILED" in summary.read_text(encoding="utf-8")
