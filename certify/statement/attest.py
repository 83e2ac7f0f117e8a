"""Certificates: canonical JSON, the in-toto Statement v1, and DSSE v1 sign / verify.

A certificate is a DSSE envelope (https://github.com/secure-systems-lab/dsse, protocol v1)
whose payload is the RFC 8785 canonical JSON of an in-toto Statement v1
(https://github.com/in-toto/attestation/blob/main/spec/v1/statement.md). Signatures are ECDSA
P-256 / SHA-256 over DSSE's pre-authentication encoding PAE(payloadType, payload), DER-encoded
and base64; `keyid` is the hex SHA-256 of the signer's DER SubjectPublicKeyInfo.

Verification authenticates the raw payload bytes before parsing them; the keyid of an envelope's
signature is only a hint (DSSE): every given key is tried, and the keyid reported is the one
computed from the key that verified.

The envelope has one accepted byte form (no malleability): payload and signatures in standard
padded base64 (RFC 4648 §4) and low-S DER signatures (s ≤ n/2); the signer emits exactly that
and the verifier refuses anything else naming the field.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import importlib.metadata
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import (
    decode_dss_signature,
    encode_dss_signature,
)

from certify.base import jsonio
from certify.base import stack as _stack
from certify.base.canonical import canonical_json
from certify.base.errors import (
    FieldProblem,
    InvalidStatementError,
    KeyLoadError,
    MalformedEnvelopeError,
    MalformedSignatureError,
    MissingSignatureError,
    PayloadTypeError,
    RevokedKeyError,
    SignatureMismatchError,
    SpecMismatchError,
)
from certify.statement import keys as _keys
from certify.statement.keys import KeyRing, PrivateKey, PublicKey, TrustedKeys
from certify.statement.revocation import parse_keyids

PAYLOAD_TYPE = "application/vnd.in-toto+json"
STATEMENT_TYPE = "https://in-toto.io/Statement/v1"
PREDICATE_TYPE = "https://funnel-certify.dev/reachability/v1"
SUBJECT_NAME = "dataset"
SOFTWARE_NAME = "funnel-certify"

# Fields build_statement adds to the predicate; a caller's predicate may not set them.
RESERVED_PREDICATE_FIELDS = ("spec_digest", "software", "created")

# An envelope with more signatures than this is rejected before any ECDSA work (bounded cost).
MAX_SIGNATURES = 16

_HEX64 = re.compile(r"[0-9a-f]{64}")

#: The order n of the P-256 group (SEC 2 §2.4.2). A signature (r, s) verifies exactly as
#: (r, n − s) does; only the low-S one (s ≤ n/2) is accepted and emitted, so a certificate has
#: one signature byte string per signing, not two.
P256_ORDER = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551


# ----------------------------------------------------------------------------------------------
# Canonical JSON and digests
# ----------------------------------------------------------------------------------------------


def _sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def dataset_digest(data: Mapping[str, Any]) -> str:
    """Hex SHA-256 of the RFC 8785 canonical JSON of the spec's `data` object (the subject)."""
    return _sha256_hex(canonical_json(data))


def spec_digest(spec: Mapping[str, Any]) -> str:
    """Hex SHA-256 of the RFC 8785 canonical JSON of the whole spec."""
    return _sha256_hex(canonical_json(spec))


def check_spec_digest(predicate: Mapping[str, Any], spec: Mapping[str, Any]) -> None:
    """SpecMismatchError (field ``spec``) unless ``spec`` is the one the certificate with this
    predicate was computed from (its ``spec_digest``): replay and export read the spec's data."""
    expected = str(predicate.get("spec_digest"))
    got = spec_digest(spec)
    if got != expected:
        raise SpecMismatchError(
            FieldProblem(
                "spec",
                f"its digest sha256:{got[:16]}… is not the certificate's spec_digest "
                f"sha256:{expected[:16]}…: this is not the spec the certificate was computed "
                "from (a changed datum, setting or seed changes the digest); give that spec",
            )
        )


# ----------------------------------------------------------------------------------------------
# in-toto Statement v1
# ----------------------------------------------------------------------------------------------


def software_version() -> str:
    """This package's version: `certify.__version__` if set, else the installed distribution's."""
    import certify

    version = getattr(certify, "__version__", None)
    if isinstance(version, str) and version:
        return version
    try:
        return importlib.metadata.version(SOFTWARE_NAME)
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


