"""``/datasets``: upload data once, refer to it from specs by id, read, list, delete.

The logic (validation, ids, resolution) is in :mod:`service.datasets`; datasets belong to the
client that uploaded them (another client's answer 404, whatever its role).
"""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from service.datasets import store_upload
from service.deps import Caller, State, json_body
from service.problems import PROBLEM_JSON, NotFoundError
from service.schemas import (
    MAX_OFFSET,
    DatasetListPublic,
    DatasetPublic,
    ProblemPublic,
    dataset_public,
)

logger = logging.getLogger("service.routes.datasets")
router = APIRouter(prefix="/datasets", tags=["datasets"])
_PROBLEM: dict[str, Any] = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}

EXAMPLE_DATA: dict[str, Any] = {
    "x": [[-4.1, 2.0], [-1.0, 0.5], [0.3, -2.2], [2.5, 1.0], [4.0, -3.5]],
    "y": [[-3.9, 2.1], [-0.9, 0.7], [0.2, -2.3], [2.6, 0.6], [3.4, -3.9]],
}


@router.post(
    "",
    status_code=201,
    summary="Upload a dataset",
    response_model=DatasetPublic,
    responses={
        200: {
            "model": DatasetPublic,
            "description": "this client had uploaded the same data before: the stored dataset "
            "(nothing new was created)",
        },
        400: {**_PROBLEM, "description": "the body is not JSON"},
        401: {**_PROBLEM, "description": "no or unknown bearer token"},
        409: {
            **_PROBLEM,
            "description": "this client has CERTIFY_MAX_DATASETS datasets already "
            "(`limit`, `setting` name it); delete one",
        },
        413: {
            **_PROBLEM,
            "description": "the body, or the data as canonical JSON, is too large "
            "(CERTIFY_MAX_DATASET_BYTES)",
        },
        415: {**_PROBLEM, "description": "the body is not application/json"},
        422: {**_PROBLEM, "description": "data problems, each naming its field (data.*)"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/DataSpec"},
                    "examples": {"pairs": {"summary": "x and y", "value": EXAMPLE_DATA}},
                }
            },
        }
    },
)
async def upload_dataset(request: Request, state: State, caller: Caller) -> JSONResponse:
    """The body is a spec's ``data`` object in any accepted form (``x`` and ``y``; ``x``,
    ``xdot`` and ``u``; or ``csv``). Answers 201 with the dataset and ``Location:
    /datasets/{id}``; the id is ``sha256:`` + the SHA-256 of the data's canonical JSON (RFC
    8785), so the same data again answers 200 with the same dataset. Refer to it from a spec
    as ``"data": {"dataset": id}``."""
    settings = state.settings
    body = await json_body(request, max(settings.max_body_bytes, settings.max_dataset_bytes))
    dataset, created = await run_in_threadpool(
        store_upload,
        state.store,
        body,
        caller.identity,
        max_bytes=settings.max_dataset_bytes,
        max_datasets=settings.max_datasets,
    )
    if created:
        logger.info(
            "dataset uploaded",
            extra={"dataset_id": dataset.id, "owner": caller.identity, "rows": dataset.rows},
        )
    return JSONResponse(
        dataset_public(dataset),
        status_code=201 if created else 200,
        headers={"Location": f"/datasets/{dataset.id}"},
    )


@router.get(
    "",
    response_model=DatasetListPublic,
    responses={401: _PROBLEM},
    summary="List this client's datasets",
)
def list_datasets(
    state: State,
    caller: Caller,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> JSONResponse:
    """This client's datasets without their data, oldest first."""
    found = state.store.list_datasets(caller.identity, limit=limit, offset=offset)
    return JSONResponse({"datasets": [dataset_public(d) for d in found], "count": len(found)})


@router.get(
    "/{dataset_id}",
    response_model=DatasetPublic,
    responses={401: _PROBLEM, 404: _PROBLEM},
    summary="A dataset (with `?include=data`, its data)",
)
def get_dataset(
    dataset_id: str,
    state: State,
    caller: Caller,
    include: Annotated[
        Literal["data"] | None, Query(description="`data`: the data object as well")
    ] = None,
) -> JSONResponse:
    found = state.store.get_dataset(caller.identity, dataset_id, with_data=include == "data")
    if found is None:
        raise NotFoundError(f"no dataset {dataset_id}")
    return JSONResponse(dataset_public(found), headers={"Cache-Control": "private"})


@router.delete(
    "/{dataset_id}",
    status_code=204,
    responses={401: _PROBLEM, 404: _PROBLEM},
    summary="Delete a dataset",
)
def delete_dataset(dataset_id: str, state: State, caller: Caller) -> Response:
    """Jobs already submitted with it are unaffected (each holds a copy of its data); specs
    submitted afterwards that refer to it are refused (422, ``data.dataset``)."""
    if not state.store.delete_dataset(caller.identity, dataset_id):
        raise NotFoundError(f"no dataset {dataset_id}")
    logger.info("dataset deleted", extra={"dataset_id": dataset_id, "by": caller.identity})
    return Response(status_code=204)
