"""uvicorn's h11 protocol with a deadline on the request line and headers.

uvicorn times out an idle keep-alive connection only *after* a response, and only until the
first byte of the next request; a connection that never sends a byte, or sends its headers one
byte at a time ("slowloris"), is held for ever, with its socket and its memory. The ASGI layer
cannot help: it sees a request only once its headers are complete. :func:`protocol_class`
returns the h11 protocol with one more timer: from the moment the connection opens, and again
after each response, the next request's headers must be complete within ``seconds``, or the
connection is closed (no response: there is no request to answer yet). The body then has its
own deadline, :class:`service.middleware.BodyDeadlineMiddleware`.
"""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["HeaderDeadlineProtocol", "protocol_class"]


class HeaderDeadlineProtocol(H11Protocol):
    """:class:`H11Protocol` whose headers must arrive within :attr:`header_timeout_s`."""

    header_timeout_s: float = 10.0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._arm()

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_too_slow)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            self.logger.info("closed a connection whose request headers were too slow")
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        before = self.cycle
        super().data_received(data)
        if self.cycle is not before:  # a request's headers are complete: its cycle began
            self._disarm()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        # (pipelined requests may have started the next cycle already: then no deadline)
        if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def protocol_class(header_timeout_s: float) -> type[Any]:
    """The protocol class for ``uvicorn.run(http=...)`` with this header deadline."""
    return type(
        "HeaderDeadlineProtocol", (HeaderDeadlineProtocol,), {"header_timeout_s": header_timeout_s}
    )
