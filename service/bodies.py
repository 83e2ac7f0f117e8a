"""Request bodies parsed off the event loop, a bounded number of large ones at a time.

Parsing JSON is pure C work that holds the interpreter lock for the whole call: a body of a few
MiB parsed on the event loop — or in a thread of the server — stops every other request for
as long (issue 23 §1: twelve concurrent 8 MiB bodies held ``/healthz`` for 2.6 s; a thread
pool alone still held it 1.5 s). :class:`BodyGate` lets a body of at most
:data:`LARGE_BODY_BYTES` be parsed where it is (a few milliseconds), and admits at most
``slots`` larger bodies at once: each is parsed (and, for ``POST /verify``, verified) in one of
``slots`` spawned processes, so the server's interpreter only receives the result. One more
large body is refused before it is read (:class:`~service.errors.ServerBusyError`, 503 with
Retry-After), so neither the loop's time nor the server's memory grows with the senders.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import asynccontextmanager
from typing import Any

from certify.base import jsonio
from service.errors import MalformedBodyError, PayloadTooLargeError, ServerBusyError

__all__ = ["LARGE_BODY_BYTES", "BodyGate", "declared_length", "parse_body", "read_body"]

#: Bodies up to this size are parsed in the server itself (well under 10 ms of work).
LARGE_BODY_BYTES = 64 * 1024
_PR_SET_PDEATHSIG = 1


def declared_length(headers: Any) -> int | None:
    """The request's ``Content-Length`` (None when absent or not a number: chunked)."""
    value = headers.get("content-length")
    try:
        return int(value) if value is not None else None
    except ValueError:
        return None


async def read_body(
    chunks: AsyncIterator[bytes], limit: int, setting: str = "CERTIFY_MAX_BODY_BYTES"
) -> bytes:
    """The whole body, refused with PayloadTooLargeError as soon as it passes ``limit``."""
    parts: list[bytes] = []
    seen = 0
    async for chunk in chunks:
        seen += len(chunk)
        if seen > limit:
            raise PayloadTooLargeError(limit, setting)
        parts.append(chunk)
    return b"".join(parts)


def parse_body(raw: bytes, limit: int, then: Callable[[Any], Any] | None = None) -> Any:
    """The body by the one strict parser, then ``then(body)`` if given."""
    if not raw.strip():
        raise MalformedBodyError("the body is empty; send a JSON object")
    body = jsonio.loads(raw, max_bytes=limit)
    return body if then is None else then(body)


def _in_worker(raw: bytes, limit: int, then: Callable[[Any], Any] | None) -> tuple[bool, Any]:
    """:func:`parse_body` in a worker process. An error travels as (class, args, attributes):
    the named errors take other arguments than their message, so they do not unpickle."""
    try:
        return True, parse_body(raw, limit, then)
    except Exception as e:
        return False, (type(e), e.args, dict(vars(e)))


def _die_with(parent: int) -> None:
    """A worker's initializer: exit when the server ``parent`` is gone, even by SIGKILL (the
    Linux parent-death signal, and a thread that polls the parent everywhere)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="certify-orphan", daemon=True).start()


def _rebuilt(cls: type[Exception], args: tuple[Any, ...], state: dict[str, Any]) -> Exception:
    exc = cls.__new__(cls)
    exc.args = args
    vars(exc).update(state)
    return exc


class BodyGate:
    """At most ``slots`` large bodies in flight, parsed in ``slots`` processes (spawned on
    the first large body, replaced if one dies)."""

    def __init__(self, slots: int, retry_after_s: int = 1) -> None:
        self.slots, self.retry_after_s = slots, retry_after_s
        self._free = slots  # touched only on the event loop: no lock needed
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None

    @property
    def in_flight(self) -> int:
        return self.slots - self._free

    @asynccontextmanager
    async def admit(self, large: bool) -> AsyncIterator[None]:
        """A slot for a large body (a small one needs none); ServerBusyError if none is free."""
        if not large:
            yield
            return
        if self._free <= 0:
            raise ServerBusyError(self.slots, self.retry_after_s)
        self._free -= 1
        try:
            yield
        finally:
            self._free += 1

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    self.slots,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_die_with,
                    initargs=(os.getpid(),),
                )
            return self._pool

    async def parse(self, raw: bytes, limit: int, then: Callable[[Any], Any] | None) -> Any:
        """:func:`parse_body` in a worker process (call it only while holding a slot);
        ``then`` must be picklable (a module-level function, or a partial of one)."""
        pool = self._executor()
        try:
            ok, value = await asyncio.get_running_loop().run_in_executor(
                pool, _in_worker, raw, limit, then
            )
        except BrokenProcessPool:  # a worker died (the OOM killer): start afresh next time
            with self._lock:
                if self._pool is pool:
                    self._pool = None
            pool.shutdown(wait=False, cancel_futures=True)
            raise ServerBusyError(self.slots, self.retry_after_s) from None
        if ok:
            return value
        raise _rebuilt(*value)

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
