"""End to end: `certify run --min-probability` as a CI gate, in a subprocess (issue 13)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from specs import paper_spec

EXE = str(Path(sys.executable).with_name("certify"))


def gate_spec(beta: float) -> dict:
    """The case study on 30 points: P(E(β)) ≈ 0.998, 0.90, 0.50 at β = 4.3, 3.39, 2.7."""
    return paper_spec(30, 3, beta=beta, mc_seed=1, starts=1)


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, str]:
    out = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("CERTIFY_") and k != "GITHUB_ACTIONS"
    }
    out["CERTIFY_DATA_DIR"] = str(tmp_path_factory.mktemp("certify-data"))
    return out


@pytest.fixture(scope="module")
def keypair(tmp_path_factory, env) -> tuple[str, str]:
    d = tmp_path_factory.mktemp("keys")
    r = subprocess.run(
        [EXE, "keygen", "--out", str(d / "k.pem")], capture_output=True, text=True, env=env
    )
    assert r.returncode == 0, r.stderr
    return str(d / "k.pem"), str(d / "k.pub.pem")


def certify_gate(tmp: Path, env: dict, key: str, beta: float, gate: str) -> tuple[int, dict, Path]:
    spec = tmp / f"spec-{beta}.json"
    spec.write_text(json.dumps(gate_spec(beta)))
    out = tmp / f"out-{beta}"
    cmd = [EXE, "run", str(spec), "--out", str(out), "--key", key, "--min-probability", gate]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode in (0, 1), r.stderr
    assert (out / "certificate.dsse.json").exists(), "the certificate is written whatever the gate"
    statement = json.loads((out / "statement.json").read_text())
    return r.returncode, statement, out


@pytest.mark.parametrize(
    "beta,decision,early",
    [(4.3, "pass", True), (2.7, "fail", True), (3.39, "undecided", False)],
)
def test_run_gate_exit_code_certificate_and_verify(tmp_path, env, keypair, beta, decision, early):
    code, statement, out = certify_gate(tmp_path, env, keypair[0], beta, "0.9")
    pb = statement["predicate"]["probabilistic_bound"]
    assert pb["decision"] == decision
    assert code == (0 if decision == "pass" else 1)
    assert (pb["realizations"] < 2000) is early and pb["max_realizations"] == 2000
    assert "confidence sequence:" in pb["method"] and pb["domain"] == "box"
    assert pb["stopping_rule"]["min_probability"] == 0.9
    assert pb["sampler"]["realizations"] == pb["realizations"]
    assert "stopping time" in statement["predicate"]["guarantee"]
    lo, hi = pb["interval"]
    assert (lo >= 0.9) if decision == "pass" else (hi < 0.9 if decision == "fail" else lo < 0.9)
    cert = str(out / "certificate.dsse.json")
    r = subprocess.run(
        [EXE, "verify", cert, "--key", keypair[1], "--min-probability", "0.9", "--json"],
        capture_output=True,
        text=True,
        env=env,
    )
    doc = json.loads(r.stdout)
    assert doc["valid"] is True  # the signature verifies in every case
    assert r.returncode == code and doc["exit_code"] == code
    if decision != "pass":
        assert f"decided '{decision}'" in r.stderr
    plain = subprocess.run(
        [EXE, "verify", cert, "--key", keypair[1]], capture_output=True, text=True, env=env
    )
    assert plain.returncode == 0 and f"decision    {decision}" in plain.stdout


def test_min_probability_with_probability_mode_is_bad_input(tmp_path, env, keypair):
    spec = gate_spec(3.0)
    spec["bound"] = {"probability": 0.9}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    r = subprocess.run(
        [EXE, "run", str(path), "--out", str(tmp_path / "o"), "--min-probability", "0.9"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 2
    assert "montecarlo.stop" in r.stderr and "bound.probability" in r.stderr
