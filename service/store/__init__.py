"""The job and certificate store: one interface, written once in portable SQL, two backends.

``base``: the dialect-independent store (the interface and its guarantees, the SQL);
``records``: the job, certificate and dataset records; ``schema``: the migrations with the
dialects' type names as slots, and what a backend provides; ``urls``: store URLs. ``sqlite``
and ``postgres``: the backends, which import those modules only; ``pglocal``: a throw-away local
PostgreSQL server (tests, benchmarks). This module is the factory, the one place that knows
every backend; ``base`` never imports a backend.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from service.store.base import Store
from service.store.urls import _SQLITE_PREFIX, MARKER, redact_url, store_kind
from service.store.watchdog import DEFAULT_TIMEOUTS, StoreTimeouts


def open_store(
    url: str,
    *,
    pool_size: int = 10,
    connect_timeout_s: float = 30.0,
    create: bool = True,
    timeouts: StoreTimeouts = DEFAULT_TIMEOUTS,
) -> Store:
    """The store at ``url`` (``sqlite:///PATH`` or ``postgresql://...``), migrated to the
    current schema. ``pool_size``: most connections a PostgreSQL store keeps open;
    ``connect_timeout_s``: how long to wait for its server at the start; ``timeouts``: of
    every later call. ``create=False``: an absent or empty store is refused
    (StoreMissingError), not created."""
    if store_kind(url) == "sqlite":
        from service.store.sqlite import SqliteStore

        return SqliteStore(
            url[len(_SQLITE_PREFIX) :], busy_timeout_s=timeouts.statement_s, create=create
        )
    from service.store.postgres import PostgresStore

    return PostgresStore(
        url,
        pool_size=pool_size,
        timeout_s=timeouts.connect_s,
        statement_timeout_s=timeouts.statement_s,
        connect_timeout_s=connect_timeout_s,
        create=create,
    )


def open_service_store(
    url: str, data_dir: Path, *, pool_size: int = 10, timeouts: StoreTimeouts = DEFAULT_TIMEOUTS
) -> Store:
    """The service's store: created on first use and recorded in ``data_dir/store.json``;
    once recorded, an absent or empty store at the same URL is refused (StoreMissingError)
    rather than silently created empty — jobs answered 202 were in it."""
    marker = Path(data_dir) / MARKER
    shown = redact_url(url)
    try:
        recorded = json.loads(marker.read_text(encoding="utf-8")).get("url")
    except (OSError, ValueError, AttributeError):
        recorded = None
    store = open_store(url, pool_size=pool_size, create=recorded != shown, timeouts=timeouts)
    if recorded != shown:
        record = {"url": shown, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        tmp = marker.with_suffix(".tmp")
        tmp.write_text(json.dumps(record) + "\n", encoding="utf-8")
        os.chmod(tmp, 0o600)
        os.replace(tmp, marker)
    return store
