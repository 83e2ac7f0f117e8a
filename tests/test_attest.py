"""Certificates: canonical JSON, digests, the in-toto statement, DSSE PAE, sign/verify, every
named rejection, key rotation, and interoperability with securesystemslib both ways."""

from __future__ import annotations

import base64
import copy
import hashlib
import importlib.metadata
import json
import math
import platform
from datetime import UTC, datetime, timedelta, timezone
from types import MappingProxyType
from typing import Any

import numpy as np
import pytest
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import (
    decode_dss_signature,
    encode_dss_signature,
)
from securesystemslib.dsse import Envelope as SslEnvelope
from securesystemslib.exceptions import VerificationError
from securesystemslib.signer import CryptoSigner, SSlibKey

from certify.base.errors import (
    InvalidStatementError,
    KeyLoadError,
    MalformedEnvelopeError,
    MalformedSignatureError,
    MissingSignatureError,
    PayloadTypeError,
    SignatureError,
    SignatureMismatchError,
    UnsignableValueError,
)
from certify.statement import attest, keys

DATA = {"x": [[-4.1, 2.0], [0.5, -1.25]], "y": [[0.3, -1.2], [1e-7, 3.0]]}
SPEC = {"version": 1, "data": DATA, "noise_std": 0.01, "bound": {"band": [0.04, 0.04]}}
PREDICATE = {
    "probabilistic_bound": {"beta": [2.5, 2.5], "interval": [0.99, 1.0], "method": "clopper"},
    "controller": {"rho0": [1.0, 2.0], "decay": [0.5, 0.5]},
}
CREATED = datetime(2026, 12, 13, 15, 20, tzinfo=UTC)


@pytest.fixture(scope="module")
def key() -> ec.EllipticCurvePrivateKey:
    return keys.generate_private_key()


@pytest.fixture(scope="module")
def other_key() -> ec.EllipticCurvePrivateKey:
    return keys.generate_private_key()


@pytest.fixture()
def statement() -> dict[str, Any]:
    return attest.build_statement(data=DATA, spec=SPEC, predicate=PREDICATE, created=CREATED)


Key = ec.EllipticCurvePrivateKey


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _decode(text: str) -> bytes:
    return base64.b64decode(text, validate=True)


def _sslib_key(pub: ec.EllipticCurvePublicKey, keyid: str | None = None) -> SSlibKey:
    return SSlibKey.from_crypto(pub, keyid=keyid)


# --- canonical JSON and digests -------------------------------------------------------------


def test_canonical_json_rfc8785_example() -> None:
    """The example of RFC 8785 §3.2.2 (number and string serialization, key order)."""
    value = json.loads(
        '{"numbers": [333333333.33333329, 1E30, 4.50, 2e-3, 0.000000000000000000000000001],'
        ' "string": "\\u20ac$\\u000F\\u000aA\'\\u0042\\u0022\\u005c\\\\\\"\\/",'
        ' "literals": [null, true, false]}'
    )
    expected = (
        '{"literals":[null,true,false],"numbers":[333333333.3333333,1e+30,4.5,0.002,1e-27],'
        '"string":"\u20ac$\\u000f\\nA\'B\\"\\\\\\\\\\"/"}'
    ).encode()
    assert attest.canonical_json(value) == expected
    # Read-only mappings and tuples are accepted like dicts and lists.
    assert attest.canonical_json(MappingProxyType({"b": (1, 2), "a": 1.0})) == b'{"a":1,"b":[1,2]}'


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_canonical_json_rejects_non_finite_naming_the_path(bad: float) -> None:
    with pytest.raises(UnsignableValueError, match=r"\$\.predicate\.gp\[1\]\.sigma_bar") as info:
        attest.canonical_json({"predicate": {"gp": [{"sigma_bar": 1.0}, {"sigma_bar": bad}]}})
    assert "NaN" in str(info.value)
    assert isinstance(info.value, ValueError)
    with pytest.raises(UnsignableValueError):
        attest.build_statement(data=DATA, spec=SPEC, predicate={"p": bad}, created=CREATED)


