"""Datasets as resources of the service, in-process (Starlette TestClient, the stand-in
pipeline of tests/test_service_api.py): ids by content, idempotent re-upload, tenants, limits,
deletion while a job waits, references from specs, and the OpenAPI description.

The real server, the real pipeline, the SDK and ``certify submit``: tests/test_service_e2e.py.
"""
# ruff: noqa: F811 (the fixtures of test_service_api are imported, then requested by name)

from __future__ import annotations

import hashlib
import json
from typing import Any

import pytest
import rfc8785
from specs import toy_spec
from test_service_api import (  # noqa: F401 (fixtures)
    OTHER,
    SUBMIT,
    assert_problem,
    auth,
    client,
    fake,
    make_client,
    wait_for,
)

from certify.base.errors import SpecError
from certify.statement import attest
from certify.statement.spec import parse_spec
from certify.statement.spec_data import data_shape

DATA = toy_spec()["data"]


def digest_id(data: Any) -> str:
    """An independent id: hashlib over the rfc8785 package's bytes (not service code)."""
    return "sha256:" + hashlib.sha256(rfc8785.dumps(data)).hexdigest()


def upload(client, data: Any = DATA, token: str = SUBMIT):
    return client.post("/datasets", json=data, headers=auth(token))


def subject(client, job: dict, token: str = SUBMIT) -> str:
    env = client.get(job["certificate_url"], headers=auth(token)).json()
    return attest.statement_from_envelope(env)["subject"][0]["digest"]["sha256"]


# ----------------------------------------------------------------------------- upload, read


def test_upload_answers_201_with_the_content_id_and_the_shape(client) -> None:
    r = upload(client)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["id"] == digest_id(DATA) == "sha256:" + attest.dataset_digest(DATA)
    assert r.headers["location"] == f"/datasets/{body['id']}"
    assert {k: body[k] for k in ("rows", "n", "m", "form", "encoding")} == {
        "rows": 3,
        "n": 2,
        "m": 0,
        "form": "x_y",
        "encoding": "json",
    }
    assert body["bytes"] == len(rfc8785.dumps(DATA)) and "data" not in body
    got = client.get(f"/datasets/{body['id']}", headers=auth(SUBMIT))
    assert got.status_code == 200 and got.json() == body


def test_the_same_content_is_the_same_dataset(client) -> None:
    first = upload(client).json()
    # another key order, another spelling of the same numbers (2.0 vs 2): the same canonical JSON
    reordered = {"y": DATA["y"], "x": [[float(v) for v in row] for row in DATA["x"]]}
    reordered["x"][2] = [2, 2]
    again = client.post(
        "/datasets",
        content=json.dumps(reordered, indent=2).encode(),
        headers={**auth(SUBMIT), "Content-Type": "application/json"},
    )
    assert again.status_code == 200, again.text  # nothing new was created
    assert again.json() == first and again.headers["location"] == f"/datasets/{first['id']}"
    listed = client.get("/datasets", headers=auth(SUBMIT)).json()
    assert listed["count"] == 1 and listed["datasets"] == [first]


def test_include_data_gives_back_data_whose_digest_is_the_id(client) -> None:
    ident = upload(client).json()["id"]
    body = client.get(f"/datasets/{ident}", params={"include": "data"}, headers=auth(SUBMIT))
    assert body.status_code == 200
    assert body.json()["data"] == DATA and digest_id(body.json()["data"]) == ident
    bad = client.get(f"/datasets/{ident}", params={"include": "rows"}, headers=auth(SUBMIT))
    assert_problem(bad, 422, "request-invalid")


#: One uniformly sampled run of a scalar state (logged trajectories: ẋ is estimated at use).
_RUN = {
    "t": [0.01 * k for k in range(12)],
    "x": [[0.1 * k] for k in range(12)],
    "u": [[0.0] for _ in range(12)],
}


