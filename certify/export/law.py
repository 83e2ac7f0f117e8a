"""The numbers an exported controller embeds, read from a verified certificate's predicate.

:class:`ControlLaw` holds, as plain float64 arrays, everything eq. (13) and its monitor need:
the funnel (η, ρ_0, ρ_∞, ε, c, d, β, the boundary layer φ, ε̄), the right inverse
gᵀ(g gᵀ)⁻¹, the state box X, and per output i the GP posterior as the library evaluates it
(:class:`certify.model.gp.GPPosterior`): training inputs, α = A⁻¹ y, the lower Cholesky factor
of A = K + (σ_f² + jitter) I, signal std and lengthscales. It is built from the same
:func:`certify.statement.readback.controller_from_predicate` that replay and the report use, so
the exported law is the library's controller of that certificate, number for number.

Size (docs/export.md): the embedded arrays hold n·(N(N+1)/2 + N) + N·n doubles (the packed
factors, α, the inputs); at most :data:`MAX_EMBEDDED_DOUBLES` are exported
(:class:`~certify.base.errors.ExportTooLargeError` above). One call costs, per output,
N exponentials, about N·(4n + 3) flops for k(x, X) and μ, and N² + 3N for the triangular
solve of σ and |v|²: n·(N² + (4n + 6)·N) flops in all, with a stack buffer of N doubles.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certify.base.errors import ExportTooLargeError
from certify.control.funnel import _SATURATION, Controller, pseudo_inverse
from certify.model.gp import GPModel

Array = NDArray[np.float64]

#: Largest number of doubles an exported controller embeds (8 MB of static data; the C source
#: is then about 25 MB). For n = 2 that is N ≤ 997 data points.
MAX_EMBEDDED_DOUBLES = 1_000_000
#: Relative distance to the funnel's wall at which x̂ is clipped outside the funnel: the
#: library's closed-loop simulation law (certify.control.funnel, ``_xi_saturated``).
SATURATION = _SATURATION


@dataclass(frozen=True)
class OutputPosterior:
    """One output's GP posterior as embedded: μ_i(x) = k_i(x, X)·α_i and
    σ_i(x)² = s_i² − |L_i⁻¹ k_i(X, x)|² with k_i(x, x') = s_i² exp(−½ Σ_j (x_j − x'_j)²/l_ij²)."""

    signal_std: float
    lengthscales: tuple[float, ...]
    noise_std: float
    jitter: float
    alpha: Array  # (N,)
    chol: Array  # (N, N) lower triangular


@dataclass(frozen=True)
class Provenance:
    """Which certificate the law comes from and what it guarantees (the header comment)."""

    statement_sha256: str  # SHA-256 of the signed statement (the DSSE payload bytes)
    keyid: str
    spec_digest: str
    dataset_sha256: str
    software: str
    created: str
    probability_lower: float
    probability_upper: float
    confidence: float
    domain: str
    reach_time: float
    guarantee: str


@dataclass(frozen=True)
class ControlLaw:
    """Everything an exported controller embeds (module docstring)."""

    x: Array  # (N, n) training inputs, shared by the outputs
    outputs: tuple[OutputPosterior, ...]
    eta: Array
    rho0: Array
    rho_inf: Array
    decay: Array
    c: Array
    d: Array
    beta: Array
    boundary_layer: Array
    decay_max: float
    pinv: Array  # (m, n): gᵀ (g gᵀ)⁻¹
    g: Array  # (n, m)
    state: Array  # (n, 2): X
    initial: Array  # (n, 2): X_a
    target: Array  # (n, 2): X_b
    provenance: Provenance

    @property
    def n(self) -> int:
        return len(self.eta)

    @property
    def m(self) -> int:
        return int(self.pinv.shape[0])

    @property
    def N(self) -> int:
        return len(self.x)

    @property
    def embedded_doubles(self) -> int:
        return embedded_doubles(self.N, self.n)

    @property
    def flops_per_call(self) -> int:
        """n·(N² + (4n + 6)·N): the kernel row and μ, the triangular solve and |v|², per output."""
        N, n = self.N, self.n
        return n * (N * N + (4 * n + 6) * N)


def embedded_doubles(N: int, n: int) -> int:
    """n·(N(N+1)/2 + N) + N·n: the packed factors and α per output, and the inputs."""
    return n * (N * (N + 1) // 2 + N) + N * n


def check_size(N: int, n: int) -> None:
    """Refuse a model whose embedded arrays exceed :data:`MAX_EMBEDDED_DOUBLES`."""
    size = embedded_doubles(N, n)
    if size > MAX_EMBEDDED_DOUBLES:
        raise ExportTooLargeError(
            f"model: N = {N} data points in n = {n} dimensions need {size} embedded doubles "
            f"(n·(N(N+1)/2 + N) + N·n), over the export limit of {MAX_EMBEDDED_DOUBLES} "
            "(8 MB); certify with fewer points (data.max_points) to export a controller"
        )


def _floats(v: Any) -> Array:
    a = np.array(v, dtype=np.float64)
    a.setflags(write=False)
    return a


def provenance(
    predicate: Mapping[str, Any], subject: Any, statement_sha256: str, keyid: str
) -> Provenance:
    """The certificate's identity and its headline guarantee."""
    pb = predicate.get("probabilistic_bound") or {}
    interval = pb.get("interval") or [float("nan"), float("nan")]
    sw = predicate.get("software") or {}
    dataset = ""
    for s in subject or []:
        if isinstance(s, Mapping) and s.get("name") == "dataset":
            dataset = str((s.get("digest") or {}).get("sha256", ""))
    return Provenance(
        statement_sha256=statement_sha256,
        keyid=keyid,
        spec_digest=str(predicate.get("spec_digest", "")),
        dataset_sha256=dataset,
        software=f"{sw.get('name', 'funnel-certify')} {sw.get('version', '')}".strip(),
        created=str(predicate.get("created", "")),
        probability_lower=float(interval[0]),
        probability_upper=float(interval[1]),
        confidence=float(pb.get("confidence", float("nan"))),
        domain=str(pb.get("domain", "grid")),
        reach_time=float((predicate.get("controller") or {}).get("reach_time", float("nan"))),
        guarantee=str(predicate.get("guarantee", "")),
    )


