"""Built-in example systems: the paper's case study and a few others, with data generators.

Each :class:`System` knows its true drift f (vectorised), its input matrix g, the boxes
X, X_a, X_b and the measurement noise. ``generate_dataset`` produces data the way the paper
did ("by running the simulated system with different start states"); ``spec`` wraps it in a
complete spec of the public contract, so the whole method can be run on it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.integrate
from numpy.typing import NDArray
from scipy.stats import qmc

from certify.base.arrays import frozen_array

Array = NDArray[np.float64]
Drift = Callable[[Array], Array]

#: Samples kept per simulated run, and the time between two of them.
SAMPLES_PER_RUN = 3
SAMPLE_PERIOD = 0.1
#: Sinusoids per input channel of the excitation.
EXCITATION_TONES = 3
#: Trajectory logs (:meth:`System.log_runs`): sample rate (Hz), run length (s), runs, and the
#: fewest samples a kept run has (a run leaving X sooner is discarded and another one drawn).
LOG_SAMPLE_RATE = 100.0
LOG_DURATION = 4.0
LOG_RUNS = 12
LOG_MIN_SAMPLES = 60
#: The identification experiment: tracking-loop gain (1/s) and seconds per set point.
LOG_TRACKING_GAIN = 8.0
LOG_HOLD = 1.0
#: The multisine of a log: tones per input channel, their frequency band (rad/s).
LOG_TONES = 5
LOG_BAND = (0.3, 6.0)


@dataclass(frozen=True, eq=False)
class LoggedRun:
    """One logged run: sample times t (L,), measured states x (L×n: the true state plus white
    noise), the logged inputs u (L×m, exact) and, for checking, the true state and ẋ."""

    t: Array
    x: Array
    u: Array
    x_true: Array
    xdot_true: Array

    def to_json(self) -> dict[str, list[Any]]:
        """The ``data.trajectories`` entry of this run (what a user would send)."""
        return {"t": self.t.tolist(), "x": self.x.tolist(), "u": self.u.tolist()}


def multisine(rng: np.random.Generator, m: int, amplitude: float) -> Callable[[Array], Array]:
    """A seeded exciting input u(t) of m channels: per channel LOG_TONES sinusoids of
    amplitude ``amplitude``/√LOG_TONES (so each channel has the RMS of one sinusoid of
    amplitude ``amplitude``), log-uniform frequencies in LOG_BAND and random phases."""
    lo, hi = np.log(LOG_BAND[0]), np.log(LOG_BAND[1])
    omega = np.exp(rng.uniform(lo, hi, (m, LOG_TONES)))
    phase = rng.uniform(0, 2 * np.pi, (m, LOG_TONES))
    a = amplitude / np.sqrt(LOG_TONES)

    def u(t: Array) -> Array:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return a * np.sin(omega[None] * t[:, None, None] + phase[None]).sum(axis=2)

    return u


def _setpoints(points: Array, hold: float) -> Callable[[Array], Array]:
    """r(t): ``points[k]`` at t = k·hold, joined by half-cosine transitions (C¹ in time)."""

    def r(t: Array) -> Array:
        s = np.clip(np.asarray(t, dtype=float) / hold, 0.0, len(points) - 1.0)
        k = np.minimum(np.floor(s).astype(int), len(points) - 2)
        w = (0.5 - 0.5 * np.cos(np.pi * (s - k)))[:, None]
        return points[k] * (1.0 - w) + points[k + 1] * w

    return r


@dataclass(frozen=True, eq=False)
class _Experiment:
    """The input of an identification run: u = g⁺ k (r(t) − x) + w(t)."""

    g: Array
    reference: Callable[[Array], Array]
    gain: float
    excitation: Callable[[Array], Array]

    def u(self, t: Array, x: Array) -> Array:
        feedback = self.gain * (self.reference(t) - x) @ np.linalg.pinv(self.g).T
        return feedback + self.excitation(t)


@dataclass(frozen=True, eq=False)
class System:
    """A known system ẋ = f(x) + g u used to generate data and to check controllers."""

    name: str
    description: str
    f: Drift
    g: Array
    state: Array
    initial: Array
    target: Array
    noise_std: float
    bound: Mapping[str, Any]
    samples: int = 50
    excitation: float = 1.0
    grid: tuple[int, ...] = ()

    @property
    def n(self) -> int:
        return self.g.shape[0]

    @property
    def m(self) -> int:
        return self.g.shape[1]

    def generate_dataset(
        self,
        N: int | None = None,
        *,
        seed: int = 0,
        noise_std: float | None = None,
        samples_per_run: int = SAMPLES_PER_RUN,
        sample_period: float = SAMPLE_PERIOD,
    ) -> tuple[Array, Array]:
        """N pairs (x, y = f(x) + w), w ~ N(0, σ_f² I), from short simulated runs.

        Each run starts at a random state of X (the runs' starts form a seeded Latin hypercube
        of X, so they fill it) and is driven by a random sum of sinusoids u(t) (amplitude
        ``excitation`` per input channel); its state is sampled every ``sample_period`` for
        ``samples_per_run`` samples and the run stops early when it leaves X, so every kept
        state lies in X. Runs are added until N states are collected.
        """
        N = self.samples if N is None else int(N)
        if N <= 0:
            raise ValueError("N must be a positive integer")
        sigma = self.noise_std if noise_std is None else float(noise_std)
        rng = np.random.default_rng(seed)
        X = self.state
        xs: list[Array] = []
        count = 0
        # space-filling start states: a Latin hypercube of X, one stratum per run
        per = int(samples_per_run)
        if per <= 0 or not sample_period > 0:
            raise ValueError("samples_per_run and sample_period must be positive")
        runs = -(-N // per)
        starts = X[:, 0] + (X[:, 1] - X[:, 0]) * qmc.LatinHypercube(self.n, seed=rng).random(runs)
        r = 0
        while count < N:
            if r < len(starts):
                x0 = starts[r]
            else:  # runs cut short at the border of X: top up with uniform starts
                x0 = X[:, 0] + (X[:, 1] - X[:, 0]) * rng.random(self.n)
            r += 1
            amp = self.excitation * rng.uniform(-1, 1, (self.m, EXCITATION_TONES))
            omega = rng.uniform(0.5, 5.0, (self.m, EXCITATION_TONES))
            phase = rng.uniform(0, 2 * np.pi, (self.m, EXCITATION_TONES))

            def rhs(t: float, x: Array, amp: Array = amp, om: Array = omega, ph: Array = phase):
                u = np.sum(amp * np.sin(om * t + ph), axis=1) / EXCITATION_TONES
                return self.f(x[None, :])[0] + self.g @ u

            def leave(t: float, x: Array) -> float:
                return float(-np.max(np.maximum(X[:, 0] - x, x - X[:, 1])))

            leave.terminal = True  # type: ignore[attr-defined]
            t_eval = float(sample_period) * np.arange(per)
            if per == 1:
                run = x0[None, :]
            else:
                sol = scipy.integrate.solve_ivp(
                    rhs, (0.0, t_eval[-1]), x0, t_eval=t_eval, events=leave, rtol=1e-8, atol=1e-10
                )
                run = sol.y.T
            run = run[np.all((run >= X[:, 0]) & (run <= X[:, 1]), axis=1)]
            xs.append(run[: N - count])
            count += len(xs[-1])
        x = np.concatenate(xs, axis=0)
        y = self.f(x) + sigma * rng.standard_normal(x.shape)
        return x, y

    def log_runs(
        self,
        runs: int = LOG_RUNS,
        *,
        seed: int = 0,
        sample_rate: float = LOG_SAMPLE_RATE,
        duration: float = LOG_DURATION,
        noise_std: float | None = None,
        tracking: float = LOG_TRACKING_GAIN,
        hold: float = LOG_HOLD,
        min_samples: int = LOG_MIN_SAMPLES,
    ) -> tuple[LoggedRun, ...]:
        """Logs of ``runs`` simulated identification experiments, as a test rig records them.

        Each run starts at a random state of X and follows random set points in X (the
        starts and set points of all runs form one seeded Latin hypercube of X), one per
        ``hold`` seconds, joined by smooth (C¹) transitions, under a proportional tracking loop
        of gain ``tracking`` (1/s; an unstable plant like the case study's can only be logged
        for long that way) plus its own :func:`multisine` of amplitude ``excitation``:
        u = g⁺ k (r(t) − x) + w(t), g⁺ the pseudo-inverse of g. The commanded u is logged
        exactly, the state with white noise of std ``noise_std`` (default: the system's), at
        ``sample_rate`` for ``duration`` seconds; a run stops when it leaves X (the rig's safety
        stop), and one with fewer than ``min_samples`` samples is discarded and another drawn.
        ``tracking=0`` logs the open loop.
        """
        if runs <= 0 or not sample_rate > 0 or not duration > 0 or min_samples < 1:
            raise ValueError("runs, sample_rate, duration and min_samples must be positive")
        if tracking < 0 or not hold > 0:
            raise ValueError("tracking must be ≥ 0 and hold > 0")
        sigma = self.noise_std if noise_std is None else float(noise_std)
        rng = np.random.default_rng(seed)
        X = self.state
        per = int(duration / hold) + 2  # set points per run, the start included
        width = X[:, 1] - X[:, 0]
        design = X[:, 0] + width * qmc.LatinHypercube(self.n, seed=rng).random(runs * per)
        t_eval = np.arange(0.0, duration + 0.5 / sample_rate, 1.0 / sample_rate, dtype=np.float64)
        out: list[LoggedRun] = []
        for attempt in range(50 * runs):
            if len(out) == runs:
                break
            if attempt < runs:  # the runs' starts and set points: one Latin hypercube of X
                points = design[attempt * per : (attempt + 1) * per]
            else:  # runs discarded as too short: top up with uniform draws
                points = X[:, 0] + width * rng.random((per, self.n))
            x0 = points[0]
            law = _Experiment(
                self.g,
                _setpoints(points, hold),
                tracking,
                multisine(rng, self.m, self.excitation),
            )
            run = self._simulate_log(x0, law, t_eval)
            if run is not None and len(run[0]) >= min_samples:
                t, x = run
                ut = law.u(t, x)
                xdot = self.f(x) + ut @ self.g.T
                noisy = x + sigma * rng.standard_normal(x.shape)
                out.append(LoggedRun(t, noisy, ut, x, xdot))
        if len(out) < runs:
            raise ValueError(
                f"only {len(out)} of {runs} runs stayed {min_samples} samples in X; lower "
                "min_samples or the excitation, or raise the tracking gain"
            )
        return tuple(out)

    def _simulate_log(
        self, x0: Array, law: _Experiment, t_eval: Array
    ) -> tuple[Array, Array] | None:
        X = self.state

        def rhs(t: float, x: Array) -> Array:
            return self.f(x[None, :])[0] + self.g @ law.u(np.array([t]), x[None, :])[0]

        def leave(t: float, x: Array) -> float:
            return float(-np.max(np.maximum(X[:, 0] - x, x - X[:, 1])))

        leave.terminal = True  # type: ignore[attr-defined]
        sol = scipy.integrate.solve_ivp(
            rhs, (0.0, t_eval[-1]), x0, t_eval=t_eval, events=leave, rtol=1e-9, atol=1e-11
        )
        x = sol.y.T
        inside = np.all((x >= X[:, 0]) & (x <= X[:, 1]), axis=1)
        k = len(x) if inside.all() else int(np.argmin(inside))
        return (sol.t[:k], x[:k]) if k else None

    def trajectory_spec(
        self, logs: tuple[LoggedRun, ...], noise_std: float, seed: int = 0, **overrides: Any
    ) -> dict[str, Any]:
        """A complete spec from logs alone (``data.trajectories``; ẋ estimated by the library);
        ``noise_std`` is the std of the estimated ẋ's error (the GP's output noise), and
        ``overrides`` replace whole top-level sections as in :meth:`spec`."""
        data = {"trajectories": [r.to_json() for r in logs]}
        return self._spec(data, float(noise_std), seed, overrides)

    def spec(self, N: int | None = None, seed: int = 0, **overrides: Any) -> dict[str, Any]:
        """A complete spec (CONTRACT, version 1) for this system; ``overrides`` replace whole
        top-level sections (e.g. ``montecarlo={...}``), never merge into them."""
        x, y = self.generate_dataset(N, seed=seed)
        return self._spec({"x": x.tolist(), "y": y.tolist()}, self.noise_std, seed, overrides)

    def _spec(
        self, data: dict[str, Any], noise_std: float, seed: int, overrides: Mapping[str, Any]
    ) -> dict[str, Any]:
        n = self.n
        out: dict[str, Any] = {
            "version": 1,
            "data": data,
            "system": {"g": self.g.tolist()},
            "noise_std": noise_std,
            "sets": {
                "state": self.state.tolist(),
                "initial": self.initial.tolist(),
                "target": self.target.tolist(),
            },
            "gp": {"hyperparameters": None, "restarts": 2},
            "bound": dict(self.bound),
            "montecarlo": {
                "realizations": 2000,
                "confidence": 1.0 - 1e-6,
                "grid": list(self.grid or (41,) * n),
                "seed": seed,
            },
            "funnel": {"decay": [0.5] * n, "rho_inf_fraction": 0.5, "eta": None},
        }
        for key, value in overrides.items():
            out[key] = value
        return out


# --------------------------------------------------------------------------------------------
# The systems


def paper_f(X: Array) -> Array:
    """Case study (Section V): f_1 = x_1 + (cos x_1 − 1) x_2, f_2 = −s(x_1) + x_2."""
    X = np.atleast_2d(X)
    x1, x2 = X[:, 0], X[:, 1]
    s = 1.0 / (1.0 + np.exp(-2.0 * x1)) - 0.5  # shifted sigmoid
    return np.stack([x1 + (np.cos(x1) - 1.0) * x2, -s + x2], axis=1)


def coupled3_f(X: Array) -> Array:
    """A smooth coupled 3-state drift (ours): rotation in (x_1, x_2), saturated coupling to x_3."""
    X = np.atleast_2d(X)
    x1, x2, x3 = X[:, 0], X[:, 1], X[:, 2]
    return np.stack(
        [
            -0.5 * x1 + 0.8 * np.sin(x2),
            0.5 * x1 - 0.3 * x2 + 0.5 * np.tanh(x3),
            -0.2 * x3 + 0.4 * np.cos(x1) - 0.4,
        ],
        axis=1,
    )


def duffing_f(X: Array) -> Array:
    """Damped Duffing oscillator (ours): f_1 = x_2, f_2 = −x_1 − 0.1 x_1³ − 0.2 x_2."""
    X = np.atleast_2d(X)
    x1, x2 = X[:, 0], X[:, 1]
    return np.stack([x2, -x1 - 0.1 * x1**3 - 0.2 * x2], axis=1)


SYSTEMS: dict[str, System] = {
    "paper": System(
        name="paper",
        description=(
            "Case study of Gorantla et al. (Section V): f_1 = x1 + (cos x1 - 1) x2, "
            "f_2 = -s(x1) + x2, g = I, X = [-5,5]^2, X_a = [-3,-2]^2, X_b = [1,3]^2, "
            "N = 50, sigma_f = 0.01"
        ),
        f=paper_f,
        g=frozen_array(np.eye(2)),
        state=frozen_array([[-5, 5], [-5, 5]]),
        initial=frozen_array([[-3, -2], [-3, -2]]),
        target=frozen_array([[1, 3], [1, 3]]),
        noise_std=0.01,
        samples=50,
        bound={"band": [0.04, 0.04]},
        grid=(41, 41),
    ),
    "coupled3": System(
        name="coupled3",
        description=(
            "Three coupled states (n = 3, g = I): X = [-3,3]^3, X_a = [-2,-1.5]x[-2,-1]x[0,1], "
            "X_b = [0.5,2]x[0.5,2]x[-0.5,1.5] (X_a and X_b overlap along x3)"
        ),
        f=coupled3_f,
        g=frozen_array(np.eye(3)),
        state=frozen_array([[-3, 3], [-3, 3], [-3, 3]]),
        initial=frozen_array([[-2.0, -1.5], [-2.0, -1.0], [0.0, 1.0]]),
        target=frozen_array([[0.5, 2], [0.5, 2], [-0.5, 1.5]]),
        noise_std=0.01,
        samples=80,
        bound={"beta": [4.0, 4.0, 4.0]},
        grid=(13, 13, 13),
    ),
    "duffing_redundant": System(
        name="duffing_redundant",
        description=(
            "Damped Duffing oscillator with three actuators (n = 2, m = 3, g non-identity): "
            "g = [[0.8, 0.3, 0.7], [-0.2, 1, -0.6]], X = [-4,4]^2, X_a = [-3,-2]x[1,2.5], "
            "X_b = [1.5,3]x[-1,0.5]"
        ),
        f=duffing_f,
        g=frozen_array([[0.8, 0.3, 0.7], [-0.2, 1.0, -0.6]]),
        state=frozen_array([[-4, 4], [-4, 4]]),
        initial=frozen_array([[-3.0, -2.0], [1.0, 2.5]]),
        target=frozen_array([[1.5, 3], [-1, 0.5]]),
        noise_std=0.01,
        samples=50,
        bound={"beta": [4.0, 4.0]},
        grid=(41, 41),
    ),
}


def get_system(name: str) -> System:
    """The built-in system called ``name``; KeyError listing the names otherwise."""
    try:
        return SYSTEMS[name]
    except KeyError:
        raise KeyError(
            f"unknown system {name!r}; built-in systems are: {', '.join(sorted(SYSTEMS))}"
        ) from None
