"""Closed-loop simulation: start states, funnel containment and reach on every built-in system
(true and adversarial in-band plants), the boundary layer's containment and its equilibrium,
violation detection, and agreement with an independent high-accuracy integration."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from certify.base.errors import ArgumentError
from certify.control.funnel import Controller, synthesize
from certify.control.simulate import (
    adversarial_plant,
    box_excess,
    fixed_step,
    mean_plant,
    simulate,
    simulate_many,
    start_states,
    validate,
)
from certify.control.systems import SYSTEMS, System
from certify.statement.certificate import validation_section

CONTRACT_KEYS = {"trajectories", "reached", "funnel_violations", "max_reach_time", "max_abs_u"}


@dataclass(frozen=True)
class ExactModel:
    """μ = f + δ with a known error |δ_i| ≤ a_i, and σ_i ≥ 0.7 s_i: with β = 1 and
    a_i = 0.5 · 0.7 s_i the band μ ± βσ contains the true f everywhere (E(β) holds)."""

    f: object
    s: np.ndarray

    def delta(self, X: np.ndarray) -> np.ndarray:
        a = 0.35 * self.s
        return a * np.sin(1.3 * X + np.arange(X.shape[1]) + X[:, :1])

    def mean_std(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.atleast_2d(X)
        sigma = self.s * (1.0 + 0.3 * np.cos(X[:, :1])) * np.ones(X.shape[1])
        return self.f(X) + self.delta(X), sigma  # type: ignore[operator]


def exact_model(system: System, scale: float = 0.05) -> ExactModel:
    return ExactModel(system.f, np.full(system.n, scale))


def controller_for(system: System, model: ExactModel, **funnel: object) -> Controller:
    p = synthesize(system.initial, system.target, beta=np.ones(system.n), g=system.g, **funnel)
    return Controller(p, model)


# --------------------------------------------------------------------------------------------


def test_start_states_are_corners_centre_and_seeded_uniform_points() -> None:
    A = np.array([[-3.0, -2.0], [0.0, 4.0], [1.0, 1.5]])
    S = start_states(A, 10, seed=3)
    assert S.shape == (8 + 1 + 10, 3)
    assert {tuple(r) for r in S[:8]} == set(itertools.product(*A))
    np.testing.assert_array_equal(S[8], A.mean(axis=1))
    assert np.all((S >= A[:, 0]) & (S <= A[:, 1]))
    np.testing.assert_array_equal(S, start_states(A, 10, seed=3))
    assert not np.array_equal(S[9:], start_states(A, 10, seed=4)[9:])


@pytest.mark.parametrize("phi", ["default", "pure_sign"])
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_every_system_true_and_adversarial_plants_stay_in_funnel_and_reach(
    name: str, phi: str
) -> None:
    system = SYSTEMS[name]
    model = exact_model(system)
    ctrl = controller_for(
        system, model, boundary_layer=None if phi == "default" else np.zeros(system.n)
    )
    res = validate(
        ctrl, model, initial=system.initial, target=system.target, truth=system.f, k=6, seed=1
    )
    n_starts = 2**system.n + 1 + 6
    assert len(res.trajectories) == 3 * n_starts
    assert set(res.per_plant) == {"mean", "adversarial", "truth"}
    T = ctrl.params.reach_time
    for tr in res.trajectories:
        assert tr.stayed_in_funnel, (tr.plant, tr.x0)
        assert np.all(ctrl.in_funnel(tr.x, tr.t))  # every sample strictly inside
        assert tr.entry_time is not None and tr.entry_time <= T
        assert tr.in_target_after_reach_time is True
        assert tr.t[-1] == pytest.approx(res.t_final)
        # on E(β) the run never leaves the invariant box of docs/controller.md
        inv = ctrl.params.invariant_box
        assert np.all(tr.x >= inv[:, 0] - 1e-9) and np.all(tr.x <= inv[:, 1] + 1e-9)
    assert res.ok
    d = validation_section(res).to_json()
    assert CONTRACT_KEYS <= set(d)
    assert d["funnel_violations"] == 0 and d["reached"] == d["trajectories"] == 3 * n_starts


def test_validation_summary_is_consistent_with_the_runs() -> None:
    system = SYSTEMS["paper"]
    model = exact_model(system)
    ctrl = controller_for(system, model)
    res = validate(ctrl, model, initial=system.initial, target=system.target, truth=system.f, k=4)
    d = validation_section(res).to_json()
    per = d["plants"]
    for key in ("trajectories", "reached", "funnel_violations"):
        assert d[key] == sum(v[key] for v in per.values())
    assert d["max_abs_u"] == max(float(np.max(np.abs(tr.u))) for tr in res.trajectories)
    assert d["max_reach_time"] == max(tr.entry_time for tr in res.trajectories)
    assert d["reach_time_bound"] == ctrl.params.reach_time
    for tr in res.runs("truth")[:3]:  # stored u is the law at the stored samples
        np.testing.assert_allclose(tr.u, ctrl.u(tr.x, tr.t), rtol=1e-12, atol=1e-12)
        # the entry time interpolates onto the face of X_b
        xe = np.array([np.interp(tr.entry_time, tr.t, tr.x[:, i]) for i in range(2)])
        assert abs(box_excess(xe[None, :], system.target)[0]) < 1e-3


def test_matches_an_independent_high_accuracy_integration() -> None:
    system = SYSTEMS["duffing_redundant"]
    model = exact_model(system)
    ctrl = controller_for(system, model)
    p = ctrl.params
    x0 = np.array([-2.7, 2.2])
    tr = simulate(ctrl, system.f, x0, 6.0, name="truth")

    def closed_loop(t: float, x: np.ndarray) -> np.ndarray:  # eq. (13) written out
        mu, sigma = model.mean_std(x[None, :])
        r = p.rho0 * np.exp(-p.decay * t) + p.rho_inf
        xh = (x - p.eta) / r
        xi = np.log(p.d * (p.c + xh) / (p.c * (p.d - xh)))
        s = np.clip((x - p.eta) / p.boundary_layer, -1, 1)
        v = mu[0] + s * p.beta * sigma[0] + xi + np.max(p.decay) * (x - p.eta)
        u = -np.linalg.pinv(system.g) @ v
        return system.f(x[None, :])[0] + system.g @ u

    ref = scipy.integrate.solve_ivp(
        closed_loop, (0, 6.0), x0, method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True
    )
    np.testing.assert_allclose(tr.x, ref.sol(tr.t).T, rtol=0, atol=2e-5)


# --------------------------------------------------------------------------------------------
# Boundary layer


@dataclass(frozen=True)
class Linear1D:
    """μ(x) = −0.3 x, σ = 0.2 (constant): the equilibrium can be computed by hand."""

    def mean_std(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.atleast_2d(X)
        return -0.3 * X, np.full(X.shape, 0.2)


def test_boundary_layer_keeps_the_funnel_and_settles_where_the_hand_balance_says() -> None:
    model = Linear1D()
    p = synthesize([[-3.0, -2.0]], [[1.0, 3.0]], beta=[1.0], g=np.eye(1), boundary_layer=[0.08])
    ctrl = Controller(p, model)
    # adversarial plant: ẋ = (sign(e) − e/φ) βσ − ξ − ε̄ e; from e < 0 it settles at e* with
    # −(1 − |e*|/φ) βσ = T(e*/ρ∞) + ε̄ e*, strictly inside the layer (|e*| < φ)
    phi, bs, eps, c, d, r = 0.08, 0.2, p.decay_max, p.c[0], p.d[0], p.rho_inf[0]

    def balance(e: float) -> float:
        return -(1 - abs(e) / phi) * bs - (math.log(d * (c + e / r) / (c * (d - e / r))) + eps * e)

    e_star = scipy.optimize.brentq(balance, -phi, 0.0, xtol=1e-14)
    tr = simulate(ctrl, adversarial_plant(model, p.eta, p.beta), [-3.0], 60.0, name="adv")
    assert tr.stayed_in_funnel and np.all(ctrl.in_funnel(tr.x, tr.t))
    assert -phi < e_star < 0
    assert tr.x[-1, 0] - p.eta[0] == pytest.approx(e_star, abs=1e-6)


def test_pure_sign_stays_in_the_funnel_and_stays_fast() -> None:
    system = SYSTEMS["paper"]
    model = exact_model(system)
    ctrl = controller_for(system, model, boundary_layer=[0.0, 0.0])
    h = fixed_step(ctrl)
    began = time.perf_counter()
    res = validate(ctrl, model, initial=system.initial, target=system.target, truth=system.f)
    seconds = time.perf_counter() - began
    assert res.ok and validation_section(res).to_json()["funnel_violations"] == 0
    for tr in res.trajectories:  # fixed steps: no crawling at the switching surface
        assert len(tr.t) <= math.ceil(res.t_final / h) + 3
    assert seconds < 30.0  # ~3 s measured on 2 loaded cores; generous for CI
    # with the mean plant the pure sign slides onto η (chattering amplitude ≲ h β σ)
    for tr in res.runs("mean"):
        e = np.abs(tr.x[-1] - ctrl.params.eta)
        assert np.all(e < h * 0.2)


def test_pure_sign_adversarial_plant_converges_to_eta() -> None:
    model = Linear1D()
    p = synthesize([[-3.0, -2.0]], [[1.0, 3.0]], beta=[1.0], g=np.eye(1), boundary_layer=[0.0])
    ctrl = Controller(p, model)
    tr = simulate(ctrl, adversarial_plant(model, p.eta, p.beta), [-2.5], 30.0)
    assert tr.stayed_in_funnel
    assert abs(tr.x[-1, 0] - p.eta[0]) < 1e-6  # the robust term exactly cancels the push


# --------------------------------------------------------------------------------------------
# Violations


def test_an_out_of_band_plant_is_caught_leaving_the_funnel() -> None:
    model = Linear1D()
    p = synthesize([[-3.0, -2.0]], [[1.0, 3.0]], beta=[1.0], g=np.eye(1))
    ctrl = Controller(p, model)

    def wild(X: np.ndarray) -> np.ndarray:  # far outside μ ± βσ, pushes away from η
        return mean_plant(model)(X) + 1e3 * np.sign(X - p.eta)

    runs = simulate_many(ctrl, wild, [[-2.5], [-2.2]], 5.0, name="wild")
    for tr in runs:
        assert not tr.stayed_in_funnel
        assert tr.exit_time is not None and 0 < tr.exit_time < 0.05
        assert tr.t[-1] == pytest.approx(tr.exit_time)
        assert abs(ctrl.margin(tr.x[-1], tr.t[-1])) < 1e-6  # stopped on the wall
        assert tr.in_target_after_reach_time is None
    starts = np.array([[-2.5], [p.eta[0] - 0.1]])
    outside = simulate_many(ctrl, wild, np.array([[10.0], *starts[1:]]), 1.0)
    assert outside[0].exit_time == 0.0 and len(outside[0].t) == 1


def test_violations_are_counted_in_the_validation_summary() -> None:
    model = Linear1D()
    p = synthesize([[-3.0, -2.0]], [[1.0, 3.0]], beta=[1.0], g=np.eye(1))
    ctrl = Controller(p, model)

    def wild(X: np.ndarray) -> np.ndarray:
        return -1e3 * np.ones_like(X)

    res = validate(ctrl, model, initial=p.initial, target=p.target, truth=wild, k=3)
    d = validation_section(res).to_json()
    assert d["plants"]["truth"]["funnel_violations"] == 2 + 1 + 3  # every start, n = 1
    assert d["plants"]["mean"]["funnel_violations"] == 0
    assert d["funnel_violations"] == 6 and not res.ok


def test_argument_checks() -> None:
    model = Linear1D()
    p = synthesize([[-3.0, -2.0]], [[1.0, 3.0]], beta=[1.0], g=np.eye(1))
    ctrl = Controller(p, model)
    with pytest.raises(ArgumentError, match="x0"):
        simulate(ctrl, mean_plant(model), [[-2.5], [-2.4]], 1.0)
    with pytest.raises(ArgumentError, match="t_final"):
        simulate(ctrl, mean_plant(model), [-2.5], 0.0)
    with pytest.raises(ArgumentError, match="target"):
        validate(ctrl, model, initial=p.initial, target=[[0.0, 3.0]])


def test_a_discontinuous_plant_does_not_make_the_adaptive_integrator_crawl() -> None:
    model = Linear1D()
    p = synthesize([[-3.0, -2.0]], [[1.0, 3.0]], beta=[1.0], g=np.eye(1))  # φ > 0: adaptive
    ctrl = Controller(p, model)

    def sliding(X: np.ndarray) -> np.ndarray:  # jumps by 2 across x = η: Filippov sliding
        return mean_plant(model)(X) - 1.0 * np.sign(X - p.eta)

    began = time.perf_counter()
    tr = simulate(ctrl, sliding, [-2.5], 12.0)
    assert time.perf_counter() - began < 20.0
    assert "switched to RK45 at a fixed step" in tr.integrator
    assert tr.stayed_in_funnel and abs(tr.x[-1, 0] - p.eta[0]) < 0.05
