"""The certificate's assumptions in plain words: the header comment of every exported controller.

What the guarantee requires (the plant, the GP model, the band, the sets, the probability and
its confidence) and what the monitor's statuses mean, as lines of text without markup, so
the C and the Python generators wrap them in their own comment syntax.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from certify.export.law import ControlLaw


def _g(v: float) -> str:
    return f"{float(v):.10g}"


def _vec(v: Sequence[float] | np.ndarray) -> str:
    return "(" + ", ".join(_g(x) for x in np.asarray(v, dtype=float).ravel()) + ")"


def _box(b: np.ndarray) -> str:
    return " x ".join(f"[{_g(lo)}, {_g(hi)}]" for lo, hi in np.asarray(b, dtype=float))


def _matrix(a: np.ndarray) -> str:
    return "[" + "; ".join(", ".join(_g(x) for x in row) for row in np.asarray(a)) + "]"


def identity_lines(law: ControlLaw) -> list[str]:
    """Which certificate, signed by whom, for which spec and data."""
    p = law.provenance
    return [
        f"Signed statement: sha256:{p.statement_sha256}",
        "  (SHA-256 of the signed in-toto statement, the DSSE payload of the certificate),",
        f"  verified against the signing key {p.keyid}",
        "  before this code was generated.",
        f"Spec:        sha256:{p.spec_digest}",
        f"Dataset:     sha256:{p.dataset_sha256}",
        f"Made by {p.software} on {p.created}.",
    ]


def guarantee_lines(law: ControlLaw) -> list[str]:
    """The guarantee and everything it requires, in plain words."""
    p, n, m = law.provenance, law.n, law.m
    where = "the continuous box X" if p.domain == "box" else "the sampling grid of X"
    lines = [
        "WHAT IS GUARANTEED. With confidence "
        f"{p.confidence:.12g}, the probability of the band event E(beta) below is at least",
        f"{p.probability_lower:.6g} (interval [{p.probability_lower:.6g}, "
        f"{p.probability_upper:.6g}], lower end valid on {where}).",
        "On E(beta), every trajectory of the closed loop that starts in X_a stays inside the",
        f"funnel for all t >= 0 and lies in X_b for all t >= T = {_g(p.reach_time)} (Theorem 1).",
        "",
        "WHAT THE GUARANTEE REQUIRES.",
        f"- The plant is xdot = f(x) + g u with n = {n} states and m = {m} inputs and exactly",
        f"  this known input matrix g = {_matrix(law.g)};",
        "  f is unknown and modelled as below. The control is applied continuously in time,",
        "  with t = 0 at the moment the state was in X_a (sampling and actuator limits are",
        "  not covered).",
        "- The GP model: each f_i is a Gaussian process with zero prior mean and the squared-",
        "  exponential ARD kernel k_i(x, x') = s_i^2 exp(-1/2 sum_j (x_j - x'_j)^2 / l_ij^2),",
        f"  conditioned on the N = {law.N} certified data points y = f(x) + w,",
        "  w ~ N(0, sigma_f^2 I):",
    ]
    for i, o in enumerate(law.outputs):
        lines.append(
            f"    output {i}: s = {_g(o.signal_std)}, l = {_vec(o.lengthscales)}, "
            f"sigma_f = {_g(o.noise_std)}, jitter = {_g(o.jitter)}"
        )
    return [
        *lines,
        "  mu_i(x) and sigma_i(x) below are that posterior's mean and standard deviation.",
        "- The band: E(beta) is the event |f_i(x) - mu_i(x)| <= beta_i sigma_i(x) for every x in",
        f"  X and every i, with beta = {_vec(law.beta)}.",
        f"- The state set X = {_box(law.state)}: the band is only known on X.",
        f"- The start set X_a = {_box(law.initial)}; the target set X_b = {_box(law.target)}.",
        "",
        "THE LAW (eq. (13), as certified): e = x - eta,",
        "rho_i(t) = rho0_i exp(-eps_i t) + rho_inf_i, xhat_i = e_i / rho_i(t),",
        "xi_i = ln(d_i (c_i + xhat_i) / (c_i (d_i - xhat_i))),",
        "s_i = clip(e_i / phi_i, -1, 1) (sign(e_i) where phi_i = 0),",
        "u = -g^T (g g^T)^-1 (mu(x) + s o beta o sigma(x) + xi + eps_max e), with",
        f"eta = {_vec(law.eta)}, rho0 = {_vec(law.rho0)}, rho_inf = {_vec(law.rho_inf)},",
        f"eps = {_vec(law.decay)}, eps_max = {_g(law.decay_max)}, c = {_vec(law.c)}, "
        f"d = {_vec(law.d)}, phi = {_vec(law.boundary_layer)}.",
        "",
        "THE MONITOR. Status 0: x in X and inside the funnel, -c_i rho_i(t) < e_i < d_i rho_i(t)",
        "for all i: the certified case. Status 1: x in X but outside the funnel: the guarantee",
        "no longer applies; u is the law with xhat clipped just inside the funnel's wall",
        "(relative distance 1e-12, as the library's closed-loop simulation does), finite but",
        "large. Status 2: x outside X (or not finite): the band is not known there; u is computed",
        "the same way and is not covered by the certificate. The margin is",
        "min_i min(e_i + c_i rho_i(t), d_i rho_i(t) - e_i) in state units: the distance to the",
        "funnel's nearest wall, negative outside the funnel.",
    ]


def header_lines(law: ControlLaw) -> list[str]:
    """The whole header comment: identity, guarantee, requirements, law, monitor, cost."""
    return [
        "Funnel controller exported from a verified funnel-certify certificate. Do not edit:",
        "regenerate with `certify export`.",
        "",
        *identity_lines(law),
        "",
        *guarantee_lines(law),
        "",
        f"COST PER CALL: about {law.flops_per_call} flops and {law.N * law.n} exponentials",
        f"(n (N^2 + (4n + 6) N), N = {law.N}), a stack buffer of N doubles, no heap;",
        f"{law.embedded_doubles} embedded doubles ({law.embedded_doubles * 8} bytes) of static",
        "data.",
    ]
