"""The sections of the certificate report, as :mod:`certify.report.html` markup.

Each function turns one part of a (checked) predicate into escaped HTML; none reads anything
but the statement and the figures drawn from it.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from typing import Any

from certify.report.fields import (
    BoxReading,
    ReportError,
    Signature,
    Verdict,
    bound_text,
    box_reading,
    box_text,
    boxes_at,
    certified_interval,
    confidence_markup,
    confidence_of,
    dataset_digest,
    domain_of,
    g6,
    interval_g,
    interval_text,
    is_number,
    list_of,
    lower_text,
    number_at,
    numbers_at,
    probability_down,
    section_of,
    value_at,
)
from certify.report.html import Markup, join, tag

# --------------------------------------------------------------------------------------------
# Building blocks


def _table(
    head: Sequence[object],
    rows: Sequence[Sequence[object]],
    *,
    caption: str | None = None,
    numeric_from: int = 1,
) -> Markup:
    """A table with a header row; the first column are row headers (th scope=row)."""
    thead = tag("thead", tag("tr", [tag("th", h, scope="col") for h in head]))
    body = []
    for row in rows:
        cells = [tag("th", row[0], scope="row")]
        cells += [
            tag("td", c, class_="num" if k + 1 >= numeric_from else None)
            for k, c in enumerate(row[1:])
        ]
        body.append(tag("tr", cells))
    return tag(
        "div",
        tag("table", tag("caption", caption) if caption else None, thead, tag("tbody", body)),
        class_="scroll",
    )


def _facts(items: Sequence[tuple[object, object]]) -> Markup:
    """A definition list of (term, value) pairs, values None left out."""
    parts = [join(tag("dt", k), tag("dd", v)) for k, v in items if v is not None and v != ""]
    return tag("dl", parts, class_="facts")


def _section(ident: str, title: str, *body: object) -> Markup:
    return tag("section", tag("h2", title), *body, id=ident)


def code(text: object) -> Markup:
    return tag("code", text)


def _figure(fig: Any) -> Markup:
    """An inline SVG image; its alt text carries the figure's key numbers."""
    src = "data:image/svg+xml;base64," + base64.b64encode(fig.svg).decode("ascii")
    return tag(
        "figure",
        tag("img", src=src, alt=fig.alt),
        tag("figcaption", fig.title),
        class_=f"fig fig-{fig.key}",
    )


def _figures(figs: Sequence[Any]) -> Markup | None:
    return tag("div", [_figure(f) for f in figs], class_="figs") if figs else None


def _mark(ok: bool) -> Markup:
    """A symbol and a word: the status is never told by colour alone."""
    return tag("span", "✔ " if ok else "✘ ", class_="sym", aria_hidden="true")


# --------------------------------------------------------------------------------------------
# Sections


#: X_a and X_b as the paper writes them.
XA = join("X", tag("sub", "a"))
XB = join("X", tag("sub", "b"))


def _signature_block(sig: Signature) -> Markup:
    if sig.verified:
        return tag(
            "p",
            _mark(True),
            tag("strong", "Signature verified"),
            " against key id ",
            code(sig.keyid),
            f" ({sig.against})" if sig.against else None,
            ". The statement below is exactly what that key signed.",
            class_="sig sig-ok",
            id="signature",
        )
    return tag(
        "p",
        _mark(False),
        tag("strong", "Signature NOT verified"),
        ": no verification key was given, so nothing on this page is authenticated",
        join(" (the envelope names key id ", code(sig.claimed_keyid), ", unchecked)")
        if sig.claimed_keyid
        else None,
        ". Verify it with ",
        code("certify report CERT --key PUBLIC.pem"),
        " or ",
        code("certify verify"),
        ".",
        class_="sig sig-bad",
        id="signature",
    )


def _domain_words(pb: Mapping[str, Any], box: BoxReading | None) -> tuple[str, Markup | str]:
    """(where the event is asserted, what to know about that) for the bound's domain."""
    if box is not None:
        return (
            "for every x in the continuous box X",
            join(
                "The lower end holds on the continuous box X, not only on the sampling grid: "
                "the grid-only interval and the Kac–Rice numbers are under ",
                tag("a", "Error bounds", href="#box-bound"),
                ".",
            ),
        )
    grid = "×".join(str(g) for g in pb.get("grid") or []) or "the"
    return (
        f"for every x on the {grid} grid over X",
        "A maximum over grid points cannot exceed the maximum over the continuous box, so the "
        "lower end is optimistic for the box X; the upper end stays valid.",
    )


