"""Datasets end to end: a real ``certify serve`` on 127.0.0.1 (spawn process pool, the real
pipeline), the SDK and the CLI as clients. Upload, reuse by id from two specs (both
certificates' subject digest is the id), idempotent re-upload, tenant isolation, the count and
size limits, ``certify submit`` uploading once, deletion, and ``certify run`` refusing an id."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import rfc8785
from specs import case_study_spec
from test_service_e2e import ENV

from certify.sdk.client import Client, ConflictError, NotFoundError, SpecRejectedError
from certify.statement import attest
from certify.statement.keys import generate_private_key, jwks_to_public_keys, write_keypair
from service.process import ServiceProcess

pytestmark = pytest.mark.slow

ALICE, BOB = "e2e-alice-token", "e2e-bob-token"
TOKENS = f"submit:{ALICE},submit:{BOB}"


def subject_of(statement: dict) -> str:
    return "sha256:" + statement["subject"][0]["digest"]["sha256"]


def cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    return subprocess.run(
        [sys.executable, "-m", "certify.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )


def test_datasets_through_the_real_service(tmp_path: Path) -> None:
    key = tmp_path / "signing.pem"
    write_keypair(key, generate_private_key())
    data = case_study_spec(2_000, 0)["data"]
    size = len(rfc8785.dumps(data))
    env = {
        **ENV,
        "CERTIFY_SIGNING_KEY": str(key),
        "CERTIFY_MAX_DATASETS": "2",
        "CERTIFY_MAX_DATASET_BYTES": str(2 * size),
    }
    with ServiceProcess(tmp_path / "data", tokens=TOKENS, env=env) as svc:
        a = {"Authorization": f"Bearer {ALICE}"}
        with Client(svc.url, token=ALICE) as alice, Client(svc.url, token=BOB) as bob:
            # upload: the id is the SHA-256 of the canonical JSON (computed here independently)
            ident = alice.upload_dataset(data)
            assert ident == "sha256:" + hashlib.sha256(rfc8785.dumps(data)).hexdigest()
            again = httpx.post(f"{svc.url}/datasets", json=data, headers=a)
            assert again.status_code == 200 and again.json()["id"] == ident  # idempotent
            info = alice.dataset(ident, include_data=True)
            assert (info.rows, info.n, info.m, info.form) == (30, 2, 0, "x_y")
            assert info.data == data

            # two specs refer to it: both certificates certify the dataset's id
            done = [
                alice.certify(
                    {**case_study_spec(2_000, s), "data": {"dataset": ident}}, poll_interval=0.1
                )
                for s in (0, 1)
            ]
            assert [subject_of(d.statement) for d in done] == [ident, ident]
            seeds = [d.statement["predicate"]["probabilistic_bound"]["seed"] for d in done]
            assert seeds == [0, 1]

            # tenants: bob sees nothing of alice's and cannot certify with her id
            with pytest.raises(NotFoundError):
                bob.dataset(ident)
            assert bob.datasets() == []
            with pytest.raises(SpecRejectedError) as err:
                bob.certify({**case_study_spec(2_000, 0), "data": {"dataset": ident}}, wait=False)
            assert [p.field for p in err.value.problems] == ["data.dataset"]

            # limits: the count (CERTIFY_MAX_DATASETS = 2) and the size (2× the first one)
            alice.upload_dataset({"x": data["x"], "y": data["x"]})  # her 2nd of 2
            with pytest.raises(ConflictError) as quota:
                alice.upload_dataset({"x": data["x"], "y": data["x"][::-1]})
            assert quota.value.problem["setting"] == "CERTIFY_MAX_DATASETS"
            big = {"x": data["x"] * 3, "y": data["y"] * 3}
            too_big = httpx.post(f"{svc.url}/datasets", json=big, headers=a)
            assert too_big.status_code == 413
            assert too_big.json()["setting"] == "CERTIFY_MAX_DATASET_BYTES"

            # `certify submit` uploads the data once and refers to it; twice: still one dataset
            spec_path = tmp_path / "spec.json"
            spec_path.write_text(json.dumps(case_study_spec(2_000, 2)))
            subjects = []
            for run in ("first", "again"):
                out = tmp_path / f"out-{run}"
                r = cli("submit", str(spec_path), "--server", svc.url, "--token", BOB,
                        "--out", str(out), "--json")  # fmt: skip
                assert r.returncode == 0, r.stderr
                cert = (out / "certificate.dsse.json").read_text()
                jwks = jwks_to_public_keys(httpx.get(f"{svc.url}/keys").json())
                subjects.append(subject_of(attest.verify_envelope(cert, jwks).statement))
            listed = bob.datasets()
            assert [d.id for d in listed] == subjects[:1] == subjects[1:] == [ident]

            # deletion: gone for alice only; a spec still referring to it is refused
            alice.delete_dataset(ident)
            with pytest.raises(NotFoundError):
                alice.dataset(ident)
            with pytest.raises(SpecRejectedError):
                alice.certify({**case_study_spec(2_000, 0), "data": {"dataset": ident}}, wait=False)
            assert bob.dataset(ident).id == ident
            jobs = httpx.get(f"{svc.url}/jobs", headers=a).json()["jobs"]
            assert [j["status"] for j in jobs] == ["succeeded", "succeeded"]

    # locally a dataset id cannot be resolved: exit 2, naming the field
    ref_path = tmp_path / "ref.json"
    ref_path.write_text(json.dumps({**case_study_spec(2_000, 0), "data": {"dataset": ident}}))
    r = cli("run", str(ref_path), "--out", str(tmp_path / "local"), "--json", timeout=120)
    assert r.returncode == 2
    problems = json.loads(r.stdout)["problems"]
    assert problems[0]["field"] == "data.dataset" and "certify submit" in problems[0]["message"]
