"""Reading a certificate back: the exact GP model and the controller of Theorem 1 from its
predicate alone (the verifier's side of :mod:`certify.statement.certificate`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from certify.base.errors import InvalidStatementError
from certify.statement.schema import ModelSection

if TYPE_CHECKING:
    from certify.control.funnel import Controller, FunnelParameters
    from certify.model.gp import GPModel

__all__ = ["check_model_rows", "controller_from_predicate", "funnel_parameters", "gp_model"]


def gp_model(section: Mapping[str, Any]) -> GPModel:
    """The exact GP model of a certificate's `model` section."""
    from certify.model.gp import GPModel, GPPosterior, Hyperparameters

    try:
        m = ModelSection.model_validate(section)
    except ValidationError as e:
        raise InvalidStatementError(f"model: section is incomplete or malformed: {e}") from None
    X = np.asarray(m.x, dtype=float)
    outs = tuple(
        GPPosterior.condition(
            X,
            np.asarray(o.y, float),
            Hyperparameters(o.signal_std, tuple(o.lengthscales)),
            m.noise_std if o.noise_std is None else o.noise_std,
        )
        for o in m.outputs
    )
    return GPModel(outs)


def check_model_rows(predicate: Mapping[str, Any]) -> None:
    """A reduced dataset (``gp.reduction``): the rows of ``model`` are the ones recorded.

    Recomputes ``rows_sha256`` from ``model.x`` and the outputs' y and compares it, and checks
    that ``model`` has ``points`` rows and ``indices`` has as many sorted, distinct entries
    below ``rows_in``. A verifier holding the data can further check
    ``x[indices] == model.x``. Raises InvalidStatementError on a mismatch."""
    from certify.model.subsets import indices_digest, rows_digest

    red = (predicate.get("gp") or {}).get("reduction")
    if red is None:
        return
    model = predicate.get("model") or {}
    try:
        x = np.asarray(model["x"], dtype=float)
        y = np.stack([np.asarray(o["y"], dtype=float) for o in model["outputs"]], axis=1)
        idx = [int(i) for i in red["indices"]]
    except (KeyError, TypeError, ValueError) as e:
        raise InvalidStatementError(f"gp.reduction / model: malformed: {e}") from None
    if len(x) != red.get("points") or len(idx) != len(x):
        raise InvalidStatementError("gp.reduction: points does not match the rows of model.x")
    if idx != sorted(set(idx)) or (idx and not 0 <= idx[0] <= idx[-1] < red.get("rows_in", 0)):
        raise InvalidStatementError("gp.reduction.indices: must be sorted, distinct rows")
    if indices_digest(idx) != red.get("indices_sha256"):
        raise InvalidStatementError("gp.reduction.indices_sha256 does not match its indices")
    if rows_digest(x, y) != red.get("rows_sha256"):
        raise InvalidStatementError(
            "gp.reduction.rows_sha256 does not match the rows of model: the model is not "
            "conditioned on the recorded rows"
        )


def _vector(d: Mapping[str, Any], key: str, n: int | None) -> np.ndarray:
    try:
        v = np.asarray(d[key], dtype=float)
    except KeyError:
        raise InvalidStatementError(f"controller: missing key {key!r}") from None
    except (TypeError, ValueError) as e:
        raise InvalidStatementError(f"controller.{key}: malformed numbers: {e}") from None
    if v.ndim != 1 or (n is not None and v.shape != (n,)) or not np.all(np.isfinite(v)):
        raise InvalidStatementError(f"controller.{key}: must be {n or 'n'} finite numbers")
    return v


def _matrix(d: Mapping[str, Any], key: str, n: int) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=float)
    except KeyError:
        raise InvalidStatementError(f"controller: missing key {key!r}") from None
    except (TypeError, ValueError) as e:
        raise InvalidStatementError(f"controller.{key}: malformed numbers: {e}") from None
    if a.ndim != 2 or a.shape[0] != n or not np.all(np.isfinite(a)):
        raise InvalidStatementError(f"controller.{key}: must be a finite matrix with {n} rows")
    return a


def funnel_parameters(d: Mapping[str, Any]) -> FunnelParameters:
    """Theorem 1's constants from a `controller` section; every stored number is used as is.

    Derived fields a section may lack (ρ*, T_i, Ξ_i ≠ ∅, the invariant box) are recomputed
    from the stored constants exactly as :func:`certify.control.funnel.synthesize` computes them.
    """
    from certify.base.arrays import frozen_array
    from certify.control import funnel

    n = len(_vector(d, "eta", None))
    names = ("eta", "rho0", "rho_inf", "decay", "c", "d", "beta", "boundary_layer")
    vec = {k: _vector(d, k, n) for k in names}
    g, initial, target = (_matrix(d, k, n) for k in ("g", "initial", "target"))
    if np.any(vec["c"] <= 0) or np.any(vec["d"] <= 0) or np.any(vec["rho_inf"] <= 0):
        raise InvalidStatementError("controller: c, d and rho_inf must be positive")
    rs = np.asarray(d.get("rho_star", funnel.rho_star(vec["eta"], vec["c"], vec["d"], target)))
    T = np.asarray(
        d.get(
            "reach_time_per_dimension",
            funnel.reach_time(vec["rho0"], vec["rho_inf"], rs, vec["decay"]),
        ),
        dtype=float,
    )
    lo_x, hi_x = funnel.xi_set(initial, target)
    nonempty = tuple(bool(v) for v in d.get("xi_nonempty", list(lo_x <= hi_x)))
    default_construction = ["xi" if a < b else "hull" for a, b in zip(lo_x, hi_x, strict=True)]
    construction = tuple(str(v) for v in d.get("construction", default_construction))
    fraction = float(d.get("rho_inf_fraction", float(np.max(vec["rho_inf"] / rs))))
    inv = d.get("invariant_box")
    invariant = (
        np.asarray(inv, dtype=float)
        if inv is not None
        else funnel.invariant_box(
            vec["eta"],
            vec["rho0"] + vec["rho_inf"],
            vec["c"],
            vec["d"],
            vec["rho_inf"],
            vec["boundary_layer"],
            initial,
        )
    )
    return funnel.FunnelParameters(
        **{k: frozen_array(v) for k, v in vec.items()},
        g=frozen_array(g),
        initial=frozen_array(initial),
        target=frozen_array(target),
        rho_star=frozen_array(rs),
        reach_time_per_dimension=frozen_array(T),
        xi_nonempty=nonempty,
        construction=construction,
        rho_inf_fraction=fraction,
        invariant_box=frozen_array(invariant),
    )


def controller_from_predicate(predicate: Mapping[str, Any]) -> Controller:
    """The controller of a certificate's predicate (`model` + `controller`), exactly."""
    from certify.control.funnel import Controller

    for key in ("model", "controller"):
        if key not in predicate:
            raise InvalidStatementError(f"{key}: the predicate has no `{key}` section")
    check_model_rows(predicate)
    model = gp_model(predicate["model"])
    params = funnel_parameters(predicate["controller"])
    if model.n != params.n:
        raise InvalidStatementError(
            f"controller: model has {model.n} outputs but the controller {params.n} dimensions"
        )
    return Controller(params, model)
