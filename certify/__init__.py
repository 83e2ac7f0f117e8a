"""funnel-certify: Monte-Carlo certification of GP-learned funnel controllers.

The library entry point is :func:`certify.certify` (:func:`certify.pipeline.certify`); the CLI,
the SDK and the service are thin shells over it. The public names below are imported lazily,
so ``import certify`` stays cheap and the modules' import layers stay one-way.
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("funnel-certify")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

#: public name → the module that defines it
_EXPORTS = {
    "certify": "certify.pipeline",
    "CertificationResult": "certify.pipeline",
    "RunOptions": "certify.pipeline",
    "parse_spec": "certify.statement.spec",
    "load_spec_file": "certify.statement.spec",
    "Problem": "certify.statement.spec",
    "Limits": "certify.statement.spec",
    "Statement": "certify.statement.certificate",
    "Predicate": "certify.statement.certificate",
    "build_predicate": "certify.statement.certificate",
    "controller_from_predicate": "certify.statement.certificate",
    "json_schema": "certify.statement.certificate",
    "sign_statement": "certify.statement.attest",
    "verify_envelope": "certify.statement.attest",
    "Client": "certify.sdk.client",
    "AsyncClient": "certify.sdk.client",
    "CertifyError": "certify.base.errors",
    "SpecError": "certify.base.errors",
    "ArgumentError": "certify.base.errors",
    "ConvergenceWarning": "certify.base.errors",
}

__all__ = [
    "ArgumentError",
    "AsyncClient",
    "CertificationResult",
    "CertifyError",
    "Client",
    "ConvergenceWarning",
    "Limits",
    "Predicate",
    "Problem",
    "RunOptions",
    "SpecError",
    "Statement",
    "__version__",
    "build_predicate",
    "certify",
    "controller_from_predicate",
    "json_schema",
    "load_spec_file",
    "parse_spec",
    "sign_statement",
    "verify_envelope",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'certify' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


if TYPE_CHECKING:  # the same names, for type checkers and IDEs
    from certify.base.errors import ArgumentError, CertifyError, ConvergenceWarning, SpecError
    from certify.pipeline import CertificationResult, RunOptions, certify
    from certify.sdk.client import AsyncClient, Client
    from certify.statement.attest import sign_statement, verify_envelope
    from certify.statement.certificate import (
        Predicate,
        Statement,
        build_predicate,
        controller_from_predicate,
        json_schema,
    )
    from certify.statement.spec import Limits, Problem, load_spec_file, parse_spec