@pytest.mark.parametrize(
    "data,shape",
    [
        ({"x": [[0.0], [1.0]], "xdot": [[1.0], [2.0]], "u": [[0.5, 1.0], [0.0, 0.2]]},
         ("x_xdot_u", 2, 1, 2, "json")),
        ({"csv": "x1,x2,y1,y2\n1,2,3,4\n5,6,7,8\n-1,0,1,2\n"}, ("x_y", 3, 2, 0, "csv")),
        ({"csv": "x1,xdot1,u1\n0.5,1,2\n"}, ("x_xdot_u", 1, 1, 1, "csv")),
        ({"trajectories": [_RUN, _RUN]}, ("trajectories", 2 * len(_RUN["t"]), 1, 1, "json")),
        ({"csv": "run,t,x1,u1\n" + "".join(f"a,{0.01 * k},{k},0\n" for k in range(9))},
         ("trajectories", 9, 1, 1, "csv")),
        # a UTF-8 byte-order mark (spreadsheets' "CSV UTF-8") is not part of the first header
        ({"csv": "\ufeffx1,x2,y1,y2\n1,2,3,4\n5,6,7,8\n-1,0,1,2\n"}, ("x_y", 3, 2, 0, "csv")),
        ({"csv": "\ufeffrun,t,x1,u1\n" + "".join(f"a,{0.01 * k},{k},0\n" for k in range(9))},
         ("trajectories", 9, 1, 1, "csv")),
    ],
)  # fmt: skip
def test_every_data_form_is_recognised(client, data: dict, shape: tuple) -> None:
    body = upload(client, data).json()
    assert (body["form"], body["rows"], body["n"], body["m"], body["encoding"]) == shape
    assert body["id"] == digest_id(data)
    s = data_shape(data)  # the one detection, as the library reports it
    assert (s.form, s.rows, s.n, s.m, s.encoding) == shape


@pytest.mark.parametrize(
    "data,field",
    [
        ({"x": [[1.0, 2.0]], "y": [[1.0]]}, "data.y"),
        ({"x": [[1.0], [2.0]], "y": [[1.0]]}, "data.y"),
        ({"x": [[1.0]], "xdot": [[1.0]], "u": [[1.0], [2.0]]}, "data.u"),
        ({"x": [[1.0]], "y": [[True]]}, "data.y[0][0]"),
        ({"x": [[1.0]]}, "data"),
        ({"x": [[1.0]], "y": [[1.0]], "version": 1}, "data.version"),
        ({"csv": "a,b\n1,2\n"}, "data.csv"),
        ({"dataset": "sha256:" + "0" * 64}, "data.dataset"),
        ([1, 2], "data"),
    ],
)
def test_invalid_data_is_refused_naming_the_field(client, data: Any, field: str) -> None:
    body = assert_problem(upload(client, data), 422, "spec-invalid")
    assert field in [e["field"] for e in body["errors"]], body
    assert client.get("/datasets", headers=auth(SUBMIT)).json()["count"] == 0


# ----------------------------------------------------------------------------- tenants, limits


def test_a_dataset_belongs_to_the_client_that_uploaded_it(client) -> None:
    ident = upload(client).json()["id"]
    for method in ("get", "delete"):
        r = getattr(client, method)(f"/datasets/{ident}", headers=auth(OTHER))
        assert_problem(r, 404, "not-found")
    assert client.get("/datasets", headers=auth(OTHER)).json() == {"datasets": [], "count": 0}
    refused = client.post(
        "/certify", json={**toy_spec(), "data": {"dataset": ident}}, headers=auth(OTHER)
    )
    assert [e["field"] for e in assert_problem(refused, 422)["errors"]] == ["data.dataset"]
    # the other client's own upload of the same data is its own resource
    assert upload(client, token=OTHER).status_code == 201
    assert client.delete(f"/datasets/{ident}", headers=auth(OTHER)).status_code == 204
    assert client.get(f"/datasets/{ident}", headers=auth(SUBMIT)).status_code == 200
    assert client.get("/datasets").status_code == 401


