"""The one entry point of ``certify export`` and ``GET /certificates/{id}/controller``.

:func:`export_controller` verifies the envelope first (the same
:func:`certify.statement.attest.verify_envelope` as ``certify verify``), checks a given spec
against the certificate's ``spec_digest`` (:class:`~certify.base.errors.SpecMismatchError`),
rebuilds the controller exactly as replay and the report do
(:func:`certify.statement.readback.controller_from_predicate`) and renders it as C99 or as a
standard-library Python module, with the certificate's digest and assumptions embedded.

A certificate carries its model's rows (``model.x``, ``model.outputs[i].y``); one that holds
only their digest (no ``model`` section) needs the spec: the rows are then the spec's data
(reduced to ``gp.reduction.indices`` where the certificate recorded a reduction, whose
``rows_sha256`` must then match), conditioned with the certificate's hyperparameters.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from certify.base.errors import (
    ArgumentError,
    InvalidStatementError,
)
from certify.export import c_source, py_source
from certify.export.law import ControlLaw, control_law, provenance
from certify.statement import attest, readback

__all__ = ["LANGS", "Export", "export_controller", "law_of"]

Lang = Literal["c", "python"]
#: The languages and their generators (file name → text).
GENERATORS: Mapping[str, Callable[[ControlLaw], dict[str, str]]] = {
    "c": c_source.files,
    "python": py_source.files,
}
LANGS: tuple[str, ...] = tuple(GENERATORS)


@dataclass(frozen=True)
class Export:
    """The generated files of one certificate's controller, and what was embedded."""

    lang: str
    files: Mapping[str, str]
    law: ControlLaw

    def to_json(self) -> dict[str, Any]:
        law, p = self.law, self.law.provenance
        return {
            "lang": self.lang,
            "statement_sha256": p.statement_sha256,
            "keyid": p.keyid,
            "spec_digest": p.spec_digest,
            "n": law.n,
            "m": law.m,
            "points": law.N,
            "flops_per_call": law.flops_per_call,
            "embedded_doubles": law.embedded_doubles,
            "files": dict(self.files),
        }


def model_from_spec(predicate: Mapping[str, Any], spec: Mapping[str, Any]) -> dict[str, Any]:
    """The `model` section of a certificate that holds only digests: the spec's rows (reduced
    as recorded) with the certificate's hyperparameters (``gp.dimensions``)."""
    from certify.statement.spec import parse_spec

    problem = parse_spec(spec)
    x, y = np.asarray(problem.data.x), np.asarray(problem.data.y).reshape(len(problem.data.x), -1)
    red = (predicate.get("gp") or {}).get("reduction")
    if red is not None:
        idx = [int(i) for i in red.get("indices", [])]
        x, y = x[idx], y[idx]
    dims = (predicate.get("gp") or {}).get("dimensions") or []
    if len(dims) != y.shape[1]:
        raise InvalidStatementError(
            f"gp.dimensions: {len(dims)} outputs, but the spec's data have {y.shape[1]}"
        )
    return {
        "kernel": "squared_exponential_ard",
        "prior_mean": "zero",
        "formula": "",
        "noise_std": float(dims[0]["noise_std"]),
        "x": x.tolist(),
        "outputs": [
            {
                "y": y[:, i].tolist(),
                "signal_std": float(d["signal_std"]),
                "lengthscales": [float(v) for v in d["lengthscales"]],
                "jitter": 0.0,
                "noise_std": float(d["noise_std"]),
            }
            for i, d in enumerate(dims)
        ],
    }


def law_of(
    envelope: str | bytes | Mapping[str, Any],
    keys: attest.KeySource,
    *,
    spec: Mapping[str, Any] | None = None,
) -> ControlLaw:
    """The embedded numbers of a verified certificate's controller (module docstring)."""
    verified = attest.verify_envelope(envelope, keys)
    predicate = dict(verified.statement["predicate"])
    if spec is not None:
        attest.check_spec_digest(predicate, spec)
    if "model" not in predicate:
        if spec is None:
            raise InvalidStatementError(
                "model: the certificate holds only the digest of its data; give the spec it "
                "was computed from (certify export --spec SPEC)"
            )
        predicate["model"] = model_from_spec(predicate, spec)
    controller = readback.controller_from_predicate(predicate)
    try:
        state = np.asarray(predicate["sets"]["state"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InvalidStatementError("sets.state: the predicate has no state box X") from None
    if state.shape != (controller.params.n, 2) or not np.all(np.isfinite(state)):
        raise InvalidStatementError(
            f"sets.state: must be {controller.params.n} finite intervals [lo, hi]"
        )
    digest = hashlib.sha256(verified.payload).hexdigest()
    origin = provenance(predicate, verified.statement.get("subject"), digest, verified.keyid)
    return control_law(controller, state, origin)


def export_controller(
    envelope: str | bytes | Mapping[str, Any],
    keys: attest.KeySource,
    lang: str,
    *,
    spec: Mapping[str, Any] | None = None,
) -> Export:
    """The controller of a verified certificate as code in ``lang`` (``"c"`` or ``"python"``).

    Raises the SignatureError family (not a valid certificate), SpecMismatchError (``spec`` is
    not the certificate's), ExportTooLargeError (the model exceeds the size limit of
    :mod:`certify.export.law`) and ArgumentError for an unknown ``lang``."""
    if lang not in GENERATORS:
        raise ArgumentError(f"lang: {lang!r} is not one of {', '.join(LANGS)}")
    law = law_of(envelope, keys, spec=spec)
    return Export(lang, GENERATORS[lang](law), law)
