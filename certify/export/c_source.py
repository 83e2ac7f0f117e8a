"""C99 source of an exported controller: ``fc_controller.h`` and ``fc_controller.c``.

No heap allocation, only ``<math.h>``, ``double`` throughout; compiles with
``cc -std=c99 -Wall -Wextra -Werror -pedantic``. Every number is written with Python's
``repr`` (the shortest decimal that reads back as the same double), so the embedded arrays are
the certificate's float64 values bit for bit. The arithmetic follows the library's
(:class:`certify.control.funnel.Controller`, :class:`certify.model.gp.GPPosterior`) operation by
operation where that is cheap (the switching term, ξ, the sum of eq. (13)); the kernel row is
computed from the differences x − x_j, and σ by forward substitution through the packed factor.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

from certify.export.assumptions import header_lines
from certify.export.law import SATURATION, ControlLaw

HEADER = "fc_controller.h"
SOURCE = "fc_controller.c"
#: Numbers per line in the embedded arrays.
PER_LINE = 4


def _num(v: float) -> str:
    return repr(float(v))


def _comment(lines: Iterable[str]) -> str:
    body = "\n".join((" * " + line).rstrip() for line in lines)
    return "/*\n" + body.replace("*/", "* /") + "\n */\n"


def _flat(values: ArrayLike, indent: str) -> str:
    flat = [_num(v) for v in np.asarray(values, dtype=float).ravel()]
    rows = [", ".join(flat[i : i + PER_LINE]) for i in range(0, len(flat), PER_LINE)]
    return f"{{\n{indent}    " + f",\n{indent}    ".join(rows) + f"\n{indent}}}"


def _array(name: str, values: ArrayLike, dims: str) -> str:
    """A static const array, one brace level per dimension (``-Wmissing-braces``)."""
    a = np.asarray(values, dtype=float)
    if a.ndim == 1:
        body = _flat(a, "")
    else:
        body = "{\n" + ",\n".join("    " + _flat(row, "    ") for row in a) + "\n}"
    return f"static const double {name}{dims} = {body};\n"


def _packed(chol: np.ndarray) -> np.ndarray:
    """Row-major packed lower triangle: L[j][k] (k ≤ j) at j(j+1)/2 + k."""
    return np.concatenate([chol[j, : j + 1] for j in range(len(chol))])


def header(law: ControlLaw) -> str:
    p = law.provenance
    return (
        _comment(header_lines(law))
        + f"""#ifndef FC_CONTROLLER_H
#define FC_CONTROLLER_H

#define FC_N {law.n}
#define FC_M {law.m}
#define FC_NDATA {law.N}
#define FC_STATEMENT_SHA256 "{p.statement_sha256}"
#define FC_KEYID "{p.keyid}"

#define FC_INSIDE 0
#define FC_OUTSIDE_FUNNEL 1
#define FC_OUTSIDE_STATE 2

/* u = the law of eq. (13) at (t, x); returns FC_INSIDE, FC_OUTSIDE_FUNNEL or FC_OUTSIDE_STATE. */
int fc_control(double t, const double x[FC_N], double u[FC_M]);
/* The signed distance (state units) to the funnel's nearest wall; negative outside. */
double fc_margin(double t, const double x[FC_N]);
/* The GP posterior mean mu(x) and standard deviation sigma(x) of every output. */
void fc_posterior(const double x[FC_N], double mu[FC_N], double sigma[FC_N]);

#endif
"""
    )


def _data(law: ControlLaw) -> str:
    n = law.n
    parts = [
        _array("fc_eta", law.eta, "[FC_N]"),
        _array("fc_rho0", law.rho0, "[FC_N]"),
        _array("fc_rho_inf", law.rho_inf, "[FC_N]"),
        _array("fc_decay", law.decay, "[FC_N]"),
        _array("fc_c", law.c, "[FC_N]"),
        _array("fc_d", law.d, "[FC_N]"),
        _array("fc_beta", law.beta, "[FC_N]"),
        _array("fc_phi", law.boundary_layer, "[FC_N]"),
        _array("fc_state_lo", law.state[:, 0], "[FC_N]"),
        _array("fc_state_hi", law.state[:, 1], "[FC_N]"),
        _array("fc_pinv", law.pinv, "[FC_M][FC_N]"),
        _array("fc_x", law.x, "[FC_NDATA][FC_N]"),
        _array("fc_s2", [o.signal_std**2 for o in law.outputs], "[FC_N]"),
        _array("fc_l", [o.lengthscales for o in law.outputs], "[FC_N][FC_N]"),
        _array("fc_alpha", np.stack([o.alpha for o in law.outputs]), "[FC_N][FC_NDATA]"),
        _array("fc_chol", np.stack([_packed(o.chol) for o in law.outputs]), "[FC_N][FC_NPACK]"),
    ]
    assert law.x.shape[1] == n
    return (
        "#define FC_NPACK (FC_NDATA * (FC_NDATA + 1) / 2)\n"
        f"static const double fc_decay_max = {_num(law.decay_max)};\n"
        f"static const double fc_saturation = {_num(SATURATION)};\n\n" + "\n".join(parts)
    )


_CODE = r"""
static double fc_rho(int i, double t)
{
    return fc_rho0[i] * exp(-fc_decay[i] * t) + fc_rho_inf[i];
}

