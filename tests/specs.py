"""The one spec factory of the tests (import as ``from specs import ...``).

Every test that needs a spec builds it here, from three builders and a merge:

- :func:`system_spec` — a built-in system's own spec (``certify.control.systems``) on ``N``
  generated points: the system's defaults, whole top-level sections replaced by ``sections``.
- :func:`paper_spec` — the paper's case study (docs/method.md §5) made small: the knobs the
  tests turn (fit restarts, β, realizations, grid, seeds, validation starts) are keywords, each
  writing its whole section as the tests always wrote it, and ``sections`` replace whole
  top-level sections last (never merged into them).
- :func:`data_spec` — a hand-written spec on given data with the paper's sets (no generated
  data, no system section), for tests that fix the data or the hyperparameters.
- :func:`merged` — a deep merge of overrides into a spec (nested sections merged key by key).

and the named presets below, one per family of tests that shares its numbers. A preset's values
are what its tests assert against (golden values, reference comparisons): change one and those
tests' meaning changes with it.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

from certify.control.systems import get_system

Spec = dict[str, Any]

#: The paper's state set, initial set and target set, as hand-written specs spell them.
PAPER_SETS: Mapping[str, Any] = {
    "state": [[-5, 5], [-5, 5]],
    "initial": [[-3, -2], [-3, -2]],
    "target": [[1, 3], [1, 3]],
}

#: The hyperparameters fitted on the paper's case study (docs/method.md §5), for tests that fix
#: them instead of fitting.
PAPER_HYPERPARAMETERS: list[dict[str, Any]] = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]


def system_spec(name: str = "paper", N: int | None = None, seed: int = 0, **sections: Any) -> Spec:
    """``name``'s spec on ``N`` points generated with ``seed`` (the system's defaults);
    ``sections`` replace whole top-level sections."""
    return get_system(name).spec(N=N, seed=seed, **copy.deepcopy(sections))


def paper_spec(
    N: int = 30,
    seed: int = 11,
    *,
    restarts: int = 1,
    beta: float | None = 3.5,
    realizations: int = 2000,
    grid: int = 21,
    mc_seed: int = 0,
    domain: str | None = None,
    starts: int = 0,
    **sections: Any,
) -> Spec:
    """The paper's case study on ``N`` points (data ``seed``), small enough for a test.

    ``gp`` is ``{"restarts": restarts}``; ``bound`` is ``{"beta": [beta, beta]}`` (the system's
    default bound with ``beta=None``); ``montecarlo`` is ``realizations`` on a ``grid``×``grid``
    grid with ``mc_seed`` (and ``domain`` when given); ``validation`` is ``{"starts": starts}``.
    ``sections`` then replace whole top-level sections. The defaults are :func:`case_study_spec`."""
    montecarlo: dict[str, Any] = {"realizations": realizations, "grid": [grid, grid]}
    montecarlo["seed"] = mc_seed
    if domain is not None:
        montecarlo["domain"] = domain
    preset: dict[str, Any] = {"gp": {"restarts": restarts}}
    if beta is not None:
        preset["bound"] = {"beta": [beta, beta]}
    preset["montecarlo"] = montecarlo
    preset["validation"] = {"starts": starts}
    return system_spec("paper", N, seed, **{**preset, **sections})


def data_spec(
    x: Sequence[Sequence[float]],
    y: Sequence[Sequence[float]],
    *,
    noise_std: float = 0.01,
    state: Sequence[Sequence[float]] = PAPER_SETS["state"],
    **sections: Any,
) -> Spec:
    """A hand-written spec on the data ``x``, ``y`` with the paper's sets (``state`` may be
    given as the test writes it); ``sections`` (gp, bound, montecarlo, ...) follow in order."""
    sets = {**PAPER_SETS, "state": state}
    return {
        "version": 1,
        "data": {"x": x, "y": y},
        "noise_std": noise_std,
        "sets": sets,
        **copy.deepcopy(sections),
    }


def spec_on_data(data: Mapping[str, Any], N: int = 10, seed: int = 1) -> Spec:
    """The paper's spec on ``N`` points without validation starts, its ``data`` section
    replaced by ``data`` (a file, a CSV, a dataset reference: the input-handling tests)."""
    return system_spec("paper", N, seed, validation={"starts": 0}, data=data)


def merged(spec: Mapping[str, Any], overrides: Mapping[str, Any]) -> Spec:
    """A copy of ``spec`` with ``overrides`` merged in: a mapping into a mapping key by key
    (recursively), anything else replacing what was there."""
    out = copy.deepcopy(dict(spec))
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merged(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


# --------------------------------------------------------------------------------------- presets


def case_study_spec(realizations: int = 2000, mc_seed: int = 0) -> Spec:
    """The paper's case study on 30 points (seed 11), β = 3.5 on a 21×21 grid, no random
    validation starts (≈ 5 s at 2000 realizations): the replay, report and service tests."""
    return paper_spec(realizations=realizations, mc_seed=mc_seed)


def small_paper_spec() -> Spec:
    """:func:`case_study_spec` at its defaults (2000 realizations, Monte-Carlo seed 0)."""
    return case_study_spec()


#: The three points of :func:`toy_spec` (a spec that is valid, not a meaningful fit).
TOY_X = [[-1.0, 0.5], [0.5, -1.0], [2.0, 2.0]]
TOY_Y = [[-1.1, 0.4], [0.6, -1.0], [2.1, 1.9]]


def toy_spec(seed: int = 0, realizations: int = 1000) -> Spec:
    """Three points, a band bound and an 11×11 grid: the cheapest spec the service accepts
    (the REST tests)."""
    return data_spec(
        TOY_X,
        TOY_Y,
        bound={"band": [0.04, 0.04]},
        montecarlo={"realizations": realizations, "grid": [11, 11], "seed": seed},
    )


def fixed_hyperparameter_spec(x: Any, y: Any) -> Spec:
    """The data ``x``, ``y`` (arrays) with the hyperparameters fixed (no fit), a band bound and
    5000 realizations on a 25×25 grid (the Dask tests, on conftest's ``paper_data``)."""
    return data_spec(
        x.tolist(),
        y.tolist(),
        state=[[-5.0, 5.0], [-5.0, 5.0]],
        gp={"hyperparameters": PAPER_HYPERPARAMETERS},
        bound={"band": [0.04, 0.04]},
        montecarlo={"realizations": 5000, "grid": [25, 25], "seed": 11},
        validation={"starts": 1},
    )


def pipeline_spec(**sections: Any) -> Spec:
    """40 points (seed 3), the system's bound, 3000 realizations on 21×21 (tests/test_pipeline)."""
    return paper_spec(40, 3, beta=None, realizations=3000, mc_seed=2, starts=1, **sections)


def deadline_spec(domain: str = "grid", **sections: Any) -> Spec:
    """:func:`pipeline_spec` without fit restarts, on the lower bound's ``domain``
    (tests/test_deadline)."""
    return paper_spec(
        40,
        3,
        restarts=0,
        beta=None,
        realizations=3000,
        mc_seed=2,
        domain=domain,
        starts=1,
        **sections,
    )


def certificate_spec(**sections: Any) -> Spec:
    """25 points (seed 4), the system's bound, 300 realizations on 15×15
    (tests/test_certificate)."""
    return paper_spec(25, 4, beta=None, realizations=300, grid=15, mc_seed=2, starts=1, **sections)


def large_data_spec(**sections: Any) -> Spec:
    """200 points (seed 3), β = 3, 500 realizations on a 15×15 grid (tests/test_large_data)."""
    return paper_spec(
        200,
        3,
        restarts=0,
        beta=3.0,
        realizations=500,
        grid=15,
        mc_seed=2,
        domain="grid",
        starts=1,
        **sections,
    )


def cli_spec() -> Spec:
    """30 points (seed 3), β = 3, two validation starts: small enough for many CLI runs."""
    return paper_spec(30, 3, beta=3.0, mc_seed=1, starts=2)


def conformance_spec() -> Spec:
    """20 points (seed 5), no fit restarts, 1000 realizations on 15×15 (the API conformance
    run)."""
    return paper_spec(20, 5, restarts=0, realizations=1000, grid=15, mc_seed=1)
