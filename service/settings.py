"""The service's one Settings: the shared library settings plus what only the service needs.

Environment variables carry the prefix ``CERTIFY_`` (``CERTIFY_HOST``, ``CERTIFY_QUEUE_SIZE``,
...); ``certify serve`` flags override them. :meth:`ServiceSettings.check`, run by the model's
validator, refuses insecure combinations when the settings are made, before anything listens:
no tokens, ``no_auth`` off loopback, and — off loopback in every environment, and in production
everywhere — the development signing key and tokens shorter than :data:`MIN_TOKEN_CHARS`.
"""

from __future__ import annotations

import hashlib
import ipaddress
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from certify.base.errors import CertifyError
from certify.config import Settings

ROLES = ("submit", "admin")
Role = Literal["submit", "admin"]
#: Shortest token accepted off loopback (and in production): 24 characters of
#: ``secrets.token_urlsafe()`` or ``openssl rand -hex 24`` (48) are well above it.
MIN_TOKEN_CHARS = 24


class InsecureSettingsError(CertifyError):
    """The settings would start the service in an insecure or unusable way; it refuses to.

    Not a ValueError on purpose: raised from the model validator it reaches the caller as
    itself, not wrapped in pydantic's ValidationError."""


@dataclass(frozen=True)
class TokenEntry:
    """One configured bearer token, kept only as its SHA-256 digest."""

    role: Role
    digest: bytes

    @property
    def identity(self) -> str:
        """A stable, non-secret name of the client: role and a prefix of the token's digest."""
        return f"{self.role}:{self.digest.hex()[:16]}"


def token_digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8")).digest()


