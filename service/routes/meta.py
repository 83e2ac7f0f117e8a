"""Open endpoints: ``/keys`` (JWKS), ``/healthz``, ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from certify import __version__
from service.deps import State
from service.health import UnhealthyError
from service.metrics import CONTENT_TYPE
from service.problems import PROBLEM_JSON
from service.schemas import HealthPublic, JWKSPublic, ProblemPublic

router = APIRouter(tags=["service"])


@router.get("/keys", response_model=JWKSPublic, summary="Public keys (JWKS)")
def keys(state: State) -> JSONResponse:
    """The current signing key (``status: current``) and retired ones, as a JWKS."""
    return JSONResponse(state.keyring.jwks(), headers={"Cache-Control": "public, max-age=300"})


@router.get(
    "/healthz",
    response_model=HealthPublic,
    responses={503: {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}},
    summary="Health: the store can be read and written, and the data directory written",
)
async def healthz(state: State) -> dict:
    """200 when the service can work; 503 (``checks`` says which failed) when the store cannot
    be read or written or the data directory cannot be written, or does not answer within
    1.5 s (a hung store). The checks run in a thread of their own, never on the event loop."""
    report = await state.health.report()
    if not report.ok:
        raise UnhealthyError(report)
    return {
        "status": "ok",
        "version": __version__,
        "workers": state.settings.workers,
        "running": state.manager.in_flight,
    }


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={
        200: {
            "description": "the Prometheus text exposition format",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        }
    },
)
def metrics(state: State) -> Response:
    return Response(state.metrics.render(), media_type=CONTENT_TYPE)
