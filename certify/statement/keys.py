"""Signing keys: ECDSA P-256 key pairs as PEM files, key ids, JWK(S), and the service's key ring.

A key id is the hex SHA-256 of the DER SubjectPublicKeyInfo of the public key (the contract's
`keyid`). Private keys are written PKCS#8 PEM, unencrypted, with mode 0600 from the first byte on
disk; the public key goes beside it as `<name>.pub.pem`. Private key material is never logged,
returned in a JWK, or shown in a repr.

Key status (the ``status`` member of the service's JWKs; :data:`KEY_STATUSES`):

- ``current``: the key the service signs with now; verifies.
- ``retired``: a key it signed with before a rotation; still verifies the certificates signed
  with it (they stay valid).
- ``revoked``: a key that must no longer be trusted (e.g. leaked); **never verifies**, whatever
  the certificate's date, so a signature by it is refused (``RevokedKeyError``) even if it is
  mathematically valid. A key listed as revoked anywhere is revoked everywhere: revocation
  wins over any other listing of the same key.

The rule is applied in one place, :class:`TrustedKeys`, which the CLI, the SDK (``GET /keys``)
and ``POST /verify`` all hand to :func:`certify.statement.attest.verify_envelope`. A revocation
list (:mod:`certify.statement.revocation`: key ids, or the revoked entries of a JWKS) revokes
keys whatever their source, e.g. a PEM key given alone. Only JWKs for signatures verify
(``use`` ``sig``, ``key_ops`` with ``verify``; :func:`check_jwk_use`).
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import logging
import os
import tempfile
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from certify.base.errors import (
    KeyFileExistsError,
    KeyLoadError,
    KeyUseError,
    UnsupportedKeyError,
)
from certify.base.userfiles import MAX_JWKS_BYTES, MAX_KEY_BYTES, UserFileError, read_bounded_file

logger = logging.getLogger(__name__)

PrivateKey = ec.EllipticCurvePrivateKey
PublicKey = ec.EllipticCurvePublicKey

DEV_KEY_RELPATH = Path("keys") / "dev-signing.pem"
RETIRED_RELDIR = Path("keys") / "retired"
REVOKED_RELDIR = Path("keys") / "revoked"
#: The ``status`` of a JWK: current and retired keys verify, revoked ones never do.
KEY_STATUSES = ("current", "retired", "revoked")
_COORDINATE_BYTES = 32  # P-256 field elements are 32 bytes (RFC 7518 §6.2.1.2)


class DevKeyWarning(UserWarning):
    """A development signing key (generated on this machine, not configured) is in use."""


# ----------------------------------------------------------------------------------------------
# Key material
# ----------------------------------------------------------------------------------------------


def generate_private_key() -> PrivateKey:
    """A fresh ECDSA P-256 private key."""
    return ec.generate_private_key(ec.SECP256R1())


def _as_public(key: PublicKey | PrivateKey) -> PublicKey:
    if isinstance(key, ec.EllipticCurvePrivateKey):
        return key.public_key()
    if isinstance(key, ec.EllipticCurvePublicKey):
        return key
    raise TypeError(f"expected an ECDSA P-256 key, got {type(key).__name__}")


def _require_p256(key: PublicKey | PrivateKey, where: str) -> None:
    if not isinstance(key, ec.EllipticCurvePrivateKey | ec.EllipticCurvePublicKey):
        raise UnsupportedKeyError(
            f"{where}: a {type(key).__name__} key is not supported; certificates are signed with "
            "ECDSA P-256. Create one with `certify keygen --out key.pem`."
        )
    if not isinstance(key.curve, ec.SECP256R1):
        raise UnsupportedKeyError(
            f"{where}: an EC key on curve {key.curve.name} is not supported; only P-256 "
            "(secp256r1) is. Create one with `certify keygen --out key.pem`."
        )


def keyid(key: PublicKey | PrivateKey) -> str:
    """Hex SHA-256 of the DER SubjectPublicKeyInfo of the (public part of the) key."""
    der = _as_public(key).public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    return hashlib.sha256(der).hexdigest()


def private_pem(key: PrivateKey) -> bytes:
    """PKCS#8 PEM, unencrypted. Handle with care: this is the secret."""
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def public_pem(key: PublicKey | PrivateKey) -> bytes:
    """SubjectPublicKeyInfo PEM of the (public part of the) key."""
    return _as_public(key).public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------