def parse_tokens(text: str) -> tuple[TokenEntry, ...]:
    """``"submit:abc,admin:def"`` → token entries (hashes only). Raises InsecureSettingsError."""
    entries: list[TokenEntry] = []
    seen: set[bytes] = set()
    for i, raw in enumerate(part.strip() for part in text.split(",")):
        if not raw:
            continue
        role, sep, token = raw.partition(":")
        role = role.strip()
        token = token.strip()
        if not sep or not token:
            raise InsecureSettingsError(
                f"CERTIFY_API_TOKENS entry {i + 1} is not 'role:token' (roles: {', '.join(ROLES)})"
            )
        if role not in ROLES:
            raise InsecureSettingsError(
                f"CERTIFY_API_TOKENS entry {i + 1} has role {role!r}; use one of {', '.join(ROLES)}"
            )
        digest = token_digest(token)
        if digest in seen:
            raise InsecureSettingsError(
                f"CERTIFY_API_TOKENS entry {i + 1} repeats a token; give each client its own"
            )
        seen.add(digest)
        entries.append(TokenEntry(role, digest))  # type: ignore[arg-type]
    return tuple(entries)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``; False for 0.0.0.0, :: and everything else."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class ServiceSettings(Settings):
    """Deployment settings of the service (env ``CERTIFY_*``); see :meth:`check`."""

    environment: Literal["development", "production"] = Field(
        "development",
        description="production refuses the dev signing key and short tokens even on loopback "
        "(off loopback they are refused in every environment)",
    )
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=0, le=65535)
    no_auth: bool = Field(False, description="no bearer tokens; allowed only on loopback")
    max_body_bytes: int = Field(8 * 1024 * 1024, gt=0, description="larger bodies → 413")
    max_open_body_bytes: int = Field(
        4 * 1024 * 1024,
        gt=0,
        description="largest body of a request without a valid bearer token (POST /verify "
        "answers anyone); larger → 413. The largest certificate the default limits allow "
        "(5000 model rows of n = 6) is about 1.5 MiB",
    )
    max_large_bodies: int = Field(
        2,
        ge=1,
        le=64,
        description="most request bodies over 64 KiB read and parsed at once (in threads, off "
        "the event loop); one more → 503 with Retry-After",
    )
    body_timeout_s: float = Field(
        60.0,
        gt=0,
        le=3600,
        description="the whole request body must arrive within this many seconds → else 408",
    )
    max_header_bytes: int = Field(
        16 * 1024,
        ge=1024,
        le=1024 * 1024,
        description="largest request line + header block (uvicorn's h11 limit) → else 400",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="the request line and headers must arrive within this many seconds of the "
        "connection (or the previous response) → else the connection is closed",
    )
    keep_alive_s: int = Field(
        5, ge=1, le=3600, description="an idle keep-alive connection is closed after this"
    )
    max_dataset_bytes: int = Field(
        8 * 1024 * 1024,
        gt=0,
        description="largest uploaded dataset, as canonical JSON (POST /datasets); larger → 413 "
        "(an upload's body may be as large as this or max_body_bytes, whichever is larger)",
    )
    max_datasets: int = Field(
        100, gt=0, description="most datasets one client keeps (POST /datasets); one more → 409"
    )
    queue_size: int = Field(
        64,
        gt=0,
        description="most unfinished (queued + running) jobs of all clients; one more → 429 "
        "queue-full",
    )
    tenant_max_queued: int = Field(
        32,
        ge=0,
        description="most queued jobs of one client (token); one more → 429 tenant-quota, "
        "while other clients still get in (0: no per-client limit)",
    )
    tenant_max_running: int = Field(
        0,
        ge=0,
        description="most running jobs of one client; its other jobs wait queued even with "
        "workers free (0: no cap; clients with queued jobs get the workers round-robin)",
    )
    max_wait_s: float = Field(60.0, ge=0, description="cap of `Prefer: wait=N`")
    retry_after_s: int = Field(5, gt=0, description="Retry-After when no job duration is known")
    executor: Literal["process", "thread", "dask"] = Field(
        "process",
        description="process: a spawn process pool (default); thread: in-process; dask: whole "
        "jobs on the CERTIFY_DASK_SCHEDULER cluster",
    )
    progress_interval_s: float = Field(0.2, gt=0, description="least time between progress writes")
    lease_s: float = Field(
        30.0,
        ge=1.0,
        le=3600.0,
        description="lease of a running job, renewed every lease_s/4 by its replica; once it "
        "expires (replica dead or store unreachable) any replica re-runs the job",
    )
    job_timeout: float = Field(
        3600.0,
        gt=0,
        le=30 * 86400,
        description="wall-clock limit of one run of a job, in seconds; past it the job fails "
        "as timed out (naming the stage)",
    )
    stop_grace_s: float = Field(
        10.0,
        ge=0.5,
        le=3600.0,
        description="how long a run that was told to stop (cancel, delete, time limit, lost "
        "lease) may take to stop by itself before its worker process is killed",
    )
    max_attempts: int = Field(
        5,
        ge=1,
        le=100,
        description="runs of one job before a lost run (its worker process or replica died) "
        "fails it for good",
    )
    retry_backoff_s: float = Field(
        2.0,
        ge=0,
        le=300,
        description="a job whose worker process died is queued again after this many seconds, "
        "doubled at each further attempt (at most 300 s)",
    )
    database_pool_size: int = Field(
        10, ge=1, le=1000, description="most PostgreSQL connections of the server process"
    )
    database_connect_timeout_s: float = Field(
        3.0,
        gt=0,
        le=600,
        description="PostgreSQL: most time to open a connection, or to wait for a free one of "
        "the pool; past it the request answers 503 store-unavailable",
    )
    database_statement_timeout_s: float = Field(
        5.0,
        gt=0,
        le=3600,
        description="most time one store statement may take (PostgreSQL: the server's "
        "statement_timeout, and the client gives up on a server that does not answer; SQLite: "
        "the busy timeout, how long a write waits for another writer); past it → 503",
    )
    log_level: str = Field("info")
    log_json: bool = Field(True, description="one JSON object per log line")

    @model_validator(mode="after")
    def _refuse_insecure(self) -> ServiceSettings:
        """An insecure ServiceSettings cannot be constructed (see :meth:`check`)."""
        self.check()
        return self

    def store_url(self) -> str:
        """The job store: ``CERTIFY_DATABASE_URL`` (``sqlite:///PATH`` or
        ``postgresql://...``), or a SQLite file in the data dir when unset."""
        from service.store.base import StoreConfigError, sqlite_url, store_kind

        url = self.database_url or sqlite_url(self.sqlite_path)
        try:
            store_kind(url)
        except StoreConfigError as e:
            raise InsecureSettingsError(str(e)) from None
        return url

    def tokens(self) -> tuple[TokenEntry, ...]:
        return parse_tokens(self.api_tokens)

    def check(self) -> None:
        """Refuse to start insecurely. Raises InsecureSettingsError naming the fix.

        Everywhere: tokens (or ``no_auth`` on loopback). Off loopback, in every environment,
        and in production also on loopback: each token at least :data:`MIN_TOKEN_CHARS`
        characters and a configured signing key that is not the development key (a
        development key proves nothing to anyone else, and a short token can be guessed by
        whoever reaches the port).
        """
        loopback = is_loopback(self.host)
        tokens = self.tokens()
        production = self.environment == "production"
        self.store_url()
        if self.no_auth:
            if production:
                raise InsecureSettingsError(
                    "no_auth is refused when CERTIFY_ENVIRONMENT=production"
                )
            if not loopback:
                raise InsecureSettingsError(
                    f"--no-auth is allowed only on a loopback address, not {self.host!r}; bind "
                    "127.0.0.1 or configure CERTIFY_API_TOKENS"
                )
            return
        if not tokens:
            raise InsecureSettingsError(
                "no API tokens: set CERTIFY_API_TOKENS='submit:TOKEN,admin:TOKEN' (or, on "
                "127.0.0.1 only, start with --no-auth)"
            )
        if loopback and not production:
            return
        where = "in production" if loopback else f"off loopback (host {self.host!r})"
        check_signing_key(self.signing_key, self.data_dir, where)
        check_token_lengths(self.api_tokens, where)


def check_signing_key(signing_key: Path | None, data_dir: Path, where: str) -> None:
    """A configured signing key that is not the development key (``DATA_DIR/keys/dev-...``)."""
    from certify.statement.keys import DEV_KEY_RELPATH

    fix = "set CERTIFY_SIGNING_KEY to a PEM from `certify keygen --out key.pem`"
    if signing_key is None or str(signing_key) == "":
        raise InsecureSettingsError(
            f"{where} the service needs CERTIFY_SIGNING_KEY; the development key is refused: {fix}"
        )
    dev = Path(data_dir) / DEV_KEY_RELPATH
    if Path(signing_key).resolve() == dev.resolve():
        raise InsecureSettingsError(
            f"{where} CERTIFY_SIGNING_KEY must not be the development key {dev}: {fix}"
        )


def check_token_lengths(api_tokens: str, where: str = "in production") -> None:
    """Every token needs :data:`MIN_TOKEN_CHARS` characters (off loopback or in production)."""
    for i, raw in enumerate(p.strip() for p in api_tokens.split(",")):
        token = raw.partition(":")[2].strip()
        if raw and len(token) < MIN_TOKEN_CHARS:
            raise InsecureSettingsError(
                f"{where}, CERTIFY_API_TOKENS entry {i + 1} is shorter than {MIN_TOKEN_CHARS} "
                "characters; use e.g. `python -c 'import secrets; print(secrets.token_urlsafe())'`"
            )