def _allowance_words(box: BoxReading) -> str:
    a = box.discretization_allowance
    if a >= 0:
        return (
            f"discretization allowance grid_interval[0] − interval[0] = {a:.3g}: what the "
            "statement on the whole box gives up against the grid points alone"
        )
    return (
        f"grid_interval[0] − interval[0] = {a:.3g}: here the box lower end is above the grid's "
        "own lower end, because the Kac–Rice bound is deterministic and spends none of the "
        "confidence budget, while the grid's Clopper–Pearson end carries the sampling error"
    )


def box_paragraph(box: BoxReading) -> Markup:
    """How the certified interval of a "box" certificate is made, in words."""
    return tag(
        "p",
        "The lower end ",
        tag("strong", lower_text(box.interval)),
        f" is the {box.winner.replace('_', '–').title()} bound on the box "
        f"(lower_bound.winner = {box.winner})",
        " — deterministic given the model, it uses none of the confidence budget"
        if box.winner == "kac_rice"
        else None,
        "; the upper end is the grid Monte-Carlo's Clopper–Pearson end, valid for the box "
        "because the box event is contained in the grid event. Grid-only interval ",
        tag("strong", interval_text(box.grid_interval), id="grid-interval"),
        f" ({_allowance_words(box)}).",
        " The box value exceeded the grid's upper end and was lowered to it (lowering a lower "
        "bound keeps it valid)."
        if box.lowered_to_grid_upper_end
        else None,
        class_="event box",
        id="box-statement",
    )


def _claim(T_text: str, lower: str, conf: float) -> Markup:
    return join(
        "Every trajectory that starts in X",
        tag("sub", "a"),
        " reaches X",
        tag("sub", "b"),
        f" by T = {T_text} s and stays there, with probability at least ",
        tag("strong", lower, class_="prob"),
        ", at confidence ",
        confidence_markup(conf),
        ".",
    )


def _event(where: str, ci: Any) -> Markup:
    return join(
        "That probability is the probability of the error band |f",
        tag("sub", "i"),
        "(x) − μ",
        tag("sub", "i"),
        "(x)| ≤ β",
        tag("sub", "i"),
        " σ",
        tag("sub", "i"),
        f"(x) holding {where} and every output i; its certified interval is ",
        tag("strong", interval_text(ci), class_="prob", id="interval"),
        ".",
    )


def _outcome(v: Verdict, lower: str) -> Markup:
    """The verdict against the threshold, or that none was given."""
    if v.status == "certified":
        return join(
            tag("strong", "No threshold was given"),
            ": the bound is stated, not judged. ",
            "Pass ",
            code("--min-probability P"),
            " to judge it.",
        )
    rel = {"pass": "≥", "fail": "<"}.get(v.status, "vs")
    thr = "" if v.threshold is None else f"{v.threshold:g}"
    words = {
        "pass": "meets",
        "fail": "does not meet",
        "undecided": "could not yet be decided against",
    }[v.status]
    return join(
        _mark(v.status == "pass")
        if v.status != "undecided"
        else tag("span", "? ", class_="sym", aria_hidden="true"),
        tag("strong", v.label),
        f": the certified lower bound {lower} {words} the required probability ",
        tag("strong", thr or "—"),
        f" ({lower} {rel} {thr})" if thr and v.status != "undecided" else "",
        f"; {v.source}." if v.source else ".",
    )


Card = tuple[str, Any, Any]


