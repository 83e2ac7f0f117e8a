"""Say when an optimiser did not converge (as scikit-learn's ``ConvergenceWarning`` does).

The hyperparameter fit (L-BFGS-B on the log marginal likelihood) and the σ̄ polish (L-BFGS-B
on −σ²(x)) each record their optimiser's verdict in their result (:class:`FitReport`,
:class:`SigmaBar`); :func:`convergence_warnings` turns those records into messages, which the
pipeline issues as :class:`~certify.base.errors.ConvergenceWarning` and the CLI and the service
show.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

from certify.base.errors import ConvergenceWarning
from certify.bounds.rkhs import SigmaBar
from certify.model.gp import FitReport

__all__ = ["convergence_warnings", "warn_all"]


def _parameter(j: int, n: int) -> str:
    if j == 0:
        return "signal_std"
    return f"lengthscales[{j - 1}]" if j <= n else "noise_std (learned, ratio to signal_std)"


def fit_warnings(i: int, r: FitReport) -> list[str]:
    """Warnings for output i's fit: L-BFGS-B did not converge; parameters at their bounds."""
    if not (r.fitted or r.noise_fitted):
        return []
    out = []
    if not r.converged:
        out.append(
            f"gp output {i}: L-BFGS-B stopped without converging ({r.message}); the "
            "hyperparameters may not maximise the likelihood: raise gp.restarts or give "
            "gp.hyperparameters"
        )
    n = len(r.hyper.lengthscales)
    at = [_parameter(j, n) for j, flag in enumerate(r.at_bound) if flag]
    if at:
        out.append(
            f"gp output {i}: {', '.join(at)} ended close to the bound of its search range; "
            "increasing the bound may find a better value: rescale the data or give "
            "gp.hyperparameters"
        )
    return out


def sigma_bar_warnings(i: int, s: SigmaBar) -> list[str]:
    """A warning when the polish run that gave σ̄_i did not converge (σ̄_i may be low)."""
    if s.polish_converged:
        return []
    return [
        f"sigma_bar of output {i}: the L-BFGS-B polish that gave the maximum stopped without "
        f"converging ({s.polish_message}); sigma_bar may be underestimated"
    ]


def convergence_warnings(
    fit: Sequence[FitReport], sigma_bar: Sequence[SigmaBar]
) -> tuple[str, ...]:
    """Every convergence warning of one certification, per output, fit first."""
    out: list[str] = []
    for i, r in enumerate(fit):
        out += fit_warnings(i, r)
    for i, s in enumerate(sigma_bar):
        out += sigma_bar_warnings(i, s)
    return tuple(out)


def warn_all(messages: Sequence[str], stacklevel: int = 3) -> None:
    """Issue each message as a :class:`ConvergenceWarning` (visible to ``warnings`` filters);
    ``stacklevel`` counts from the caller of this function's caller (3: its caller's caller)."""
    for message in messages:
        warnings.warn(message, ConvergenceWarning, stacklevel=stacklevel)
