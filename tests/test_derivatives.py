"""certify.model.derivatives: the filter against a hand-written least-squares fit, exact
derivatives,
the error model (bias coefficient, noise estimate, plug-in window), and the estimate's record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from certify.model import derivatives as d
from certify.model.derivatives import DerivativeRule, Run


def hand_savgol_derivative(x: np.ndarray, dt: float, window: int, polyorder: int) -> np.ndarray:
    """Savitzky–Golay by its definition: per window, the least-squares polynomial of order p in
    the time offset from the centre; its slope at the centre (the coefficient of τ¹)."""
    h = (window - 1) // 2
    tau = np.arange(-h, h + 1) * dt
    V = np.vander(tau, polyorder + 1, increasing=True)
    out = []
    for c in range(h, len(x) - h):
        coef, *_ = np.linalg.lstsq(V, x[c - h : c + h + 1], rcond=None)
        out.append(coef[1])
    return np.array(out)


@pytest.mark.parametrize(("window", "polyorder"), [(5, 1), (5, 2), (11, 2), (11, 3), (21, 4)])
def test_savgol_equals_a_least_squares_polynomial_fit_per_window(window, polyorder):
    rng = np.random.default_rng(window + polyorder)
    dt = 0.02
    x = np.sin(np.arange(120) * dt * 3) + 0.05 * rng.standard_normal(120)
    ours = d.savgol_derivative(x, dt, window, polyorder)
    hand = hand_savgol_derivative(x, dt, window, polyorder)
    assert ours.shape == hand.shape == (120 - window + 1,)
    np.testing.assert_allclose(ours, hand, rtol=1e-9, atol=1e-9 * np.abs(hand).max())


def test_estimate_keeps_window_centres_at_the_stride_and_x_as_measured():
    rng = np.random.default_rng(1)
    t = np.arange(200) * 0.01
    x = np.stack([np.sin(2 * t), np.cos(t)], axis=1) + 0.01 * rng.standard_normal((200, 2))
    u = rng.standard_normal((200, 2))
    est = d.estimate([Run(t, x, u)], DerivativeRule("savgol", window=11, polyorder=2, stride=7))
    rows = np.arange(5, 195, 7)  # centres 5 … 194, every 7th
    np.testing.assert_array_equal(est.x, x[rows])
    np.testing.assert_array_equal(est.u, u[rows])
    for j in range(2):
        hand = hand_savgol_derivative(x[:, j], 0.01, 11, 2)
        np.testing.assert_allclose(est.xdot[:, j], hand[rows - 5], rtol=1e-9, atol=1e-12)
    rec = est.record
    assert (rec.method, rec.method_source, rec.window, rec.window_source) == (
        "savgol",
        "given",
        (11, 11),
        "given",
    )
    assert rec.rows == 200 and rec.points == len(rows) == len(est.x)
    assert sum(x.rows for x in rec.drops) == rec.rows - rec.points
    assert rec.dt == pytest.approx((0.01, 0.01))


@pytest.mark.parametrize("polyorder", [1, 2, 3, 4])
def test_savgol_is_exact_on_polynomials_of_its_order(polyorder):
    t = np.arange(80) * 0.05 - 1.0
    coef = np.arange(1, polyorder + 2) * 0.3
    x = np.polyval(coef, t)
    exact = np.polyval(np.polyder(coef), t)
    w = 9
    got = d.savgol_derivative(x, 0.05, w, polyorder)
    np.testing.assert_allclose(got, exact[4:-4], rtol=0, atol=1e-10)


def test_bias_coefficient_closed_form_and_the_bias_on_sine():
    # p = 2: the slope filter Σ k x_k / (dt Σ k²) applied to k³/6 gives (3h² + 3h − 1)/30
    for h in range(1, 12):
        assert d.bias_coefficient(2 * h + 1, 2) == pytest.approx((3 * h * h + 3 * h - 1) / 30)
    # on x = sin t (noise-free) the error is the leading bias B x''' dt² = −B cos t dt² at O(dt⁴)
    dt, w = 0.01, 21
    t = np.arange(400) * dt
    got = d.savgol_derivative(np.sin(t), dt, w, 2)
    err = got - np.cos(t[10:-10])
    predicted = d.bias_coefficient(w, 2) * -np.cos(t[10:-10]) * dt**2
    np.testing.assert_allclose(err, predicted, rtol=0, atol=2e-3 * np.abs(predicted).max())


def test_exact_derivatives_of_sin_and_cos():
    dt = 1e-3
    t = np.arange(0, 2 * np.pi, dt)
    x = np.stack([np.sin(t), np.cos(t)], axis=1)
    got = np.stack([d.savgol_derivative(x[:, j], dt, 7, 2) for j in range(2)], axis=1)
    np.testing.assert_allclose(got, np.stack([np.cos(t), -np.sin(t)], axis=1)[3:-3], atol=1e-5)
    # the smoothing spline on non-uniform times, interior and ends
    rng = np.random.default_rng(0)
    ts = np.sort(rng.uniform(0, 2 * np.pi, 400))
    xs = np.stack([np.sin(ts), np.cos(ts)], axis=1)
    got = d.spline_derivative(ts, xs)
    exact = np.stack([np.cos(ts), -np.sin(ts)], axis=1)
    assert np.abs(got - exact)[20:-20].max() < 1e-3
    assert np.abs(got - exact).max() < 2e-2  # the natural spline's ends are less accurate


def test_interpolating_spline_is_exact_on_lines():
    ts = np.sort(np.random.default_rng(2).uniform(0, 3, 30))
    xs = np.stack([2.0 * ts - 1.0, -0.5 * ts], axis=1)
    got = d.spline_derivative(ts, xs, lam=0.0)
    np.testing.assert_allclose(got, np.tile([2.0, -0.5], (30, 1)), atol=1e-9)


def test_noise_estimate_from_third_differences():
    rng = np.random.default_rng(3)
    t = np.arange(5000) * 0.01
    for sigma in (1e-3, 1e-2, 1e-1):
        x = np.sin(t) + sigma * rng.standard_normal(len(t))
        assert d.noise_std(x) == pytest.approx(sigma, rel=0.05)
    assert d.noise_std(np.sin(t)) < 1e-6


@pytest.mark.parametrize(("dt", "sigma"), [(0.01, 1e-3), (0.01, 1e-2), (0.05, 1e-2), (0.01, 0.1)])
def test_plug_in_window_is_near_the_best_window(dt, sigma):
    """The rule's window is within 20% of the best achievable RMS error (the oracle knows ẋ)."""
    rng = np.random.default_rng(4)
    t = np.arange(0, 8, dt)
    exact = 2 * np.cos(2 * t)
    x = np.sin(2 * t) + sigma * rng.standard_normal(len(t))

    def rmse(w: int) -> float:
        h = (w - 1) // 2
        return float(np.sqrt(np.mean((d.savgol_derivative(x, dt, w, 2) - exact[h:-h]) ** 2)))

    best = min(rmse(w) for w in range(3, min(201, len(t)), 2))
    choice = d.choose_window([x], [dt], 2)
    assert rmse(choice.window) <= 1.2 * best
    # and its predicted error is the size of the real one
    assert choice.rms_error == pytest.approx(rmse(choice.window), rel=0.35)
    assert choice.sigma == pytest.approx(sigma, rel=0.15)


