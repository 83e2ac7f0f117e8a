"""The certification service: ``create_app(settings)`` and ``serve(...)`` for ``certify serve``.

Routes are thin: they validate, read or write the store, and hand work to the job manager
(:mod:`service.jobs`); nothing is computed on the event loop.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import stat
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI

from certify import __version__
from certify.statement.certificate import Statement
from certify.statement.spec import Limits
from certify.statement.spec_schema import Spec
from service import problems
from service.auth import Authenticator
from service.bodies import BodyGate
from service.deps import AppState
from service.executors import DaskJobExecutor, JobExecutor, ThreadJobExecutor
from service.health import HealthChecker
from service.jobs import JobManager
from service.metrics import ServiceMetrics
from service.middleware import (
    BodyDeadlineMiddleware,
    BodyLimitMiddleware,
    HeaderLimitMiddleware,
    RequestContextMiddleware,
)
from service.openapi_doc import conform_responses
from service.routes import (
    certificates,
    controllers,
    datasets,
    docs,
    jobs,
    meta,
    replays,
    reports,
    verify,
)
from service.routes import certify as certify_routes
from service.run import DEFAULT_CERTIFY_FN, CertifyFn, JobOutcome, JobTask
from service.schemas import EnvelopePublic
from service.settings import InsecureSettingsError, ServiceSettings
from service.store import open_service_store
from service.store.base import JobRecord, Store
from service.store.watchdog import StoreTimeouts
from service.workers import ProcessJobExecutor

logger = logging.getLogger("service")

DESCRIPTION = """
Monte-Carlo certification of GP-learned funnel controllers, as a service.

`POST /datasets` data once and refer to it from specs as `data: {"dataset": id}`.
`POST /certify` a spec; poll `GET /jobs/{id}` (or send `Prefer: wait=N`); fetch the signed
certificate (a DSSE envelope) at `GET /certificates/{id}`; check it with `POST /verify` or
offline against `GET /keys`. Job and certificate endpoints need `Authorization: Bearer <token>`.
Every error is `application/problem+json` (RFC 9457).
"""


def _executor(settings: ServiceSettings) -> JobExecutor:
    if settings.executor == "thread":
        return ThreadJobExecutor(settings.workers)
    if settings.executor == "dask":
        if not settings.dask_scheduler:
            raise InsecureSettingsError(
                "CERTIFY_EXECUTOR=dask needs CERTIFY_DASK_SCHEDULER (the scheduler's address)"
            )
        return DaskJobExecutor(settings.dask_scheduler)
    return ProcessJobExecutor(settings.workers, settings.log_level, settings.log_json)


def _openapi(app: FastAPI) -> Any:
    """The generated document plus the spec's schema (with its definitions) as components."""

    def build() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        from fastapi.openapi.utils import get_openapi

        doc = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        spec = Spec.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        schemas.update(spec.pop("$defs", {}))
        schemas["Spec"] = spec
        env = EnvelopePublic.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(env.pop("$defs", {}))
        schemas.setdefault("EnvelopePublic", env)
        # The certificate's statement (docs/certificate.schema.json), for independent verifiers.
        statement = Statement.model_json_schema(
            by_alias=True, ref_template="#/components/schemas/{model}"
        )
        schemas.update(statement.pop("$defs", {}))
        schemas["Statement"] = statement
        conform_responses(doc)
        app.openapi_schema = doc
        return doc

    return build


def private_dir(path: Path) -> None:
    """The data directory: created 0700 (it holds every tenant's jobs and the keys); an
    existing one that others may read is left as it is, with a warning."""
    if not path.exists():
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)
    elif stat.S_IMODE(path.stat().st_mode) & 0o077:
        logger.warning(
            "the data directory is readable by other users; chmod 700 it",
            extra={"data_dir": str(path)},
        )


#: The routers, in the order their paths are matched and documented.
ROUTERS = (
    certify_routes,
    datasets,
    jobs,
    certificates,
    reports,
    controllers,
    replays,
    verify,
    meta,
    docs,
)