def public_key_path(private_path: str | Path) -> Path:
    """Where the public key of `private_path` lives: key.pem -> key.pub.pem, key -> key.pub.pem."""
    p = Path(private_path)
    stem = p.name[: -len(".pem")] if p.name.endswith(".pem") else p.name
    return p.with_name(stem + ".pub.pem")


def _atomic_write(path: Path, data: bytes, mode: int, overwrite: bool) -> None:
    """Write `data` to `path` atomically with permission bits `mode`.

    The bytes go to a temporary file in the same directory that is created 0600 (mkstemp) and
    chmod-ed to `mode` before any byte is written, then moved into place: the final name never
    refers to a partial file or to one with broader permissions. Without `overwrite`, an existing
    file is never replaced, even under a race (hard link, which fails if the name exists).
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise KeyFileExistsError(
                    f"{path}: file exists; refusing to overwrite a key. Choose another path or "
                    "remove the old file first."
                ) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_keypair(
    path: str | Path, key: PrivateKey, *, overwrite: bool = False
) -> tuple[Path, Path]:
    """Write `key` as PKCS#8 PEM at `path` (0600) and its public key at `<name>.pub.pem` (0644).

    Missing parent directories are created with mode 0700. Returns (private path, public path).
    Raises KeyFileExistsError if either file exists and `overwrite` is false.
    """
    _require_p256(key, str(path))
    priv_path = Path(path)
    pub_path = public_key_path(priv_path)
    mkdir_private(priv_path.parent)
    if not overwrite:
        for p in (priv_path, pub_path):
            if p.exists():
                raise KeyFileExistsError(
                    f"{p}: file exists; refusing to overwrite a key. Choose another path or "
                    "remove the old file first."
                )
    _atomic_write(priv_path, private_pem(key), 0o600, overwrite)
    _atomic_write(pub_path, public_pem(key), 0o644, overwrite)
    return priv_path, pub_path


def _read(path: Path, what: str, max_bytes: int = MAX_KEY_BYTES) -> bytes:
    """A key file's bytes: a regular file of at most ``max_bytes`` (a FIFO or /dev/zero is
    refused before a byte is read)."""
    if not path.exists() and not path.is_symlink():
        raise KeyLoadError(
            f"{path}: no such file; give the path of a PEM {what} (create one with "
            "`certify keygen --out key.pem`)."
        )
    try:
        return read_bounded_file(path, str(path), max_bytes)
    except UserFileError as exc:
        raise KeyLoadError(
            f"{exc}; give the {what} file (check the path and its permissions)."
        ) from None


def _load_private_pem(data: bytes, where: str) -> PrivateKey:
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise KeyLoadError(
            f"{where}: the private key is encrypted; give an unencrypted PKCS#8 PEM "
            "(e.g. `openssl pkcs8 -topk8 -nocrypt -in IN -out OUT`)."
        ) from None
    except ValueError:
        raise KeyLoadError(
            f"{where}: not a PEM private key; give a PKCS#8 PEM ECDSA P-256 key "
            "(create one with `certify keygen --out key.pem`)."
        ) from None
    except UnsupportedAlgorithm as exc:
        raise UnsupportedKeyError(
            f"{where}: unsupported key ({exc}); use an ECDSA P-256 key "
            "(create one with `certify keygen --out key.pem`)."
        ) from None
    _require_p256(key, where)  # type: ignore[arg-type]
    return key  # type: ignore[return-value]


def load_private_key(path: str | Path) -> PrivateKey:
    """Load an ECDSA P-256 private key from a PEM file (PKCS#8 or SEC1, unencrypted)."""
    p = Path(path)
    return _load_private_pem(_read(p, "private key"), str(p))


def load_public_key(path: str | Path) -> PublicKey:
    """Load an ECDSA P-256 public key from a PEM file; a private-key PEM gives its public key."""
    p = Path(path)
    data = _read(p, "public key")
    if b"PRIVATE KEY-----" in data:
        return _load_private_pem(data, str(p)).public_key()
    try:
        key = serialization.load_pem_public_key(data)
    except ValueError:
        raise KeyLoadError(
            f"{p}: not a PEM public key; give the `.pub.pem` written by `certify keygen` "
            "(or the private key PEM itself)."
        ) from None
    except UnsupportedAlgorithm as exc:
        raise UnsupportedKeyError(
            f"{p}: unsupported key ({exc}); use an ECDSA P-256 key."
        ) from None
    _require_p256(key, str(p))  # type: ignore[arg-type]
    return key  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# JWK (RFC 7517 / RFC 7518 §6.2)
# ----------------------------------------------------------------------------------------------


def _b64url(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _b64url_decode(text: str, where: str) -> bytes:
    if not isinstance(text, str):
        raise KeyLoadError(f"{where}: expected a base64url string, got {type(text).__name__}.")
    try:
        return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))
    except (ValueError, TypeError):
        raise KeyLoadError(f"{where}: not base64url.") from None


