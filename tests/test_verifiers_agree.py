"""The three verifiers agree on every case (issue 23 item 5): ``certify verify`` (the CLI),
``POST /verify`` on a real server, and the SDK (its local check against ``GET /keys`` and its
``Client.verify``), one table of envelopes and key sources, one verdict per row.

Rows: a good certificate (PEM and JWKS key sources), a key a JWKS marks revoked given as a PEM
(with that JWKS as ``--revoked``), a key revoked by the caller's list of key ids, a key with
``"use": "enc"``, and the malleable forms of the envelope (unpadded and URL-safe base64 of the
payload, URL-safe base64 and high-S of the signature). Each row failed (some verifier said
valid) on the main before the fix, except the good rows.
"""

from __future__ import annotations

import base64
import copy
import json
import shutil

import httpx
import pytest
from cryptography.hazmat.primitives.asymmetric.utils import (
    decode_dss_signature,
    encode_dss_signature,
)
from specs import paper_spec

from certify import cli
from certify.base.errors import CertifyError
from certify.sdk import core as sdk_core
from certify.sdk.client import Client
from certify.statement import attest
from certify.statement.keys import generate_private_key, keyid, public_jwk, write_keypair
from service.process import ServiceProcess

pytestmark = pytest.mark.slow  # a real server and a pipeline run (about 30 s under load)

TOKEN = "submit:" + "v" * 32


def _differs(text: str) -> bool:
    return text.endswith("=") and any(c in text for c in "+/")


def _signed(statement: dict, key) -> dict:
    """An envelope of ``statement`` (with a note sized so the payload has '=' padding and
    '+' or '/') whose signature has both too, so every malleable form really differs."""
    for n in range(300):
        st = {
            **statement,
            "predicate": {**statement["predicate"], "note": "?>~" * (n % 7) + "x" * n},
        }
        env = attest.sign_statement(st, key)
        if _differs(env["payload"]) and _differs(env["signatures"][0]["sig"]):
            return env
    raise AssertionError("no envelope with padding and '+'/'/' found")


def _url(text: str) -> str:
    return base64.urlsafe_b64encode(base64.b64decode(text)).decode()


def _with_sig(env: dict, sig: str) -> dict:
    out = copy.deepcopy(env)
    out["signatures"][0]["sig"] = sig
    return out


