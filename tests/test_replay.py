"""Issue 20: the certificate names its numerical stack, and ``certify replay`` recomputes it.

Everything here is real: the pipeline, signatures, the ``certify`` executable in a subprocess
(under another BLAS kernel or thread count), and a ``certify serve`` on 127.0.0.1 for
``POST /certificates/{id}/replay``.
"""

from __future__ import annotations

import copy
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from specs import small_paper_spec

from certify.base import stack
from certify.base.errors import InvalidStatementError, SpecMismatchError
from certify.pipeline import certify
from certify.replay import (
    FITTED_RTOL,
    FLOAT64_RTOL,
    compare_predicates,
    float32_rtol,
    float64_rtol,
    replay,
)
from certify.statement import attest
from certify.statement.certificate import SCHEMA_PATH
from certify.statement.keys import generate_private_key, write_keypair

EXE = shutil.which("certify", path=str(Path(sys.executable).parent)) or "certify"
X86 = platform.machine() in ("x86_64", "AMD64")


@pytest.fixture(scope="module")
def signed(tmp_path_factory) -> dict[str, Any]:
    """One certificate of the small spec, signed; files as ``certify run`` writes them."""
    d = tmp_path_factory.mktemp("replay")
    key = generate_private_key()
    write_keypair(d / "key.pem", key)
    spec = small_paper_spec()
    (d / "spec.json").write_text(json.dumps(spec))
    result = certify(spec, signer=key)
    assert result.envelope is not None
    (d / "certificate.dsse.json").write_text(json.dumps(result.envelope))
    return {"dir": d, "key": key, "spec": spec, "result": result, "envelope": result.envelope}


def _env() -> dict[str, str]:
    return {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("CERTIFY_", "OPENBLAS_", "OMP_")) and k != "GITHUB_ACTIONS"
    }


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = {**_env(), **(env or {})}
    return subprocess.run([EXE, *args], capture_output=True, text=True, env=full, timeout=300)


def _resign(signed: dict[str, Any], change) -> dict[str, Any]:
    statement = copy.deepcopy(signed["result"].statement)
    change(statement["predicate"])
    return attest.sign_statement(statement, signed["key"])


# ------------------------------------------------------------------ the stack in the certificate


def test_the_certificate_names_its_numerical_stack_and_the_schema_validates_it(signed) -> None:
    import scipy
    from threadpoolctl import threadpool_info

    statement = signed["result"].statement
    sw = statement["predicate"]["software"]
    assert sw["python"] == platform.python_version()
    assert sw["numpy"] == np.__version__ and sw["scipy"] == scipy.__version__
    loaded = {(i["internal_api"], i.get("version")) for i in threadpool_info()}
    assert sw["blas"] and {(b["internal_api"], b["version"]) for b in sw["blas"]} <= loaded
    openblas = [b for b in sw["blas"] if b["internal_api"] == "openblas"]
    assert all(b["kernel"] and b["num_threads"] >= 1 for b in openblas)
    assert sw["threads"]["cpus"] == os.cpu_count()
    assert sw["cpu"] == stack.cpu_model() and sw["cpu"]
    assert sw["lock"] == stack.lock_digest()
    validator = jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text(encoding="utf-8")))
    validator.validate(statement)
    bad = copy.deepcopy(statement)
    bad["predicate"]["software"]["lock"] = "pinned, probably"
    err = jsonschema.exceptions.best_match(validator.iter_errors(bad))
    assert err is not None and "'pinned, probably' does not match" in err.message
    bad["predicate"]["software"]["lock"] = stack.UNLOCKED
    bad["predicate"]["software"]["blas"][0].pop("kernel")
    assert not validator.is_valid(bad)
    # a certificate from before these fields is still valid under the published schema
    old = copy.deepcopy(statement)
    old["predicate"]["software"] = {"name": "funnel-certify", "version": "0.1.0"}
    validator.validate(old)


