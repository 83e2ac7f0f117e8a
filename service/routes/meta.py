"""Open endpoints: ``/keys`` (JWKS), ``/healthz``, ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from certify import __version__
from service.deps import State
from service.metrics import CONTENT_TYPE
from service.schemas import HealthPublic, JWKSPublic

router = APIRouter(tags=["service"])


@router.get("/keys", response_model=JWKSPublic, summary="Public keys (JWKS)")
def keys(state: State) -> JSONResponse:
    """The current signing key (``status: current``) and retired ones, as a JWKS."""
    return JSONResponse(state.keyring.jwks(), headers={"Cache-Control": "public, max-age=300"})


@router.get("/healthz", response_model=HealthPublic, summary="Liveness")
def healthz(state: State) -> dict:
    state.store.ping()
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
