"""Datasets as resources: an upload validated and addressed by its content, and the
``data: {"dataset": id}`` of a spec resolved to that data when the spec is submitted.

A dataset's id is ``sha256:`` + the hex SHA-256 of the RFC 8785 canonical JSON of its data
object — exactly the digest :func:`certify.statement.attest.dataset_digest` puts in a certificate's
subject. The service replaces a reference by the stored data *before* the spec is validated
and stored with its job, so

- the job runs on a copy: deleting the dataset later never takes a job's data away;
- the certificate is the one an inline submission of the same data gives (its subject digest
  is the dataset's id, its ``spec_digest`` that of the spec with the data inline);
- the library (``certify``) never learns about datasets beyond the field's name.

Datasets belong to the client that uploaded them (its token's identity, as jobs do); another
client's dataset is not found, whatever its role.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from certify.base.canonical import canonical_json
from certify.base.errors import FieldProblem, SpecError, UnsignableValueError
from certify.statement.spec_data import data_shape
from certify.statement.spec_problem import DataShape
from certify.statement.spec_schema import DATASET_ID
from service.errors import DatasetTooLargeError
from service.store.base import DatasetRecord, Store

__all__ = ["Upload", "dataset_id", "prepare_upload", "resolve_dataset", "store_upload"]

_DATASET_ID = re.compile(DATASET_ID)


def dataset_id(canonical: bytes) -> str:
    """The id of the data whose RFC 8785 canonical JSON is ``canonical``."""
    return "sha256:" + hashlib.sha256(canonical).hexdigest()


@dataclass(frozen=True)
class Upload:
    """A validated upload: what it holds, its canonical JSON and its id."""

    shape: DataShape
    canonical: bytes
    id: str


def prepare_upload(data: Any, max_bytes: int) -> Upload:
    """Validate an uploaded data object (SpecError naming ``data.*`` fields) and canonicalize
    it; DatasetTooLargeError when its canonical JSON exceeds ``max_bytes``."""
    if isinstance(data, Mapping) and "dataset" in data:
        raise SpecError(
            FieldProblem(
                "data.dataset",
                "a dataset is data, not a reference to another dataset: upload the data "
                "itself (x and y; x, xdot and u; or csv)",
            )
        )
    shape = data_shape(data)  # every accepted data form, in one place (certify.statement.spec_data)
    canonical = _canonical(data)
    if len(canonical) > max_bytes:
        raise DatasetTooLargeError(len(canonical), max_bytes)
    return Upload(shape, canonical, dataset_id(canonical))


def _canonical(data: Any) -> bytes:
    try:
        return canonical_json(data)
    except UnsignableValueError as e:
        raise SpecError(
            FieldProblem("data", f"cannot be written as canonical JSON (RFC 8785): {e}")
        ) from None


def store_upload(
    store: Store, data: Any, owner: str, *, max_bytes: int, max_datasets: int
) -> tuple[DatasetRecord, bool]:
    """Validate and store ``owner``'s upload; ``(dataset, created)`` (False: it was there).
    Data this owner already has (the same canonical JSON) is not validated again."""
    if isinstance(data, Mapping):
        known = store.get_dataset(owner, dataset_id(_canonical(data)))
        if known is not None:
            return known, False
    upload = prepare_upload(data, max_bytes)
    s = upload.shape
    return store.create_dataset(
        owner=owner,
        dataset_id=upload.id,
        form=s.form,
        encoding=s.encoding,
        rows=s.rows,
        n=s.n,
        m=s.m,
        canonical=upload.canonical,
        max_datasets=max_datasets,
    )


def resolve_dataset(store: Store, spec: Any, owner: str) -> Any:
    """``spec`` with ``data: {"dataset": id}`` replaced by ``owner``'s dataset ``id``; any
    other spec as it is (its validation judges it, a malformed id included). SpecError naming
    ``data.dataset`` when ``owner`` has no such dataset."""
    data = spec.get("data") if isinstance(spec, Mapping) else None
    if not isinstance(data, Mapping) or set(data) != {"dataset"}:
        return spec
    ref = data["dataset"]
    if not isinstance(ref, str) or not _DATASET_ID.fullmatch(ref):
        return spec
    found = store.get_dataset(owner, ref, with_data=True)
    if found is None or found.data is None:
        raise SpecError(
            FieldProblem(
                "data.dataset",
                f"no dataset {ref} for this client: upload the data first (POST /datasets; "
                "`certify submit` does it for you). Datasets are per client, and a deleted one "
                "is gone",
            )
        )
    return {**spec, "data": found.data}
