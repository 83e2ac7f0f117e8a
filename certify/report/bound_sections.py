"""The report's sections on the bounds: the error bounds (Proposition 1, the box lower end,
Lemmas 4–5) and the Monte-Carlo details, as :mod:`certify.report.html` markup."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from certify.report.blocks import (
    facts_block,
    figures_block,
    section_block,
    status_mark,
    table_block,
)
from certify.report.fields import (
    bound_text,
    certified_interval,
    confidence_markup,
    confidence_of,
    g6,
    interval_text,
    is_number,
    list_of,
    numbers_at,
    section_of,
)
from certify.report.html import Markup, join, tag
from certify.report.lower_parts import part_of, view_of
from certify.report.part_base import PartView


def _interval_or_dash(iv: Any) -> str:
    ok = isinstance(iv, list) and len(iv) == 2 and all(is_number(x) for x in iv)
    return interval_text(iv) if ok else "—"


def _probabilistic_part(pred: Mapping[str, Any], part: PartView) -> Markup:
    """Proposition 1 per output: β, band, successes, intervals and the scenario β."""
    pb = pred["probabilistic_bound"]
    per = list_of(pb, "per_dimension")
    beta = numbers_at(pred, "probabilistic_bound.beta")
    band = numbers_at(pred, "probabilistic_bound.band", len(beta))
    scen = list_of(pb, "scenario_beta")
    rows = []
    for i, b in enumerate(beta):
        d = per[i] if i < len(per) and isinstance(per[i], Mapping) else {}
        rows.append(
            (
                f"output {i + 1}",
                f"{b:.6g}",
                f"{band[i]:.6g}",
                g6(d.get("successes")),
                _interval_or_dash(d.get("interval")),
                *([_interval_or_dash(d.get("grid_interval"))] if part.grid_column else []),
                g6(scen[i]) if i < len(scen) else "—",
            )
        )
    slb = pb.get("scenario_lower_bound")
    return join(
        tag("h3", "Probabilistic bound (Proposition 1, Monte-Carlo)"),
        tag(
            "p",
            "Per output, the event |f",
            tag("sub", "i"),
            " − μ",
            tag("sub", "i"),
            "| ≤ β",
            tag("sub", "i"),
            "σ",
            tag("sub", "i"),
            " alone; the certificate's interval is for all outputs jointly. The scenario β is "
            "the largest max|g",
            tag("sub", "i"),
            "| over the realizations.",
        ),
        table_block(
            [
                "output",
                "βᵢ",
                "band βᵢσ̄ᵢ",
                "successes",
                part.interval_header,
                *(["grid-only interval"] if part.grid_column else []),
                "scenario βᵢ",
            ],
            rows,
        ),
        tag(
            "p",
            "With the scenario β, the probability is at least ",
            tag("strong", bound_text(float(slb), "down")),
            f" at the same confidence (Campi–Garatti, {len(beta)} support constraints).",
        )
        if is_number(slb)
        else None,
    )


def _deterministic_body(pred: Mapping[str, Any]) -> Markup:
    """Lemmas 4–5: β̃ per output, or why it does not exist."""
    det = section_of(pred, "deterministic_bound")
    if "beta_tilde_sigma_bar" in det:
        keys = ("lipschitz", "rkhs_norm_bound", "beta_tilde", "beta_tilde_sigma_bar")
        cols = [list_of(det, k) for k in keys]
        drows = [
            (
                f"output {i + 1}",
                *[g6(c[i]) if i < len(c) else "—" for c in cols[:3]],
                bound_text(float(cols[3][i]), "up") if is_number(cols[3][i]) else g6(cols[3][i]),
            )
            for i in range(len(cols[3]))
        ]
        return join(
            tag(
                "p",
                f"Lipschitz constants: {g6(det.get('lipschitz_source'))}. ",
                g6(det.get("lipschitz_method")) if det.get("lipschitz_method") else None,
            ),
            table_block(["output", "Lᵢ", "Bᵢ ≥ ‖fᵢ‖ₖ", "β̃ᵢ", "β̃ᵢσ̄ᵢ (rounded up)"], drows),
        )
    if "error" in det:
        return tag("p", tag("strong", "Not available: "), str(det["error"]), class_="unavailable")
    return tag("p", "The certificate has no deterministic bound.")


def bounds_section(pred: Mapping[str, Any]) -> Markup:
    part = view_of(pred)
    return section_block(
        "bounds",
        "Error bounds",
        _probabilistic_part(pred, part),
        part.bound_block,
        tag("h3", "Deterministic bound (Lemmas 4–5, RKHS)"),
        tag(
            "p",
            "|f",
            tag("sub", "i"),
            "(x) − μ",
            tag("sub", "i"),
            "(x)| ≤ β̃",
            tag("sub", "i"),
            "σ",
            tag("sub", "i"),
            "(x) for every x, if f",
            tag("sub", "i"),
            " satisfies the Lipschitz-like condition with constant L",
            tag("sub", "i"),
            ".",
        ),
        _deterministic_body(pred),
    )


def _factor_rows(sampler: Mapping[str, Any]) -> list[tuple[str, ...]]:
    factors = list_of(sampler, "factors")
    return [
        (
            f"output {k + 1}",
            g6(f.get("points")),
            g6(f.get("rank")),
            g6(f.get("precision")),
            g6(f.get("dtype")),
            g6(f.get("max_residual_variance")),
            g6(f.get("tolerance_reached")),
        )
        for k, f in enumerate(factors)
        if isinstance(f, Mapping)
    ]


def _resample_note(resample: Any) -> Markup | None:
    """What re-sampling for the report found, against the certificate."""
    if resample is None:
        return None
    same = resample.successes == resample.certified_successes
    if resample.repeats_certified_run:
        return tag(
            "p",
            status_mark(same),
            f"Re-sampled for this report with the certificate's grid and seed: "
            f"{resample.successes} of {resample.realizations} realizations succeed; the "
            f"certificate says {resample.certified_successes}."
            + ("" if same else " (float32 rounding on another machine can move a few.)"),
            class_="muted",
        )
    return tag(
        "p",
        f"The curve re-samples the first {resample.realizations} of the certificate's "
        f"{resample.certified_realizations} realizations (same seed and streams); "
        f"{resample.successes} of them succeed. Only the certificate's interval is certified.",
        class_="muted",
    )


def montecarlo_section(
    pred: Mapping[str, Any], figs: Sequence[Any], resample: Any, box_curve: Any = None
) -> Markup:
    pb = pred["probabilistic_bound"]
    sampler = section_of(pb, "sampler")
    frows = _factor_rows(sampler)
    realizations, successes = pb.get("realizations"), pb.get("successes")
    extra = []
    if "grid_interval" in pb:
        extra.append(("grid-only interval", _interval_or_dash(pb["grid_interval"])))
    if "domain" in pb:
        extra.append(("domain", g6(pb["domain"])))
    if "decision" in pb:
        extra.append(("sequential decision", g6(pb["decision"])))
    method = pb.get("method")
    # other method statements (e.g. of a box-valid lower end, of a sequential test), by name
    others = [
        tag("p", tag("strong", k.removesuffix("_method").replace("_", " "), ": "), v,
            class_="method")
        for k, v in pb.items()
        if k.endswith("_method") and isinstance(v, str)
    ]  # fmt: skip
    others += view_of(pred).method_notes
    return section_block(
        "montecarlo",
        "Monte-Carlo details",
        facts_block(
            [
                ("realizations", g6(realizations)),
                ("successes", g6(successes)),
                ("estimate", g6(pb.get("estimate"))),
                ("interval", interval_text(certified_interval(pred))),
                ("confidence", confidence_markup(confidence_of(pred))),
                ("grid", "×".join(g6(g) for g in pb.get("grid") or []) + " points over X"),
                ("seed", g6(pb.get("seed"))),
                ("bound mode", g6(pb.get("bound_mode"))),
                ("precision", g6(sampler.get("dtype"))),
                ("random streams", g6(sampler.get("streams"))),
                *extra,
            ]
        ),
        tag("h3", "Correlation factors"),
        table_block(
            [
                "factor",
                "grid points",
                "rank",
                "precision",
                "GEMM dtype",
                "max residual variance",
                "tolerance reached",
            ],
            frows,
        )
        if frows
        else tag("p", "Not recorded."),
        tag("h3", "Method"),
        tag("p", str(method), class_="method") if method else tag("p", "Not recorded."),
        others,
        figures_block(figs),
        _resample_note(resample),
        part_of(pred).figure_note(pred, box_curve) if figs else None,
    )