def control_law(controller: Controller, state: Any, origin: Provenance) -> ControlLaw:
    """The embedded numbers of ``controller`` (its model a :class:`GPModel`) on the state box."""
    model = controller.model
    if not isinstance(model, GPModel):
        raise TypeError("control_law needs the controller's exact GPModel")
    first = model.outputs[0]
    check_size(len(first.X), model.n)
    for o in model.outputs[1:]:
        if not np.array_equal(o.X, first.X):  # the certificate's model has one x
            raise ValueError("every output must share the training inputs")
    p = controller.params
    outputs = tuple(
        OutputPosterior(
            signal_std=float(o.hyper.signal_std),
            lengthscales=tuple(float(v) for v in o.hyper.lengthscales),
            noise_std=float(o.noise_std),
            jitter=float(o.jitter),
            alpha=_floats(o.alpha),
            chol=_floats(np.tril(o.L)),
        )
        for o in model.outputs
    )
    return ControlLaw(
        x=_floats(first.X),
        outputs=outputs,
        eta=_floats(p.eta),
        rho0=_floats(p.rho0),
        rho_inf=_floats(p.rho_inf),
        decay=_floats(p.decay),
        c=_floats(p.c),
        d=_floats(p.d),
        beta=_floats(p.beta),
        boundary_layer=_floats(p.boundary_layer),
        decay_max=p.decay_max,
        pinv=_floats(pseudo_inverse(p.g)),
        g=_floats(p.g),
        state=_floats(state),
        initial=_floats(p.initial),
        target=_floats(p.target),
        provenance=origin,
    )