def test_default_method_savgol_when_uniform_else_spline():
    t = np.arange(50) * 0.1
    x = np.stack([np.sin(t)], axis=1)
    u = np.zeros((50, 1))
    uniform = [Run(t, x, u)]
    assert d.choose_method(uniform, d.pieces(uniform)) == "savgol"
    jitter = t + np.random.default_rng(0).uniform(-0.01, 0.01, 50)  # 10% of the step
    uneven = [Run(np.sort(jitter), x, u)]
    assert d.choose_method(uneven, d.pieces(uneven)) == "spline"
    assert d.estimate(uneven, DerivativeRule()).record.method == "spline"
    tiny = t + np.r_[0, np.full(49, 1e-5)]  # within UNIFORM_TOLERANCE of dt: still uniform
    assert d.is_uniform(tiny)


def test_gaps_split_runs_and_short_pieces_are_dropped_and_recorded():
    t = np.r_[np.arange(40) * 0.01, 1.0 + np.arange(5) * 0.01, 2.0 + np.arange(40) * 0.01]
    x = np.stack([t, np.sin(t)], axis=1)  # x1 = t: a window across a gap would not see slope 1
    u = np.zeros((len(t), 2))
    runs = [Run(t, x, u)]
    parts = d.pieces(runs)
    assert [(p.start, p.stop) for p in parts] == [(0, 40), (40, 45), (45, 85)]
    est = d.estimate(runs, DerivativeRule("savgol", window=9))
    rec = est.record
    assert rec.pieces == 3
    short = [x for x in rec.drops if "between gaps" in x.reason]
    assert len(short) == 1 and short[0].rows == 5
    assert sum(x.rows for x in rec.drops) == rec.rows - rec.points
    # no window spans a gap: every kept derivative is the one of its own piece
    np.testing.assert_allclose(est.xdot[:, 0], 1.0, atol=1e-9)
    np.testing.assert_allclose(est.xdot[:, 1], np.cos(est.x[:, 0]), atol=1e-3)