def _verdict_cards(
    pred: Mapping[str, Any], v: Verdict, ci: Any, conf: float, T_text: str, box: Any
) -> list[Card]:
    """The key numbers of the verdict: (label, value, note) per card."""
    pb = pred["probabilistic_bound"]
    beta = numbers_at(pred, "probabilistic_bound.beta")
    band = numbers_at(pred, "probabilistic_bound.band", len(beta))
    cards: list[Card] = [
        (
            "Probability",
            tag("span", interval_text(ci), class_="big"),
            "certified interval, joint" + (", on the continuous box X" if box else ""),
        ),
        ("Confidence", confidence_markup(conf, exact=False), f"{conf:.12g}, of the interval"),
        ("β", ", ".join(f"{b:.6g}" for b in beta), "per output"),
        ("Band β·σ̄", ", ".join(f"{b:.6g}" for b in band), "per output"),
        ("Reach time T", f"{T_text} s", join("every start in ", XA, " is in ", XB, " by T")),
        (
            "Threshold",
            "none" if v.threshold is None else f"≥ {v.threshold:g}",
            {"pass": "met", "fail": "not met", "undecided": "undecided"}.get(
                v.status, "pass --min-probability"
            ),
        ),
    ]
    if box is not None:
        cards.insert(
            1,
            (
                "Grid only",
                interval_text(box.grid_interval),
                f"grid points alone; grid lo − box lo = {box.discretization_allowance:.3g}",
            ),
        )
        cards.append(("Domain", "box", f"continuous X; lower end: {box.winner}"))
    elif "domain" in pb:
        cards.append(("Domain", str(pb["domain"]), "grid points only"))
    if "decision" in pb:
        cards.append(("Sequential decision", str(pb["decision"]), "recorded by the sampler"))
    return cards


def _cards(cards: list[Card]) -> Markup:
    return tag(
        "dl",
        [
            tag(
                "div",
                tag("dt", k),
                tag("dd", val),
                tag("dd", note, class_="note"),
                class_="card card-wide" if k in ("Probability", "Grid only") else "card",
            )
            for k, val, note in cards
        ],
        class_="cards",
    )


_VERDICT_TITLES = {
    "pass": "The certified bound meets the threshold",
    "fail": "The certified bound is below the threshold",
    "undecided": "The sequential test stopped undecided",
    "certified": "What this certificate guarantees",
}


def verdict_block(
    pred: Mapping[str, Any],
    sig: Signature,
    v: Verdict,
    min_probability: float | None,
    schema_problem: str | None = None,
) -> Markup:
    ci = certified_interval(pred)
    conf = confidence_of(pred)
    T_text = bound_text(number_at(pred, "controller.reach_time"), "up")
    box = box_reading(pred)
    where, caveat = _domain_words(pred["probabilistic_bound"], box)
    lower = lower_text(ci)
    return tag(
        "section",
        tag(
            "h2",
            None if sig.verified else tag("span", "NOT VERIFIED", class_="badge badge-fail"),
            tag("span", v.label, class_=f"badge badge-{v.status}"),
            " ",
            _VERDICT_TITLES[v.status],
            id="verdict-title",
        ),
        _signature_block(sig),
        tag("p", _claim(T_text, lower, conf), class_="claim", id="claim"),
        tag("p", _event(where, ci), class_="event"),
        box_paragraph(box) if box is not None else None,
        tag("p", _outcome(v, lower), class_=f"outcome outcome-{v.status}", id="outcome"),
        _cards(_verdict_cards(pred, v, ci, conf, T_text, box)),
        tag("p", caveat, class_="caveat"),
        tag("p", _mark(False), schema_problem, class_="caveat schema-bad")
        if schema_problem
        else None,
        id="verdict",
        class_=f"verdict verdict-{v.status} {'signed' if sig.verified else 'unsigned'}",
        aria_labelledby="verdict-title",
    )


def sets_section(pred: Mapping[str, Any]) -> Markup:
    X, Xa, Xb = (boxes_at(pred, k) for k in ("state", "initial", "target"))
    n = len(X)
    if len(Xa) != n or len(Xb) != n:
        raise ReportError("predicate.sets: state, initial and target need the same dimension")
    sbar = [d.get("sigma_bar") for d in value_at(pred, "gp.dimensions") or [{}] * n]
    rows = [
        (
            f"x{i + 1}",
            interval_g(*X[i]),
            interval_g(*Xa[i]),
            interval_g(*Xb[i]),
            bound_text(float(sbar[i]), "up") if i < len(sbar) and is_number(sbar[i]) else "—",
        )
        for i in range(n)
    ]
    return _section(
        "sets",
        "Sets",
        tag(
            "p",
            "The task: steer every start in the initial box X",
            tag("sub", "a"),
            " into the target box X",
            tag("sub", "b"),
            ", both inside the state box X where the model's error band is known.",
        ),
        _table(
            [
                "dimension",
                "X (state)",
                join(XA, " (initial)"),
                join(XB, " (target)"),
                "σ̄ᵢ = maxₓ σᵢ(x)",
            ],
            rows,
        ),
        tag(
            "p",
            join(
                f"X = {box_text(X)}, ",
                XA,
                f" = {box_text(Xa)}, ",
                XB,
                f" = {box_text(Xb)}. ",
                "σ̄ is rounded up.",
            ),
            class_="muted",
        ),
    )