def public_jwk(key: PublicKey | PrivateKey) -> dict[str, str]:
    """The public key as a JWK: kty EC, crv P-256, x, y (base64url, no padding), kid = keyid."""
    pub = _as_public(key)
    _require_p256(pub, "public_jwk")
    numbers = pub.public_numbers()
    return {
        "kty": "EC",
        "crv": "P-256",
        "x": _b64url(numbers.x.to_bytes(_COORDINATE_BYTES, "big")),
        "y": _b64url(numbers.y.to_bytes(_COORDINATE_BYTES, "big")),
        "kid": keyid(pub),
        "use": "sig",
        "alg": "ES256",
    }


def jwk_to_public_key(jwk: Mapping[str, Any]) -> PublicKey:
    """The public key of a P-256 JWK. `kid` is not trusted: key ids are recomputed from the key."""
    if not isinstance(jwk, Mapping):
        raise KeyLoadError(f"JWK: expected a JSON object, got {type(jwk).__name__}.")
    kid = jwk.get("kid", "?")
    where = f"JWK {kid}"
    if "d" in jwk:
        raise KeyLoadError(
            f"{where}: contains a private key ('d'); only public JWKs are accepted — never "
            "publish the private part."
        )
    if jwk.get("kty") != "EC" or jwk.get("crv") != "P-256":
        raise UnsupportedKeyError(
            f"{where}: kty={jwk.get('kty')!r}, crv={jwk.get('crv')!r}; only kty 'EC' with crv "
            "'P-256' is supported."
        )
    if jwk.get("alg", "ES256") != "ES256":
        raise UnsupportedKeyError(f"{where}: alg={jwk.get('alg')!r}; only 'ES256' is supported.")
    x = _b64url_decode(jwk.get("x"), f"{where}.x")  # type: ignore[arg-type]
    y = _b64url_decode(jwk.get("y"), f"{where}.y")  # type: ignore[arg-type]
    if len(x) != _COORDINATE_BYTES or len(y) != _COORDINATE_BYTES:
        raise KeyLoadError(f"{where}: x and y must each be 32 bytes for P-256.")
    try:
        return ec.EllipticCurvePublicNumbers(
            int.from_bytes(x, "big"), int.from_bytes(y, "big"), ec.SECP256R1()
        ).public_key()
    except ValueError:
        raise KeyLoadError(f"{where}: the point (x, y) is not on the P-256 curve.") from None


def check_jwk_use(jwk: Mapping[str, Any]) -> None:
    """Raise KeyUseError unless the JWK may verify signatures (RFC 7517 §4.2–4.3): ``use``
    absent or ``"sig"``, and ``key_ops`` absent or a list containing ``"verify"``. An
    encryption key (``"use": "enc"``) never verifies a certificate, whatever its material."""
    where = f"JWK {jwk.get('kid', '?')}"
    use = jwk.get("use", "sig")
    if use != "sig":
        raise KeyUseError(
            f"{where}.use: {use!r}; only keys with use 'sig' verify signatures (an encryption "
            "key is not a signing key): give the signer's JWKS (GET /keys) or its PEM"
        )
    ops = jwk.get("key_ops")
    if ops is not None and (not isinstance(ops, list) or "verify" not in ops):
        raise KeyUseError(
            f"{where}.key_ops: {ops!r} does not include 'verify'; only keys whose key_ops allow "
            "'verify' verify signatures"
        )


def jwk_status(jwk: Mapping[str, Any]) -> str:
    """The JWK's ``status`` (absent: ``current``); anything but :data:`KEY_STATUSES` is refused
    rather than guessed, so an unknown word never makes a key trusted."""
    status = jwk.get("status", "current") if isinstance(jwk, Mapping) else "current"
    if status not in KEY_STATUSES:
        raise KeyLoadError(
            f"JWK {jwk.get('kid', '?')}: status {status!r} is not one of {', '.join(KEY_STATUSES)}"
        )
    return str(status)


def _dedupe(keys: Iterable[PublicKey], exclude: Iterable[str] = ()) -> tuple[PublicKey, ...]:
    seen = set(exclude)
    out: list[PublicKey] = []
    for k in keys:
        kid = keyid(k)
        if kid not in seen:
            seen.add(kid)
            out.append(k)
    return tuple(out)


