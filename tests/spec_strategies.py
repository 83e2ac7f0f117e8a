"""Hypothesis strategies over the spec's numeric fields (tests of issue 12): a small base spec
and one-field mutations with boundary values, shared by the in-process and the e2e tests."""

from __future__ import annotations

import copy
import re
from typing import Any

from hypothesis import strategies as st
from specs import paper_spec

EDGES = [
    0.0,
    -0.0,
    5e-324,
    2.2250738585072014e-308,
    1e-300,
    1e-41,
    1e-40,
    1e-39,
    1e-12,
    1e-3,
    0.5,
    0.999999,
    1.0,
    3.0,
    1e5,
    1e39,
    1e40,
    1e41,
    1e300,
    1.7976931348623157e308,
]
HUGE_INTS = [2**53 - 1, 2**53, 2**63, 10**30, 10**400]
numbers = st.one_of(
    st.sampled_from(EDGES),
    st.sampled_from(EDGES).map(lambda v: -v),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(-(2**70), 2**70),
    st.sampled_from(HUGE_INTS),
)
counts = st.one_of(
    st.sampled_from([-1, 0, 1, 2, 3, 34, 35, 10**7, 10**7 + 1, *HUGE_INTS]),
    st.integers(-5, 10**9),
)
wrong_types = st.sampled_from(["0.01", "2000", True, False, None, [], {}, [1.0], 2000.0])
vector = st.lists(numbers, min_size=2, max_size=2)


def base() -> dict[str, Any]:
    """The paper's task on 12 points, as small as the pipeline allows (≈ 3 s per run)."""
    return paper_spec(
        12,
        3,
        restarts=0,
        beta=3.0,
        montecarlo={
            "realizations": 64,
            "grid": [7, 7],
            "seed": 0,
            "domain": "grid",
            "confidence": 0.999,
        },
    )


#: (path with '.' and [i], strategy of its new value); a path ending in a section replaces it.
def mutations(values: st.SearchStrategy[Any], ints: st.SearchStrategy[Any]) -> st.SearchStrategy:
    vec = st.lists(values, min_size=2, max_size=2)
    cell = st.tuples(st.integers(0, 1), st.integers(0, 1))
    return st.one_of(
        st.tuples(st.just("noise_std"), values),
        st.tuples(
            st.just("gp.hyperparameters"),
            st.tuples(values, vec).map(
                lambda h: [
                    {"signal_std": h[0], "lengthscales": h[1]},
                    {"signal_std": 1.0, "lengthscales": [1.0, 1.0]},
                ]
            ),
        ),
        st.tuples(st.just("gp.restarts"), ints),
        st.tuples(st.just("gp.seed"), ints),
        st.tuples(st.just("bound.beta"), vec),
        st.tuples(st.just("bound.band"), vec),
        st.tuples(st.just("bound.probability"), values),
        st.tuples(st.just("montecarlo.realizations"), ints),
        st.tuples(st.just("montecarlo.confidence"), values),
        st.tuples(st.just("montecarlo.grid"), st.lists(ints, min_size=2, max_size=2)),
        st.tuples(st.just("montecarlo.seed"), ints),
        st.tuples(st.just("rkhs.lipschitz"), vec),
        st.tuples(st.just("funnel.decay"), vec),
        st.tuples(st.just("funnel.rho_inf_fraction"), values),
        st.tuples(st.just("funnel.eta"), vec),
        st.tuples(st.just("funnel.boundary_layer"), vec),
        st.tuples(st.just("validation.starts"), ints),
        st.tuples(st.just("validation.seed"), ints),
        *(
            cell.flatmap(lambda c, b=box: st.tuples(st.just(f"sets.{b}[{c[0]}][{c[1]}]"), values))
            for box in ("state", "initial", "target")
        ),
        st.tuples(st.sampled_from("xy"), st.integers(0, 11), st.integers(0, 1)).flatmap(
            lambda c: st.tuples(st.just(f"data.{c[0]}[{c[1]}][{c[2]}]"), values)
        ),
        cell.flatmap(lambda c: st.tuples(st.just(f"system.g[{c[0]}][{c[1]}]"), values)),
    )


_STEP = re.compile(r"([A-Za-z_]+)|\[(\d+)\]")


def apply(spec: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    spec = copy.deepcopy(spec)
    steps = [name or int(index) for name, index in _STEP.findall(path)]
    node: Any = spec
    for step in steps[:-1]:
        node = node.setdefault(step, {}) if isinstance(step, str) else node[step]
    if steps[0] == "bound":  # exactly one mode: replace the section
        spec["bound"] = {steps[-1]: value}
    else:
        node[steps[-1]] = value
    return spec


def leaves(path: str, value: Any) -> list[tuple[str, Any]]:
    """(entry path, value) of every number a mutation wrote."""
    if isinstance(value, list):
        return [leaf for i, v in enumerate(value) for leaf in leaves(f"{path}[{i}]", v)]
    if isinstance(value, dict):
        return [leaf for k, v in value.items() for leaf in leaves(f"{path}.{k}", v)]
    return [(path, value)]
