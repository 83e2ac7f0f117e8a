"""A standard-library Python module of an exported controller (``fc_controller.py``).

It imports ``math`` only and offers ``control(t, x) -> (u, status)``, ``margin(t, x)`` and
``posterior(x) -> (mu, sigma)`` with the semantics of the C export (:mod:`certify.export.c_source`):
the same loops in the same order, so the two agree to the last bits wherever ``exp`` and ``log``
of the C library and of Python's ``math`` agree. Numbers are written with ``repr`` (exact).
"""

from __future__ import annotations

import numpy as np

from certify.export.assumptions import header_lines
from certify.export.law import SATURATION, ControlLaw

MODULE = "fc_controller.py"


def _tuple(values: np.ndarray) -> str:
    a = np.asarray(values, dtype=float)
    if a.ndim == 1:
        return "(" + ", ".join(repr(float(v)) for v in a) + ("," if len(a) == 1 else "") + ")"
    inner = ",\n    ".join(_tuple(row) for row in a)
    return "(\n    " + inner + ",\n)"


def _rows(chol: np.ndarray) -> np.ndarray:
    return np.concatenate([chol[j, : j + 1] for j in range(len(chol))])


def _data(law: ControlLaw) -> str:
    p = law.provenance
    items = [
        ("N", str(law.n)),
        ("M", str(law.m)),
        ("NDATA", str(law.N)),
        ("STATEMENT_SHA256", repr(p.statement_sha256)),
        ("KEYID", repr(p.keyid)),
        ("INSIDE", "0"),
        ("OUTSIDE_FUNNEL", "1"),
        ("OUTSIDE_STATE", "2"),
        ("_ETA", _tuple(law.eta)),
        ("_RHO0", _tuple(law.rho0)),
        ("_RHO_INF", _tuple(law.rho_inf)),
        ("_DECAY", _tuple(law.decay)),
        ("_C", _tuple(law.c)),
        ("_D", _tuple(law.d)),
        ("_BETA", _tuple(law.beta)),
        ("_PHI", _tuple(law.boundary_layer)),
        ("_STATE_LO", _tuple(law.state[:, 0])),
        ("_STATE_HI", _tuple(law.state[:, 1])),
        ("_DECAY_MAX", repr(float(law.decay_max))),
        ("_SATURATION", repr(float(SATURATION))),
        ("_PINV", _tuple(law.pinv)),
        ("_X", _tuple(law.x)),
        ("_S2", _tuple(np.array([o.signal_std**2 for o in law.outputs]))),
        ("_L", _tuple(np.array([o.lengthscales for o in law.outputs]))),
        ("_ALPHA", _tuple(np.stack([o.alpha for o in law.outputs]))),
        ("_CHOL", _tuple(np.stack([_rows(o.chol) for o in law.outputs]))),
    ]
    return "\n".join(f"{name} = {value}" for name, value in items) + "\n"


_CODE = '''

def _rho(i, t):
    return _RHO0[i] * math.exp(-_DECAY[i] * t) + _RHO_INF[i]


def posterior(x):
    """(mu, sigma): the GP posterior mean and standard deviation of every output at x."""
    mu, sigma = [], []
    for i in range(N):
        m, q, w = 0.0, 0.0, [0.0] * NDATA
        L, l, a = _CHOL[i], _L[i], _ALPHA[i]
        for j in range(NDATA):
            r2 = 0.0
            xj = _X[j]
            for k in range(N):
                z = (x[k] - xj[k]) / l[k]
                r2 += z * z
            w[j] = _S2[i] * math.exp(-0.5 * r2)
            m += w[j] * a[j]
        for j in range(NDATA):  # w = L^-1 k(X, x), in place
            base = j * (j + 1) // 2
            s = w[j]
            for k in range(j):
                s -= L[base + k] * w[k]
            w[j] = s / L[base + j]
            q += w[j] * w[j]
        mu.append(m)
        sigma.append(math.sqrt(_S2[i] - q) if _S2[i] - q > 0.0 else 0.0)
    return mu, sigma


def _status(t, x):
    status = INSIDE
    for i in range(N):
        if not (x[i] >= _STATE_LO[i] and x[i] <= _STATE_HI[i]):
            return OUTSIDE_STATE
        xh = (x[i] - _ETA[i]) / _rho(i, t)
        if not (xh > -_C[i] and xh < _D[i]):
            status = OUTSIDE_FUNNEL
    return status


def control(t, x):
    """(u, status): the law of eq. (13) at (t, x) and the monitor's verdict (0, 1 or 2)."""
    t = float(t)
    x = [float(v) for v in x]
    if len(x) != N:
        raise ValueError(f"x: give N = {N} numbers, got {len(x)}")
    mu, sigma = posterior(x)
    v = []
    for i in range(N):
        e = x[i] - _ETA[i]
        xh = e / _rho(i, t)
        lo, hi = -_C[i] * (1.0 - _SATURATION), _D[i] * (1.0 - _SATURATION)
        xh = lo if xh < lo else (hi if xh > hi else xh)
        xi = math.log(_D[i] * (_C[i] + xh)) - math.log(_C[i] * (_D[i] - xh))
        if _PHI[i] > 0.0:
            s = e / _PHI[i]
            s = -1.0 if s < -1.0 else (1.0 if s > 1.0 else s)
        else:
            s = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
        v.append(mu[i] + s * _BETA[i] * sigma[i] + xi + _DECAY_MAX * e)
    u = []
    for j in range(M):
        acc = 0.0
        for i in range(N):
            acc += v[i] * _PINV[j][i]
        u.append(-acc)
    return u, _status(t, x)


def margin(t, x):
    """The signed distance (state units) to the funnel's nearest wall; negative outside."""
    t = float(t)
    best = math.inf
    for i in range(N):
        r = _rho(i, t)
        below = float(x[i]) - (_ETA[i] - _C[i] * r)
        above = (_ETA[i] + _D[i] * r) - float(x[i])
        near = below if below < above else above
        if not (near >= best):
            best = near
    return best
'''


def module(law: ControlLaw) -> str:
    doc = "\n".join(header_lines(law)).replace('"""', "'''").replace("\\", "\\\\")
    return f'"""{doc}\n"""\n\nimport math\n\n{_data(law)}{_CODE}'


def files(law: ControlLaw) -> dict[str, str]:
    """The one module, by name."""
    return {MODULE: module(law)}
