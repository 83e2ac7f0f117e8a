"""Theorem 1 synthesis against hand computations, the law u(x, t) against an independent
per-point implementation, round trips, and every refusal."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from certify.base.errors import ArgumentError, InfeasibleError, InvalidStatementError
from certify.control.funnel import (
    Controller,
    FunnelParameters,
    synthesize,
    transformation,
    transformation_inverse,
)
from certify.statement.certificate import (
    controller_from_predicate,
    controller_section,
    funnel_parameters,
    model_section,
)

PAPER_A = [[-3.0, -2.0], [-3.0, -2.0]]
PAPER_B = [[1.0, 3.0], [1.0, 3.0]]
CONTRACT_KEYS = {
    "eta", "rho0", "rho_inf", "decay", "decay_max", "c", "d", "beta", "g", "reach_time",
    "boundary_layer",
}  # fmt: skip


@dataclass(frozen=True)
class ToyModel:
    """μ(x) = A x + sin(x), σ(x) = 0.1 + 0.05 cos(x_1): smooth, exact, cheap."""

    A: np.ndarray

    def mean_std(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.atleast_2d(X)
        mu = X @ self.A.T + np.sin(X)
        sigma = np.repeat((0.1 + 0.05 * np.cos(X[:, :1])), X.shape[1], axis=1)
        return mu, sigma


def toy(n: int) -> ToyModel:
    return ToyModel(np.random.default_rng(n).normal(size=(n, n)))


# --------------------------------------------------------------------------------------------
# Synthesis: hand computations


def test_paper_case_by_hand() -> None:
    p = synthesize(PAPER_A, PAPER_B, beta=[2.0, 3.0], g=np.eye(2))
    # Ξ_i = [-3,-2] ∩ [1,3] = ∅ → η = centre of X_b = 2; hull [-3, 3];
    # ρ0 = max(|2+3|, |2-3|) = 5, c = 5/5 = 1, d = 1/5 = 0.2
    assert p.xi_nonempty == (False, False)
    np.testing.assert_allclose(p.eta, [2, 2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(p.rho0, [5, 5], rtol=0, atol=1e-15)
    np.testing.assert_allclose(p.c, [1, 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(p.d, [0.2, 0.2], rtol=0, atol=1e-15)
    # ρ* = min((2-1)/1, (3-2)/0.2) = 1, ρ∞ = 0.5 · 1; T = ln(5 / (1 - 0.5)) / 0.5 = 2 ln 10
    np.testing.assert_allclose(p.rho_star, [1, 1], rtol=1e-15)
    np.testing.assert_allclose(p.rho_inf, [0.5, 0.5], rtol=1e-15)
    assert p.reach_time == pytest.approx(2 * math.log(10), rel=1e-14)
    assert p.decay_max == 0.5
    # φ default = 0.5 · min(c, d) ρ∞ = 0.5 · 0.2 · 0.5
    np.testing.assert_allclose(p.boundary_layer, [0.05, 0.05], rtol=1e-15)
    np.testing.assert_array_equal(p.beta, [2.0, 3.0])


def test_xi_nonempty_in_one_dimension_only_by_hand() -> None:
    A = [[-3.0, -2.0], [0.0, 2.0]]
    B = [[1.0, 3.0], [1.0, 4.0]]
    p = synthesize(A, B, beta=[1, 1], g=np.eye(2), decay=[0.5, 2.0], rho_inf_fraction=0.4)
    assert p.xi_nonempty == (False, True)
    assert p.construction == ("hull", "xi")
    # axis 1 as in the paper; axis 2: Ξ = [1, 2] → η = 1.5, ρ0 = max(1.5, 0.5) = 1.5,
    # c = 1.5/1.5 = 1, d = 0.5/1.5 = 1/3, ρ* = min(0.5/1, 2.5/(1/3)) = 0.5, ρ∞ = 0.4·0.5
    np.testing.assert_allclose(p.eta, [2.0, 1.5], rtol=1e-15)
    np.testing.assert_allclose(p.rho0, [5.0, 1.5], rtol=1e-15)
    np.testing.assert_allclose(p.c, [1.0, 1.0], rtol=1e-15)
    np.testing.assert_allclose(p.d, [0.2, 1 / 3], rtol=1e-15)
    np.testing.assert_allclose(p.rho_star, [1.0, 0.5], rtol=1e-15)
    np.testing.assert_allclose(p.rho_inf, [0.4, 0.2], rtol=1e-15)
    T = [math.log(5 / 0.6) / 0.5, math.log(1.5 / 0.3) / 2.0]
    np.testing.assert_allclose(p.reach_time_per_dimension, T, rtol=1e-14)
    assert p.reach_time == pytest.approx(max(T), rel=1e-14)
    assert p.decay_max == 2.0


def test_reach_time_zero_when_the_funnel_starts_inside_the_target() -> None:
    # X_a ⊂ X_b along both axes: Ξ = X_a, ρ(0) = ρ0 + ρ∞ ≤ ρ* → T = 0
    p = synthesize([[0.0, 1.0], [0.0, 1.0]], [[-5.0, 6.0], [-5.0, 6.0]], beta=[1, 1], g=np.eye(2))
    assert p.reach_time == 0.0
    lo, hi = p.bounds(0.0)
    assert np.all(lo >= p.target[:, 0]) and np.all(hi <= p.target[:, 1])


def _random_boxes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    A = np.sort(rng.uniform(-5, 5, (n, 2)), axis=1)
    B = np.sort(rng.uniform(-5, 5, (n, 2)), axis=1)
    return A, B


@pytest.mark.parametrize("seed", range(40))
def test_theorem_conditions_hold_on_random_boxes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 5))
    A, B = _random_boxes(rng, n)
    p = synthesize(A, B, beta=np.ones(n), g=np.eye(n), decay=rng.uniform(0.1, 2, n))
    assert np.all(p.c > 0) and np.all(p.d > 0) and np.all(p.rho_inf > 0)
    assert np.all((B[:, 0] < p.eta) & (p.eta < B[:, 1]))  # η ∈ Int(X_b)
    for i in range(n):  # η_i ∈ Ξ_i whenever Ξ_i has positive length
        lo, hi = max(A[i, 0], B[i, 0]), min(A[i, 1], B[i, 1])
        if lo < hi:
            assert lo <= p.eta[i] <= hi
    lo0, hi0 = p.bounds(0.0)
    assert np.all(lo0 < A[:, 0]) and np.all(A[:, 1] < hi0)  # X_a strictly inside at t = 0
    loT, hiT = p.bounds(p.reach_time)
    tol = 1e-12 * (1 + np.abs(B))
    assert np.all(loT >= B[:, 0] - tol[:, 0]) and np.all(hiT <= B[:, 1] + tol[:, 1])
    # T_i is the first such time: just before it, axis i's funnel still sticks out of X_b
    for i in np.flatnonzero(p.reach_time_per_dimension > 0):
        lo, hi = p.bounds(p.reach_time_per_dimension[i] * (1 - 1e-6))
        assert lo[i] < B[i, 0] or hi[i] > B[i, 1]
    lo_inf, hi_inf = p.eta - p.c * p.rho_inf, p.eta + p.d * p.rho_inf
    assert np.all(lo_inf > B[:, 0]) and np.all(hi_inf < B[:, 1])


def test_touching_boxes_use_the_hull_construction() -> None:
    # Ξ_0 = {1}: η_0 ∈ Ξ_0 would sit on faces of X_a and X_b; the hull formulas apply
    p = synthesize([[0.0, 1.0], [0.0, 1.0]], [[1.0, 2.0], [0.5, 3.0]], beta=[1, 1], g=np.eye(2))
    assert p.xi_nonempty == (True, True)
    assert p.construction == ("hull", "xi")
    assert p.eta[0] == 1.5  # centre of X_b
    # hull [0, 2]: ρ0 = 1.5, c = 1, d = 1/3
    assert p.rho0[0] == 1.5 and p.c[0] == 1.0 and p.d[0] == pytest.approx(1 / 3, rel=1e-15)


def test_degenerate_initial_interval_uses_the_hull_construction() -> None:
    p = synthesize([[1.5, 1.5]], [[1.0, 3.0]], beta=[1], g=np.eye(1))
    assert p.construction == ("hull",)
    assert p.eta[0] == 2.0 and p.rho0[0] == 1.0 and p.c[0] == 1.0 and p.d[0] == 1.0


def test_given_eta_is_used() -> None:
    p = synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2), eta=[1.5, 2.5])
    np.testing.assert_array_equal(p.eta, [1.5, 2.5])
    # axis 1: hull [-3, 3], η = 2.5 → ρ0 = 5.5, c = 1, d = 0.5/5.5
    assert p.rho0[1] == 5.5 and p.c[1] == 1.0 and p.d[1] == pytest.approx(1 / 11, rel=1e-15)


# --------------------------------------------------------------------------------------------
# Refusals


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"eta": [2.0, 3.0]}, "funnel.eta[1]"),  # on the face of X_b
        ({"eta": [0.5, 2.0]}, "funnel.eta[0]"),  # outside X_b
        ({"rho_inf_fraction": 0.0}, "funnel.rho_inf_fraction"),
        ({"rho_inf_fraction": 1.0}, "funnel.rho_inf_fraction"),
        ({"rho_inf_fraction": float("nan")}, "funnel.rho_inf_fraction"),
        ({"decay": [0.5, 0.0]}, "funnel.decay[1]"),
        ({"decay": [-1.0, 0.5]}, "funnel.decay[0]"),
        ({"boundary_layer": [0.1, 0.0]}, "funnel.boundary_layer[0]"),  # = min(c,d)ρ∞
        ({"boundary_layer": [0.0, -0.01]}, "funnel.boundary_layer[1]"),
        ({"g": np.array([[1.0, 2.0], [2.0, 4.0]])}, "system.g"),
        ({"g": np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])}, "system.g"),
    ],
)
def test_infeasible_inputs_name_the_field(kwargs: dict, field: str) -> None:
    args = {"beta": [1.0, 1.0], "g": np.eye(2), **kwargs}
    with pytest.raises(InfeasibleError) as e:
        synthesize(PAPER_A, PAPER_B, **args)
    assert field in str(e.value)


def test_eta_on_a_face_of_the_initial_set_is_refused() -> None:
    A, B = [[0.0, 2.0]], [[1.0, 3.0]]  # Ξ = [1, 2]; η = 2 is on X_a's face → d = 0
    with pytest.raises(InfeasibleError, match=r"funnel\.eta\[0\].*face of X_a.*d_0 = 0"):
        synthesize(A, B, beta=[1], g=np.eye(1), eta=[2.0])
    with pytest.raises(InfeasibleError, match=r"funnel\.eta\[0\].*Ξ_i = \[1, 2\]"):
        synthesize(A, B, beta=[1], g=np.eye(1), eta=[2.5])  # in Int(X_b) but not in Ξ


def test_empty_target_interior_and_bad_shapes() -> None:
    with pytest.raises(InfeasibleError, match=r"sets\.target\[0\]"):
        synthesize([[0.0, 1.0]], [[2.0, 2.0]], beta=[1], g=np.eye(1))
    with pytest.raises(ArgumentError, match=r"initial\[1\].*reversed"):
        synthesize([[-3.0, -2.0], [-2.0, -3.0]], PAPER_B, beta=[1, 1], g=np.eye(2))
    with pytest.raises(ArgumentError, match=r"decay"):
        synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2), decay=[0.5])
    with pytest.raises(ArgumentError, match=r"^g: "):
        synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(3))


def test_boundary_layer_zero_is_accepted_and_just_below_the_limit_too() -> None:
    p = synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2), boundary_layer=[0.0, 0.0999])
    np.testing.assert_array_equal(p.boundary_layer, [0.0, 0.0999])


# --------------------------------------------------------------------------------------------
# The law


def u_by_hand(p: FunnelParameters, model: ToyModel, x: np.ndarray, t: float) -> np.ndarray:
    """eq. (13) for one state, written out with math.log and the Moore–Penrose inverse."""
    mu, sigma = model.mean_std(x[None, :])
    v = np.empty(p.n)
    for i in range(p.n):
        r = p.rho0[i] * math.exp(-p.decay[i] * t) + p.rho_inf[i]
        xh = (x[i] - p.eta[i]) / r
        xi = math.log(p.d[i] * (p.c[i] + xh) / (p.c[i] * (p.d[i] - xh)))
        e = x[i] - p.eta[i]
        phi = p.boundary_layer[i]
        s = (math.copysign(1.0, e) if e != 0 else 0.0) if phi == 0 else max(-1, min(1, e / phi))
        v[i] = mu[0, i] + s * p.beta[i] * sigma[0, i] + xi + max(p.decay) * e
    return -np.linalg.pinv(p.g) @ v


@pytest.mark.parametrize("phi", [None, 0.0])
@pytest.mark.parametrize("g", [np.eye(2), np.array([[1.0, 0.0, 0.7], [0.3, 1.0, -0.7]])])
def test_u_matches_a_per_point_hand_implementation(phi: float | None, g: np.ndarray) -> None:
    p = synthesize(
        PAPER_A,
        PAPER_B,
        beta=[1.5, 2.5],
        g=g,
        decay=[0.5, 0.8],
        boundary_layer=None if phi is None else [phi, phi],
    )
    model = toy(2)
    ctrl = Controller(p, model)
    rng = np.random.default_rng(1)
    t = 0.7
    lo, hi = p.bounds(t)
    X = lo + (hi - lo) * rng.uniform(0.01, 0.99, (200, 2))
    X[:5] = p.eta + np.array([[0, 0], [1e-3, -1e-3], [0.02, 0.0], [-0.2, 0.1], [0.0, 0.04]])
    U = ctrl.u(X, t)
    assert U.shape == (200, g.shape[1])
    for x, u in zip(X, U, strict=True):
        np.testing.assert_allclose(u, u_by_hand(p, model, x, t), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctrl.u(X[7], t), U[7], rtol=1e-14, atol=1e-14)
    # g u cancels the bracket exactly: g u = −(μ + sβσ + ξ + ε̄ e)
    mu, sigma = model.mean_std(X)
    v = mu + ctrl.switching(X) * p.beta * sigma + ctrl.xi(X, t) + p.decay_max * (X - p.eta)
    np.testing.assert_allclose(U @ g.T, -v, rtol=1e-12, atol=1e-12)


def test_u_vectorises_over_time_too() -> None:
    p = synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2))
    ctrl = Controller(p, toy(2))
    X = np.array([[-2.5, -2.5], [0.0, 1.0], [2.1, 1.9]])
    ts = np.array([0.0, 1.0, 3.0])
    U = ctrl.u(X, ts)
    for k in range(3):
        np.testing.assert_allclose(U[k], ctrl.u(X[k], ts[k]), rtol=1e-15, atol=1e-15)


def test_transformation_properties() -> None:
    c, d = np.array([1.0, 0.3]), np.array([0.2, 2.0])
    assert np.all(transformation(np.zeros(2), c, d) == 0)  # T(0) = 0
    xh = np.stack([np.linspace(-c[i] * 0.999, d[i] * 0.999, 501) for i in range(2)], axis=1)
    y = transformation(xh, c, d)
    assert np.all(np.diff(y, axis=0) > 0)  # strictly increasing
    np.testing.assert_allclose(transformation_inverse(y, c, d), xh, rtol=1e-12, atol=1e-12)


def test_xi_and_in_funnel_at_and_beyond_the_wall() -> None:
    p = synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2))
    ctrl = Controller(p, toy(2))
    lo, hi = p.bounds(2.0)
    inside = np.array([[p.eta[0], p.eta[1]], [lo[0] + 1e-9, hi[1] - 1e-9]])
    outside = np.array([[lo[0] - 1e-9, p.eta[1]], [p.eta[0], hi[1]], [100.0, 0.0]])
    np.testing.assert_array_equal(ctrl.in_funnel(inside, 2.0), [True, True])
    np.testing.assert_array_equal(ctrl.in_funnel(outside, 2.0), [False, False, False])
    assert np.all(np.isfinite(ctrl.xi(inside, 2.0)))
    assert np.all(np.isnan(ctrl.xi(outside, 2.0)).any(axis=1))
    assert np.all(np.isnan(ctrl.u(outside, 2.0)))
    assert ctrl.in_funnel(p.eta, 0.0) is True


def test_switching_is_sign_or_saturated_ramp() -> None:
    p = synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2), boundary_layer=[0.0, 0.08])
    ctrl = Controller(p, toy(2))
    e = np.array([-0.5, -0.08, -0.04, 0.0, 0.02, 0.08, 0.3])
    X = p.eta + np.stack([e, e], axis=1)
    s = ctrl.switching(X)
    np.testing.assert_array_equal(s[:, 0], np.sign(e))
    np.testing.assert_allclose(s[:, 1], [-1, -1, -0.5, 0, 0.25, 1, 1], rtol=1e-15)


# --------------------------------------------------------------------------------------------
# Round trips


def test_to_dict_has_the_contract_keys_and_survives_json() -> None:
    p = synthesize(
        [[-3.0, -2.0], [0.0, 2.0]],
        [[1.0, 3.0], [1.0, 4.0]],
        beta=[1.2, 3.4],
        g=np.array([[1.0, 0.0, 0.7], [0.0, 1.0, -0.7]]),
        decay=[0.4, 0.9],
        boundary_layer=[0.0, 0.01],
    )
    d = json.loads(json.dumps(controller_section(p).to_json()))
    assert CONTRACT_KEYS <= set(d)
    q = funnel_parameters(d)
    for k in ("eta", "rho0", "rho_inf", "decay", "c", "d", "beta", "g", "boundary_layer"):
        np.testing.assert_array_equal(getattr(q, k), getattr(p, k))
    assert q.reach_time == p.reach_time and q.decay_max == p.decay_max
    assert q.xi_nonempty == p.xi_nonempty and q.construction == p.construction
    np.testing.assert_array_equal(q.invariant_box, p.invariant_box)
    model = toy(2)
    X = np.random.default_rng(3).uniform(-2.5, 2.5, (50, 2))
    np.testing.assert_allclose(
        Controller(q, model).u(X, 1.3), Controller(p, model).u(X, 1.3), rtol=0, atol=1e-12
    )


def test_from_dict_refuses_missing_or_broken_fields() -> None:
    d = controller_section(synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2))).to_json()
    with pytest.raises(InvalidStatementError, match="controller"):
        funnel_parameters({k: v for k, v in d.items() if k != "c"})
    with pytest.raises(InvalidStatementError, match=r"controller\.rho0"):
        funnel_parameters({**d, "rho0": [1.0]})
    with pytest.raises(InvalidStatementError, match="controller"):
        funnel_parameters({**d, "d": [0.2, 0.0]})


def test_controller_from_statement_with_a_fitted_gp() -> None:
    from certify.model.gp import fit_model

    rng = np.random.default_rng(5)
    X = rng.uniform(-5, 5, (30, 2))
    Y = np.stack([np.sin(X[:, 0]) + X[:, 1], np.cos(X[:, 1])], axis=1)
    Y += 0.01 * rng.standard_normal(Y.shape)
    model = fit_model(X, Y, 0.01)
    p = synthesize(PAPER_A, PAPER_B, beta=[2.0, 2.0], g=np.eye(2))
    ctrl = Controller(p, model)
    sections = {"model": model_section(model), "controller": controller_section(p)}
    predicate = json.loads(json.dumps({k: v.to_json() for k, v in sections.items()}))
    rebuilt = controller_from_predicate(predicate)
    for t in (0.0, 0.5, 4.0):
        lo, hi = p.bounds(t)
        Zt = lo + (hi - lo) * rng.uniform(0.001, 0.999, (100, 2))
        np.testing.assert_allclose(rebuilt.u(Zt, t), ctrl.u(Zt, t), rtol=0, atol=1e-12)
    with pytest.raises(InvalidStatementError, match="model"):
        controller_from_predicate({"controller": controller_section(p).to_json()})


def test_invariant_box_contains_the_initial_set_and_lies_in_the_funnel_at_zero() -> None:
    for phi in (None, [0.0, 0.0]):
        p = synthesize(PAPER_A, PAPER_B, beta=[1, 1], g=np.eye(2), boundary_layer=phi)
        lo0, hi0 = p.bounds(0.0)
        inv = p.invariant_box
        assert np.all(inv[:, 0] <= p.initial[:, 0] + 1e-12)
        assert np.all(inv[:, 1] >= p.initial[:, 1] - 1e-12)
        assert np.all(inv[:, 0] > lo0) and np.all(inv[:, 1] < hi0)
