"""``/certificates/{id}/report``: the certificate as one self-contained HTML page.

Same access as the certificate itself (its owner or an admin; anyone else gets 404). The page
is :func:`certify.report.render.render_report` of the stored envelope, verified against the
service's
current and retired keys. Rendering redraws the figures (about a second or two of CPU), so it
runs in the thread pool, never on the event loop, and recent pages are kept in memory.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import OrderedDict

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from certify.base.errors import SignatureError
from certify.report.render import CSP, read_certificate, report_for
from service.deps import Caller, State
from service.problems import PROBLEM_JSON, NotFoundError
from service.schemas import ProblemPublic

router = APIRouter(prefix="/certificates", tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}

#: Pages kept in memory (each about 1 MB for a 2-D case).
CACHE_SIZE = 16
#: The page's own policy (also in its <meta>), plus what only a header can say: no framing.
REPORT_CSP = f"{CSP}; frame-ancestors 'none'"
#: Headers of every report: that policy, no referrer, private cache (the middleware adds
#: nosniff and X-Frame-Options to every response).
HEADERS = {
    "Content-Security-Policy": REPORT_CSP,
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "private",
}


class PageCache:
    """A small LRU map from (envelope digest, signing key id) to the rendered page."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._pages: OrderedDict[tuple[str, str], str] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, str]) -> str | None:
        with self._lock:
            page = self._pages.get(key)
            if page is not None:
                self._pages.move_to_end(key)
            return page

    def put(self, key: tuple[str, str], page: str) -> None:
        with self._lock:
            self._pages[key] = page
            self._pages.move_to_end(key)
            while len(self._pages) > self.size:
                self._pages.popitem(last=False)


_cache = PageCache(CACHE_SIZE)


def render_envelope(envelope: dict, keyring: object) -> str:
    """The report of a stored envelope, its signature checked against the service's keys."""
    try:
        statement, sig = read_certificate(envelope, keyring, against="this service's keys")
    except SignatureError:
        # e.g. signed by a key since removed from the ring: shown, but marked NOT verified
        statement, sig = read_certificate(envelope, None)
    return report_for(statement, sig).html


@router.get(
    "/{cert_id}/report",
    response_class=HTMLResponse,
    responses={
        200: {"content": {"text/html": {}}, "description": "the report page"},
        401: _PROBLEM,
        404: _PROBLEM,
    },
    summary="A certificate as a self-contained HTML report",
)
def get_report(cert_id: str, state: State, caller: Caller) -> HTMLResponse:
    """One HTML page: the guarantee and its signature status first, then every section of the
    certificate with its figures inline (no external resource, no script)."""
    cert = state.store.get_certificate(cert_id)
    if cert is None or not (caller.is_admin or cert.owner == caller.identity):
        raise NotFoundError(f"no certificate {cert_id}")
    digest = hashlib.sha256(json.dumps(cert.envelope, sort_keys=True).encode()).hexdigest()
    key = (digest, str(getattr(state.keyring, "keyid", "")))
    page = _cache.get(key)
    if page is None:
        page = render_envelope(cert.envelope, state.keyring)
        _cache.put(key, page)
    headers = {**HEADERS, "Link": f'</certificates/{cert_id}>; rel="alternate"'}
    return HTMLResponse(page, headers=headers)