def create_app(
    settings: ServiceSettings | None = None,
    *,
    executor: JobExecutor | None = None,
    certify_fn: str | CertifyFn = DEFAULT_CERTIFY_FN,
) -> FastAPI:
    """The app. ``executor``/``certify_fn`` replace the process pool / the pipeline (tests)."""
    settings = settings or ServiceSettings()  # its validator refuses insecure settings
    auth = Authenticator(settings.tokens(), settings.no_auth)
    # From here on only the tokens' digests exist in the app (the settings keep no copy).
    settings = settings.model_copy(
        update={"api_tokens": "<redacted>" if settings.api_tokens else ""}
    )
    from certify.statement.keys import load_keyring

    private_dir(settings.data_dir)
    keyring = load_keyring(settings.signing_key, settings.data_dir)
    store = open_service_store(
        settings.store_url(),
        settings.data_dir,
        pool_size=settings.database_pool_size,
        timeouts=StoreTimeouts(
            settings.database_connect_timeout_s, settings.database_statement_timeout_s
        ),
    )
    limits = settings.limits()
    metrics = ServiceMetrics(store.counts)
    manager = JobManager(
        store,
        executor or _executor(settings),
        _task_for(settings, store, limits, certify_fn),
        settings.workers,
        _on_finished(metrics),
        lease_s=settings.lease_s,
        max_attempts=settings.max_attempts,
        job_timeout_s=settings.job_timeout,
        stop_grace_s=settings.stop_grace_s,
        tenant_max_running=settings.tenant_max_running,
        retry_backoff_s=settings.retry_backoff_s,
    )
    app = FastAPI(
        title="funnel-certify",
        version=__version__,
        description=DESCRIPTION,
        lifespan=_lifespan(settings, store, manager, keyring.keyid),
        debug=False,
        # /docs is served from local assets with a strict CSP (service/routes/docs.py); no
        # ReDoc page, which would load its script and fonts from CDNs
        docs_url=None,
        redoc_url=None,
        swagger_ui_oauth2_redirect_url=None,
    )
    app.state.certify = AppState(
        settings=settings,
        store=store,
        manager=manager,
        keyring=keyring,
        metrics=metrics,
        auth=auth,
        limits=limits,
        bodies=BodyGate(settings.max_large_bodies),
        health=HealthChecker(store, settings.data_dir),
    )
    problems.install(app)
    _add_middleware(app, settings, metrics)
    for module in ROUTERS:
        app.include_router(module.router)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    return app


def _task_for(
    settings: ServiceSettings,
    store: Store,
    limits: Limits,
    certify_fn: str | CertifyFn,
) -> Callable[[JobRecord], JobTask]:
    """What the job manager hands a worker for one attempt of ``job``."""

    def task_for(job: JobRecord) -> JobTask:
        return JobTask(
            job_id=job.id,
            attempt=job.attempt,
            store_url=store.url,
            data_dir=str(settings.data_dir),
            signing_key=str(settings.signing_key) if settings.signing_key else None,
            n_jobs=settings.n_jobs,
            progress_interval_s=settings.progress_interval_s,
            limits=dataclasses.asdict(limits),
            certify_fn=certify_fn,
            dask_scheduler=settings.dask_scheduler,
            lease_s=settings.lease_s,
            job_timeout_s=settings.job_timeout,
        )

    return task_for


def _on_finished(metrics: ServiceMetrics) -> Callable[[JobOutcome], None]:
    """A finished run's metrics (a superseded run counts for whoever owns its job now)."""

    def on_finished(outcome: JobOutcome) -> None:
        if outcome.status != "superseded":
            metrics.job_finished(
                outcome.status, outcome.duration_s, outcome.realizations, outcome.montecarlo_s
            )

    return on_finished


def _lifespan(
    settings: ServiceSettings, store: Store, manager: JobManager, keyid: str
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Start the job manager with the app; stop it and close the store when the app stops."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        manager.start()
        logger.info(
            "service started",
            extra={
                "keyid": keyid,
                "workers": settings.workers,
                "executor": settings.executor,
                "auth": not settings.no_auth,
                "store": store.display_url,
                "replica": manager.replica,
            },
        )
        try:
            yield
        finally:
            manager.stop()
            app.state.certify.bodies.close()
            app.state.certify.health.close()
            store.close()
            logger.info("service stopped")

    return lifespan


def _add_middleware(app: FastAPI, settings: ServiceSettings, metrics: ServiceMetrics) -> None:
    """The request limits (body deadline and size, header size) and the request context."""
    app.add_middleware(BodyDeadlineMiddleware, seconds=settings.body_timeout_s)
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=settings.max_body_bytes,
        per_path={"/datasets": max(settings.max_body_bytes, settings.max_dataset_bytes)},
    )
    app.add_middleware(HeaderLimitMiddleware, max_bytes=settings.max_header_bytes)
    app.add_middleware(RequestContextMiddleware, metrics=metrics)


def serve(
    host: str | None = None,
    port: int | None = None,
    no_auth: bool | None = None,
    workers: int | None = None,
) -> None:
    """Run the service with uvicorn (one server process; ``workers`` = concurrent jobs)."""
    import uvicorn

    from service import logs
    from service.protocol import protocol_class

    overrides: dict[str, Any] = {
        "host": host,
        "port": port,
        "no_auth": no_auth or None,
        "workers": workers,
    }
    settings = ServiceSettings(**{k: v for k, v in overrides.items() if v is not None})
    logs.configure(settings.log_level, settings.log_json)
    app = create_app(settings)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_config=logs.logging_config(settings.log_level, settings.log_json),
        server_header=False,
        timeout_graceful_shutdown=10,
        # h11 always (not httptools when installed): its limit bounds the header block, and
        # the headers of every request have a deadline (service/protocol.py)
        http=protocol_class(settings.header_timeout_s),
        h11_max_incomplete_event_size=settings.max_header_bytes,
        timeout_keep_alive=settings.keep_alive_s,
    )