def _high_s(env: dict) -> dict:
    r, s = decode_dss_signature(base64.b64decode(env["signatures"][0]["sig"]))
    flipped = encode_dss_signature(r, attest.P256_ORDER - s)
    return _with_sig(env, base64.b64encode(flipped).decode())


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A real server signing with S that publishes R as revoked; E is an encryption key."""
    from certify.pipeline import RunOptions, certify

    statement = certify(
        paper_spec(15, 2, restarts=0, realizations=300, grid=11), options=RunOptions(n_jobs=1)
    ).statement
    root = tmp_path_factory.mktemp("agree")
    keys = {name: generate_private_key() for name in ("S", "R", "E")}
    pem = {n: write_keypair(root / f"{n}.pem", k)[1] for n, k in keys.items()}
    data = root / "data"
    (data / "keys" / "revoked").mkdir(parents=True)
    shutil.copy(pem["R"], data / "keys" / "revoked" / "R.pem")
    env = {"CERTIFY_SIGNING_KEY": str(root / "S.pem")}
    with ServiceProcess(data, tokens=TOKEN, env=env) as svc:
        jwks = httpx.get(f"{svc.url}/keys").json()
        files = {"jwks": root / "keys.json", "enc": root / "enc.json", "ids": root / "ids.txt"}
        files["jwks"].write_text(json.dumps(jwks))
        files["enc"].write_text(json.dumps({"keys": [{**public_jwk(keys["E"]), "use": "enc"}]}))
        files["ids"].write_text(f"# revoked by the caller\n{keyid(keys['S'])}\n")
        yield {
            "svc": svc, "statement": statement, "keys": keys, "pem": pem, "jwks": jwks,
            "files": files, "root": root,
        }  # fmt: skip
        assert "Traceback" not in svc.log(), svc.log()[-4000:]


def _rows(w: dict) -> dict[str, tuple[dict, str, bool, str | None]]:
    """name → (envelope, key source, caller revokes S?, expected error or None for valid).
    The key source is what the CLI's --key and the SDK's local check get ("jwks" = the
    server's GET /keys); POST /verify always uses the server's own ring."""
    good = _signed(w["statement"], w["keys"]["S"])
    sig = good["signatures"][0]["sig"]
    revoked = attest.sign_statement(w["statement"], w["keys"]["R"])
    return {
        "good-pem": (good, "pem:S", False, None),
        "good-jwks": (good, "jwks", False, None),
        "revoked-in-jwks-given-as-pem": (revoked, "pem:R", False, "RevokedKeyError"),
        "revoked-by-the-callers-list": (good, "pem:S", True, "RevokedKeyError"),
        "enc-key": (attest.sign_statement(w["statement"], w["keys"]["E"]), "enc", False, "*"),
        "payload-unpadded": (
            {**good, "payload": good["payload"].rstrip("=")}, "pem:S", False,
            "MalformedEnvelopeError",
        ),
        "payload-url-safe": (
            {**good, "payload": _url(good["payload"])}, "pem:S", False, "MalformedEnvelopeError"
        ),
        "sig-unpadded": (_with_sig(good, sig.rstrip("=")), "pem:S", False,
                         "MalformedSignatureError"),
        "sig-url-safe": (_with_sig(good, _url(sig)), "pem:S", False, "MalformedSignatureError"),
        "sig-high-s": (_high_s(good), "pem:S", False, "MalformedSignatureError"),
    }  # fmt: skip


def _cli_verdict(w: dict, name: str, env: dict, source: str, revoke: bool, capsys) -> tuple:
    cert = w["root"] / f"{name}.dsse.json"
    cert.write_text(json.dumps(env))
    key = {"jwks": w["files"]["jwks"], "enc": w["files"]["enc"]}.get(source)
    if key is None:
        key = w["pem"][source.split(":")[1]]
    args = ["verify", str(cert), "--key", str(key), "--revoked", str(w["files"]["jwks"]), "--json"]
    if revoke:
        args += ["--revoked", str(w["files"]["ids"])]
    capsys.readouterr()
    code = cli.main(args)
    doc = json.loads(capsys.readouterr().out)
    return (code == 0, doc.get("error"))


def _sdk_local_verdict(w: dict, env: dict, source: str, revoke: bool) -> tuple:
    jwks = json.loads(w["files"]["enc"].read_text()) if source == "enc" else w["jwks"]
    try:
        sdk_core.verified("j", "/certificates/j", env, jwks, _revoked(w, revoke))
    except CertifyError as e:
        return (False, type(e).__name__)
    return (True, None)


def _revoked(w: dict, revoke: bool) -> tuple[str, ...]:
    return (keyid(w["keys"]["S"]),) if revoke else ()


def test_cli_post_verify_and_sdk_agree_on_every_row(world, capsys) -> None:
    w = world
    rows = _rows(w)
    for name, (env, _, _, _) in rows.items():  # every malleable form is a different string
        if name.startswith(("payload", "sig")):
            assert json.dumps(env) != json.dumps(rows["good-pem"][0]), name
    verdicts: dict[str, dict[str, tuple]] = {}
    for name, (env, source, revoke, _) in rows.items():
        params = {"revoked": keyid(w["keys"]["S"])} if revoke else None
        body = httpx.post(f"{w['svc'].url}/verify", json=env, params=params).json()
        with Client(w["svc"].url, revoked=_revoked(w, revoke)) as client:
            remote = client.verify(env)
        verdicts[name] = {
            "cli": _cli_verdict(w, name, env, source, revoke, capsys),
            "post": (body["valid"], body.get("error")),
            "sdk-client": (remote.valid, remote.error),
            "sdk-local": _sdk_local_verdict(w, env, source, revoke),
        }
    for name, (_, _, _, expected) in rows.items():
        got = verdicts[name]
        assert {v[0] for v in got.values()} == {expected is None}, (name, got)
        if expected == "*":
            # the encryption key: the local verifiers refuse the key itself; the server does
            # not hold it (it only ever holds signing keys), so its signature matches no key
            assert got["cli"][1] == got["sdk-local"][1] == "KeyUseError", got
            assert got["post"] == got["sdk-client"] == (False, "SignatureMismatchError"), got
        else:
            assert {v[1] for v in got.values()} == {expected}, (name, got)


def test_post_verify_refuses_a_revoked_entry_that_is_not_a_key_id(world) -> None:
    r = httpx.post(
        f"{world['svc'].url}/verify", json={"payload": "x"}, params={"revoked": "not-hex"}
    )
    assert r.status_code == 422, r.text
    assert [e["field"] for e in r.json()["errors"]] == ["revoked"]
