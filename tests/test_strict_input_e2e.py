"""Hostile input against the real server (``certify serve`` on 127.0.0.1) and the real CLI
executable (issue 12, classes 1 and 4): out-of-range and mistyped spec fields, repeated keys at
the top and nested, 100 000 ``[``, NaN literals, oversized bodies, huge query offsets. Every
answer is a 4xx problem naming the field (or a 202 for a spec that is computable), never a
5xx, and no request leaves a traceback in the log. ``certify verify`` and ``POST /verify``
read the same bytes the same way."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from spec_strategies import apply, base, counts, mutations, numbers, wrong_types

from service.process import ServiceProcess

pytestmark = pytest.mark.slow

EXE = shutil.which("certify", path=str(Path(sys.executable).parent)) or "certify"
SUBMIT = "strict-input-submit-token"
H = {"Authorization": f"Bearer {SUBMIT}"}
ENV = {"CERTIFY_N_JOBS": "1", "CERTIFY_PROGRESS_INTERVAL_S": "0.05"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("strict") / "data"
    with ServiceProcess(data, tokens=f"submit:{SUBMIT}", env=ENV) as svc:
        yield svc
        assert "Traceback" not in svc.log(), svc.log()[-4000:]


@pytest.fixture(scope="module")
def certificate(server) -> bytes:
    """A real certificate of the service (the small spec, done within Prefer: wait)."""
    r = httpx.post(
        f"{server.url}/certify", json=base(), headers={**H, "Prefer": "wait=120"}, timeout=150
    )
    assert r.status_code == 201, r.text
    return r.content


def post(server, path: str, body: bytes | str) -> httpx.Response:
    raw = body.encode() if isinstance(body, str) else body
    ctype = {"Content-Type": "application/json"}
    return httpx.post(f"{server.url}{path}", content=raw, headers={**H, **ctype}, timeout=60)


def problem(r: httpx.Response, status: int, slug: str) -> dict[str, Any]:
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["type"].endswith(slug), body
    return body


def fields(body: dict[str, Any]) -> list[str]:
    return [e["field"] for e in body.get("errors", [])]


SPEC_TEXT = json.dumps(base())


def with_text(old: str, new: str, text: str = SPEC_TEXT) -> str:
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize(
    ("body", "status", "slug", "field"),
    [
        (with_text('"noise_std": 0.01', '"noise_std": 1e300'), 422, "spec-invalid", "noise_std"),
        (with_text('"decay": [0.5, 0.5]', '"decay": [1e-300, 0.5]'), 422, "spec-invalid",
         "funnel.decay[0]"),
        (with_text('"realizations": 64', '"realizations": true'), 422, "spec-invalid",
         "montecarlo.realizations"),
        (with_text('"realizations": 64', '"realizations": "2000"'), 422, "spec-invalid",
         "montecarlo.realizations"),
        (with_text('"realizations": 64', '"realizations": 64.0'), 422, "spec-invalid",
         "montecarlo.realizations"),
        (with_text('"noise_std": 0.01', '"noise_std": "0.01"'), 422, "spec-invalid", "noise_std"),
        (with_text('"noise_std": 0.01', '"noise_std": 0.01, "noise_std": 1.0'), 422,
         "duplicate-key", "noise_std"),
        (with_text('"realizations": 64', '"realizations": 64, "realizations": 10'), 422,
         "duplicate-key", "montecarlo.realizations"),
        (with_text('"noise_std": 0.01', '"noise_std": NaN'), 400, "malformed-body", None),
        (with_text('"noise_std": 0.01', '"noise_std": 1e999'), 400, "malformed-body", None),
        ("[" * 100_000, 400, "json-too-deep", None),
        ('{"a": ' * 70 + "1" + "}" * 70, 400, "json-too-deep", None),
        (b"\xff\xfe{}", 400, "malformed-body", None),
        (b"[" + b"0," * (5 * 1024 * 1024) + b"0]", 413, "payload-too-large", None),
    ],
)  # fmt: skip
def test_post_certify_refuses_by_field_never_500(server, body, status, slug, field) -> None:
    got = problem(post(server, "/certify", body), status, slug)
    if field is not None:
        assert field in fields(got), got


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.one_of(mutations(numbers, counts), mutations(wrong_types, wrong_types)))
def test_generated_specs_are_4xx_naming_a_field_or_accepted(server, mutation) -> None:
    path, value = mutation
    body = json.dumps(apply(base(), path, value), allow_nan=False)  # huge ints are JSON too
    r = post(server, "/certify", body)
    assert r.status_code in (202, 422), (r.status_code, r.text[:300])
    if r.status_code == 422:
        assert fields(r.json()), r.text
        return
    job = r.json()["id"]  # computable (the in-process test runs such specs): no need to wait
    httpx.post(f"{server.url}/jobs/{job}/cancel", headers=H, timeout=30)


@pytest.mark.parametrize("offset", [2**53, 2**63, 10**30, -1])
def test_listing_offsets_are_bounded(server, offset: int) -> None:
    r = httpx.get(f"{server.url}/jobs", params={"offset": str(offset)}, headers=H)
    assert "query.offset" in fields(problem(r, 422, "request-invalid"))
    assert httpx.get(f"{server.url}/jobs?offset={2**53 - 1}", headers=H).status_code == 200


def variants(envelope: bytes) -> dict[str, tuple[bytes, int, str | None]]:
    """(bytes, HTTP status of POST /verify, the JSON path named) of each tampering."""
    doc = json.loads(envelope)
    text = json.dumps(doc)  # with the separators the replacements below expect
    forged = json.dumps({**doc, "payload": doc["payload"][::-1]})
    sig = doc["signatures"][0]["sig"]
    return {
        "original": (envelope, 200, None),
        # the forged payload first: a last-wins reader would still see a valid envelope
        "dup-payload": (forged[:-1] + f', "payload": "{doc["payload"]}"}}', 422, "payload"),
        "dup-nested": (
            with_text(f'"sig": "{sig}"', f'"sig": "AAAA", "sig": "{sig}"', text).encode(),
            422,
            "signatures[0].sig",
        ),
        "deep": (b'{"x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", 400, None),
        "nan": (with_text('"signatures"', '"n": NaN, "signatures"', text).encode(), 400, None),
    }


def cli(cwd: Path, *args: str) -> subprocess.Popen[str]:
    """The real executable, in ``cwd`` (where a development key would be written)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env.update(NO_COLOR="1", CERTIFY_DATA_DIR=str(cwd / "certify-data"))
    return subprocess.Popen(
        [EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd
    )


def test_verify_reads_the_same_bytes_as_the_cli(server, certificate, tmp_path) -> None:
    jwks = tmp_path / "keys.json"
    jwks.write_bytes(httpx.get(f"{server.url}/keys").content)
    runs = {}
    for name, (raw, _, _) in variants(certificate).items():
        (tmp_path / f"{name}.json").write_bytes(raw if isinstance(raw, bytes) else raw.encode())
        runs[name] = cli(
            tmp_path, "verify", str(tmp_path / f"{name}.json"), "--key", str(jwks), "--json"
        )
    for name, (raw, status, path) in variants(certificate).items():
        r = post(server, "/verify", raw)
        out, err = runs[name].communicate(timeout=120)
        code = runs[name].returncode
        if status == 200:
            assert r.status_code == 200 and r.json()["valid"] is True, r.text
            assert code == 0, err
            assert json.loads(out)["keyid"] == r.json()["keyid"]
            continue
        slug = (
            "duplicate-key" if path else ("json-too-deep" if name == "deep" else "malformed-body")
        )
        got = problem(r, status, slug)
        assert code == 2, (name, code, err)  # bad input on both sides, never "valid"
        assert "Traceback" not in err
        if path is not None:
            assert fields(got) == [path]
            assert f"{path}: duplicate key" in err, err


@pytest.mark.parametrize(
    ("name", "text", "field"),
    [
        ("range.json", with_text('"noise_std": 0.01', '"noise_std": 1e300'), "noise_std"),
        ("dup.json", with_text('"seed": 0', '"seed": 0, "seed": 1'), "montecarlo.seed"),
        ("deep.json", "[" * 100_000, "spec"),
        ("dup.yaml", "version: 1\nnoise_std: 0.01\nnoise_std: 0.02\n", "noise_std"),
        ("type.yaml", "realizations: '2000'\n", None),  # the YAML test below: full spec
    ],
)
def test_cli_run_refuses_by_field(tmp_path, name: str, text: str, field: str | None) -> None:
    if field is None:
        import yaml

        spec = base()
        spec["montecarlo"]["realizations"] = "2000"
        text, field = yaml.safe_dump(spec), "montecarlo.realizations"
    path = tmp_path / name
    path.write_text(text)
    p = cli(tmp_path, "run", str(path), "--out", str(tmp_path / "out"), "--json")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 2, err
    assert "Traceback" not in err and "unexpected" not in err
    assert field in [x["field"] for x in json.loads(out)["problems"]], out
    assert f"error: {field}" in err
