"""Closed-loop simulation of the funnel controller and its validation (scipy ``solve_ivp``).

All start states of one plant are integrated together as one stacked ODE of dimension M·n:
the right-hand side then costs one vectorised model evaluation per stage for all M states,
instead of M Python-level calls (the GP posterior dominates the cost). A terminal event fires
when any running trajectory touches the funnel's wall; that trajectory is recorded as a
violation and frozen, and the others go on from the event time.

Integrator (``benchmarks/integrators.py`` prints the timings behind these choices):

* Boundary layer φ_i > 0 on every axis: the closed loop is Lipschitz, so adaptive RK45
  (rtol 1e-6, atol 1e-8, max_step 0.05) is accurate and cheap.
* Pure sign (φ_i = 0 on some axis, the paper's law): the right-hand side jumps by 2β_iσ_i
  across x_i = η_i and the mean plant slides along that surface. Error-controlled methods
  (LSODA, Radau, adaptive RK45) keep rejecting steps there, at a cost growing with the time
  spent sliding. We therefore run the explicit Dormand–Prince RK45 stages at a fixed step h
  (:func:`fixed_step`, ≤ 0.01) by switching error control off (rtol = atol = huge): cost
  linear in the horizon, and across a switch the local error is O(h · 2βσ), the numerical
  chattering amplitude; the funnel-exit event is still located by the solver's root finder.
* Safety net: an adaptive run that needs far more right-hand-side calls than a run at its
  ``max_step`` would (a discontinuous user plant, say) is redone at the fixed step, and the
  trajectory's ``integrator`` says so.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import scipy.integrate
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from certify.base.deadline import Poll
from certify.base.errors import ArgumentError, SimulationError
from certify.control.funnel import FIXED_STEP, Controller, Model, horizon, loop_gain

Array = NDArray[np.float64]
Plant = Callable[[Array], Array]

#: Adaptive tolerances used when every boundary layer is positive.
RTOL, ATOL, ADAPTIVE_MAX_STEP = 1e-6, 1e-8, 0.05
# FIXED_STEP, the step used with the paper's pure sign (φ_i = 0 on some axis), is defined in
# certify.control.funnel, so the spec's horizon rule (certify.statement.spec_ranges) can count the
# steps.
#: Most integrator steps of one closed-loop run (horizon / step); more is refused up front (a
#: spec cannot ask for that many, see certify.statement.spec_ranges; direct calls can).
MAX_STEPS = 1_000_000
#: Most right-hand-side calls of one run (all its segments and restarts together).
MAX_RHS_CALLS = 20 * MAX_STEPS
#: Points of the start-state set drawn uniformly, besides the corners and the centre.
DEFAULT_RANDOM_STARTS = 16


def start_states(initial: ArrayLike, k: int = DEFAULT_RANDOM_STARTS, seed: int = 0) -> Array:
    """All 2ⁿ corners of X_a, its centre, then k seeded uniform points of X_a: (2ⁿ + 1 + k, n)."""
    A = np.asarray(initial, dtype=float)
    n = len(A)
    idx = (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1
    corners = A[np.arange(n), idx]  # bit j of row r picks lo/hi of axis j
    centre = A.mean(axis=1)[None, :]
    rng = np.random.default_rng(seed)
    uniform = A[:, 0] + (A[:, 1] - A[:, 0]) * rng.random((int(k), n))
    return np.concatenate([corners, centre, uniform], axis=0)


def box_excess(X: Array, box: Array) -> Array:
    """max_i max(X̲_i − x_i, x_i − X̄_i): ≤ 0 exactly when x lies in the closed box."""
    return np.max(np.maximum(box[:, 0] - X, X - box[:, 1]), axis=-1)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One closed-loop run: samples (t, x, u) and what the certificate checks of it."""

    plant: str
    x0: Array
    t: Array
    x: Array
    u: Array
    stayed_in_funnel: bool
    exit_time: float | None
    entry_time: float | None
    in_target_after_reach_time: bool | None
    max_abs_u: float
    integrator: str = ""

    @property
    def reached(self) -> bool:
        return self.entry_time is not None