def test_canonical_json_rejects_other_unsignable_values() -> None:
    with pytest.raises(UnsignableValueError, match=r"\$\.n"):
        attest.canonical_json({"n": 2**60})  # beyond IEEE double integers
    with pytest.raises(UnsignableValueError, match="keys must be strings"):
        attest.canonical_json({1: "a"})
    with pytest.raises(UnsignableValueError, match=r"\$\.s\[0\]"):
        attest.canonical_json({"s": [object()]})


def test_dataset_digest_independent_of_key_order_and_whitespace() -> None:
    text_a = '{"x": [[1, 2.0], [3.5, -0.0]], "y": [[0.25, 1E2], [7, 8]]}'
    text_b = '{\n  "y" : [ [0.250, 100.0] , [7.0,8] ],\n\t"x":[[1.0,2],[3.50,0]]\n}'
    a, b = json.loads(text_a), json.loads(text_b)
    assert attest.dataset_digest(a) == attest.dataset_digest(b)
    # By hand: the canonical form sorts keys, drops whitespace, writes 2.0 as 2 and 1E2 as 100.
    by_hand = b'{"x":[[1,2],[3.5,0]],"y":[[0.25,100],[7,8]]}'
    assert attest.dataset_digest(a) == hashlib.sha256(by_hand).hexdigest()
    # Any change of a value changes the digest.
    changed = copy.deepcopy(a)
    changed["y"][1][1] = 8.000000000000002
    assert attest.dataset_digest(changed) != attest.dataset_digest(a)
    assert attest.spec_digest({"data": a, "v": 1}) == attest.spec_digest({"v": 1, "data": b})
    assert attest.spec_digest({"data": a}) != attest.dataset_digest(a)


# --- statement ------------------------------------------------------------------------------


def test_build_statement_shape(statement: dict[str, Any]) -> None:
    assert statement["_type"] == "https://in-toto.io/Statement/v1"
    assert statement["predicateType"] == "https://funnel-certify.dev/reachability/v1"
    canonical_data = b'{"x":[[-4.1,2],[0.5,-1.25]],"y":[[0.3,-1.2],[1e-7,3]]}'
    assert statement["subject"] == [
        {"name": "dataset", "digest": {"sha256": hashlib.sha256(canonical_data).hexdigest()}}
    ]
    pred = statement["predicate"]
    assert pred["spec_digest"] == attest.spec_digest(SPEC)
    software = pred["software"]
    assert software["name"] == "funnel-certify"
    assert software["version"] == importlib.metadata.version("funnel-certify")
    # the numerical stack (issue 20): certify.base.stack.collect() of this process
    assert software["numpy"] == np.__version__ and software["python"] == platform.python_version()
    assert software["lock"] == "unlocked" or software["lock"].startswith("sha256:")
    assert pred["created"] == "2026-12-13T15:20:00Z"
    for section in PREDICATE:
        assert pred[section] == PREDICATE[section]
    attest.check_statement(statement)


def test_build_statement_created_is_utc_rfc3339() -> None:
    plus2 = timezone(timedelta(hours=2))
    moment = datetime(2026, 12, 13, 17, 20, 0, 999_999, tzinfo=plus2)
    st = attest.build_statement(data=DATA, spec=SPEC, predicate={}, created=moment)
    assert st["predicate"]["created"] == "2026-12-13T15:20:00Z"
    assert datetime.fromisoformat(st["predicate"]["created"]) == moment.replace(microsecond=0)
    now = attest.build_statement(data=DATA, spec=SPEC, predicate={})["predicate"]["created"]
    assert abs(datetime.fromisoformat(now) - datetime.now(UTC)) < timedelta(minutes=1)
    with pytest.raises(ValueError, match="timezone"):
        attest.build_statement(data=DATA, spec=SPEC, predicate={}, created=datetime(2026, 1, 1))
    with pytest.raises(ValueError, match="spec_digest"):
        attest.build_statement(data=DATA, spec=SPEC, predicate={"spec_digest": "x"})


# --- PAE --------------------------------------------------------------------------------------