@dataclass(frozen=True)
class TrustedKeys:
    """What a verifier trusts: the keys that verify (current and retired) and the revoked keys
    that never do. Keys are compared by key id (their material), never by a claimed ``kid``; a
    key that is both accepted and revoked is revoked."""

    accepted: tuple[PublicKey, ...]
    revoked: tuple[PublicKey, ...] = ()
    #: Key ids revoked by a revocation list, without their key material (a given key with one
    #: of these ids moves from ``accepted`` to ``revoked``).
    revoked_keyids: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        listed = frozenset(self.revoked_keyids)
        moved = (k for k in self.accepted if keyid(k) in listed)
        revoked = _dedupe((*self.revoked, *moved))
        object.__setattr__(self, "revoked_keyids", listed)
        object.__setattr__(self, "revoked", revoked)
        object.__setattr__(
            self, "accepted", _dedupe(self.accepted, exclude=(keyid(k) for k in revoked))
        )

    @property
    def revoked_ids(self) -> frozenset[str]:
        return frozenset(keyid(k) for k in self.revoked) | self.revoked_keyids

    def revoking(self, keyids: Iterable[str]) -> TrustedKeys:
        """These keys with the key ids ``keyids`` revoked too (a revocation list)."""
        extra = frozenset(keyids)
        if extra <= self.revoked_keyids:
            return self
        return TrustedKeys(self.accepted, self.revoked, self.revoked_keyids | extra)


def jwks_trusted_keys(jwks: Mapping[str, Any]) -> TrustedKeys:
    """The keys of a JWKS `{"keys": [...]}` (e.g. the service's `GET /keys`) by status."""
    keys = jwks.get("keys") if isinstance(jwks, Mapping) else None
    if not isinstance(keys, list):
        raise KeyLoadError('JWKS: expected a JSON object {"keys": [...]}.')
    return jwk_list_trusted_keys(keys)


def jwk_list_trusted_keys(jwks: Iterable[Mapping[str, Any]]) -> TrustedKeys:
    """A list of JWKs, split into the accepted and the revoked ones by their ``status``."""
    accepted: list[PublicKey] = []
    revoked: list[PublicKey] = []
    for j in jwks:
        status = jwk_status(j)
        if status != "revoked":  # a revoked key is refused whatever its use
            check_jwk_use(j)
        (revoked if status == "revoked" else accepted).append(jwk_to_public_key(j))
    return TrustedKeys(tuple(accepted), tuple(revoked))


def jwks_to_public_keys(jwks: Mapping[str, Any]) -> tuple[PublicKey, ...]:
    """The public keys of a JWKS that verify: current and retired ones; revoked ones are left
    out (use :func:`jwks_trusted_keys` to refuse them by name)."""
    return jwks_trusted_keys(jwks).accepted


def jwks_file_keys(path: str | Path) -> TrustedKeys:
    """The keys of a JWKS file (``GET /keys`` saved), a regular file of at most
    ``MAX_JWKS_BYTES``."""
    from certify.base import jsonio
    from certify.base.errors import JSONInputError

    p = Path(path)
    raw = _read(p, "JWKS", MAX_JWKS_BYTES)
    try:  # the one strict parser: a repeated key in a key file is refused, not last-wins
        doc = jsonio.loads(raw, max_bytes=MAX_JWKS_BYTES)
    except JSONInputError as e:
        raise KeyLoadError(
            f"--key {p}: not a strict JSON JWKS file ({e}); give the document of GET /keys"
        ) from None
    return jwks_trusted_keys(doc)