def _entry_time(t: Array, x: Array, target: Array) -> float | None:
    """First time in X_b, linearly interpolated between the two samples around the crossing."""
    ex = box_excess(x, target)
    inside = np.flatnonzero(ex <= 0)
    if len(inside) == 0:
        return None
    k = int(inside[0])
    if k == 0:
        return float(t[0])
    a, b = ex[k - 1], ex[k]
    return float(t[k - 1] + (t[k] - t[k - 1]) * a / (a - b))


def fixed_step(controller: Controller) -> float:
    """Step for the pure sign: ``FIXED_STEP``, or less where the loop gain near η is large.

    Near η the closed loop is ẋ_i ≈ −(J_i + ε̄) e_i with J_i = ∂ξ_i/∂x_i = (1/ρ_i)(1/c_i + 1/d_i)
    at x̂ = 0, largest as ρ_i → ρ_i∞; h (J + ε̄) ≤ 1 keeps the explicit stages well inside their
    stability region (≈ 3.3 on the negative real axis for Dormand–Prince).
    """
    p = controller.params
    return min(FIXED_STEP, 1.0 / loop_gain(p.rho_inf, p.c, p.d, p.decay))


def _options(controller: Controller, method: str | None, max_step: float | None) -> dict[str, Any]:
    pure_sign = bool(np.any(controller.params.boundary_layer == 0))
    if method is not None:
        return {
            "method": method,
            "rtol": RTOL,
            "atol": ATOL,
            "max_step": max_step if max_step is not None else np.inf,
        }
    if pure_sign:
        h = fixed_step(controller) if max_step is None else max_step
        return {"method": "RK45", "rtol": 1e10, "atol": 1e10, "max_step": h, "first_step": h}
    h = ADAPTIVE_MAX_STEP if max_step is None else max_step
    return {"method": "RK45", "rtol": RTOL, "atol": ATOL, "max_step": h}


class _CrawlingError(Exception):
    """An error-controlled integration used far more steps than expected."""


def describe_integrator(controller: Controller, max_step: float | None = None) -> str:
    return _describe(_options(controller, None, max_step))


def _describe(o: Mapping[str, Any]) -> str:
    if o["rtol"] > 1:
        return f"RK45 (Dormand-Prince) at a fixed step {o['max_step']:g}"
    return (
        f"{o['method']} adaptive, rtol {o['rtol']:g}, atol {o['atol']:g}, "
        f"max_step {o['max_step']:g}"
    )


def simulate_many(
    controller: Controller,
    plant: Plant,
    x0: ArrayLike,
    t_final: float,
    *,
    name: str = "plant",
    method: str | None = None,
    max_step: float | None = None,
    check: Poll | None = None,
) -> tuple[Trajectory, ...]:
    """Closed loop ẋ = f(x) + g u(x, t) from each row of ``x0`` (M, n) over [0, t_final].

    ``plant`` is the drift f, vectorised (M, n) → (M, n). ``method`` (a solve_ivp method name)
    overrides the default choice described in the module docstring. ``check`` (a stop poll)
    runs in every right-hand-side call. A run needing more than ``MAX_STEPS`` steps at its
    largest step is refused before it starts (SimulationError), and one making more than
    ``MAX_RHS_CALLS`` right-hand-side calls is stopped with one.
    """
    X0 = np.atleast_2d(np.asarray(x0, dtype=float))
    p = controller.params
    M, n = X0.shape
    if n != p.n:
        raise ArgumentError(f"x0: start states have {n} columns, the controller {p.n}")
    if not (np.isfinite(t_final) and t_final > 0):
        raise ArgumentError("t_final must be a positive finite number")
    active = np.ones(M, dtype=bool)
    exit_time: list[float | None] = [None] * M
    margin0 = controller.margin(X0, 0.0)
    for j in np.flatnonzero(margin0 <= 0).tolist():  # not even inside the funnel at t = 0
        active[j] = False
        exit_time[j] = 0.0

    opts = _options(controller, method, max_step)
    _check_steps(t_final, float(opts["max_step"]), p.reach_time)
    with threadpool_limits(1, user_api="blas"):
        return _integrate(controller, plant, X0, t_final, name, opts, active, exit_time, check)