def test_the_count_limit_is_per_client_and_named(make_client) -> None:
    c = make_client(max_datasets=2)
    ids = [upload(c, {"x": [[float(i)]], "y": [[1.0]]}).json()["id"] for i in range(2)]
    body = assert_problem(upload(c, {"x": [[9.0]], "y": [[1.0]]}), 409, "dataset-quota")
    assert body["limit"] == 2 and body["setting"] == "CERTIFY_MAX_DATASETS"
    assert "CERTIFY_MAX_DATASETS" in body["detail"]
    assert upload(c, {"x": [[0.0]], "y": [[1.0]]}).status_code == 200  # a re-upload is no new one
    assert upload(c, {"x": [[9.0]], "y": [[1.0]]}, token=OTHER).status_code == 201
    assert c.delete(f"/datasets/{ids[0]}", headers=auth(SUBMIT)).status_code == 204
    assert upload(c, {"x": [[9.0]], "y": [[1.0]]}).status_code == 201


def test_the_size_limit_is_on_the_canonical_json_and_named(make_client) -> None:
    size = len(rfc8785.dumps(DATA))
    c = make_client(max_dataset_bytes=size)
    assert upload(c).status_code == 201
    bigger = {**DATA, "x": [*DATA["x"][:2], [2.5, 2.0]]}
    body = assert_problem(upload(c, bigger), 413, "dataset-too-large")
    assert body["limit"] == size and body["setting"] == "CERTIFY_MAX_DATASET_BYTES"


def test_uploads_may_exceed_the_body_limit_up_to_the_dataset_limit(make_client) -> None:
    rows = [[i / 1000.0, -i / 7000.0] for i in range(2000)]
    data = {"x": rows, "y": rows}
    c = make_client(max_body_bytes=16 * 1024, max_dataset_bytes=1024 * 1024)
    assert len(json.dumps(data)) > 16 * 1024
    assert upload(c, data).status_code == 201
    assert_problem(c.post("/certify", json={**toy_spec(), "data": data}, headers=auth(SUBMIT)), 413)
    small = make_client(max_body_bytes=16 * 1024, max_dataset_bytes=16 * 1024)
    assert_problem(upload(small, data), 413, "payload-too-large")


def test_listing_is_paginated_oldest_first(client) -> None:
    ids = [upload(client, {"x": [[float(i)]], "y": [[0.0]]}).json()["id"] for i in range(4)]
    page = client.get("/datasets", params={"limit": 2, "offset": 1}, headers=auth(SUBMIT))
    assert [d["id"] for d in page.json()["datasets"]] == ids[1:3]
    assert page.json()["count"] == 2
    assert_problem(client.get("/datasets", params={"limit": 0}, headers=auth(SUBMIT)), 422)


# ----------------------------------------------------------------------------- specs refer to it


def test_specs_refer_to_a_dataset_and_certify_its_id(client) -> None:
    ident = upload(client).json()["id"]
    inline = client.post("/certify", json=toy_spec(seed=1), headers=auth(SUBMIT)).json()
    jobs = [
        client.post(
            "/certify", json={**toy_spec(seed=s), "data": {"dataset": ident}}, headers=auth(SUBMIT)
        ).json()
        for s in (1, 2)
    ]
    done = [wait_for(client, j["id"]) for j in (inline, *jobs)]
    assert [j["status"] for j in done] == ["succeeded"] * 3
    digests = {subject(client, j) for j in done}
    assert digests == {ident.removeprefix("sha256:")}  # inline and by reference: one subject
    # the job by reference and the inline one with the same seed made the same statement
    envs = [client.get(j["certificate_url"], headers=auth(SUBMIT)).json() for j in done[:2]]
    a, b = (attest.statement_from_envelope(e)["predicate"] for e in envs)
    assert a["spec_digest"] == b["spec_digest"]