def test_issues_name_run_and_row():
    t = np.arange(30) * 0.1
    x = np.stack([np.sin(t), np.cos(t)], axis=1)
    u = np.zeros((30, 2))
    ok = Run(t, x, u)
    dup = Run(np.r_[t[:17], t[16], t[18:]], x, u)
    back = Run(np.r_[t[:17], t[15], t[18:]], x, u)
    nan = Run(t, np.where(np.arange(30)[:, None] == 4, np.nan, x), u)
    short = Run(t[:4], x[:4], u[:4])
    issues = d.run_issues([ok, dup, back, nan, short], DerivativeRule())
    got = {(i.run, i.row, i.column) for i in issues}
    assert got == {(1, 17, "t"), (2, 17, "t"), (3, 4, "x"), (4, None, "t")}
    by_run = {i.run: i.message for i in issues}
    assert "repeats" in by_run[1] and "is before" in by_run[2] and "NaN" in by_run[3]
    assert "has 4 samples" in by_run[4]
    # Savitzky–Golay asked for on a non-uniform run: the first uneven step is named
    uneven = Run(np.r_[t[:10], t[10:] + 0.03], x, u)
    (issue,) = d.run_issues([uneven], DerivativeRule("savgol"))
    assert (issue.run, issue.row, issue.column) == (0, 10, "t") and "spline" in issue.message
    assert d.run_issues([uneven], DerivativeRule()) == []


def test_savgol_record_of_the_plug_in_rule():
    rng = np.random.default_rng(5)
    runs = []
    for k in range(3):
        t = np.arange(300) * 0.01
        x = np.stack([np.sin(2 * t + k), 0.5 * np.cos(t + k)], axis=1)
        runs.append(Run(t, x + 0.01 * rng.standard_normal(x.shape), np.zeros((300, 1))))
    rec = d.estimate(runs, DerivativeRule()).record
    assert rec.method == "savgol" and rec.method_source == "default"
    assert rec.window_source == "plug-in" and rec.stride == max(rec.window or ())
    assert all(w % 2 == 1 for w in rec.window or ())
    assert rec.measurement_noise_std == pytest.approx((0.01, 0.01), rel=0.15)
    assert rec.runs == 3 and rec.rows == 900
    assert math.isclose(sum(x.rows for x in rec.drops), rec.rows - rec.points)