def model_section(pred: Mapping[str, Any], figs: Sequence[Any]) -> Markup:
    gp = section_of(pred, "gp")
    dims = list_of(gp, "dimensions")
    rows = []
    for i, d in enumerate(dims):
        d = d if isinstance(d, Mapping) else {}
        sb = d.get("sigma_bar")
        rows.append(
            (
                f"f{i + 1}",
                bound_text(float(sb), "up") if is_number(sb) else g6(sb),
                g6(d.get("sigma_bar_argmax")),
                g6(d.get("signal_std")),
                g6(d.get("lengthscales")),
                g6(d.get("noise_std")),
                g6(d.get("log_marginal_likelihood")),
            )
        )
    facts = _facts(
        [
            ("kernel", g6(gp.get("kernel"))),
            ("hyperparameters", g6(gp.get("hyperparameters_source"))),
            ("restarts", g6(gp.get("restarts"))),
            ("data points", g6(gp.get("data_points"))),
        ]
    )
    return _section(
        "model",
        "Learned model",
        tag(
            "p",
            "One Gaussian process per output of the unknown drift f; μ",
            tag("sub", "i"),
            " and σ",
            tag("sub", "i"),
            " are its posterior mean and standard deviation. σ̄",
            tag("sub", "i"),
            " is the maximum of σ",
            tag("sub", "i"),
            " over the continuous box X (rounded up).",
        ),
        facts,
        _table(
            [
                "output",
                "σ̄ᵢ",
                "argmax of σᵢ",
                "signal std sᵢ",
                "length-scales",
                "noise std",
                "log marginal likelihood",
            ],
            rows,
        )
        if rows
        else tag("p", "The certificate records no GP dimensions."),
        _figures(figs),
    )


def _interval_or_dash(iv: Any) -> str:
    ok = isinstance(iv, list) and len(iv) == 2 and all(is_number(x) for x in iv)
    return interval_text(iv) if ok else "—"


def box_bound_part(pred: Mapping[str, Any], box: BoxReading) -> Markup:
    """The box lower end (docs/box_bound.md): the bound that won, and Kac–Rice per output."""
    rows = [
        (
            f"output {k.output + 1}",
            f"{k.beta:.6g}",
            bound_text(k.expected_maxima, "up"),
            bound_text(k.quadrature_allowance, "up"),
            bound_text(k.sup_abs_exceedance, "up"),
            k.precision,
            "—" if k.smallest_cell is None else f"{k.smallest_cell:.3g}",
        )
        for k in box.kac_rice
    ]
    rigour = (
        "not recorded (a certificate from before the rigour field)"
        if box.rigour is None
        else ", ".join(f"{part}: {v}" for part, v in box.rigour.items())
    )
    candidates = ", ".join(
        f"{name} {probability_down(v)}" for name, v in sorted(box.candidates.items())
    )
    return join(
        tag("h3", "Box lower end (Kac–Rice, valid on the continuous box)", id="box-bound"),
        tag(
            "p",
            "P(sup",
            tag("sub", "X"),
            " |g",
            tag("sub", "i"),
            "| > β",
            tag("sub", "i"),
            ") ≤ min(1, 2B",
            tag("sub", "i"),
            "(β",
            tag("sub", "i"),
            ")), with B",
            tag("sub", "i"),
            "(β",
            tag("sub", "i"),
            ") an upper bound of the expected number of local maxima of the normalized error g",
            tag("sub", "i"),
            " = (f",
            tag("sub", "i"),
            " − μ",
            tag("sub", "i"),
            ")/σ",
            tag("sub", "i"),
            " above β",
            tag("sub", "i"),
            " on the faces of X; the lower end is Π",
            tag("sub", "i"),
            " max(0, 1 − 2B",
            tag("sub", "i"),
            "). B",
            tag("sub", "i"),
            " includes the quadrature allowance: the x-integral is Gauss–Legendre on a mesh "
            "graded around every data point down to the width of its σ-dip, and the allowance "
            "is the sum over cells of the difference between a cell's rule and its children's "
            "(an a-posteriori estimate, not a proof: docs/box_bound.md §5; see rigour).",
        ),
        _facts(
            [
                ("lower end won by", code(box.winner)),
                ("rigour", rigour),
                ("candidates", candidates),
                ("certified interval", interval_text(box.interval)),
                ("grid-only interval", interval_text(box.grid_interval)),
                ("grid lo − box lo", f"{box.discretization_allowance:.6g}"),
                (
                    "lowered to the grid's upper end",
                    "yes" if box.lowered_to_grid_upper_end else "no",
                ),
            ]
        ),
        _table(
            [
                "output",
                "βᵢ",
                "Bᵢ(βᵢ), maxima above βᵢ",
                "of which quadrature allowance",
                "P(supₓ |gᵢ| > βᵢ) ≤",
                "precision",
                "smallest cell half-width",
            ],
            rows,
            caption="Kac–Rice per output (upper bounds, rounded up)",
        ),
    )