def test_pae_dsse_test_vector() -> None:
    assert (
        attest.pae("http://example.com/HelloWorld", b"hello world")
        == b"DSSEv1 29 http://example.com/HelloWorld 11 hello world"
    )


@pytest.mark.parametrize(
    ("ptype", "body"),
    [("", b""), ("t", b"\x00 \xff" * 50), ("application/vnd.in-toto+json", b"{}"), ("é", b"1")],
)
def test_pae_equals_securesystemslib(ptype: str, body: bytes) -> None:
    assert attest.pae(ptype, body) == SslEnvelope(body, ptype, {}).pae()
    # LEN counts bytes, not characters.
    assert attest.pae(ptype, body).startswith(b"DSSEv1 %d " % len(ptype.encode()))


# --- sign / verify --------------------------------------------------------------------------


def test_envelope_shape_and_round_trip(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    assert set(env) == {"payloadType", "payload", "signatures"}
    assert env["payloadType"] == "application/vnd.in-toto+json"
    payload = _decode(env["payload"])  # standard base64
    assert payload == attest.canonical_json(statement)
    assert env["signatures"] == [{"keyid": keys.keyid(key), "sig": env["signatures"][0]["sig"]}]
    # The signature is DER ECDSA over PAE, checked here directly with cryptography.
    key.public_key().verify(
        _decode(env["signatures"][0]["sig"]),
        b"DSSEv1 28 application/vnd.in-toto+json %d %b" % (len(payload), payload),
        ec.ECDSA(hashes.SHA256()),
    )
    for form in (env, json.dumps(env), json.dumps(env).encode(), attest.envelope_to_json(env)):
        v = attest.verify_envelope(form, [key.public_key()])
        assert v.keyid == keys.keyid(key)
        assert v.statement == statement
        assert v.payload_type == attest.PAYLOAD_TYPE
        assert v.payload == payload
    with pytest.raises(AttributeError):
        v.keyid = "x"  # type: ignore[misc]
    # A single key, a private key, a KeyRing and a JWKS all work as the verification set.
    ring = keys.KeyRing(signing=key)
    for ks in (key.public_key(), key, ring, ring.jwks(), json.loads(json.dumps(ring.jwks()))):
        assert attest.verify_envelope(env, ks).keyid == keys.keyid(key)
    assert attest.statement_from_envelope(env) == statement


def _envelope_with_padding_and_plus_slash(key: Key) -> tuple[dict[str, Any], dict[str, Any]]:
    """A statement and its envelope whose payload and signature both have '+' or '/' and '='
    padding in standard base64, so the URL-safe and unpadded forms really differ."""

    def differs(text: str) -> bool:
        return text.endswith("=") and any(c in text for c in "+/")

    for n in range(400):
        st = attest.build_statement(
            data=DATA, spec=SPEC, predicate={"note": "?>~" * (n % 7) + "x" * n}, created=CREATED
        )
        env = attest.sign_statement(st, key)
        if differs(env["payload"]) and differs(env["signatures"][0]["sig"]):
            return st, env
    pytest.fail("no envelope with '+'/'/' and padding found")


def _url(text: str) -> str:
    return base64.urlsafe_b64encode(_decode(text)).decode()


def _bump_pad_bits(text: str) -> str:
    """The same bytes with a non-zero pad bit: the last data character before '=' + 1."""
    body, pad = text.rstrip("="), text[len(text.rstrip("=")) :]
    alphabet = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"
    return body[:-1] + alphabet[alphabet.index(body[-1]) + 1] + pad


NON_CANONICAL = {
    "url-safe": (_url, "URL-safe base64"),
    "url-safe-unpadded": (lambda t: _url(t).rstrip("="), "URL-safe base64"),
    "unpadded": (lambda t: t.rstrip("="), "not padded to a multiple of 4"),
    "extra-padding": (lambda t: t + "====", "not base64"),
    "pad-bits": (_bump_pad_bits, "not the canonical base64"),
    "newline": (lambda t: t[:8] + "\n" + t[8:], "not"),
}


@pytest.mark.parametrize("form", sorted(NON_CANONICAL))
def test_non_canonical_base64_is_refused_naming_the_field(key: Key, form: str) -> None:
    # issue 23 item 5: every form decoded to the same bytes, so two byte strings verified as
    # one certificate; the contract's base64 is standard, padded, and now the only form
    st, env = _envelope_with_padding_and_plus_slash(key)
    assert attest.verify_envelope(env, [key.public_key()]).statement == st
    change, words = NON_CANONICAL[form]
    payload = change(env["payload"])
    assert payload != env["payload"]
    if form != "extra-padding" and form != "newline":
        assert base64.urlsafe_b64decode(payload + "==") == _decode(env["payload"])  # same bytes
    with pytest.raises(MalformedEnvelopeError, match=f"payload: .*{words}"):
        attest.verify_envelope({**env, "payload": payload}, [key.public_key()])
    sig = change(env["signatures"][0]["sig"])
    bad_sig = {**env, "signatures": [{**env["signatures"][0], "sig": sig}]}
    with pytest.raises(MalformedSignatureError, match=rf"signatures\[0\]\.sig: .*{words}"):
        attest.verify_envelope(bad_sig, [key.public_key()])


def _high_s(sig_b64: str) -> str:
    r, s = decode_dss_signature(_decode(sig_b64))
    return _b64(encode_dss_signature(r, attest.P256_ORDER - s))


def test_high_s_signatures_are_refused_and_the_signer_emits_low_s(
    key: Key, statement: dict[str, Any]
) -> None:
    n = attest.P256_ORDER
    # n is the P-256 group order: n·G = O, checked as (n − 1)·G = −G (same x, y negated)
    g = ec.derive_private_key(1, ec.SECP256R1()).public_key().public_numbers()
    minus_g = ec.derive_private_key(n - 1, ec.SECP256R1()).public_key().public_numbers()
    assert (minus_g.x, minus_g.y) == (g.x, (-g.y) % (2**256 - 2**224 + 2**192 + 2**96 - 1))
    for _ in range(40):  # a raw ECDSA signer gives high S half of the time; ours never
        env = attest.sign_statement(statement, key)
        _r, s = decode_dss_signature(_decode(env["signatures"][0]["sig"]))
        assert 0 < s <= n // 2
        flipped = {
            **env,
            "signatures": [{**env["signatures"][0], "sig": _high_s(env["signatures"][0]["sig"])}],
        }
        # (r, n − s) is mathematically valid: cryptography accepts it ...
        key.public_key().verify(
            _decode(flipped["signatures"][0]["sig"]),
            attest.pae(env["payloadType"], _decode(env["payload"])),
            ec.ECDSA(hashes.SHA256()),
        )
        # ... but it is a second byte string for the same certificate: refused by name
        with pytest.raises(MalformedSignatureError, match=r"signatures\[0\]\.sig: high-S"):
            attest.verify_envelope(flipped, [key.public_key()])
    assert attest.low_s(_decode(flipped["signatures"][0]["sig"])) == _decode(
        env["signatures"][0]["sig"]
    )


def test_non_minimal_der_is_refused(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    der = _decode(env["signatures"][0]["sig"])
    # the same SEQUENCE with a long-form length byte (BER, not DER)
    ber = bytes([0x30, 0x81, der[1]]) + der[2:]
    bad = {**env, "signatures": [{**env["signatures"][0], "sig": _b64(ber)}]}
    with pytest.raises(MalformedSignatureError, match=r"signatures\[0\]\.sig: "):
        attest.verify_envelope(bad, [key.public_key()])


def test_unknown_fields_ignored(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    env["comment"] = {"anything": [1, 2]}
    env["signatures"][0]["extension"] = "x"
    assert attest.verify_envelope(env, [key.public_key()]).keyid == keys.keyid(key)
    # keyid is only a hint: missing, empty or wrong keyids still verify against the key set.
    for kid in (None, "", "0" * 64):
        env2 = copy.deepcopy(env)
        if kid is None:
            del env2["signatures"][0]["keyid"]
        else:
            env2["signatures"][0]["keyid"] = kid
        assert attest.verify_envelope(env2, [key.public_key()]).keyid == keys.keyid(key)


# --- one test per rejection -----------------------------------------------------------------


def test_changed_payload_rejected(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    forged = copy.deepcopy(statement)
    forged["predicate"]["probabilistic_bound"]["interval"] = [0.999999, 1.0]
    env["payload"] = _b64(attest.canonical_json(forged))
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env, [key.public_key()])
    # Even a one-byte change of the raw payload that keeps it valid JSON.
    env = attest.sign_statement(statement, key)
    raw = _decode(env["payload"]).replace(b"2026-12-13", b"2026-12-14")
    env["payload"] = _b64(raw)
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env, [key.public_key()])


def test_changed_payload_type_rejected(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    env["payloadType"] = "application/json"
    with pytest.raises(PayloadTypeError, match="application/json"):
        attest.verify_envelope(env, [key.public_key()])


def test_wrong_key_rejected(key: Key, other_key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    with pytest.raises(SignatureMismatchError, match=keys.keyid(other_key)):
        attest.verify_envelope(env, [other_key.public_key()])
    # A P-384 key in the set is not a P-256 verifier and is simply not matched.
    p384 = ec.generate_private_key(ec.SECP384R1()).public_key()
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env, [p384])


def test_missing_signature_rejected(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    for mutate in (lambda e: e.update(signatures=[]), lambda e: e.pop("signatures")):
        bad = copy.deepcopy(env)
        mutate(bad)
        with pytest.raises(MissingSignatureError):
            attest.verify_envelope(bad, [key.public_key()])


@pytest.mark.parametrize(
    "sig",
    [
        "not base64!",
        "QUJD",  # valid base64 of b"ABC": not DER
        "",
        None,
        123,
        "A",  # impossible base64 length
    ],
)
def test_malformed_signature_rejected(key: Key, statement: dict[str, Any], sig: Any) -> None:
    env = attest.sign_statement(statement, key)
    if sig is None:
        del env["signatures"][0]["sig"]
    else:
        env["signatures"][0]["sig"] = sig
    with pytest.raises(MalformedSignatureError):
        attest.verify_envelope(env, [key.public_key()])


def test_truncated_der_signature_is_malformed(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    der = _decode(env["signatures"][0]["sig"])
    env["signatures"][0]["sig"] = _b64(der[:-1])
    with pytest.raises(MalformedSignatureError):
        attest.verify_envelope(env, [key.public_key()])
    # A well-formed DER signature with a flipped bit in r is a mismatch, not malformed.
    flipped = bytearray(der)
    flipped[6] ^= 0x01
    env["signatures"][0]["sig"] = _b64(bytes(flipped))
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env, [key.public_key()])


@pytest.mark.parametrize(
    "mutate",
    [
        lambda e: "not json {",
        lambda e: b"\xff\xfe",
        lambda e: json.dumps([e]),
        lambda e: '{"payloadType": "a", "payloadType": "b", "payload": "", "signatures": []}',
        lambda e: json.dumps({**e, "x": float("nan")}),
        lambda e: {k: v for k, v in e.items() if k != "payload"},
        lambda e: {k: v for k, v in e.items() if k != "payloadType"},
        lambda e: {**e, "payload": 42},
        lambda e: {**e, "payloadType": None},
        lambda e: {**e, "payload": "%%%"},
        lambda e: {**e, "signatures": "abc"},
        lambda e: {**e, "signatures": ["abc"]},
        lambda e: {**e, "signatures": [{"keyid": 7, "sig": "QUJD"}]},
        lambda e: {**e, "signatures": e["signatures"] * (attest.MAX_SIGNATURES + 1)},
    ],
)
def test_malformed_envelope_rejected(key: Key, statement: dict[str, Any], mutate: Any) -> None:
    env = attest.sign_statement(statement, key)
    with pytest.raises(MalformedEnvelopeError):
        attest.verify_envelope(mutate(env), [key.public_key()])


def _sign_raw(payload: bytes, key: ec.EllipticCurvePrivateKey) -> dict[str, Any]:
    """An envelope signed with securesystemslib (independent signer), any payload, its
    signature put in low-S form (securesystemslib does not normalise S)."""
    signer = CryptoSigner(key, _sslib_key(key.public_key(), keys.keyid(key)))
    env = SslEnvelope(payload, attest.PAYLOAD_TYPE, {})
    env.sign(signer)
    return _low_s_envelope(env.to_dict())


def _low_s_envelope(env: dict[str, Any]) -> dict[str, Any]:
    """``env`` with each signature (r, s) replaced by (r, min(s, n − s)), computed here."""
    out = copy.deepcopy(env)
    for sig in out["signatures"]:
        r, s = decode_dss_signature(_decode(sig["sig"]))
        sig["sig"] = _b64(encode_dss_signature(r, min(s, attest.P256_ORDER - s)))
    return out


def _is_high_s(env: dict[str, Any]) -> bool:
    return decode_dss_signature(_decode(env["signatures"][0]["sig"]))[1] > attest.P256_ORDER // 2


@pytest.mark.parametrize(
    "change",
    [
        lambda s: s.update(predicateType="https://slsa.dev/provenance/v1"),
        lambda s: s.update(_type="https://in-toto.io/Statement/v0.1"),
        lambda s: s.update(subject=[]),
        lambda s: s.update(subject=[{"name": "dataset", "digest": {"sha256": "abc"}}]),
        lambda s: s.update(predicate=[1]),
        lambda s: s["predicate"].pop("spec_digest"),
        lambda s: s["predicate"].pop("created"),
        lambda s: s["predicate"].update(created="yesterday"),
        lambda s: s["predicate"].update(software="funnel-certify"),
    ],
)
def test_signed_but_not_our_statement_rejected(
    key: Key, statement: dict[str, Any], change: Any
) -> None:
    change(statement)
    env = _sign_raw(attest.canonical_json(statement), key)
    with pytest.raises(InvalidStatementError):
        attest.verify_envelope(env, [key.public_key()])
    with pytest.raises(InvalidStatementError):  # and we refuse to sign it in the first place
        attest.sign_statement(statement, key)


@pytest.mark.parametrize(
    "payload", [b"not json", b"[]", b'{"_type": 1, "_type": 2}', b"\xff", b'{"a": NaN}']
)
def test_signed_non_statement_payload_rejected(key: Key, payload: bytes) -> None:
    with pytest.raises(InvalidStatementError):
        attest.verify_envelope(_sign_raw(payload, key), [key.public_key()])


def test_all_rejections_are_signature_errors() -> None:
    for cls in (
        MalformedEnvelopeError,
        PayloadTypeError,
        InvalidStatementError,
        MissingSignatureError,
        MalformedSignatureError,
        SignatureMismatchError,
    ):
        assert issubclass(cls, SignatureError)


def test_empty_key_set_is_a_key_error(key: Key, statement: dict[str, Any]) -> None:
    env = attest.sign_statement(statement, key)
    with pytest.raises(KeyLoadError):
        attest.verify_envelope(env, [])
    with pytest.raises(KeyLoadError):
        attest.verify_envelope(env, ["not a key"])  # type: ignore[list-item]


# --- key rotation ---------------------------------------------------------------------------


def test_rotation_old_signature_verifies_with_new_plus_retired(statement: dict[str, Any]) -> None:
    old, new = keys.generate_private_key(), keys.generate_private_key()
    env_old = attest.sign_statement(statement, old)
    ring = keys.KeyRing(signing=new, retired=(old.public_key(),))
    assert attest.verify_envelope(env_old, ring).keyid == keys.keyid(old)
    assert attest.verify_envelope(env_old, ring.jwks()).keyid == keys.keyid(old)
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env_old, keys.KeyRing(signing=new))
    # New certificates are signed by the ring's current key.
    assert attest.verify_envelope(attest.sign_statement(statement, ring), ring).keyid == ring.keyid


def test_rotation_signed_by_both_keys(statement: dict[str, Any]) -> None:
    old, new, third = (keys.generate_private_key() for _ in range(3))
    env = attest.sign_statement(statement, [old, new])
    assert [s["keyid"] for s in env["signatures"]] == [keys.keyid(old), keys.keyid(new)]
    assert attest.verify_envelope(env, [new.public_key()]).keyid == keys.keyid(new)
    assert attest.verify_envelope(env, [old.public_key()]).keyid == keys.keyid(old)
    assert attest.verify_envelope(env, [third.public_key(), new.public_key()]).keyid == (
        keys.keyid(new)
    )
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env, [third.public_key()])
    # One broken signature does not hide a good one.
    env["signatures"][0]["sig"] = "QUJD"
    assert attest.verify_envelope(env, [new.public_key()]).keyid == keys.keyid(new)
    with pytest.raises(SignatureMismatchError):  # the good one is there, just not for this key
        attest.verify_envelope(env, [old.public_key()])


# --- securesystemslib interop ---------------------------------------------------------------


def test_securesystemslib_verifies_our_envelopes(
    key: Key, other_key: Key, statement: dict[str, Any]
) -> None:
    env = attest.sign_statement(statement, [key, other_key])
    ssl_env = SslEnvelope.from_dict(copy.deepcopy(env))
    assert ssl_env.payload == attest.canonical_json(statement)
    assert ssl_env.pae() == attest.pae(env["payloadType"], ssl_env.payload)
    # securesystemslib matches signatures to keys by keyid; its default keyid (a hash of its own
    # key-dict format) differs from ours, so give it our keyids.
    default = _sslib_key(key.public_key())
    assert default.keyid != keys.keyid(key)
    ours = _sslib_key(key.public_key(), keys.keyid(key))
    accepted = ssl_env.verify([ours], 1)
    assert list(accepted) == [keys.keyid(key)]
    both = [ours, _sslib_key(other_key.public_key(), keys.keyid(other_key))]
    assert set(ssl_env.verify(both, 2)) == {keys.keyid(key), keys.keyid(other_key)}
    # securesystemslib rejects what we would reject: a changed payload, a wrong key.
    forged = copy.deepcopy(env)
    forged["payload"] = _b64(_decode(env["payload"]).replace(b"clopper", b"cl0pper"))
    with pytest.raises(VerificationError):
        SslEnvelope.from_dict(forged).verify([ours], 1)
    third = keys.generate_private_key()
    with pytest.raises(VerificationError):
        SslEnvelope.from_dict(copy.deepcopy(env)).verify(
            [_sslib_key(third.public_key(), keys.keyid(key))], 1
        )


def test_we_verify_securesystemslib_envelopes(key: Key, statement: dict[str, Any]) -> None:
    payload = attest.canonical_json(statement)
    for sslib_keyid in (keys.keyid(key), None):  # ours, and securesystemslib's default keyid
        signer = CryptoSigner(key, _sslib_key(key.public_key(), sslib_keyid))
        ssl_env = SslEnvelope(payload, attest.PAYLOAD_TYPE, {})
        ssl_env.sign(signer)
        raw = ssl_env.to_dict()
        assert raw["signatures"][0]["keyid"] == signer.public_key.keyid
        if _is_high_s(raw):  # securesystemslib does not normalise S: its high-S half is refused
            with pytest.raises(MalformedSignatureError, match="high-S"):
                attest.verify_envelope(raw, [key.public_key()])
        env = _low_s_envelope(raw)
        # Round trip through JSON text, as it would travel.
        v = attest.verify_envelope(json.dumps(env), [key.public_key()])
        assert v.statement == statement
        assert v.keyid == keys.keyid(key)  # the authenticated keyid, whatever the hint said
    # A key pair generated by securesystemslib itself, with its default keyid.
    gen = CryptoSigner.generate_ecdsa()
    ssl_env = SslEnvelope(payload, attest.PAYLOAD_TYPE, {})
    ssl_env.sign(gen)
    pub = serialization.load_pem_public_key(gen.public_key.keyval["public"].encode())
    assert isinstance(pub, ec.EllipticCurvePublicKey)
    assert gen.public_key.keyid != keys.keyid(pub)
    env = _low_s_envelope(ssl_env.to_dict())
    assert attest.verify_envelope(env, [pub]).keyid == keys.keyid(pub)
    with pytest.raises(SignatureMismatchError):
        attest.verify_envelope(env, [key.public_key()])
