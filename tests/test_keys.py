"""Keys: key ids against independent computations, PEM files and their permissions, JWK round
trips, the key ring and the development key."""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import os
import stat
import warnings
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519

from certify.base.errors import KeyFileExistsError, KeyLoadError, UnsupportedKeyError
from certify.statement import keys


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _pem_body_der(pem: bytes) -> bytes:
    """DER inside a PEM, decoded with the standard library only (RFC 7468)."""
    lines = [ln for ln in pem.decode("ascii").splitlines() if ln and not ln.startswith("-----")]
    return base64.b64decode("".join(lines))


# --- key ids ------------------------------------------------------------------------------------


def test_keyid_equals_sha256_of_der_spki_computed_independently() -> None:
    key = keys.generate_private_key()
    pub = key.public_key()
    der = pub.public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    # Two independent routes to the DER: cryptography's DER output, and the PEM's base64 body.
    assert keys.keyid(pub) == hashlib.sha256(der).hexdigest()
    pem = pub.public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    assert keys.keyid(pub) == hashlib.sha256(_pem_body_der(pem)).hexdigest()
    # A P-256 SPKI is 91 bytes: SEQUENCE{AlgorithmIdentifier(ecPublicKey, prime256v1), BIT STRING
    # of the 65-byte uncompressed point 04||x||y}; check the point really is in there.
    numbers = pub.public_numbers()
    point = b"\x04" + numbers.x.to_bytes(32, "big") + numbers.y.to_bytes(32, "big")
    assert len(der) == 91 and der.endswith(point)
    # keyid of the private key is that of its public key; different keys differ.
    assert keys.keyid(key) == keys.keyid(pub)
    assert keys.keyid(keys.generate_private_key()) != keys.keyid(pub)


# --- PEM files ----------------------------------------------------------------------------------


def test_write_keypair_perms_names_and_round_trip(tmp_path: Path) -> None:
    key = keys.generate_private_key()
    old = os.umask(0)  # the most permissive umask must not widen the private key's mode
    try:
        priv, pub = keys.write_keypair(tmp_path / "sub" / "key.pem", key)
    finally:
        os.umask(old)
    assert priv == tmp_path / "sub" / "key.pem"
    assert pub == tmp_path / "sub" / "key.pub.pem"
    assert _mode(priv) == 0o600
    assert _mode(tmp_path / "sub") == 0o700
    assert b"BEGIN PRIVATE KEY" in priv.read_bytes()  # PKCS#8, unencrypted
    assert b"BEGIN PUBLIC KEY" in pub.read_bytes()
    assert b"PRIVATE" not in pub.read_bytes()
    loaded = keys.load_private_key(priv)
    assert loaded.private_numbers() == key.private_numbers()
    assert keys.load_public_key(pub).public_numbers() == key.public_key().public_numbers()
    # A private PEM given as public key yields its public key.
    assert keys.load_public_key(priv).public_numbers() == key.public_key().public_numbers()
    # No temporary files are left beside the keys.
    assert sorted(p.name for p in priv.parent.iterdir()) == ["key.pem", "key.pub.pem"]