@pytest.mark.parametrize(
    "data,message",
    [
        ({"dataset": "sha256:" + "a" * 64}, "no dataset"),
        ({"dataset": "sha256:ABC"}, "pattern"),
        ({"dataset": 7}, "string"),
        ({"dataset": "sha256:" + "a" * 64, "x": [[1.0]]}, "either"),
    ],
)
def test_an_unusable_reference_is_refused_naming_data_dataset(client, data, message) -> None:
    r = client.post("/certify", json={**toy_spec(), "data": data}, headers=auth(SUBMIT))
    errors = assert_problem(r, 422, "spec-invalid")["errors"]
    assert errors[0]["field"].startswith("data") and message in errors[0]["message"], errors
    assert client.get("/jobs", headers=auth(SUBMIT)).json()["count"] == 0


def test_deleting_a_dataset_leaves_waiting_jobs_their_copy(client, fake) -> None:
    ident = upload(client).json()["id"]
    fake.gate.clear()  # the first job holds the only worker; the second waits in the queue
    ref = {"data": {"dataset": ident}}
    running = client.post("/certify", json={**toy_spec(1), **ref}, headers=auth(SUBMIT)).json()
    queued = client.post("/certify", json={**toy_spec(2), **ref}, headers=auth(SUBMIT)).json()
    wait_for(client, running["id"], until=lambda j: j["status"] == "running")
    assert client.get(f"/jobs/{queued['id']}", headers=auth(SUBMIT)).json()["status"] == "queued"
    assert client.delete(f"/datasets/{ident}", headers=auth(SUBMIT)).status_code == 204
    assert_problem(client.get(f"/datasets/{ident}", headers=auth(SUBMIT)), 404)
    assert_problem(client.delete(f"/datasets/{ident}", headers=auth(SUBMIT)), 404)
    late = client.post("/certify", json={**toy_spec(3), **ref}, headers=auth(SUBMIT))
    assert assert_problem(late, 422)["errors"][0]["field"] == "data.dataset"
    fake.gate.set()
    for job in (running, queued):
        done = wait_for(client, job["id"])
        assert done["status"] == "succeeded", done
        assert subject(client, done) == ident.removeprefix("sha256:")


def test_a_dataset_id_needs_the_service() -> None:
    """The library alone (``certify run``) cannot resolve an id: a clear error on the field."""
    with pytest.raises(SpecError) as err:
        parse_spec({**toy_spec(), "data": {"dataset": "sha256:" + "b" * 64}})
    (problem,) = err.value.problems
    assert problem.field == "data.dataset" and "certify submit" in problem.message


def test_openapi_describes_the_dataset_endpoints(client) -> None:
    doc = client.get("/openapi.json").json()
    paths, schemas = doc["paths"], doc["components"]["schemas"]
    post = paths["/datasets"]["post"]
    assert post["requestBody"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/DataSpec"
    }
    example = post["requestBody"]["content"]["application/json"]["examples"]["pairs"]["value"]
    assert data_shape(example).form == "x_y"
    for code in ("200", "201"):
        ref = post["responses"][code]["content"]["application/json"]["schema"]["$ref"]
        assert ref.endswith("/DatasetPublic")
    for code in ("400", "401", "409", "413", "415", "422"):
        assert "application/problem+json" in post["responses"][code]["content"], code
    assert "dataset" in schemas["DataSpec"]["properties"]
    assert set(schemas["DatasetPublic"]["properties"]) >= {"id", "rows", "n", "m", "form", "data"}
    assert {"get"} <= set(paths["/datasets"])
    assert {"get", "delete"} <= set(paths["/datasets/{dataset_id}"])
    for method, code in (("get", "404"), ("delete", "404"), ("delete", "204")):
        assert code in paths["/datasets/{dataset_id}"][method]["responses"]