# ----------------------------------------------------------------------------------------------
# Key ring
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KeyRing:
    """The current signing key, the public keys of retired ones (still accepted to verify) and
    of revoked ones (published as revoked, never accepted)."""

    signing: PrivateKey = field(repr=False)
    retired: tuple[PublicKey, ...] = ()
    revoked: tuple[PublicKey, ...] = ()

    def __post_init__(self) -> None:
        _require_p256(self.signing, "KeyRing.signing")
        for k in (*self.retired, *self.revoked):
            _require_p256(k, "KeyRing.retired/revoked")
        revoked = _dedupe(self.revoked)
        revoked_ids = {keyid(k) for k in revoked}
        if keyid(self.signing) in revoked_ids:
            raise KeyLoadError(
                f"the signing key {keyid(self.signing)} is revoked (it is in keys/revoked); "
                "configure a new key with CERTIFY_SIGNING_KEY (`certify keygen --out key.pem`)"
            )
        object.__setattr__(self, "revoked", revoked)
        object.__setattr__(
            self,
            "retired",
            _dedupe(self.retired, exclude=(keyid(self.signing), *revoked_ids)),
        )

    @property
    def keyid(self) -> str:
        """Key id of the current signing key."""
        return keyid(self.signing)

    def public_keys(self) -> tuple[PublicKey, ...]:
        """Current public key first, then the retired ones."""
        return (self.signing.public_key(), *self.retired)

    def trusted(self) -> TrustedKeys:
        """The ring as a verifier sees it: current and retired accepted, revoked refused."""
        return TrustedKeys(self.public_keys(), self.revoked)

    def jwks(self) -> dict[str, list[dict[str, str]]]:
        """`{"keys": [...]}`: current key first (status "current"), then retired ("retired"),
        then revoked ("revoked": published so that verifiers refuse them)."""
        current = {**public_jwk(self.signing), "status": "current"}
        retired = [{**public_jwk(k), "status": "retired"} for k in self.retired]
        revoked = [{**public_jwk(k), "status": "revoked"} for k in self.revoked]
        return {"keys": [current, *retired, *revoked]}

    def __repr__(self) -> str:
        return (
            f"KeyRing(keyid={self.keyid!r}, retired={[keyid(k) for k in self.retired]!r}, "
            f"revoked={[keyid(k) for k in self.revoked]!r})"
        )


def mkdir_private(directory: Path) -> None:
    """Create ``directory`` and each missing parent 0700 (``Path.mkdir(mode=, parents=True)``
    gives the mode to the last one only: the parents get 0777 & ~umask). Existing directories
    are left as they are."""
    missing = [d for d in (directory, *directory.parents) if not d.exists()]
    for d in reversed(missing):
        try:
            d.mkdir(mode=0o700)
        except FileExistsError:  # a concurrent first call made it
            continue
        os.chmod(d, 0o700)  # whatever the umask


def dev_signing_key(data_dir: str | Path) -> PrivateKey:
    """The development signing key at `data_dir/keys/dev-signing.pem`, generated on first use.

    Generated once (0600, in a 0700 directory) and reused afterwards; concurrent first calls agree
    on one key. Every call warns (logging and DevKeyWarning) that a development key is in use.
    """
    path = Path(data_dir) / DEV_KEY_RELPATH
    mkdir_private(path.parent)  # the data directory too, when this creates it
    os.chmod(path.parent, 0o700)
    if path.exists():
        key = load_private_key(path)
        action = "using"
    else:
        try:
            write_keypair(path, generate_private_key())
            action = "generated"
        except KeyFileExistsError:  # another process won the race; use its key
            action = "using"
        key = load_private_key(path)
    message = (
        f"{action} a DEVELOPMENT signing key {path} (keyid {keyid(key)}): certificates signed "
        "with it prove nothing outside this machine. Configure a real key with "
        "CERTIFY_SIGNING_KEY=/path/key.pem (create one with `certify keygen --out key.pem`)."
    )
    logger.warning(message)
    warnings.warn(message, DevKeyWarning, stacklevel=2)
    return key


def _load_key_dir(directory: Path) -> tuple[PublicKey, ...]:
    if not directory.is_dir():
        return ()
    return _dedupe(load_public_key(p) for p in sorted(directory.glob("*.pem")))


def load_retired_keys(data_dir: str | Path) -> tuple[PublicKey, ...]:
    """Public keys of `data_dir/keys/retired/*.pem` (public or private PEM), sorted by file name."""
    return _load_key_dir(Path(data_dir) / RETIRED_RELDIR)


def load_revoked_keys(data_dir: str | Path) -> tuple[PublicKey, ...]:
    """Public keys of `data_dir/keys/revoked/*.pem`: never accepted, published as revoked."""
    return _load_key_dir(Path(data_dir) / REVOKED_RELDIR)


def load_keyring(signing_key_path: str | Path | None, data_dir: str | Path) -> KeyRing:
    """The service's key ring: the configured key (or the dev key if none), retired and revoked
    keys. Raises KeyLoadError if the signing key itself is revoked."""
    if signing_key_path is None or str(signing_key_path) == "":
        signing = dev_signing_key(data_dir)
    else:
        signing = load_private_key(signing_key_path)
    return KeyRing(
        signing=signing, retired=load_retired_keys(data_dir), revoked=load_revoked_keys(data_dir)
    )