def _check_steps(t_final: float, step: float, reach_time: float) -> None:
    """Refuse a horizon that would take more than MAX_STEPS steps of the largest step."""
    if np.isfinite(step) and t_final / step > MAX_STEPS:
        raise SimulationError(
            f"the closed-loop validation would need {t_final / step:.3g} integrator steps "
            f"(horizon {t_final:.6g} at a step of {step:g}; at most {MAX_STEPS:g}): the reach "
            f"time {reach_time:.6g} is too long to simulate; raise funnel.decay or shrink the "
            "distance from sets.initial to sets.target"
        )


def _fixed_step_options(controller: Controller) -> dict[str, Any]:
    """solve_ivp options of RK45 at the fixed step of :func:`fixed_step` (no error control)."""
    h = fixed_step(controller)
    return {"method": "RK45", "rtol": 1e10, "atol": 1e10, "max_step": h, "first_step": h}


def _mark_exits(
    controller: Controller,
    X: Array,
    t: float,
    active: NDArray[np.bool_],
    exit_time: list[float | None],
) -> None:
    """At a wall event at time t: the active runs at the smallest margin left the funnel."""
    m = controller.margin(X, t)
    hit = np.flatnonzero(active & (m <= np.min(m[active]) + 1e-9))
    for j in hit.tolist():
        active[j] = False
        exit_time[j] = t


def _trajectories(
    controller: Controller,
    X0: Array,
    t_all: Array,
    Y: Array,
    exit_time: list[float | None],
    name: str,
    t_final: float,
    integrator: str,
) -> tuple[Trajectory, ...]:
    """One Trajectory per run from the joint solution Y (T, M, n), each cut at its exit."""
    p = controller.params
    T = p.reach_time
    M = len(X0)
    out = []
    for j in range(M):
        end = exit_time[j]
        keep = t_all <= (np.inf if end is None else end)
        tj, xj = t_all[keep], Y[keep, j, :]
        uj = controller._u(xj, tj, saturate=True)
        stayed = exit_time[j] is None
        after = tj >= T - 1e-12
        in_after = (
            bool(np.all(box_excess(xj[after], p.target) <= 0)) if stayed and t_final >= T else None
        )
        out.append(
            Trajectory(
                plant=name,
                x0=X0[j].copy(),
                t=tj,
                x=xj,
                u=uj,
                stayed_in_funnel=stayed,
                exit_time=exit_time[j],
                entry_time=_entry_time(tj, xj, p.target),
                in_target_after_reach_time=in_after,
                max_abs_u=float(np.max(np.abs(uj))) if uj.size else 0.0,
                integrator=integrator,
            )
        )
    return tuple(out)


def _integrate(
    controller: Controller,
    plant: Plant,
    X0: Array,
    t_final: float,
    name: str,
    opts: dict[str, Any],
    active: NDArray[np.bool_],
    exit_time: list[float | None],
    check: Poll | None = None,
) -> tuple[Trajectory, ...]:
    p = controller.params
    M, n = X0.shape
    G = p.g

    calls = [0, 0]  # right-hand-side calls in this segment, and the segment's budget
    total = [0]  # right-hand-side calls of the whole run

    def rhs(t: float, y: Array) -> Array:
        calls[0] += 1
        total[0] += 1
        if check is not None:
            check()
        if total[0] > MAX_RHS_CALLS:
            raise SimulationError(
                f"the closed-loop integration stopped after {MAX_RHS_CALLS:g} right-hand-side "
                f"calls at t = {t:.6g} of {t_final:.6g}: the closed loop is too stiff to "
                "simulate (a positive funnel.boundary_layer smooths the law)"
            )
        if calls[1] and calls[0] > calls[1]:
            raise _CrawlingError
        X = y.reshape(M, n)
        U = controller._u(X, t, saturate=True)
        dX = plant(X) + U @ G.T
        dX[~active] = 0.0
        return dX.ravel()

    def wall(t: float, y: Array) -> float:
        if not active.any():
            return 1.0
        return float(np.min(controller.margin(y.reshape(M, n)[active], t)))

    wall.terminal = True  # type: ignore[attr-defined]
    wall.direction = -1  # type: ignore[attr-defined]

    used = [_describe(opts)]
    T = p.reach_time
    stops = sorted({float(t_final), *([T] if 0 < T < t_final else [])})
    ts: list[Array] = [np.array([0.0])]
    ys: list[Array] = [X0.ravel()[:, None]]
    t0, y0 = 0.0, X0.ravel().copy()
    for stop in stops:
        while t0 < stop and active.any():
            adaptive = opts["rtol"] < 1
            # an error-controlled run that needs 20× the calls of a run at max_step is crawling
            # through a discontinuity (e.g. a discontinuous plant): redo it at a fixed step
            steps = (stop - t0) / opts["max_step"] if np.isfinite(opts["max_step"]) else 1000
            calls[:] = [0, int(20 * 12 * steps) + 2000 if adaptive else 0]
            try:
                sol = scipy.integrate.solve_ivp(rhs, (t0, stop), y0, events=wall, **opts)
            except _CrawlingError:
                opts = _fixed_step_options(controller)
                h = opts["max_step"]
                used[0] = f"{used[0]}; switched to RK45 at a fixed step {h:g} at t = {t0:g}"
                continue
            if sol.status == -1:
                raise SimulationError(f"closed-loop integration failed: {sol.message}")
            ts.append(sol.t[1:])
            ys.append(sol.y[:, 1:])
            t0, y0 = float(sol.t[-1]), sol.y[:, -1].copy()
            if sol.status == 1 and len(sol.t_events[0]):
                # solve_ivp ends a terminal run at the event point
                _mark_exits(controller, y0.reshape(M, n), t0, active, exit_time)
        if not active.any():
            break
    t_all = np.concatenate(ts)
    Y = np.concatenate(ys, axis=1).T.reshape(len(t_all), M, n)

    return _trajectories(controller, X0, t_all, Y, exit_time, name, t_final, used[0])


