"""The real `certify` executable in a subprocess: stdout JSON, stderr messages, exit codes."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from specs import cli_spec

EXE = shutil.which("certify", path=str(Path(sys.executable).parent)) or "certify"


@pytest.fixture(scope="module", autouse=True)
def isolated_env(tmp_path_factory):
    """No CERTIFY_* or GITHUB_ACTIONS of the caller leaks in; dev keys live in a tmp dir."""
    global ENV
    ENV = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("CERTIFY_") and k != "GITHUB_ACTIONS"
    }
    ENV["CERTIFY_DATA_DIR"] = str(tmp_path_factory.mktemp("certify-data"))
    yield


ENV: dict[str, str] = {}


def run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full = {**ENV, **(env or {})}
    return subprocess.run([EXE, *args], capture_output=True, text=True, env=full, timeout=300)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    (d / "spec.json").write_text(json.dumps(cli_spec()))
    return d


@pytest.fixture(scope="module")
def keypair(workdir) -> tuple[Path, Path]:
    r = run("keygen", "--out", str(workdir / "k.pem"), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert oct(os.stat(info["private_key"]).st_mode & 0o777) == "0o600"
    return Path(info["private_key"]), Path(info["public_key"])


@pytest.fixture(scope="module")
def certified(workdir, keypair) -> Path:
    out = workdir / "out"
    r = run(
        "run", str(workdir / "spec.json"), "--out", str(out), "--key", str(keypair[0]), "--json"
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    pred = doc["statement"]["predicate"]
    for section in (
        "gp",
        "probabilistic_bound",
        "deterministic_bound",
        "controller",
        "model",
        "validation",
    ):
        assert section in pred
    assert (out / "certificate.dsse.json").exists() and (out / "statement.json").exists()
    return out


def test_run_writes_certificate_and_statement(certified):
    st = json.loads((certified / "statement.json").read_text())
    env = json.loads((certified / "certificate.dsse.json").read_text())
    assert json.loads(base64.b64decode(env["payload"])) == st
    assert st["predicate"]["probabilistic_bound"]["realizations"] == 2000


def test_keygen_refuses_to_overwrite(keypair):
    r = run("keygen", "--out", str(keypair[0]))
    assert r.returncode == 2 and "error" in r.stderr


def test_verify_ok_and_threshold(certified, keypair):
    cert = str(certified / "certificate.dsse.json")
    r = run("verify", cert, "--key", str(keypair[1]))
    assert r.returncode == 0, r.stderr
    for word in ("probability", "confidence", "grid", "reach time", "event"):
        assert word in r.stdout
    r = run("verify", cert, "--key", str(keypair[1]), "--json")
    doc = json.loads(r.stdout)
    assert doc["valid"] is True and doc["meets_min_probability"] is True
    lo = doc["statement"]["predicate"]["probabilistic_bound"]["interval"][0]
    assert (
        run("verify", cert, "--key", str(keypair[1]), "--min-probability", str(lo)).returncode == 0
    )
    r = run(
        "verify",
        cert,
        "--key",
        str(keypair[1]),
        "--min-probability",
        str(min(lo + 1e-3, 1.0)),
        "--json",
    )
    assert r.returncode == 1
    assert json.loads(r.stdout)["exit_code"] == 1 and "below" in r.stderr


def test_verify_gate_includes_the_confidence(certified, keypair, workdir):
    # issue 23: a validly signed certificate whose interval holds with probability 5e-324
    # passed --min-probability; the gate now needs confidence >= --min-confidence (0.5)
    from certify.statement import attest
    from certify.statement.keys import load_private_key

    env = json.loads((certified / "certificate.dsse.json").read_text())
    st = json.loads(base64.b64decode(env["payload"]))
    lo = st["predicate"]["probabilistic_bound"]["interval"][0]
    st["predicate"]["probabilistic_bound"]["confidence"] = 5e-324
    weak = workdir / "weak.json"
    weak.write_text(json.dumps(attest.sign_statement(st, load_private_key(keypair[0]))))
    key = ("--key", str(keypair[1]))
    r = run("verify", str(weak), *key, "--min-probability", str(lo), "--json")
    assert r.returncode == 1, r.stderr
    assert "confidence 4.94065645841e-324 is below --min-confidence 0.5" in r.stderr
    doc = json.loads(r.stdout)
    # the lower bound meets the threshold; the confidence check fails the gate
    assert doc["valid"] is True and doc["meets_min_probability"] is True
    assert doc["verdict"] == "FAILED" and doc["exit_code"] == 1
    assert {c["name"]: c["status"] for c in doc["checks"]}["confidence"] == "failed"
    assert run("verify", str(weak), *key).returncode == 0  # no gate: the signature is good
    good = str(certified / "certificate.dsse.json")
    conf = json.loads(base64.b64decode(env["payload"]))["predicate"]["probabilistic_bound"]
    assert run("verify", good, *key, "--min-confidence", str(conf["confidence"])).returncode == 0
    r = run("verify", good, *key, "--min-confidence", str(min(1.0, conf["confidence"] + 1e-12)))
    assert r.returncode == 1 and "--min-confidence" in r.stderr


def test_verify_bad_signature_exit_3(certified, keypair, workdir):
    env = json.loads((certified / "certificate.dsse.json").read_text())
    st = json.loads(base64.b64decode(env["payload"]))
    st["predicate"]["probabilistic_bound"]["interval"][0] = 0.999999
    env["payload"] = base64.b64encode(json.dumps(st).encode()).decode()
    bad = workdir / "tampered.json"
    bad.write_text(json.dumps(env))
    r = run("verify", str(bad), "--key", str(keypair[1]))
    assert r.returncode == 3 and "error" in r.stderr
    other = run("keygen", "--out", str(workdir / "other.pem"))
    assert other.returncode == 0
    r = run(
        "verify", str(certified / "certificate.dsse.json"), "--key", str(workdir / "other.pub.pem")
    )
    assert r.returncode == 3


def test_bad_input_exit_2_names_field(workdir):
    spec = cli_spec()
    spec["sets"]["initial"] = [[-2, -3], [-3, -2]]
    (workdir / "bad.json").write_text(json.dumps(spec))
    r = run("run", str(workdir / "bad.json"), "--out", str(workdir / "bad-out"), "--json")
    assert r.returncode == 2
    assert "sets.initial[0]" in r.stderr
    doc = json.loads(r.stdout)
    assert doc["problems"][0]["field"] == "sets.initial[0]"
    r = run("run", str(workdir / "missing.json"), "--out", str(workdir / "missing-out"))
    assert r.returncode == 2


def test_github_actions_annotation(workdir):
    spec = cli_spec()
    spec["noise_std"] = -1
    (workdir / "bad2.json").write_text(json.dumps(spec))
    r = run(
        "run",
        str(workdir / "bad2.json"),
        "--out",
        str(workdir / "bad2-out"),
        env={"GITHUB_ACTIONS": "true", "NO_COLOR": "1"},
    )
    assert r.returncode == 2
    assert "::error title=certify::noise_std" in r.stderr
    assert "\033[" not in r.stderr


def test_submit_unreachable_exit_4(workdir):
    r = run("submit", str(workdir / "spec.json"), "--server", "http://127.0.0.1:9", "--token", "x")
    assert r.returncode == 4, r.stderr


def test_plot_from_certificate(certified, workdir):
    r = run(
        "plot", str(certified / "certificate.dsse.json"), "--out", str(workdir / "fig"), "--json"
    )
    assert r.returncode == 0, r.stderr
    figs = json.loads(r.stdout)["figures"]
    assert figs and all(Path(f).stat().st_size > 1000 for f in figs)


def test_not_json_certificate_is_bad_input(workdir, keypair):
    (workdir / "garbage.json").write_text("not json at all")
    r = run("verify", str(workdir / "garbage.json"), "--key", str(keypair[1]))
    assert r.returncode == 2 and "not JSON" in r.stderr and "Traceback" not in r.stderr
    r = run("plot", str(workdir / "garbage.json"), "--out", str(workdir / "g"))
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = run("demo", "--out", str(out), "--realizations", "3000", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert set(summary["validation"]["plants"]) == {"mean", "adversarial", "truth"}
    assert summary["validation"]["funnel_violations"] == 0
    assert all(Path(f).stat().st_size > 1000 for f in summary["figures"])
    v = run("verify", str(out / "certificate.dsse.json"), "--key", str(out / "public-key.pem"))
    assert v.returncode == 0, v.stderr
    statement = json.loads((out / "statement.json").read_text())
    spec = json.loads((out / "spec.json").read_text())
    assert (
        statement["predicate"]["probabilistic_bound"]["interval"][0] >= spec["bound"]["probability"]
    )


def test_convergence_warnings_and_debug_traceback(workdir):
    import numpy as np

    rng = np.random.default_rng(0)
    X = rng.uniform(-5, 5, (30, 2))
    Y = np.stack([X[:, 0], np.sin(X[:, 1])], axis=1) + 0.01 * rng.standard_normal((30, 2))
    spec = cli_spec()
    spec["data"] = {"x": X.tolist(), "y": Y.tolist()}  # f_1 ignores x_2, f_2 ignores x_1
    spec["montecarlo"] = {"realizations": 200, "grid": [11, 11], "seed": 1}
    (workdir / "flat.json").write_text(json.dumps(spec))
    r = run("run", str(workdir / "flat.json"), "--out", str(workdir / "flat-out"), "--json")
    assert r.returncode == 0, r.stderr
    assert "warning: gp output 0: lengthscales[1] ended close to the bound" in r.stderr
    assert "ConvergenceWarning" not in r.stderr  # said once, by the CLI, not by `warnings`
    assert json.loads(r.stdout)["warnings"][0].startswith("gp output 0: lengthscales[1]")
    r = run("verify", str(workdir / "missing.json"), "--debug")
    assert r.returncode == 2 and "Traceback (most recent call last)" in r.stderr
    r = run("verify", str(workdir / "missing.json"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
