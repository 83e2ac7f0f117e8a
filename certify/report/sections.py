"""The sections of the certificate report, as :mod:`certify.report.html` markup.

Each function turns one part of a (checked) predicate into escaped HTML; none reads anything
but the statement and the figures drawn from it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from certify.report.blocks import (
    XA,
    XB,
    code,
    facts_block,
    figures_block,
    section_block,
    status_mark,
    table_block,
)
from certify.report.fields import (
    ReportError,
    Signature,
    Verdict,
    bound_text,
    box_text,
    boxes_at,
    certified_interval,
    confidence_markup,
    confidence_of,
    dataset_digest,
    g6,
    interval_g,
    interval_text,
    is_number,
    list_of,
    lower_text,
    number_at,
    numbers_at,
    section_of,
    value_at,
)
from certify.report.html import Markup, join, tag
from certify.report.lower_parts import view_of
from certify.report.part_base import Card, PartView

# --------------------------------------------------------------------------------------------
# Building blocks


# --------------------------------------------------------------------------------------------
# Sections


def _signature_block(sig: Signature) -> Markup:
    if sig.verified:
        return tag(
            "p",
            status_mark(True),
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
        status_mark(False),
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
        status_mark(v.status == "pass")
        if v.status != "undecided"
        else tag("span", "? ", class_="sym", aria_hidden="true"),
        tag("strong", v.label),
        f": the certified lower bound {lower} {words} the required probability ",
        tag("strong", thr or "—"),
        f" ({lower} {rel} {thr})" if thr and v.status != "undecided" else "",
        f"; {v.source}." if v.source else ".",
    )


def _verdict_cards(
    pred: Mapping[str, Any], v: Verdict, ci: Any, conf: float, T_text: str, part: PartView
) -> list[Card]:
    """The key numbers of the verdict: (label, value, note) per card."""
    pb = pred["probabilistic_bound"]
    beta = numbers_at(pred, "probabilistic_bound.beta")
    band = numbers_at(pred, "probabilistic_bound.band", len(beta))
    cards: list[Card] = [
        (
            "Probability",
            tag("span", interval_text(ci), class_="big"),
            "certified interval, joint" + part.probability_note,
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
    cards[1:1] = part.lead_cards
    cards += part.domain_cards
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
    part = view_of(pred)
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
        tag("p", _event(part.where, ci), class_="event"),
        part.statement,
        tag("p", _outcome(v, lower), class_=f"outcome outcome-{v.status}", id="outcome"),
        _cards(_verdict_cards(pred, v, ci, conf, T_text, part)),
        tag("p", part.caveat, class_="caveat"),
        tag("p", status_mark(False), schema_problem, class_="caveat schema-bad")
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
    return section_block(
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
        table_block(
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
    facts = facts_block(
        [
            ("kernel", g6(gp.get("kernel"))),
            ("hyperparameters", g6(gp.get("hyperparameters_source"))),
            ("restarts", g6(gp.get("restarts"))),
            ("data points", g6(gp.get("data_points"))),
        ]
    )
    return section_block(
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
        table_block(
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
        figures_block(figs),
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
    return section_block(
        "controller",
        "Funnel controller (Theorem 1)",
        tag(
            "p",
            "Funnel −cᵢρᵢ(t) < xᵢ(t) − ηᵢ < dᵢρᵢ(t) with ρᵢ(t) = ρᵢ₀e",
            tag("sup", "−εᵢt"),
            " + ρᵢ∞; φᵢ is the boundary layer of the smoothed sign (0: the paper's sign).",
        ),
        facts_block(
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
        table_block(["dimension", *[label for label, _ in cols]], rows),
        figures_block(figs),
    )


def validation_section(pred: Mapping[str, Any], resim: Any | None) -> Markup:
    v = section_of(pred, "validation")
    if not v:
        return section_block("validation", "Closed-loop validation", tag("p", "Not recorded."))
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
    return section_block(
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
            status_mark(bool(ok)),
            tag("strong", "all checks passed" if ok else "some checks failed"),
            f" (integrator: {g6(v.get('integrator'))})." if v.get("integrator") else ".",
            class_="ok" if ok else "bad",
        )
        if isinstance(ok, bool)
        else None,
        table_block(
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
    return section_block(
        "data",
        "Data",
        tag(
            "p",
            "The digest is SHA-256 of the RFC 8785 canonical JSON of the spec's data: anyone "
            "holding the data can check it is the dataset certified.",
        ),
        facts_block(items),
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

    return section_block(
        "provenance",
        "Provenance",
        facts_block(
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
                    join(status_mark(False), schema_problem)
                    if schema_problem
                    else join(
                        status_mark(True), "conforms to ", code("docs/certificate.schema.json")
                    ),
                ),
                ("report", f"certify report (funnel-certify {__version__})"),
            ]
        ),
    )


def guarantee_quote(pred: Mapping[str, Any]) -> Markup | None:
    text = pred.get("guarantee")
    if not text:
        return None
    return section_block(
        "guarantee",
        "The certificate's own words",
        tag("blockquote", tag("p", str(text))),
    )