def simulate(
    controller: Controller,
    plant: Plant,
    x0: ArrayLike,
    t_final: float,
    *,
    name: str = "plant",
    method: str | None = None,
    max_step: float | None = None,
) -> Trajectory:
    """One closed-loop run from ``x0`` (n,); see :func:`simulate_many`."""
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 1:
        raise ArgumentError("x0: give one start state of shape (n,); use simulate_many")
    return simulate_many(
        controller, plant, x0[None, :], t_final, name=name, method=method, max_step=max_step
    )[0]


# --------------------------------------------------------------------------------------------
# Plants and validation


@runtime_checkable
class Described(Protocol):
    """A model that says how it evaluates μ and σ (``certify.bounds.fastposterior.FastModel``)."""

    def describe(self) -> str: ...


class _LastCall:
    """``mean_std`` that reuses its last answer when asked again for the same states.

    In a closed-loop right-hand side the controller and the plant (μ, or μ ± βσ) ask the GP
    for the same X; this halves the GP work of a validation. Results are read-only.
    """

    def __init__(self, model: Model) -> None:
        self.model = model
        self._key: tuple[tuple[int, ...], bytes] | None = None
        self._value: tuple[Array, Array] | None = None

    def mean_std(self, X: Array) -> tuple[Array, Array]:
        X = np.ascontiguousarray(X, dtype=float)
        key = (X.shape, X.tobytes())
        if key != self._key or self._value is None:
            mu, sigma = self.model.mean_std(X)
            mu.setflags(write=False)
            sigma.setflags(write=False)
            self._key, self._value = key, (mu, sigma)
        return self._value


def mean_plant(model: Model) -> Plant:
    """f = μ, the posterior mean."""

    def f(X: Array) -> Array:
        return model.mean_std(X)[0]

    return f


def adversarial_plant(model: Model, eta: Array, beta: Array) -> Plant:
    """f = μ + sign(x − η) ∘ β σ: in the band, and pushing every coordinate away from η.

    This is the pointwise worst case of E(β) for the law: it cancels the robust term of
    eq. (13) exactly (with the pure sign) and, inside a boundary layer, pushes outwards by
    (1 − |e_i|/φ_i) β_i σ_i, the case the containment argument of docs/controller.md has to
    cover. (μ − sign(x − η) ∘ β σ, the other edge of the band, pushes towards η and only helps.)
    """

    def f(X: Array) -> Array:
        mu, sigma = model.mean_std(X)
        return mu + np.sign(X - eta) * beta * sigma

    return f


