"""Make the OpenAPI document say what the service sends: every error is problem+json.

FastAPI documents each error response as ``application/json`` (and adds its own 422 schema,
``HTTPValidationError``, to every operation with parameters), while every error of this service
is an RFC 9457 ``application/problem+json`` body from :mod:`service.problems`. It also cannot
know the errors that middleware and dependencies answer. :func:`conform_responses` rewrites the
generated document once, in place, so that a client generated from it (or schemathesis,
``tests/test_api_conformance.py``) sees exactly the statuses and media types that are sent:

- every 4xx/5xx response: ``application/problem+json`` with the ``ProblemPublic`` schema;
- every operation: ``431`` (headers over CERTIFY_MAX_HEADER_BYTES) and ``503`` (the job store
  is unreachable, or too many large bodies are being read; ``Retry-After``);
- an operation that reads a body: ``400`` (not JSON), ``408`` (body too slow), ``413`` (too
  large), ``415`` (not JSON media type), ``422`` (wrong shape or content);
- an operation behind a bearer token: ``401``.
"""

from __future__ import annotations

import json
from typing import Any

from service.problems import PROBLEM_JSON

__all__ = ["conform_responses"]

PROBLEM_REF = "#/components/schemas/ProblemPublic"
_METHODS = ("get", "put", "post", "delete", "patch", "head", "options", "trace")

_BODY_ERRORS = {
    "400": "the body is not JSON",
    "408": "the body did not arrive within CERTIFY_BODY_TIMEOUT_S",
    "413": "the body is larger than CERTIFY_MAX_BODY_BYTES",
    "415": "the body is not application/json",
    "422": "the request is invalid; each problem names its field",
}
_AUTH_ERRORS = {"401": "no or unknown bearer token"}
_EVERY_OPERATION = {
    "431": "the request line and headers exceed CERTIFY_MAX_HEADER_BYTES",
    "503": "the job store is unavailable (or, for a body, too many large bodies are being "
    "read at once); retry after Retry-After seconds",
}
#: FastAPI's own validation-error schemas, never sent by this service.
_FASTAPI_SCHEMAS = ("HTTPValidationError", "ValidationError")


def _problem_content() -> dict[str, Any]:
    return {PROBLEM_JSON: {"schema": {"$ref": PROBLEM_REF}}}


def _conform_operation(op: dict[str, Any]) -> None:
    responses: dict[str, Any] = op.setdefault("responses", {})
    wanted = dict(_EVERY_OPERATION)
    if "requestBody" in op:
        wanted.update(_BODY_ERRORS)
    if op.get("security"):
        wanted.update(_AUTH_ERRORS)
    for status, description in wanted.items():
        responses.setdefault(status, {"description": description})
    for status, response in responses.items():
        if status.isdigit() and int(status) >= 400:
            if response.get("description") in ("Validation Error", "", None):
                response["description"] = _BODY_ERRORS["422"] if status == "422" else "error"
            response["content"] = _problem_content()


def conform_responses(doc: dict[str, Any]) -> dict[str, Any]:
    """Rewrite ``doc`` (a generated OpenAPI document) in place, as described above."""
    for item in doc.get("paths", {}).values():
        for method in _METHODS:
            if method in item:
                _conform_operation(item[method])
    schemas = doc.get("components", {}).get("schemas", {})
    if "ProblemPublic" not in schemas:
        from service.schemas import ProblemPublic

        problem = ProblemPublic.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(problem.pop("$defs", {}))
        schemas["ProblemPublic"] = problem
    for name in _FASTAPI_SCHEMAS:
        if name in schemas:
            rest = {k: v for k, v in schemas.items() if k != name}
            text = json.dumps({"paths": doc.get("paths", {}), "schemas": rest})
            if f"#/components/schemas/{name}" not in text:
                del schemas[name]
    return doc