void fc_posterior(const double x[FC_N], double mu[FC_N], double sigma[FC_N])
{
    double w[FC_NDATA];
    int i, j, k;
    for (i = 0; i < FC_N; ++i) {
        double m = 0.0, q = 0.0;
        const double *L = fc_chol[i];
        for (j = 0; j < FC_NDATA; ++j) {
            double r2 = 0.0;
            for (k = 0; k < FC_N; ++k) {
                double z = (x[k] - fc_x[j][k]) / fc_l[i][k];
                r2 += z * z;
            }
            w[j] = fc_s2[i] * exp(-0.5 * r2);
            m += w[j] * fc_alpha[i][j];
        }
        for (j = 0; j < FC_NDATA; ++j) {  /* w = L^-1 k(X, x), in place */
            const double *row = L + j * (j + 1) / 2;
            double s = w[j];
            for (k = 0; k < j; ++k)
                s -= row[k] * w[k];
            w[j] = s / row[j];
            q += w[j] * w[j];
        }
        mu[i] = m;
        sigma[i] = fc_s2[i] - q > 0.0 ? sqrt(fc_s2[i] - q) : 0.0;
    }
}

static int fc_status(double t, const double x[FC_N])
{
    int i, status = FC_INSIDE;
    for (i = 0; i < FC_N; ++i) {
        double xh;
        if (!(x[i] >= fc_state_lo[i] && x[i] <= fc_state_hi[i]))
            return FC_OUTSIDE_STATE;
        xh = (x[i] - fc_eta[i]) / fc_rho(i, t);
        if (!(xh > -fc_c[i] && xh < fc_d[i]))
            status = FC_OUTSIDE_FUNNEL;
    }
    return status;
}

int fc_control(double t, const double x[FC_N], double u[FC_M])
{
    double mu[FC_N], sigma[FC_N], v[FC_N];
    int i, j;
    fc_posterior(x, mu, sigma);
    for (i = 0; i < FC_N; ++i) {
        double e = x[i] - fc_eta[i];
        double xh = e / fc_rho(i, t);
        double lo = -fc_c[i] * (1.0 - fc_saturation), hi = fc_d[i] * (1.0 - fc_saturation);
        double xi, s;
        xh = xh < lo ? lo : (xh > hi ? hi : xh);
        xi = log(fc_d[i] * (fc_c[i] + xh)) - log(fc_c[i] * (fc_d[i] - xh));
        if (fc_phi[i] > 0.0) {
            s = e / fc_phi[i];
            s = s < -1.0 ? -1.0 : (s > 1.0 ? 1.0 : s);
        } else {
            s = e > 0.0 ? 1.0 : (e < 0.0 ? -1.0 : 0.0);
        }
        v[i] = mu[i] + s * fc_beta[i] * sigma[i] + xi + fc_decay_max * e;
    }
    for (j = 0; j < FC_M; ++j) {
        double acc = 0.0;
        for (i = 0; i < FC_N; ++i)
            acc += v[i] * fc_pinv[j][i];
        u[j] = -acc;
    }
    return fc_status(t, x);
}

double fc_margin(double t, const double x[FC_N])
{
    double best = HUGE_VAL;
    int i;
    for (i = 0; i < FC_N; ++i) {
        double r = fc_rho(i, t);
        double below = x[i] - (fc_eta[i] - fc_c[i] * r);
        double above = (fc_eta[i] + fc_d[i] * r) - x[i];
        double near = below < above ? below : above;
        if (!(near >= best))
            best = near;
    }
    return best;
}
"""


def source(law: ControlLaw) -> str:
    p = law.provenance
    top = _comment(
        [
            "Funnel controller of certificate",
            f"sha256:{p.statement_sha256}; see {HEADER} for what it guarantees.",
            "Generated by `certify export`; do not edit.",
        ]
    )
    return f'{top}#include <math.h>\n#include "{HEADER}"\n\n{_data(law)}{_CODE}'


def files(law: ControlLaw) -> dict[str, str]:
    """The two files, by name."""
    return {HEADER: header(law), SOURCE: source(law)}