def test_the_lock_digest_is_the_lock_files_sha256_or_unlocked(tmp_path, monkeypatch) -> None:
    import hashlib

    lock = tmp_path / "requirements.lock"
    lock.write_bytes(b"numpy==2.4.6 --hash=sha256:00\n")
    monkeypatch.setenv(stack.LOCK_ENV, str(lock))
    assert stack.lock_digest() == "sha256:" + hashlib.sha256(lock.read_bytes()).hexdigest()
    assert stack.collect().lock == stack.lock_digest()
    monkeypatch.setenv(stack.LOCK_ENV, str(tmp_path / "absent.lock"))
    assert stack.lock_digest() == stack.UNLOCKED


def test_the_cpu_model_falls_back_to_platform(tmp_path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: AMD EPYC  7B13 64-Core Processor\n")
    assert stack.cpu_model(info) == "AMD EPYC 7B13 64-Core Processor"
    assert stack.cpu_model(tmp_path / "none") == (
        platform.processor() or platform.machine() or "unknown"
    )


def test_verify_json_shows_the_stack_and_an_old_certificate_still_verifies(signed) -> None:
    d = signed["dir"]
    r = _cli("verify", str(d / "certificate.dsse.json"), "--key", str(d / "key.pub.pem"), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["software"] == signed["result"].statement["predicate"]["software"]
    assert doc["software"]["blas"] and "numpy " + np.__version__ in doc["stack"]
    old = _resign(
        signed, lambda p: p.update(software={"name": "funnel-certify", "version": "0.1.0"})
    )
    (d / "old.dsse.json").write_text(json.dumps(old))
    r = _cli("verify", str(d / "old.dsse.json"), "--key", str(d / "key.pub.pem"), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["software"] == {"name": "funnel-certify", "version": "0.1.0"}
    assert "no numerical stack" in doc["stack"]


# ------------------------------------------------------------------------------------ replay


def test_replay_on_the_same_stack_reproduces_every_number_exactly(signed) -> None:
    r = replay(signed["envelope"], signed["spec"], (signed["key"].public_key(),))
    assert r.reproduced and r.same_stack and r.stack_differences == ()
    assert r.montecarlo_rule == "exact" and r.failures == ()
    assert r.differences == (), [c.path for c in r.differences]
    a = signed["result"].statement["predicate"]["probabilistic_bound"]
    b = r.statement["predicate"]["probabilistic_bound"]
    for key in ("successes", "interval", "grid_interval", "per_dimension", "scenario_beta"):
        assert a[key] == b[key], key
    judged = {c.rule for c in r.comparisons}
    assert {"float64", "montecarlo", "exact", "float32-sample"} <= judged
    assert len(r.comparisons) > 200 and r.skipped > 0


def test_a_tampered_spec_is_refused_before_any_work(signed, monkeypatch) -> None:
    import certify.pipeline

    def never(*a: Any, **k: Any) -> Any:
        raise AssertionError("the pipeline ran on a spec that is not the certificate's")

    monkeypatch.setattr(certify.pipeline, "certify", never)
    tampered = copy.deepcopy(signed["spec"])
    tampered["data"]["y"][0][0] += 1e-3  # one datum
    with pytest.raises(SpecMismatchError, match="spec_digest") as info:
        replay(signed["envelope"], tampered, (signed["key"].public_key(),))
    assert info.value.problems[0].field == "spec"
    # and a certificate that does not verify is refused first (the SignatureError family)
    not_a_statement = attest.sign_payload(b'{"_type": "x"}', signed["key"])
    with pytest.raises(InvalidStatementError):
        replay(not_a_statement, signed["spec"], (signed["key"].public_key(),))


def test_cli_replay_of_a_tampered_spec_exits_2_naming_the_error(signed) -> None:
    d = signed["dir"]
    tampered = copy.deepcopy(signed["spec"])
    tampered["data"]["x"][3][1] = 0.125
    (d / "tampered.json").write_text(json.dumps(tampered))
    cert, pub = str(d / "certificate.dsse.json"), str(d / "key.pub.pem")
    r = _cli("replay", cert, "--spec", str(d / "tampered.json"), "--key", pub, "--json")
    assert r.returncode == 2, r.stderr
    doc = json.loads(r.stdout)
    assert doc["error"] == "SpecMismatchError" and doc["problems"][0]["field"] == "spec"
    assert "spec_digest" in r.stderr


def test_a_number_out_of_tolerance_is_not_reproduced_exit_1(signed) -> None:
    """A certificate (validly signed) stating σ̄ 0.1 % higher and one more success than its
    spec gives: replay names both and exits 1; the text table shows them."""

    def change(p: dict[str, Any]) -> None:
        p["gp"]["dimensions"][0]["sigma_bar"] *= 1.001
        p["probabilistic_bound"]["successes"] += 1

    d = signed["dir"]
    (d / "off.dsse.json").write_text(json.dumps(_resign(signed, change)))
    args = ("replay", str(d / "off.dsse.json"), "--spec", str(d / "spec.json"))
    r = _cli(*args, "--key", str(d / "key.pub.pem"), "--json")
    assert r.returncode == 1, r.stderr
    doc = json.loads(r.stdout)
    assert not doc["reproduced"] and doc["exit_code"] == 1
    failed = {row["path"]: row for row in doc["rows"] if not row["ok"]}
    assert "gp.dimensions[0].sigma_bar" in failed and "probabilistic_bound.successes" in failed
    sb = failed["gp.dimensions[0].sigma_bar"]
    assert sb["rule"] == "float64" and sb["tolerance"] == FITTED_RTOL  # θ was fitted
    assert sb["rel_diff"] == pytest.approx(0.001 / 1.001, rel=1e-6)
    r = _cli(*args, "--key", str(d / "key.pub.pem"))
    assert r.returncode == 1
    assert "NOT REPRODUCED" in r.stdout and "gp.dimensions[0].sigma_bar" in r.stdout
    assert "OUT" in r.stdout and "original    python" in r.stdout


@pytest.mark.parametrize(
    "env,moved",
    [
        pytest.param(
            {"OPENBLAS_CORETYPE": "Sandybridge"},
            "blas",
            marks=pytest.mark.skipif(not X86, reason="an x86-64 OpenBLAS kernel"),
            id="another-kernel",
        ),
        pytest.param({"OPENBLAS_NUM_THREADS": "1"}, "threads", id="one-thread"),
    ],
)
def test_replay_under_another_kernel_or_thread_count_stays_within_tolerance(
    signed, env: dict[str, str], moved: str
) -> None:
    """The replay in a subprocess under another OpenBLAS kernel (Sandybridge: AVX, no FMA) or
    one BLAS thread: its stack says so, what moved is listed, all within tolerance.

    Measured on the 2-core Xeon (SkylakeX kernel by default): under Sandybridge σ̄ moves by
    ≤ 1.2e-10, β̃ by 2e-9, the radicand by 4e-9, the Kac–Rice lower end by 9e-13; the
    Monte-Carlo counts and intervals do not move. One thread moves nothing (the fit, σ̄,
    Monte-Carlo and simulation pin BLAS to one thread already)."""
    d = signed["dir"]
    r = _cli(
        "replay", str(d / "certificate.dsse.json"), "--spec", str(d / "spec.json"),
        "--key", str(d / "key.pub.pem"), "--json", "--all", env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr
    doc = json.loads(r.stdout)
    assert doc["reproduced"] and doc["failed"] == 0
    assert not doc["same_stack"] and moved in doc["stack_differences"]
    assert doc["montecarlo_rule"] == "within confidence"
    replayed = doc["stacks"]["replay"]
    assert replayed["environment"] == env
    if moved == "threads":
        assert replayed["threads"]["blas"] == 1
    else:
        assert {b["kernel"] for b in replayed["blas"] if b["internal_api"] == "openblas"} == {
            "Sandybridge"
        }
    rows = {row["path"]: row for row in doc["rows"]}
    for row in rows.values():
        if row["rule"] == "float64" and row["rel_diff"] is not None:
            assert row["tolerance"] == FITTED_RTOL and row["rel_diff"] <= FITTED_RTOL, row
    mc = rows["probabilistic_bound.successes"]
    assert mc["rule"] == "montecarlo" and mc["ok"]
    moved_rows = [row for row in rows.values() if row["original"] != row["replayed"]]
    print(f"\n{env}: {len(moved_rows)} numbers moved; largest relative change:")
    for row in sorted(moved_rows, key=lambda x: -(x["rel_diff"] or 0))[:8]:
        print(f"  {row['path']:<64} {row['rule']:<12} {row['rel_diff']:.2e}")


# ------------------------------------------------------------------- the comparison's rules


def _pred(successes: int, interval: list[float], n: int = 1000) -> dict[str, Any]:
    return {
        "probabilistic_bound": {
            "realizations": n,
            "seed": 0,
            "successes": successes,
            "estimate": successes / n,
            "interval": interval,
            "domain": "grid",
            "per_dimension": [],
            "sampler": {"dtype": "float32", "factors": [{"rank": 100}]},
        }
    }


def test_montecarlo_exact_on_the_same_stack_else_within_its_own_confidence() -> None:
    a, b = _pred(900, [0.87, 0.925]), _pred(903, [0.873, 0.928])
    same, _ = compare_predicates(a, b, same_stack=True)
    assert not all(c.ok for c in same)  # same seed and stack: one success more is a change
    other, _ = compare_predicates(a, b, same_stack=False)
    assert all(c.ok for c in other)  # 0.903 ∈ [0.87, 0.925] and 0.9 ∈ [0.873, 0.928]
    far, _ = compare_predicates(a, _pred(940, [0.915, 0.96]), same_stack=False)
    assert not any(c.ok for c in far if c.rule == "montecarlo")
    ru = 100 * 2.0**-24  # γ_r = r·u / (1 − r·u) of the rank-100 float32 product
    assert float32_rtol(a) == pytest.approx(ru / (1 - ru), rel=1e-12)
    assert float64_rtol(a) == FLOAT64_RTOL  # hyperparameters given: no optimiser in between
    fitted = {**a, "gp": {"hyperparameters_source": "fitted", "dimensions": []}}
    assert float64_rtol(fitted) == FITTED_RTOL and float32_rtol(fitted) == FITTED_RTOL


# ------------------------------------------------------------------------- REST, real server


def test_rest_replay_against_a_running_service(tmp_path) -> None:
    """``certify serve`` (real pipeline, process pool): certify a small spec, then replay it
    from the spec the service kept by digest; a tampered spec in the body is 422
    spec-mismatch; another owner's certificate and an unknown one are 404, no token 401."""
    import httpx

    from service.process import ServiceProcess

    submit, other = "replay-submit-" + "s" * 12, "replay-other-" + "o" * 12
    key = tmp_path / "signing.pem"
    write_keypair(key, generate_private_key())
    env = {"CERTIFY_N_JOBS": "1", "CERTIFY_SIGNING_KEY": str(key)}
    tokens = f"submit:{submit},submit:{other}"
    with ServiceProcess(tmp_path / "data", tokens=tokens, env=env) as svc:
        h = {"Authorization": f"Bearer {submit}"}
        r = httpx.post(
            f"{svc.url}/certify",
            json=small_paper_spec(),
            headers={**h, "Prefer": "wait=120"},
            timeout=150,
        )
        assert r.status_code == 201, r.text
        cert_id = r.headers["Location"].rsplit("/", 1)[1]
        url = f"{svc.url}/certificates/{cert_id}/replay"

        from certify.sdk.client import Client

        with Client(svc.url, token=submit) as client:  # the SDK: POST .../replay, no body
            doc = client.replay(cert_id)
        assert doc["reproduced"] and doc["failed"] == 0, doc["rows"]
        assert doc["spec_digest"] == attest.spec_digest(small_paper_spec())
        original, replayed = doc["stacks"]["original"], doc["stacks"]["replay"]
        assert original["numpy"] == replayed["numpy"] == np.__version__
        assert original["blas"] and replayed["blas"]
        print(f"\nREST replay: same stack {doc['same_stack']} {doc['stack_differences']}")
        if doc["same_stack"]:  # the job's worker and the server: one machine, one install
            assert doc["montecarlo_rule"] == "exact" and doc["differed"] == 0, doc["rows"]
        r = httpx.post(url, params={"all": "true"}, headers=h, timeout=150)
        assert r.status_code == 200 and len(r.json()["rows"]) == r.json()["compared"] > 200

        tampered = small_paper_spec()
        tampered["data"]["y"][5][1] += 0.5
        r = httpx.post(url, json={"spec": tampered}, headers=h, timeout=30)
        assert r.status_code == 422, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        problem = r.json()
        assert problem["type"].endswith("/spec-mismatch")
        assert problem["error"] == "SpecMismatchError" and problem["errors"][0]["field"] == "spec"

        r = httpx.post(url, json={"spec": 3}, headers=h, timeout=30)
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "spec"
        r = httpx.post(url, headers={"Authorization": f"Bearer {other}"}, timeout=30)
        assert r.status_code == 404
        r = httpx.post(f"{svc.url}/certificates/nope/replay", headers=h, timeout=30)
        assert r.status_code == 404
        assert httpx.post(url, timeout=30).status_code == 401


def test_a_validation_against_the_true_plant_is_named_not_replayed_without_truth(signed) -> None:
    """``certify demo`` also simulates the true drift f, which no spec carries: replay without
    ``truth`` says so and compares everything but ``validation``; with it, validation too."""
    from certify.control.systems import paper_f

    def with_truth(p: dict[str, Any]) -> None:
        p["validation"]["plants"]["truth"] = p["validation"]["plants"]["mean"]
        p["validation"]["trajectories"] += 5

    envelope = _resign(signed, with_truth)
    keys = (signed["key"].public_key(),)
    r = replay(envelope, signed["spec"], keys)
    assert r.reproduced and len(r.not_replayed) == 1 and "--truth" in r.not_replayed[0]
    assert not any(c.path.startswith("validation") for c in r.comparisons)
    r = replay(envelope, signed["spec"], keys, truth=paper_f)
    assert r.not_replayed == () and any(c.path.startswith("validation") for c in r.comparisons)


def test_the_report_shows_the_stack_or_that_an_old_certificate_has_none(signed) -> None:
    from certify.report.fields import Signature
    from certify.report.render import report_for

    statement = signed["result"].statement
    sw = statement["predicate"]["software"]
    page = report_for(statement, Signature(False), figures=False).html
    assert "BLAS / LAPACK" in page and sw["blas"][0]["kernel"] in page
    assert f"{sw['numpy']}, {sw['scipy']}" in page and sw["lock"] in page
    old = copy.deepcopy(statement)
    old["predicate"]["software"] = {"name": "funnel-certify", "version": "0.1.0"}
    page = report_for(old, Signature(False), figures=False).html
    assert "not recorded (a certificate older than these fields)" in page


def test_the_service_finds_the_spec_by_digest_or_for_older_certificates_by_its_job(
    signed, tmp_path
) -> None:
    """A certificate stored before the specs table (schema < 6: no spec_digest) is replayed
    from its job's spec when that has the certificate's digest; another spec is not used."""
    from types import SimpleNamespace

    from service.routes.replays import stored_spec
    from service.store import open_store

    store = open_store(f"sqlite:///{tmp_path / 'store.db'}")
    try:
        state: Any = SimpleNamespace(store=store)
        digest = attest.spec_digest(signed["spec"])
        for spec, kept in ((signed["spec"], None), ({"other": 1}, None), (signed["spec"], digest)):
            job, _ = store.create_job(
                owner="o", spec=spec, body_digest="b", realizations=1, idempotency_key=None,
                max_pending=10, retry_after=1,
            )  # fmt: skip
            store.claim_next(owner="r", lease_s=30, max_attempts=3)
            store.finish_succeeded(
                job.id, 1, envelope=signed["envelope"], keyid="k", timings={}, spec_digest=kept
            )
            cert = store.get_certificate(job.id)
            assert cert is not None and cert.spec_digest == kept
            found = stored_spec(state, cert)
            assert found == (signed["spec"] if spec == signed["spec"] else None)
    finally:
        store.close()
