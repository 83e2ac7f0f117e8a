"""Store URLs: which backend a ``CERTIFY_DATABASE_URL`` names, and how it is shown (redacted)."""

from __future__ import annotations

from typing import Literal
from urllib.parse import urlsplit, urlunsplit

from service.errors import ServiceError


class StoreConfigError(ServiceError, ValueError):
    """``CERTIFY_DATABASE_URL`` names no store this software can open."""


# --------------------------------------------------------------------------------------------
# URLs


StoreKind = Literal["sqlite", "postgresql"]
_SQLITE_PREFIX = "sqlite:///"


#: The file in CERTIFY_DATA_DIR that records the store this service created (JSON; written by
#: :func:`service.store.open_service_store`, named in the refusal of a missing store).
MARKER = "store.json"


def store_kind(url: str) -> StoreKind:
    """Which backend ``url`` names. Raises StoreConfigError naming the accepted forms."""
    if url.startswith(_SQLITE_PREFIX) and len(url) > len(_SQLITE_PREFIX):
        return "sqlite"
    parts = urlsplit(url)
    if parts.scheme in ("postgresql", "postgres") and (parts.netloc or parts.query):
        return "postgresql"
    raise StoreConfigError(
        "CERTIFY_DATABASE_URL must be sqlite:///PATH or postgresql://USER:PASSWORD@HOST:PORT/DB "
        f"(got {redact_url(url)!r}); leave it unset for a SQLite file in CERTIFY_DATA_DIR"
    )


def sqlite_url(path: object) -> str:
    return f"{_SQLITE_PREFIX}{path}"


def redact_url(url: str) -> str:
    """``url`` with any password replaced by ``***``."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<unparsable URL>"
    if parts.password is None:
        return url
    host = parts.netloc.rpartition("@")[2]
    return urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))