@dataclass(frozen=True, eq=False)
class PlantSummary:
    trajectories: int
    reached: int
    reached_by_reach_time: int
    funnel_violations: int
    max_reach_time: float | None
    max_abs_u: float

    @classmethod
    def of(cls, runs: tuple[Trajectory, ...], T: float) -> PlantSummary:
        entries = [r.entry_time for r in runs if r.entry_time is not None]
        return cls(
            trajectories=len(runs),
            reached=len(entries),
            reached_by_reach_time=sum(
                1
                for r in runs
                if r.entry_time is not None and r.entry_time <= T + 1e-9 and r.stayed_in_funnel
            ),
            funnel_violations=sum(1 for r in runs if not r.stayed_in_funnel),
            max_reach_time=max(entries) if entries else None,
            max_abs_u=max((r.max_abs_u for r in runs), default=0.0),
        )


@dataclass(frozen=True, eq=False)
class ValidationResult:
    """Closed-loop checks of a controller: every run, per plant and in total."""

    trajectories: tuple[Trajectory, ...]
    reach_time: float
    t_final: float
    integrator: str
    seconds: float
    per_plant: Mapping[str, PlantSummary] = field(default_factory=dict)
    gp_evaluation: str = "exact"  # how μ and σ were evaluated (certify.bounds.fastposterior)

    @property
    def total(self) -> PlantSummary:
        return PlantSummary.of(self.trajectories, self.reach_time)

    @property
    def ok(self) -> bool:
        """No funnel violation, and every run in X_b by T and after."""
        return all(
            r.stayed_in_funnel and r.in_target_after_reach_time is not False
            for r in self.trajectories
        ) and self.total.reached_by_reach_time == len(self.trajectories)

    def runs(self, plant: str) -> tuple[Trajectory, ...]:
        return tuple(r for r in self.trajectories if r.plant == plant)


def default_t_final(controller: Controller) -> float:
    """1.5 T + 1: long enough to see X_b reached by T and kept afterwards."""
    return horizon(controller.params.reach_time)


def validate(
    controller: Controller,
    model: Model,
    *,
    initial: ArrayLike,
    target: ArrayLike,
    truth: Plant | None = None,
    k: int = DEFAULT_RANDOM_STARTS,
    seed: int = 0,
    t_final: float | None = None,
    method: str | None = None,
    max_step: float | None = None,
    check: Poll | None = None,
) -> ValidationResult:
    """Simulate from the corners, the centre and k random points of X_a under three plants.

    Plants: the posterior mean μ (``"mean"``), the adversarial in-band plant
    μ + sign(x − η) ∘ β σ (``"adversarial"``), and the true drift when given (``"truth"``).
    ``target`` must be the controller's X_b (the reach check uses it). ``check`` (a stop poll)
    runs before every plant and in every right-hand-side call. ``model`` may evaluate μ and σ
    otherwise than the controller's (``certify.bounds.fastposterior``); if it says how
    (:class:`Described`), that is recorded in ``gp_evaluation``.
    """
    p = controller.params
    B = np.asarray(target, dtype=float)
    if B.shape != p.target.shape or not np.allclose(B, p.target):
        raise ArgumentError("target: differs from the target the controller was built for")
    starts = start_states(initial, k, seed)
    tf = default_t_final(controller) if t_final is None else float(t_final)
    evaluation = model
    # the law and a GP plant evaluate μ, σ at the same states in every right-hand-side call
    model = _LastCall(model)
    controller = dataclasses.replace(controller, model=model)
    plants: dict[str, Plant] = {
        "mean": mean_plant(model),
        "adversarial": adversarial_plant(model, np.asarray(p.eta), np.asarray(p.beta)),
    }
    if truth is not None:
        plants["truth"] = truth
    began = time.perf_counter()
    runs: list[Trajectory] = []
    per: dict[str, PlantSummary] = {}
    for name, f in plants.items():
        if check is not None:
            check()
        r = simulate_many(
            controller, f, starts, tf, name=name, method=method, max_step=max_step, check=check
        )
        per[name] = PlantSummary.of(r, p.reach_time)
        runs.extend(r)
    return ValidationResult(
        trajectories=tuple(runs),
        reach_time=p.reach_time,
        t_final=tf,
        integrator="; ".join(sorted({r.integrator for r in runs})),
        seconds=time.perf_counter() - began,
        per_plant=per,
        gp_evaluation=evaluation.describe() if isinstance(evaluation, Described) else "exact",
    )