def _probabilistic_part(pred: Mapping[str, Any], box: Any) -> Markup:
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
                *([_interval_or_dash(d.get("grid_interval"))] if box is not None else []),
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
        _table(
            [
                "output",
                "βᵢ",
                "band βᵢσ̄ᵢ",
                "successes",
                "interval (this output, box)" if box is not None else "interval (this output)",
                *(["grid-only interval"] if box is not None else []),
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
            _table(["output", "Lᵢ", "Bᵢ ≥ ‖fᵢ‖ₖ", "β̃ᵢ", "β̃ᵢσ̄ᵢ (rounded up)"], drows),
        )
    if "error" in det:
        return tag("p", tag("strong", "Not available: "), str(det["error"]), class_="unavailable")
    return tag("p", "The certificate has no deterministic bound.")


def bounds_section(pred: Mapping[str, Any]) -> Markup:
    box = box_reading(pred)
    return _section(
        "bounds",
        "Error bounds",
        _probabilistic_part(pred, box),
        box_bound_part(pred, box) if box is not None else None,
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


def controller_section(pred: Mapping[str, Any], figs: Sequence[Any]) -> Markup:
    c = section_of(pred, "controller")
    keys = [
        ("eta", "ηᵢ"),
        ("rho0", "ρᵢ₀"),
        ("rho_inf", "ρᵢ∞"),
        ("decay", "εᵢ"),
        ("c", "cᵢ"),
        ("d", "dᵢ"),
        ("boundary_layer", "φᵢ"),
        ("reach_time_per_dimension", "Tᵢ"),
    ]
    cols = [(label, list_of(c, k)) for k, label in keys]
    n = max((len(v) for _, v in cols), default=0)

    def cell(label: str, v: list[Any], i: int) -> str:
        if i >= len(v):
            return "—"
        if label == "Tᵢ" and is_number(v[i]):
            return bound_text(float(v[i]), "up")  # a reach time is an upper bound
        return g6(v[i])

    rows = [(f"x{i + 1}", *[cell(label, v, i) for label, v in cols]) for i in range(n)]
    return _section(
        "controller",
        "Funnel controller (Theorem 1)",
        tag(
            "p",
            "Funnel −cᵢρᵢ(t) < xᵢ(t) − ηᵢ < dᵢρᵢ(t) with ρᵢ(t) = ρᵢ₀e",
            tag("sup", "−εᵢt"),
            " + ρᵢ∞; φᵢ is the boundary layer of the smoothed sign (0: the paper's sign).",
        ),
        _facts(
            [
                ("control law", code(g6(c.get("law"))) if c.get("law") else None),
                ("ε̄ = maxᵢ εᵢ", g6(c.get("decay_max"))),
                ("g", g6(c.get("g"))),
                (
                    "reach time T",
                    f"{bound_text(float(c['reach_time']), 'up')} s (rounded up)"
                    if is_number(c.get("reach_time"))
                    else None,
                ),
            ]
        ),
        _table(["dimension", *[label for label, _ in cols]], rows),
        _figures(figs),
    )


def validation_section(pred: Mapping[str, Any], resim: Any | None) -> Markup:
    v = section_of(pred, "validation")
    if not v:
        return _section("validation", "Closed-loop validation", tag("p", "Not recorded."))
    plants = section_of(v, "plants")
    fields = ("trajectories", "reached", "reached_by_reach_time", "funnel_violations",
              "max_abs_u", "max_reach_time")  # fmt: skip

    def row(name: str, d: Mapping[str, Any]) -> tuple[object, ...]:
        return (name, *[g6(d.get(k)) for k in fields])

    rows = [row(str(name), d) for name, d in plants.items() if isinstance(d, Mapping)]
    rows.append(row("all plants", v))
    ok = v.get("ok")
    note = None
    if resim is not None:
        note = tag(
            "p",
            f"The figures come from a fresh simulation of the rebuilt controller "
            f"({len(resim.trajectories)} trajectories); the table is the certificate's.",
            class_="muted",
        )
    return _section(
        "validation",
        "Closed-loop validation",
        tag(
            "p",
            "Simulations of the certified controller from the corners, the centre and random "
            "points of ",
            XA,
            ", on the posterior mean plant μ, the adversarial in-band plant "
            "μ + sign(x − η)βσ and, where known, the true plant.",
        ),
        tag(
            "p",
            _mark(bool(ok)),
            tag("strong", "all checks passed" if ok else "some checks failed"),
            f" (integrator: {g6(v.get('integrator'))})." if v.get("integrator") else ".",
            class_="ok" if ok else "bad",
        )
        if isinstance(ok, bool)
        else None,
        _table(
            [
                "plant",
                "trajectories",
                join("reached ", XB),
                "by T",
                "funnel violations",
                "max |u|",
                "latest entry (s)",
            ],
            rows,
        ),
        note,
    )


def _box_curve_note(pred: Mapping[str, Any], curve: Any) -> Markup | None:
    """Whether Fig. 4's box lower end was recomputed from the model section, and its check."""
    if domain_of(pred) != "box":
        return None
    if curve is None:
        return tag(
            "p",
            "Fig. 4 marks the certificate's box lower end at the certified β; ",
            code("certify report --box-curve"),
            " recomputes the Kac–Rice bound from the model section and draws it over β "
            "(about as long as the certification's box bound took).",
            class_="muted",
        )
    same = bool(curve.repeats_certified_value)
    return tag(
        "p",
        _mark(same),
        f"The Kac–Rice box lower end was recomputed for this report from the model section "
        f"(the certificate's t-grid start and cells, {curve.seconds:.1f} s): "
        f"{curve.recomputed:.9f} at the certified β; the certificate says "
        + (f"{curve.certified:.9f}." if curve.certified is not None else "nothing.")
        + ("" if same else " They differ: this page's curve is not the certified bound."),
        class_="muted",
        id="box-curve-check",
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
            _mark(same),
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
    box_method = value_at(pred, "probabilistic_bound.lower_bound.method")
    if isinstance(box_method, str):
        others.append(tag("p", tag("strong", "box lower end: "), box_method, class_="method"))
    return _section(
        "montecarlo",
        "Monte-Carlo details",
        _facts(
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
        _table(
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
        _figures(figs),
        _resample_note(resample),
        _box_curve_note(pred, box_curve) if figs else None,
    )


def derivative_text(d: Mapping[str, Any]) -> str:
    """How ẋ was estimated, in one line: the method and its parameters."""
    method = d.get("method")
    if method == "savgol":
        dt = d.get("dt")
        if isinstance(dt, list) and len(dt) == 2 and is_number(dt[0]) and dt[1] == dt[0]:
            dt = dt[0]
        text = (
            f"Savitzky–Golay, window {g6(d.get('window'))} ({g6(d.get('window_source'))}), "
            f"polynomial order {g6(d.get('polyorder'))}, sample period {g6(dt)} s"
        )
    elif method == "spline":
        lam = d.get("lam")
        text = "smoothing spline, λ " + (g6(lam) if lam is not None else "by GCV")
    else:
        text = g6(method)
    return f"{text}, stride {g6(d.get('stride'))}; edges {g6(d.get('edges'))}"


def data_section(statement: Mapping[str, Any], pred: Mapping[str, Any]) -> Markup:
    digest = dataset_digest(statement)
    data = section_of(pred, "data")
    rows_ = data.get("rows", value_at(pred, "gp.data_points"))
    items: list[tuple[object, object]] = [
        ("rows", g6(rows_) if rows_ is not None else "not recorded"),
        ("dataset digest", code(f"sha256:{digest}")),
        ("form", g6(data.get("form")) if "form" in data else "not recorded in this certificate"),
    ]
    items += [
        (str(k), g6(v))
        for k, v in data.items()
        if k not in ("rows", "form", "dropped") and not isinstance(v, Mapping)
    ]
    derivative = section_of(data, "derivative")
    if derivative:
        items.append(("derivative", derivative_text(derivative)))
    drops = [d for d in list_of(data, "dropped") if isinstance(d, Mapping)]
    if drops:
        items.append(
            (
                "dropped",
                "; ".join(f"{g6(d.get('rows'))} rows: {g6(d.get('reason'))}" for d in drops),
            )
        )
    return _section(
        "data",
        "Data",
        tag(
            "p",
            "The digest is SHA-256 of the RFC 8785 canonical JSON of the spec's data: anyone "
            "holding the data can check it is the dataset certified.",
        ),
        _facts(items),
    )


def _stack_facts(sw: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """The numerical stack of ``software`` (issue 20): one fact per layer, or that the
    certificate names none (older certificates)."""
    if "numpy" not in sw:
        return [("numerical stack", "not recorded (a certificate older than these fields)")]
    blas = [
        " ".join(
            g6(b.get(k)) for k in ("internal_api", "version", "kernel") if b.get(k) is not None
        )
        + f", {g6(b.get('num_threads'))} thread(s), {g6(b.get('filename') or b.get('prefix'))}"
        for b in sw.get("blas") or []
        if isinstance(b, Mapping)
    ]
    threads = sw.get("threads") or {}
    env = sw.get("environment") or {}
    facts: list[tuple[str, Any]] = [
        ("python", f"{g6(sw.get('python'))} ({g6(sw.get('implementation'))})"),
        ("numpy, scipy", f"{g6(sw.get('numpy'))}, {g6(sw.get('scipy'))}"),
        ("BLAS / LAPACK", "; ".join(blas) or "none found"),
        ("threads", ", ".join(f"{g6(k)} {g6(v)}" for k, v in threads.items()) or "—"),
        ("CPU", f"{g6(sw.get('cpu'))} ({g6(sw.get('machine'))})"),
        ("lock", code(g6(sw.get("lock")))),
    ]
    if env:
        facts.append(("environment", ", ".join(f"{g6(k)}={g6(v)}" for k, v in env.items())))
    return facts


def provenance_section(
    statement: Mapping[str, Any],
    pred: Mapping[str, Any],
    sig: Signature,
    schema_problem: str | None = None,
) -> Markup:
    sw = section_of(pred, "software")
    from certify import __version__

    return _section(
        "provenance",
        "Provenance",
        _facts(
            [
                ("software", f"{g6(sw.get('name'))} {g6(sw.get('version'))}"),
                *_stack_facts(sw),
                ("created", g6(pred.get("created"))),
                ("spec digest", code(g6(pred.get("spec_digest")))),
                ("predicate type", code(g6(statement.get("predicateType")))),
                (
                    "signature",
                    join("verified, key id ", code(sig.keyid)) if sig.verified else "not verified",
                ),
                (
                    "schema",
                    join(_mark(False), schema_problem)
                    if schema_problem
                    else join(_mark(True), "conforms to ", code("docs/certificate.schema.json")),
                ),
                ("report", f"certify report (funnel-certify {__version__})"),
            ]
        ),
    )


def guarantee_quote(pred: Mapping[str, Any]) -> Markup | None:
    text = pred.get("guarantee")
    if not text:
        return None
    return _section(
        "guarantee",
        "The certificate's own words",
        tag("blockquote", tag("p", str(text))),
    )