def test_private_key_is_never_on_disk_with_broader_permissions(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Spy on every rename/link into place: the source already has mode 0600 and full content,
    so no name ever points at a world-readable or partial private key."""
    seen: list[tuple[int, bytes]] = []
    real_link, real_replace = os.link, os.replace

    def spy(real):  # type: ignore[no-untyped-def]
        def inner(src, dst, *a, **kw):  # type: ignore[no-untyped-def]
            if str(dst).endswith("key.pem") and not str(dst).endswith(".pub.pem"):
                seen.append((stat.S_IMODE(os.stat(src).st_mode), Path(src).read_bytes()))
            return real(src, dst, *a, **kw)

        return inner

    monkeypatch.setattr(os, "link", spy(real_link))
    monkeypatch.setattr(os, "replace", spy(real_replace))
    key = keys.generate_private_key()
    keys.write_keypair(tmp_path / "key.pem", key)
    keys.write_keypair(tmp_path / "key.pem", keys.generate_private_key(), overwrite=True)
    assert len(seen) == 2
    for mode, content in seen:
        assert mode == 0o600
        keys._load_private_pem(content, "spy")  # complete, loadable PEM


def test_write_keypair_refuses_to_overwrite(tmp_path: Path) -> None:
    first = keys.generate_private_key()
    priv, _ = keys.write_keypair(tmp_path / "key.pem", first)
    with pytest.raises(KeyFileExistsError, match=r"key.pem"):
        keys.write_keypair(tmp_path / "key.pem", keys.generate_private_key())
    assert keys.load_private_key(priv).private_numbers() == first.private_numbers()
    second = keys.generate_private_key()
    keys.write_keypair(tmp_path / "key.pem", second, overwrite=True)
    assert keys.load_private_key(priv).private_numbers() == second.private_numbers()
    assert _mode(priv) == 0o600


def test_public_key_path_naming() -> None:
    assert keys.public_key_path("a/key.pem") == Path("a/key.pub.pem")
    assert keys.public_key_path("signing") == Path("signing.pub.pem")


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    ("make", "error", "fix"),
    [
        (lambda: ec.generate_private_key(ec.SECP384R1()), UnsupportedKeyError, "P-256"),
        (lambda: ed25519.Ed25519PrivateKey.generate(), UnsupportedKeyError, "P-256"),
    ],
)
def test_non_p256_keys_are_rejected_naming_path_and_fix(
    tmp_path: Path, make: Any, error: type[Exception], fix: str
) -> None:
    key = make()
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    path = _write(tmp_path / "other.pem", pem)
    for load in (keys.load_private_key, keys.load_public_key):
        with pytest.raises(error) as info:
            load(path)
        assert str(path) in str(info.value) and fix in str(info.value)
        assert "keygen" in str(info.value)
    pub = _write(
        tmp_path / "other.pub.pem",
        key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        ),
    )
    with pytest.raises(UnsupportedKeyError, match=r"other.pub.pem"):
        keys.load_public_key(pub)


def test_unreadable_garbage_and_encrypted_keys(tmp_path: Path) -> None:
    missing = tmp_path / "missing.pem"
    with pytest.raises(KeyLoadError, match=r"missing.pem.*no such file.*keygen"):
        keys.load_private_key(missing)
    garbage = _write(tmp_path / "garbage.pem", b"not a key\n")
    with pytest.raises(KeyLoadError, match=r"garbage.pem.*not a PEM private key"):
        keys.load_private_key(garbage)
    with pytest.raises(KeyLoadError, match=r"garbage.pem.*not a PEM public key"):
        keys.load_public_key(garbage)
    encrypted = _write(
        tmp_path / "enc.pem",
        keys.generate_private_key().private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.BestAvailableEncryption(b"pw"),
        ),
    )
    with pytest.raises(KeyLoadError, match=r"enc.pem.*encrypted.*nocrypt"):
        keys.load_private_key(encrypted)
    if os.geteuid() != 0:  # root reads anything
        unreadable = _write(tmp_path / "locked.pem", b"x")
        unreadable.chmod(0)
        with pytest.raises(KeyLoadError, match=r"locked.pem.*cannot read"):
            keys.load_private_key(unreadable)


# --- JWK ----------------------------------------------------------------------------------------


def _b64url_int(text: str) -> int:
    assert "=" not in text and "+" not in text and "/" not in text
    return int.from_bytes(base64.urlsafe_b64decode(text + "=" * (-len(text) % 4)), "big")


def test_public_jwk_fields_and_round_trip() -> None:
    for _ in range(8):  # several keys, so short coordinates (leading zero bytes) get exercised
        pub = keys.generate_private_key().public_key()
        jwk = keys.public_jwk(pub)
        numbers = pub.public_numbers()
        assert {k: jwk[k] for k in ("kty", "crv", "use", "alg")} == {
            "kty": "EC",
            "crv": "P-256",
            "use": "sig",
            "alg": "ES256",
        }
        assert jwk["kid"] == keys.keyid(pub)
        assert len(jwk["x"]) == len(jwk["y"]) == 43  # 32 bytes, base64url without padding
        assert _b64url_int(jwk["x"]) == numbers.x and _b64url_int(jwk["y"]) == numbers.y
        back = keys.jwk_to_public_key(jwk)
        assert back.public_numbers() == numbers
        assert "d" not in jwk


def test_jwk_rejections() -> None:
    jwk = keys.public_jwk(keys.generate_private_key())
    with pytest.raises(UnsupportedKeyError):
        keys.jwk_to_public_key({**jwk, "crv": "P-384"})
    with pytest.raises(UnsupportedKeyError):
        keys.jwk_to_public_key({**jwk, "kty": "RSA"})
    with pytest.raises(KeyLoadError, match="private"):
        keys.jwk_to_public_key({**jwk, "d": "AAAA"})
    with pytest.raises(KeyLoadError, match="32 bytes"):
        keys.jwk_to_public_key({**jwk, "x": jwk["x"][:-4]})
    # (x, y+1) is not on the curve.
    y = _b64url_int(jwk["y"])
    bad_y = base64.urlsafe_b64encode(((y + 1) % 2**256).to_bytes(32, "big")).rstrip(b"=")
    with pytest.raises(KeyLoadError, match="not on the P-256 curve"):
        keys.jwk_to_public_key({**jwk, "y": bad_y.decode()})
    with pytest.raises(KeyLoadError, match="JWKS"):
        keys.jwks_to_public_keys({"nokeys": []})


# --- key ring -----------------------------------------------------------------------------------


def test_keyring_public_keys_and_jwks_order_and_status() -> None:
    new, old1, old2 = (keys.generate_private_key() for _ in range(3))
    ring = keys.KeyRing(
        signing=new, retired=(old1.public_key(), old2.public_key(), old1.public_key())
    )
    ids = [keys.keyid(k) for k in ring.public_keys()]
    assert ids == [keys.keyid(new), keys.keyid(old1), keys.keyid(old2)]  # deduplicated
    jwks = ring.jwks()
    assert [j["kid"] for j in jwks["keys"]] == ids
    assert [j["status"] for j in jwks["keys"]] == ["current", "retired", "retired"]
    assert all("d" not in j for j in jwks["keys"])
    assert [keys.keyid(k) for k in keys.jwks_to_public_keys(jwks)] == ids
    # The current key listed as retired too is not repeated.
    assert len(keys.KeyRing(signing=new, retired=(new.public_key(),)).public_keys()) == 1
    # The repr shows key ids, never key material.
    assert keys.keyid(new) in repr(ring) and "PRIVATE" not in repr(ring)
    with pytest.raises(AttributeError):
        ring.signing = old1  # type: ignore[misc]


def test_dev_key_generated_once_with_0600_and_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "keys" / "dev-signing.pem"
    with (
        caplog.at_level(logging.WARNING, logger="certify.statement.keys"),
        pytest.warns(keys.DevKeyWarning, match="DEVELOPMENT"),
    ):
        first = keys.dev_signing_key(tmp_path)
    assert path.is_file() and _mode(path) == 0o600
    assert _mode(path.parent) == 0o700
    assert keys.load_private_key(path).private_numbers() == first.private_numbers()
    assert any("DEVELOPMENT" in r.getMessage() for r in caplog.records)
    st = path.stat()

    caplog.clear()
    with (
        caplog.at_level(logging.WARNING, logger="certify.statement.keys"),
        pytest.warns(keys.DevKeyWarning),
    ):
        second = keys.dev_signing_key(tmp_path)
    assert second.private_numbers() == first.private_numbers()  # reused, not regenerated
    st2 = path.stat()
    assert (st2.st_ino, st2.st_mtime_ns) == (st.st_ino, st.st_mtime_ns)
    assert any("DEVELOPMENT" in r.getMessage() for r in caplog.records)
    # The private key is never logged: neither its PEM nor its base64 body nor its scalar.
    pem = keys.private_pem(first).decode()
    body = "".join(pem.splitlines()[1:-1])
    log = caplog.text
    scalar = first.private_numbers().private_value
    for secret in (body, body[48:88], str(scalar), f"{scalar:x}", f"{scalar:064x}"):
        assert secret not in log


def test_load_keyring_configured_dev_and_retired(tmp_path: Path) -> None:
    configured = keys.generate_private_key()
    kpath, _ = keys.write_keypair(tmp_path / "conf" / "signing.pem", configured)
    retired_dir = tmp_path / "data" / "keys" / "retired"
    retired_dir.mkdir(parents=True)
    old_a, old_b = keys.generate_private_key(), keys.generate_private_key()
    (retired_dir / "a.pem").write_bytes(keys.public_pem(old_a))
    keys.write_keypair(retired_dir / "b.pem", old_b)  # b.pem (private) and b.pub.pem: same key
    (retired_dir / "notes.txt").write_text("ignored")

    with warnings.catch_warnings():
        warnings.simplefilter("error", keys.DevKeyWarning)  # a configured key must not warn
        ring = keys.load_keyring(kpath, tmp_path / "data")
    assert ring.keyid == keys.keyid(configured)
    assert [keys.keyid(k) for k in ring.retired] == [keys.keyid(old_a), keys.keyid(old_b)]
    assert not (tmp_path / "data" / "keys" / "dev-signing.pem").exists()

    with pytest.warns(keys.DevKeyWarning):
        dev_ring = keys.load_keyring(None, tmp_path / "data")
    dev = keys.load_private_key(tmp_path / "data" / "keys" / "dev-signing.pem")
    assert dev_ring.keyid == keys.keyid(dev)
    assert len(dev_ring.retired) == 2
    with pytest.raises(KeyLoadError, match=r"nope.pem"):
        keys.load_keyring(tmp_path / "nope.pem", tmp_path / "data")


def test_a_data_directory_the_dev_key_creates_is_private(tmp_path: Path) -> None:
    """`certify demo` on a fresh clone creates ./certify-data through the dev key: 0700 like its
    keys/ (Path.mkdir(parents=True) left it 0755, which the service then warned about); an
    existing directory keeps its mode."""
    old = os.umask(0o022)
    try:
        with pytest.warns(keys.DevKeyWarning):
            keys.dev_signing_key(tmp_path / "certify-data")
        existing = tmp_path / "mine"
        existing.mkdir(mode=0o755)
        os.chmod(existing, 0o755)
        keys.write_keypair(existing / "a" / "b" / "key.pem", keys.generate_private_key())
    finally:
        os.umask(old)
    assert _mode(tmp_path / "certify-data") == 0o700
    assert _mode(tmp_path / "certify-data" / "keys") == 0o700
    assert _mode(existing) == 0o755
    assert _mode(existing / "a") == _mode(existing / "a" / "b") == 0o700


# --- key use and revocation lists (issue 23 item 5) -----------------------------------------


def _signed_envelope(key: ec.EllipticCurvePrivateKey) -> dict[str, Any]:
    from certify.statement import attest

    statement = attest.build_statement(
        data={"x": [[0.0]], "y": [[1.0]]}, spec={"version": 1}, predicate={"p": 1}
    )
    return attest.sign_statement(statement, key)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"use": "enc"}, "use"),
        ({"use": "SIG"}, "use"),
        ({"key_ops": ["encrypt"]}, "key_ops"),
        ({"key_ops": "verify"}, "key_ops"),  # a string, not the list RFC 7517 §4.3 asks for
    ],
)
def test_a_jwk_that_is_not_for_signatures_never_verifies(change, field) -> None:
    from certify.base.errors import KeyUseError
    from certify.statement import attest

    key = keys.generate_private_key()
    env = _signed_envelope(key)
    jwk = {**keys.public_jwk(key), **change}
    for source in ({"keys": [jwk]}, [jwk]):
        with pytest.raises(KeyUseError, match=rf"JWK {keys.keyid(key)}\.{field}: "):
            attest.verify_envelope(env, source)
    # the same key material as a sig key (or with key_ops allowing verify) verifies
    for ok in ({}, {"use": "sig"}, {"key_ops": ["verify"]}, {"key_ops": ["sign", "verify"]}):
        jwk = {**keys.public_jwk(key), **ok}
        assert attest.verify_envelope(env, {"keys": [jwk]}).keyid == keys.keyid(key)
    # a revoked entry is refused whatever its use (it never verifies anyway)
    revoked = {**keys.public_jwk(key), "use": "enc", "status": "revoked"}
    assert keys.jwks_trusted_keys({"keys": [revoked]}).revoked_ids == {keys.keyid(key)}


def test_revocation_lists_refuse_a_key_whatever_its_source(tmp_path: Path) -> None:
    from certify.base.errors import RevokedKeyError
    from certify.statement import attest
    from certify.statement.revocation import load_revocation_file

    key, other = keys.generate_private_key(), keys.generate_private_key()
    env = _signed_envelope(key)
    kid = keys.keyid(key)
    jwks = {"keys": [{**keys.public_jwk(other)}, {**keys.public_jwk(key), "status": "revoked"}]}
    (tmp_path / "keys.json").write_text(json.dumps(jwks))
    (tmp_path / "ids.txt").write_text(f"# leaked\n\n{kid.upper()}  # upper case is the same id\n")
    _, pub = keys.write_keypair(tmp_path / "k.pem", key)
    for name in ("keys.json", "ids.txt", "k.pub.pem"):
        assert load_revocation_file(tmp_path / name) == {kid}, name
    # a PEM key (or a bare public key) alone verifies; with the list it is refused by name
    assert attest.verify_envelope(env, keys.load_public_key(pub)).keyid == kid
    for source in (
        key.public_key(),
        [key],
        keys.KeyRing(key),
        keys.TrustedKeys((key.public_key(),)),
    ):
        with pytest.raises(RevokedKeyError, match=f"key {kid}, which is revoked"):
            attest.verify_envelope(env, source, revoked=[kid])
    assert attest.verify_envelope(env, key.public_key(), revoked=[keys.keyid(other)]).keyid == kid
    for bad, where in ((["xyz"], r"revoked\[0\]"), ([kid, 7], r"revoked\[1\]")):
        with pytest.raises(KeyLoadError, match=where):
            attest.verify_envelope(env, key.public_key(), revoked=bad)
    (tmp_path / "bad.txt").write_text(f"{kid}\nnot-a-key-id\n")
    with pytest.raises(KeyLoadError, match=r"--revoked .*bad.txt\[1\]: 'not-a-key-id'"):
        load_revocation_file(tmp_path / "bad.txt")
