"""``/docs``: Swagger UI from this machine, under a Content-Security-Policy that allows nothing
else.

FastAPI's default page loads Swagger UI's script and stylesheet from a CDN, without Subresource
Integrity, and starts it with an inline script: whoever controls the CDN (or the path to it)
runs script with the operator's token in reach. Here the assets come from the
``fastapi-offline`` package (Swagger UI 5, which reads OpenAPI 3.1) and are served by the
service itself; the starter is a file of our own (``service/static/docs-init.js``), so the
policy can say ``script-src 'self'``, with no ``'unsafe-inline'`` for scripts.
"""

from __future__ import annotations

import html
import importlib.resources
from functools import cache
from importlib.resources.abc import Traversable

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from service.problems import NotFoundError

router = APIRouter(include_in_schema=False)

#: Script and connections only to this origin; Swagger UI styles its elements inline and
#: draws its icons as data: images. Nothing may frame the page or be posted from it.
DOCS_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; connect-src 'self'; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'"
)


def _swagger(name: str) -> Traversable:
    return importlib.resources.files("fastapi_offline") / "static" / name


def _ours(name: str) -> Traversable:
    return importlib.resources.files("service") / "static" / name


#: The only files /docs/assets serves: name → (where, media type).
ASSETS = {
    "swagger-ui-bundle.js": (_swagger("swagger-ui-bundle.js"), "text/javascript"),
    "swagger-ui.css": (_swagger("swagger-ui.css"), "text/css"),
    "docs-init.js": (_ours("docs-init.js"), "text/javascript"),
}


@cache
def _asset_bytes(name: str) -> bytes:
    return ASSETS[name][0].read_bytes()


def docs_page(root: str, title: str) -> str:
    """The page: the stylesheet, the bundle and the starter, all from ``root``/docs/assets."""
    base = html.escape(f"{root}/docs/assets", quote=True)
    openapi = html.escape(f"{root}/openapi.json", quote=True)
    return f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{html.escape(title)} - API</title>
<link rel="stylesheet" href="{base}/swagger-ui.css">
</head>
<body>
<div id="swagger-ui" data-openapi-url="{openapi}"></div>
<script src="{base}/swagger-ui-bundle.js"></script>
<script src="{base}/docs-init.js"></script>
</body>
</html>
"""


@router.get("/docs", response_class=HTMLResponse)
def docs(request: Request) -> HTMLResponse:
    root = str(request.scope.get("root_path", "")).rstrip("/")
    return HTMLResponse(
        docs_page(root, request.app.title),
        headers={"Content-Security-Policy": DOCS_CSP, "Cache-Control": "no-cache"},
    )


@router.get("/docs/assets/{name}")
def docs_asset(name: str) -> Response:
    if name not in ASSETS:
        raise NotFoundError(f"no asset {name}")
    return Response(
        _asset_bytes(name),
        media_type=ASSETS[name][1],
        headers={"Cache-Control": "public, max-age=86400"},
    )