def rfc3339_utc(moment: datetime) -> str:
    """`moment` as RFC 3339 UTC with whole seconds, e.g. 2026-12-13T15:20:00Z."""
    if moment.tzinfo is None or moment.utcoffset() is None:
        raise ValueError("created must be timezone-aware (e.g. datetime.now(UTC))")
    return moment.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def build_statement(
    *,
    data: Mapping[str, Any],
    spec: Mapping[str, Any],
    predicate: Mapping[str, Any],
    created: datetime | None = None,
    stack: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The in-toto Statement v1 certifying `predicate` for the dataset `data` of `spec`.

    The predicate gets `spec_digest`, `software: {name, version, <numerical stack>}` and
    `created` (RFC 3339 UTC, default now) added to the given sections. The stack
    (:func:`certify.base.stack.collect`: Python, numpy, scipy, BLAS with kernel and threads, CPU,
    lock digest) is this process's unless ``stack`` gives its JSON. The result is plain JSON
    (a fresh copy, as it will read back after signing and verifying).
    """
    clash = [k for k in RESERVED_PREDICATE_FIELDS if k in predicate]
    if clash:
        raise ValueError(f"predicate must not set {clash}: build_statement adds these fields")
    full = {
        **predicate,
        "spec_digest": spec_digest(spec),
        "software": {
            "name": SOFTWARE_NAME,
            "version": software_version(),
            **(_stack.collect().to_json() if stack is None else dict(stack)),
        },
        "created": rfc3339_utc(created if created is not None else datetime.now(UTC)),
    }
    statement = {
        "_type": STATEMENT_TYPE,
        "subject": [{"name": SUBJECT_NAME, "digest": {"sha256": dataset_digest(data)}}],
        "predicateType": PREDICATE_TYPE,
        "predicate": full,
    }
    return json.loads(canonical_json(statement))


def _statement_problem(statement: Any) -> str | None:
    """Why `statement` is not an in-toto Statement v1 of our predicate type, or None."""
    if not isinstance(statement, Mapping):
        return "the statement is not a JSON object"
    if statement.get("_type") != STATEMENT_TYPE:
        return f"_type is {statement.get('_type')!r}, expected {STATEMENT_TYPE!r}"
    if statement.get("predicateType") != PREDICATE_TYPE:
        return f"predicateType is {statement.get('predicateType')!r}, expected {PREDICATE_TYPE!r}"
    subject = statement.get("subject")
    if not isinstance(subject, list) or not subject:
        return "subject must be a non-empty list"
    for i, s in enumerate(subject):
        if not isinstance(s, Mapping) or not isinstance(s.get("digest"), Mapping):
            return f"subject[{i}] must be an object with a digest object"
        digest = s["digest"]
        if not digest or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in digest.items()
        ):
            return f"subject[{i}].digest must map algorithm names to hex strings"
    if not any(
        s.get("name") == SUBJECT_NAME and _HEX64.fullmatch(str(s["digest"].get("sha256", "")))
        for s in subject
    ):
        return f"no subject named {SUBJECT_NAME!r} with a sha256 digest (64 lowercase hex)"
    predicate = statement.get("predicate")
    if not isinstance(predicate, Mapping):
        return "predicate must be a JSON object"
    if not _HEX64.fullmatch(str(predicate.get("spec_digest", ""))):
        return "predicate.spec_digest must be 64 lowercase hex characters"
    software = predicate.get("software")
    if not (
        isinstance(software, Mapping)
        and isinstance(software.get("name"), str)
        and isinstance(software.get("version"), str)
    ):
        return "predicate.software must be {name, version} strings"
    created = predicate.get("created")
    if not isinstance(created, str):
        return "predicate.created must be an RFC 3339 string"
    try:
        parsed = datetime.fromisoformat(created)
    except ValueError:
        return f"predicate.created {created!r} is not RFC 3339"
    if parsed.tzinfo is None:
        return f"predicate.created {created!r} has no time zone"
    return None


def check_statement(statement: Any) -> None:
    """Raise InvalidStatementError unless `statement` is an in-toto Statement v1 of ours."""
    problem = _statement_problem(statement)
    if problem:
        raise InvalidStatementError(f"not an in-toto Statement v1 of {PREDICATE_TYPE}: {problem}")


# ----------------------------------------------------------------------------------------------
# DSSE v1
# ----------------------------------------------------------------------------------------------


def pae(payload_type: str, payload: bytes) -> bytes:
    """DSSE v1 pre-authentication encoding.

    PAE(type, body) = "DSSEv1" SP LEN(type) SP type SP LEN(body) SP body, where LEN is the
    ASCII decimal byte length (no leading zeros) and type is UTF-8 (DSSE protocol.md).
    """
    t = payload_type.encode("utf-8")
    return b"DSSEv1 %d %b %d %b" % (len(t), t, len(payload), payload)


def _b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def b64decode_any(text: str) -> bytes:
    """Decode standard or URL-safe base64, with or without padding (lenient; for display only:
    verification reads only :func:`b64decode_canonical`).

    Raises ValueError on anything else (characters outside the alphabets, bad length).
    """
    if not isinstance(text, str):
        raise ValueError(f"expected a base64 string, got {type(text).__name__}")
    unpadded = text.rstrip("=")
    if len(text) - len(unpadded) > 2 or len(unpadded) % 4 == 1:
        raise ValueError("bad base64 length or padding")
    standard = unpadded.replace("-", "+").replace("_", "/")
    try:
        return base64.b64decode(standard + "=" * (-len(standard) % 4), validate=True)
    except binascii.Error as exc:
        raise ValueError(f"not base64: {exc}") from None


def b64decode_canonical(text: object, field: str) -> bytes:
    """Decode the contract's base64, the one form the signer writes: RFC 4648 §4, standard
    alphabet (``+``, ``/``) with ``=`` padding to a multiple of 4 characters, zero pad bits.

    Anything else that some decoder would accept (URL-safe ``-``/``_``, missing or extra
    padding, non-zero pad bits, whitespace) is refused with a ValueError naming ``field``, so
    two different byte strings never verify as the same certificate (no malleability).
    """
    if not isinstance(text, str):
        raise ValueError(f"{field}: expected a base64 string, got {type(text).__name__}")
    fix = "use standard base64 (RFC 4648 §4: alphabet A-Z a-z 0-9 + /, '=' padding)"
    if "-" in text or "_" in text:
        raise ValueError(f"{field}: URL-safe base64 ('-' or '_') is not accepted; {fix}")
    if len(text) % 4:
        raise ValueError(
            f"{field}: base64 of {len(text)} characters is not padded to a multiple of 4; {fix}"
        )
    try:
        data = base64.b64decode(text, validate=True)
    except binascii.Error as exc:
        raise ValueError(f"{field}: not base64 ({exc}); {fix}") from None
    if base64.b64encode(data).decode("ascii") != text:
        raise ValueError(f"{field}: not the canonical base64 of its bytes (pad bits); {fix}")
    return data


def low_s(sig: bytes) -> bytes:
    """The DER ECDSA P-256 signature ``sig`` with s replaced by n − s when s > n/2 (both verify;
    the low-S one is the canonical form, BIP 62 / RFC 6979 practice)."""
    r, s = decode_dss_signature(sig)
    return encode_dss_signature(r, P256_ORDER - s) if s > P256_ORDER // 2 else sig


def check_signature_encoding(sig: bytes, field: str) -> None:
    """Raise ValueError naming ``field`` unless ``sig`` is the canonical DER of a low-S ECDSA
    P-256 signature: DER SEQUENCE {r, s} as it re-encodes, 0 < r, s < n, and s ≤ n/2."""
    try:
        r, s = decode_dss_signature(sig)
    except ValueError:
        raise ValueError(f"{field}: not a DER ECDSA signature SEQUENCE {{r, s}}") from None
    if encode_dss_signature(r, s) != sig:
        raise ValueError(f"{field}: not the canonical (minimal) DER of its (r, s)")
    if not (0 < r < P256_ORDER and 0 < s < P256_ORDER):
        raise ValueError(f"{field}: r and s must lie in [1, n − 1] of P-256")
    if s > P256_ORDER // 2:
        raise ValueError(
            f"{field}: high-S ECDSA signature (s > n/2) refused: (r, n − s) is the same "
            "signature in its canonical low-S form; re-sign with a low-S signer (e.g. certify)"
        )


def _signing_keys(keys: PrivateKey | KeyRing | Iterable[PrivateKey]) -> tuple[PrivateKey, ...]:
    if isinstance(keys, KeyRing):
        return (keys.signing,)
    if isinstance(keys, ec.EllipticCurvePrivateKey):
        out: tuple[Any, ...] = (keys,)
    else:
        out = tuple(keys)
    if not out:
        raise ValueError("sign_statement needs at least one private key")
    for k in out:
        if not isinstance(k, ec.EllipticCurvePrivateKey) or not isinstance(k.curve, ec.SECP256R1):
            raise TypeError(f"expected ECDSA P-256 private keys, got {type(k).__name__}")
    return out


def sign_payload(
    payload: bytes,
    keys: PrivateKey | KeyRing | Iterable[PrivateKey],
    payload_type: str = PAYLOAD_TYPE,
) -> dict[str, Any]:
    """A DSSE envelope of arbitrary `payload` bytes, one ECDSA P-256 signature per key (low-S,
    standard padded base64: the one form :func:`verify_envelope` accepts)."""
    message = pae(payload_type, payload)
    signatures = [
        {
            "keyid": _keys.keyid(k),
            "sig": _b64encode(low_s(k.sign(message, ec.ECDSA(hashes.SHA256())))),
        }
        for k in _signing_keys(keys)
    ]
    return {"payloadType": payload_type, "payload": _b64encode(payload), "signatures": signatures}


def sign_statement(
    statement: Mapping[str, Any], keys: PrivateKey | KeyRing | Iterable[PrivateKey]
) -> dict[str, Any]:
    """The certificate: a DSSE envelope of the canonical JSON of `statement`, signed by each key.

    `keys`: a private key, several (e.g. old and new during a rotation), or a KeyRing (its
    current signing key). The statement is checked first, so a signed certificate always
    passes `verify_envelope`.
    """
    check_statement(statement)
    return sign_payload(canonical_json(statement), keys)


# ----------------------------------------------------------------------------------------------
# Verification
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Verified:
    """A verified certificate: which key signed it and what it says."""

    keyid: str
    statement: dict[str, Any]
    payload_type: str
    payload: bytes


def _strict_json(data: str | bytes) -> Any:
    """The one strict JSON reader (:func:`certify.base.jsonio.loads`): no duplicate keys, no
    NaN/Infinity, bounded depth and size. ``certify verify`` and ``POST /verify`` both use it."""
    return jsonio.loads(data)


def envelope_from_bytes(data: str | bytes | Mapping[str, Any]) -> dict[str, Any]:
    """Parse a DSSE envelope and check its structure (not its signatures).

    Returns `{"payloadType", "payload", "signatures"}` with the payload still base64 (as
    given); unknown fields are dropped. Raises MalformedEnvelopeError or MissingSignatureError.
    """
    if isinstance(data, str | bytes | bytearray):
        try:
            env = _strict_json(bytes(data) if isinstance(data, bytearray) else data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise MalformedEnvelopeError(f"the envelope is not JSON: {exc}") from None
    else:
        env = data
    if not isinstance(env, Mapping):
        raise MalformedEnvelopeError(
            f"the envelope must be a JSON object, got {type(env).__name__}"
        )
    for name in ("payloadType", "payload"):
        if name not in env:
            raise MalformedEnvelopeError(f"the envelope has no {name!r} field")
        if not isinstance(env[name], str):
            raise MalformedEnvelopeError(
                f"the envelope's {name!r} must be a string, got {type(env[name]).__name__}"
            )
    if "signatures" not in env:
        raise MissingSignatureError("the envelope has no 'signatures' field: it is unsigned")
    signatures = env["signatures"]
    if not isinstance(signatures, list):
        raise MalformedEnvelopeError(
            f"the envelope's 'signatures' must be a list, got {type(signatures).__name__}"
        )
    if not signatures:
        raise MissingSignatureError("the envelope's 'signatures' list is empty: it is unsigned")
    if len(signatures) > MAX_SIGNATURES:
        raise MalformedEnvelopeError(
            f"the envelope carries {len(signatures)} signatures; at most {MAX_SIGNATURES} accepted"
        )
    for i, s in enumerate(signatures):
        if not isinstance(s, Mapping):
            raise MalformedEnvelopeError(f"signatures[{i}] must be an object")
        if "keyid" in s and not isinstance(s["keyid"], str):
            raise MalformedEnvelopeError(f"signatures[{i}].keyid must be a string")
    return {
        "payloadType": env["payloadType"],
        "payload": env["payload"],
        "signatures": [dict(s) for s in signatures],
    }


def _payload_bytes(env: Mapping[str, Any]) -> bytes:
    try:
        return b64decode_canonical(env["payload"], "payload")
    except ValueError as exc:
        raise MalformedEnvelopeError(f"the envelope's {exc}") from None


def _decode_statement(payload: bytes) -> dict[str, Any]:
    try:
        statement = _strict_json(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidStatementError(f"the payload is not JSON: {exc}") from None
    check_statement(statement)
    return statement


def statement_from_envelope(envelope: str | bytes | Mapping[str, Any]) -> dict[str, Any]:
    """UNVERIFIED: the statement of an envelope, decoded without checking any signature.

    For display (e.g. plots of a certificate already verified elsewhere); never for a decision.
    Use `verify_envelope` to trust what it says.
    """
    env = envelope_from_bytes(envelope)
    return _decode_statement(_payload_bytes(env))


KeySource = (
    PublicKey
    | PrivateKey
    | KeyRing
    | TrustedKeys
    | Mapping[str, Any]
    | Sequence[PublicKey | PrivateKey | Mapping[str, Any]]
)


def trusted_keys(keys: KeySource) -> TrustedKeys:
    """What ``keys`` trusts and refuses: one key, a KeyRing (its revoked keys refused), a
    :class:`TrustedKeys`, a JWKS `{"keys": [...]}` or a sequence of keys or JWK objects (JWKs
    with ``status: revoked`` refused, see :mod:`certify.statement.keys`)."""
    if isinstance(keys, TrustedKeys):
        trust = keys
    elif isinstance(keys, KeyRing):
        trust = keys.trusted()
    elif isinstance(keys, Mapping):
        trust = _keys.jwks_trusted_keys(keys)
    else:
        items: list[Any] = (
            [keys]
            if isinstance(keys, ec.EllipticCurvePublicKey | ec.EllipticCurvePrivateKey)
            else list(keys)
        )
        accepted: list[PublicKey] = []
        for k in items:
            if isinstance(k, ec.EllipticCurvePrivateKey):
                accepted.append(k.public_key())
            elif isinstance(k, ec.EllipticCurvePublicKey):
                accepted.append(k)
            elif not isinstance(k, Mapping):
                raise KeyLoadError(f"not a verification key: {type(k).__name__}")
        from_jwks = _keys.jwk_list_trusted_keys([k for k in items if isinstance(k, Mapping)])
        trust = TrustedKeys((*accepted, *from_jwks.accepted), from_jwks.revoked)
    if not trust.accepted and not trust.revoked:
        raise KeyLoadError("no public key given to verify with")
    return trust


def verification_keys(keys: KeySource) -> tuple[PublicKey, ...]:
    """The public keys that ``keys`` accepts (revoked ones left out; see :func:`trusted_keys`)."""
    accepted = trusted_keys(keys).accepted
    if not accepted:
        raise KeyLoadError("no public key given to verify with (every given key is revoked)")
    return accepted


def _ecdsa_verifies(key: PublicKey, sig: bytes, message: bytes) -> bool:
    if not isinstance(key.curve, ec.SECP256R1):
        return False
    try:
        key.verify(sig, message, ec.ECDSA(hashes.SHA256()))
    except InvalidSignature:
        return False
    return True


@dataclass(frozen=True)
class VerifiedPayload:
    """The authenticated bytes of a DSSE envelope and the keyid of the key that verified them."""

    keyid: str
    payload_type: str
    payload: bytes


def verify_payload(
    envelope: str | bytes | Mapping[str, Any],
    public_keys: KeySource,
    payload_type: str = PAYLOAD_TYPE,
    *,
    what: str = "certificate",
    revoked: Iterable[str] = (),
) -> VerifiedPayload:
    """Verify the DSSE signatures of ``envelope`` and return its authenticated payload bytes
    (not parsed: the caller decodes them, only now that they are authenticated).

    The checks of :func:`verify_envelope` up to the signatures, in the same order and with the
    same errors; ``payload_type`` is the one accepted and ``what`` names the document in them
    ("certificate", "VSA"); ``revoked`` as in :func:`verify_envelope`.
    """
    env = envelope_from_bytes(envelope)
    payload = _payload_bytes(env)
    if env["payloadType"] != payload_type:
        raise PayloadTypeError(
            f"payloadType is {env['payloadType']!r}; a funnel-certify {what} has {payload_type!r}"
        )
    trust = trusted_keys(public_keys).revoking(parse_keyids(revoked, "revoked"))
    candidates = trust.accepted
    by_id = {_keys.keyid(k): k for k in candidates}
    message = pae(env["payloadType"], payload)
    malformed: list[str] = []
    well_formed: list[bytes] = []
    for i, s in enumerate(env["signatures"]):
        try:
            sig = b64decode_canonical(s.get("sig"), f"signatures[{i}].sig")
            check_signature_encoding(sig, f"signatures[{i}].sig")
        except ValueError as exc:
            malformed.append(str(exc))
            continue
        well_formed.append(sig)
        hinted = by_id.get(s.get("keyid", ""))
        order = [hinted] if hinted is not None else []
        order += [k for k in candidates if k is not hinted]
        for key in order:
            if _ecdsa_verifies(key, sig, message):
                return VerifiedPayload(_keys.keyid(key), env["payloadType"], payload)
    if len(malformed) == len(env["signatures"]):
        raise MalformedSignatureError(
            "no signature is a canonical base64 DER low-S ECDSA signature: " + "; ".join(malformed)
        )
    # No trusted key verifies. Say so by name when a revoked one does: the signature is
    # genuine, but its key must not be trusted any more (certify.statement.keys, key status).
    for key in trust.revoked:
        if any(_ecdsa_verifies(key, sig, message) for sig in well_formed):
            raise RevokedKeyError(
                f"the {what} is signed by key {_keys.keyid(key)}, which is revoked; it is "
                f"not trusted (ask its issuer for a {what} signed by a current key)"
            )
    raise SignatureMismatchError(
        f"no signature verifies with the {len(candidates)} given key(s) "
        f"({', '.join(sorted(by_id))}): the {what} was changed or signed by another key"
    )


def verify_envelope(
    envelope: str | bytes | Mapping[str, Any],
    public_keys: KeySource,
    *,
    revoked: Iterable[str] = (),
) -> Verified:
    """Verify a certificate and return what it states.

    ``revoked``: key ids (hex SHA-256 of the DER public key) the caller holds revoked, whatever
    the key source (a PEM key, a JWKS, a key ring): a signature by one of them is refused with
    RevokedKeyError like one by a key a JWKS marks revoked (see
    :func:`certify.statement.keys.load_revocation_file`). The CLI's ``--revoked``, ``POST
    /verify?revoked=`` and the SDK's ``revoked=`` all end here.

    Succeeds if any signature verifies with any of `public_keys` (key rotation: old and new keys
    may both be given, and an envelope may carry several signatures). Checks, in order: envelope
    structure (MalformedEnvelopeError), payloadType (PayloadTypeError), signatures present
    (MissingSignatureError), each signature's encoding (MalformedSignatureError if none is
    well-formed), the signatures themselves (SignatureMismatchError), and only then the
    authenticated payload (InvalidStatementError).
    """
    v = verify_payload(envelope, public_keys, revoked=revoked)
    return Verified(
        keyid=v.keyid,
        statement=_decode_statement(v.payload),
        payload_type=v.payload_type,
        payload=v.payload,
    )


def envelope_to_json(envelope: Mapping[str, Any]) -> str:
    """The envelope as pretty JSON text with a final newline (for certificate.dsse.json)."""
    return json.dumps(dict(envelope), indent=2, sort_keys=True) + "\n"


STATEMENT_FILE = "statement.json"
CERTIFICATE_FILE = "certificate.dsse.json"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def write_certificate_files(
    out_dir: str | Path, statement: Mapping[str, Any], envelope: Mapping[str, Any] | None
) -> dict[str, Path]:
    """Write ``statement.json`` and (when signed) ``certificate.dsse.json`` into ``out_dir``.

    Each file is written to a temporary name and renamed, so a reader never sees half a file.
    Returns the paths written, by kind.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"statement": out / STATEMENT_FILE}
    _write_atomic(paths["statement"], json.dumps(dict(statement), indent=2) + "\n")
    if envelope is not None:
        paths["certificate"] = out / CERTIFICATE_FILE
        _write_atomic(paths["certificate"], envelope_to_json(envelope))
    return paths
