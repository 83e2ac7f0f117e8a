"""The SDK client, written once: :class:`AsyncClient` here, :class:`Client` generated from it.

``tools/unasync.py`` writes ``certify/sdk/_client_sync.py`` from this file (dropping ``async`` and
``await``, ``AsyncClient`` → ``Client``, ``asyncio.sleep`` → ``time.sleep``, ...), and a test
checks the generated file is current, so the two clients cannot drift. Everything that does no
I/O lives in :mod:`certify.sdk.core`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterable, Mapping
from typing import Any, Literal, overload

import httpx

from certify.sdk.core import (
    DEFAULT_TIMEOUT,
    Attempts,
    Certified,
    DataLike,
    DatasetInfo,
    JobInfo,
    Poll,
    ProgressFn,
    RetryPolicy,
    SpecLike,
    VerifyResult,
    datasets_params,
    finished,
    headers_for,
    inline_data,
    job_id_from_location,
    jobs_params,
    json_of,
    load_data,
    load_spec,
    refer_to,
    submit_headers,
    verified,
    verify_result,
)

__all__ = ["AsyncClient"]


class AsyncClient:
    """SDK client of the certification service. ``transport`` replaces the network (tests:
    httpx.MockTransport); ``sleep`` replaces the waits between retries and polls."""

    def __init__(
        self,
        base_url: str,
        *,
        token: str | None = None,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        retry: RetryPolicy | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        revoked: Iterable[str] = (),
    ) -> None:
        from certify.statement.revocation import parse_keyids

        self.base_url = base_url.rstrip("/")
        #: key ids this client holds revoked (a revocation list): refused in every certificate
        #: it verifies, locally against ``GET /keys`` and in ``POST /verify?revoked=``
        self.revoked = parse_keyids(revoked, "revoked")
        self.retry = retry or RetryPolicy()
        self._sleep = sleep
        self._jwks: dict[str, Any] | None = None
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=headers_for(token), timeout=timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def request(self, method: str, url: str, **kw: Any) -> httpx.Response:
        """One call with retries; returns a 2xx response or raises the typed error."""
        attempts = Attempts(self.retry, self.base_url)
        for attempt in attempts:
            try:
                response = await self._http.request(method, url, **kw)
            except httpx.TransportError as exc:
                attempts.failed_to_connect(exc)
            else:
                if attempts.answered(response):
                    return response
            delay = attempts.delay(attempt)
            if delay is not None:
                await self._sleep(delay)
        raise attempts.give_up()

    async def _json(self, method: str, url: str, **kw: Any) -> Any:
        response = await self.request(method, url, **kw)
        return json_of(response)

    # -- endpoints

    async def submit(
        self,
        spec: SpecLike,
        *,
        idempotency_key: str | None = None,
        prefer_wait: float | None = None,
    ) -> JobInfo | Certified:
        """POST /certify once (retried under one Idempotency-Key). A job, or — when
        ``prefer_wait`` was given and the job finished within it — the verified certificate."""
        headers = submit_headers(idempotency_key, prefer_wait)
        r = await self.request("POST", "/certify", json=load_spec(spec), headers=headers)
        if r.status_code == 201:
            url = r.headers.get("location", "")
            jwks = await self.keys()
            return verified(job_id_from_location(url), url, json_of(r), jwks, self.revoked)
        return JobInfo.from_json(json_of(r))

    @overload
    async def certify(
        self,
        spec: SpecLike,
        *,
        wait: Literal[True] = ...,
        poll_interval: float = ...,
        timeout: float | None = ...,
        progress: ProgressFn | None = ...,
        idempotency_key: str | None = ...,
    ) -> Certified: ...

    @overload
    async def certify(
        self,
        spec: SpecLike,
        *,
        wait: Literal[False],
        poll_interval: float = ...,
        timeout: float | None = ...,
        progress: ProgressFn | None = ...,
        idempotency_key: str | None = ...,
    ) -> JobInfo: ...

    async def certify(
        self,
        spec: SpecLike,
        *,
        wait: bool = True,
        poll_interval: float = 1.0,
        timeout: float | None = None,
        progress: ProgressFn | None = None,
        idempotency_key: str | None = None,
    ) -> Certified | JobInfo:
        """Submit ``spec`` (a mapping or a spec file); with ``wait``, poll until done and return
        the verified certificate. ``progress(stage, done, total)`` is called on each change."""
        job = await self.submit(spec, idempotency_key=idempotency_key)
        assert isinstance(job, JobInfo)
        if not wait:
            return job
        done = await self.wait(
            job.id, poll_interval=poll_interval, timeout=timeout, progress=progress
        )
        return await self.certificate_of(done)

    async def wait(
        self,
        job_id: str,
        *,
        poll_interval: float = 1.0,
        timeout: float | None = None,
        progress: ProgressFn | None = None,
    ) -> JobInfo:
        """Poll until the job finishes; its JobInfo if it succeeded, else the typed error."""
        poll = Poll(poll_interval, timeout, progress)
        while True:
            job = await self.job(job_id)
            poll.report(job)
            if job.terminal:
                return finished(job)
            await self._sleep(poll.next_delay(job))

    async def job(self, job_id: str) -> JobInfo:
        return JobInfo.from_json(await self._json("GET", f"/jobs/{job_id}"))

    async def jobs(
        self, status: str | None = None, limit: int = 100, offset: int = 0
    ) -> list[JobInfo]:
        body = await self._json("GET", "/jobs", params=jobs_params(status, limit, offset))
        return [JobInfo.from_json(j) for j in body["jobs"]]

    async def cancel(self, job_id: str) -> JobInfo:
        return JobInfo.from_json(await self._json("POST", f"/jobs/{job_id}/cancel"))

    async def delete_job(self, job_id: str) -> None:
        await self.request("DELETE", f"/jobs/{job_id}")

    async def upload_dataset(self, data: DataLike) -> str:
        """POST /datasets: upload a data object (or a .csv / JSON file of one); its id, to use
        as ``"data": {"dataset": id}``. Idempotent: the same data gives the same id (so the
        retries are safe and a re-upload stores nothing new)."""
        body = await self._json("POST", "/datasets", json=load_data(data))
        return str(body["id"])

    async def with_dataset(self, spec: SpecLike) -> dict[str, Any]:
        """``spec`` with its inline data uploaded (:meth:`upload_dataset`) and referred to by
        id; a spec that already refers to a dataset is returned as it is."""
        obj = load_spec(spec)
        data = inline_data(obj)
        if data is None:
            return obj
        return refer_to(obj, await self.upload_dataset(data))

    async def dataset(self, dataset_id: str, *, include_data: bool = False) -> DatasetInfo:
        """GET /datasets/{id}: the dataset's metadata (and its data with ``include_data``)."""
        params = {"include": "data"} if include_data else None
        return DatasetInfo.from_json(
            await self._json("GET", f"/datasets/{dataset_id}", params=params)
        )

    async def datasets(self, limit: int = 100, offset: int = 0) -> list[DatasetInfo]:
        """This client's datasets, oldest first (without their data)."""
        body = await self._json("GET", "/datasets", params=datasets_params(limit, offset))
        return [DatasetInfo.from_json(d) for d in body["datasets"]]

    async def delete_dataset(self, dataset_id: str) -> None:
        """DELETE /datasets/{id}; jobs already submitted with it keep their copy of the data."""
        await self.request("DELETE", f"/datasets/{dataset_id}")

    async def certificate(self, cert_id: str) -> dict[str, Any]:
        """The DSSE envelope, unverified (see :meth:`certificate_of`)."""
        envelope: dict[str, Any] = await self._json("GET", f"/certificates/{cert_id}")
        return envelope

    async def certificate_of(self, job: JobInfo) -> Certified:
        """The verified certificate of a succeeded job."""
        url = job.certificate_url or f"/certificates/{job.id}"
        envelope = await self._json("GET", url)
        jwks = await self.keys()
        return verified(job.id, url, envelope, jwks, self.revoked)

    async def delete_certificate(self, cert_id: str) -> None:
        await self.request("DELETE", f"/certificates/{cert_id}")

    async def replay(
        self,
        cert_id: str,
        spec: SpecLike | None = None,
        *,
        all_rows: bool = False,
        timeout: float = 3600.0,
    ) -> dict[str, Any]:
        """POST /certificates/{id}/replay: the service recomputes the certificate from the spec
        it kept for it (or ``spec``) and compares every number (certify.replay's JSON:
        ``reproduced``, both ``stacks``, ``rows`` of what differed; every number with
        ``all_rows``). ``timeout``: seconds to wait for the answer (a whole certification)."""
        kw: dict[str, Any] = {"timeout": httpx.Timeout(30.0, read=timeout)}
        if all_rows:
            kw["params"] = {"all": "true"}
        if spec is not None:
            kw["json"] = {"spec": load_spec(spec)}
        body: dict[str, Any] = await self._json("POST", f"/certificates/{cert_id}/replay", **kw)
        return body

    async def controller(self, cert_id: str, lang: str = "c") -> dict[str, Any]:
        """GET /certificates/{id}/controller: the certificate's controller as code (``lang``
        ``"c"`` or ``"python"``), generated by the service from the verified certificate:
        ``files`` (file name → text), ``certificate_sha256`` and what was embedded."""
        params = {"lang": lang}
        body: dict[str, Any] = await self._json(
            "GET", f"/certificates/{cert_id}/controller", params=params
        )
        return body

    async def verify(self, envelope: Mapping[str, Any]) -> VerifyResult:
        """Ask the service (POST /verify). To trust nobody, use attest.verify_envelope locally."""
        params = {"revoked": ",".join(sorted(self.revoked))} if self.revoked else None
        body = await self._json("POST", "/verify", json=dict(envelope), params=params)
        return verify_result(body)

    async def keys(self, refresh: bool = False) -> dict[str, Any]:
        """The service's JWKS (cached per client; ``refresh`` to reload after a rotation)."""
        if self._jwks is None or refresh:
            self._jwks = await self._json("GET", "/keys")
        return self._jwks

    async def health(self) -> dict[str, Any]:
        body: dict[str, Any] = await self._json("GET", "/healthz")
        return body
