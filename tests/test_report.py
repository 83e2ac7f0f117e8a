"""The certificate report: its numbers, its safety (escaping, nothing loaded), the CLI, and the
page rendered in a real headless Chromium at desktop and phone widths.

One small certificate is made once for the module by the real pipeline (30 points, a 21×21
grid, 2000 realizations) and signed with a test key; a second one, signed by the same key,
carries an injected ``<script>`` (and an ``onerror`` image) in every free-text field.
"""

from __future__ import annotations

import base64
import copy
import http.server
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import threading
from decimal import Decimal
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser import Browser
from specs import small_paper_spec
from system_deps import require_chromium

from certify.bounds.stats import ConfidenceInterval
from certify.control.systems import get_system
from certify.pipeline import certify
from certify.report.figures import report_figures
from certify.report.render import (
    CSP,
    ReportError,
    Signature,
    bound_text,
    interval_text,
    read_certificate,
    render_report,
    verdict,
)
from certify.statement import attest
from certify.statement.keys import generate_private_key, write_keypair

EXE = shutil.which("certify", path=str(Path(sys.executable).parent)) or "certify"
INJECT = '<script>window.__pwned = 1</script><img src=x onerror="window.__pwned = 2">'
DESKTOP, PHONE = (1280, 900, False), (390, 844, True)


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict[str, Any]:
    """The certificate (envelope, statement, key files) and its report, made once."""
    d = tmp_path_factory.mktemp("report")
    key = generate_private_key()
    priv, pub = write_keypair(d / "signing.pem", key)
    result = certify(small_paper_spec(), signer=key)
    files = attest.write_certificate_files(d, result.statement, result.envelope)
    statement = result.statement
    keyid = attest.verify_envelope(result.envelope, [pub_key(pub)]).keyid
    html = render_report(statement, Signature(True, keyid=keyid, against="signing.pub.pem"))
    (d / "report.html").write_text(html, encoding="utf-8")

    evil = injected(statement)
    evil_env = attest.sign_statement(evil, key)
    (d / "evil.dsse.json").write_text(attest.envelope_to_json(evil_env))
    evil_html = render_report(evil, Signature(False, claimed_keyid=INJECT))
    (d / "evil.html").write_text(evil_html, encoding="utf-8")
    return {
        "dir": d,
        "result": result,
        "statement": statement,
        "keyid": keyid,
        "cert": files["certificate"],
        "pub": pub,
        "priv": priv,
        "html": html,
        "evil": evil,
        "evil_html": evil_html,
    }


def pub_key(path: Path) -> Any:
    from certify.statement.keys import load_public_key

    return load_public_key(path)


def injected(statement: dict) -> dict:
    """A statement with INJECT in every free-text field a report shows (and a data section)."""
    s = copy.deepcopy(statement)
    p = s["predicate"]
    p["guarantee"] = INJECT
    p["probabilistic_bound"]["method"] = INJECT
    p["probabilistic_bound"]["sampler"]["streams"] = INJECT
    p["probabilistic_bound"]["decision"] = INJECT
    p["deterministic_bound"]["lipschitz_method"] = INJECT
    p["deterministic_bound"]["lipschitz_source"] = INJECT
    p["controller"]["law"] = INJECT
    p["validation"]["integrator"] = INJECT
    p["validation"]["plants"] = {INJECT: p["validation"]["plants"]["mean"]}
    p["gp"]["kernel"] = INJECT
    p["software"]["version"] = INJECT
    p["created"] = "2026-12-15T00:00:00Z"  # must stay RFC 3339 to be signed
    p["data"] = {"form": INJECT, "method": INJECT, INJECT: 1}
    return s


# --------------------------------------------------------------------------------------------
# HTML structure, parsed with the standard library (independent of the builder)


class Parsed(HTMLParser):
    def __init__(self, text: str) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []
        self.styles: list[str] = []
        self._in_style = False
        self.feed(text)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))
        self._in_style = tag == "style"

    def handle_endtag(self, tag: str) -> None:
        self._in_style = False

    def handle_data(self, data: str) -> None:
        (self.styles if self._in_style else self.text).append(data)

    def all(self, name: str) -> list[dict[str, str | None]]:
        return [a for t, a in self.tags if t == name]


def test_injected_strings_render_as_text_and_no_script_exists(made) -> None:
    page = Parsed(made["evil_html"])
    assert not page.all("script")
    handlers = [(t, k) for t, a in page.tags for k in a if k.startswith("on")]
    assert handlers == []
    # every <img> is one of our figures: an inline SVG with a text alternative
    assert {a["src"][:26] for a in page.all("img")} == {"data:image/svg+xml;base64,"}
    text = "".join(page.text)
    assert text.count(INJECT) >= 10  # shown, as text, where each field is shown
    assert "&lt;script&gt;" in made["evil_html"]


def test_the_page_loads_nothing_and_declares_the_policy(made) -> None:
    html = made["html"]
    page = Parsed(html)
    metas = [a for a in page.all("meta") if a.get("http-equiv") == "Content-Security-Policy"]
    assert [m["content"] for m in metas] == [CSP]
    for must in ("default-src 'none'", "img-src data:", "style-src 'unsafe-inline'"):
        assert must in CSP
    assert not page.all("link") and not page.all("script") and not page.all("iframe")
    assert all(a["href"].startswith("#") for a in page.all("a"))
    style = "".join(page.styles)
    assert "url(" not in style and "@import" not in style and "@font-face" not in style
    srcs = [a["src"] for a in page.all("img")]
    assert len(srcs) == 4  # Fig. 1–4 for n = 2
    for src in srcs:
        svg = base64.b64decode(src.split(",", 1)[1]).decode("utf-8")
        assert svg.lstrip().startswith("<?xml") and "<svg" in svg
        assert "<script" not in svg and "<metadata" not in svg
        refs = re.findall(r'(?:xlink:)?href="([^"]*)"', svg)
        assert all(r.startswith(("#", "data:image/")) for r in refs), refs[:5]


def test_headings_in_order_and_figures_with_numbers(made) -> None:
    page = Parsed(made["html"])
    levels = [int(t[1]) for t, _ in page.tags if re.fullmatch(r"h[1-6]", t)]
    assert levels[0] == 1 and levels.count(1) == 1
    assert all(b <= a + 1 for a, b in itertools.pairwise(levels))
    pb = made["statement"]["predicate"]["probabilistic_bound"]
    alts = [a["alt"] for a in page.all("img")]
    assert all(alt and len(alt) > 60 for alt in alts)
    assert any(interval_text(pb["interval"]) in alt for alt in alts)  # Fig. 4 states it
    assert any("reach X_b" in alt and "stay inside the funnel" in alt for alt in alts)


def test_numbers_are_the_cli_numbers_and_bounds_round_outward(made) -> None:
    from certify.cli_output import summary_lines

    st = made["statement"]
    pb, ctrl = st["predicate"]["probabilistic_bound"], st["predicate"]["controller"]
    cli = next(line for line in summary_lines(st) if line.startswith("probability"))
    shown = interval_text(pb["interval"])
    assert shown in cli and shown in made["html"]
    lo, hi = (Decimal(v) for v in shown.strip("[]").split(", "))
    assert lo <= Decimal(pb["interval"][0]) and hi >= Decimal(pb["interval"][1])
    # the reach time is an upper bound: printed rounded up, never below T
    T_text = bound_text(ctrl["reach_time"], "up")
    assert Decimal(T_text) >= Decimal(ctrl["reach_time"]) and f"T = {T_text} s" in made["html"]


@pytest.mark.parametrize("seed", range(3))
def test_bound_text_rounds_to_the_nearest_six_digits_outward(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for x in rng.lognormal(0.0, 6.0, 300) * rng.choice([-1.0, 1.0], 300):
        x = float(x)
        up, down = Decimal(bound_text(x, "up")), Decimal(bound_text(x, "down"))
        exact = Decimal(x)
        assert down <= exact <= up
        # adjacent 6-significant-digit values: the gap is one unit in the 6th digit
        unit = Decimal(1).scaleb(exact.adjusted() - 5)
        assert up - down <= unit * Decimal("1.0000001")
        if exact != up:
            assert up - exact < unit
    for lo, hi in rng.uniform(0, 1, (200, 2)):
        ci = ConfidenceInterval(min(lo, hi), max(lo, hi))
        a, b = (Decimal(v) for v in interval_text(ci).strip("[]").split(", "))
        assert a <= Decimal(ci.lo) <= a + Decimal("1e-6")
        assert b - Decimal("1e-6") <= Decimal(ci.hi) <= b


def test_verdict_against_a_threshold_and_a_recorded_decision(made) -> None:
    pred = made["statement"]["predicate"]
    lo = pred["probabilistic_bound"]["interval"][0]
    assert verdict(pred, lo).status == "pass"
    assert verdict(pred, float(np.nextafter(lo, 1))).status == "fail"
    assert verdict(pred).status == "certified"
    seq = copy.deepcopy(pred)
    seq["probabilistic_bound"].update(decision="undecided", stop={"min_probability": 0.9})
    v = verdict(seq)
    assert (v.status, v.threshold) == ("undecided", 0.9)
    seq["probabilistic_bound"].update(decision="pass", min_probability=0.8)
    assert (verdict(seq).status, verdict(seq).threshold) == ("pass", 0.8)
    with pytest.raises(ReportError, match="--min-probability"):
        verdict(pred, 1.5)


def words(html: str) -> str:
    """The text of a page as a reader sees it, whitespace collapsed."""
    return re.sub(r"\s+", " ", "".join(Parsed(html).text))


def verdict_text(html: str) -> str:
    """The text of the page's first section (the guarantee and whether it holds)."""
    return words("<section " + html.split('id="verdict"', 1)[1].split("</section>", 1)[0])


def test_the_box_statement_is_stated_with_its_grid_interval_and_allowances(made) -> None:
    """The default certificate is in the "box" domain (docs/box_bound.md §6)."""
    pb = made["statement"]["predicate"]["probabilistic_bound"]
    assert pb["domain"] == "box"
    html, text = made["html"], words(made["html"])
    first = verdict_text(html)
    assert "for every x in the continuous box X" in first
    assert "on the 21×21 grid" not in first and "optimistic for the box" not in first
    # the certified interval (lower end: the Kac–Rice box bound) and the grid-only one beside it
    lower = pb["lower_bound"]
    assert lower["winner"] == "kac_rice"
    assert pb["interval"][0] == lower["candidates"]["kac_rice"]
    assert f"The lower end {interval_text(pb['interval'])[1:9]} is the Kac–Rice bound" in text
    assert f"Grid-only interval {interval_text(pb['grid_interval'])}" in text
    allowance = pb["grid_interval"][0] - pb["interval"][0]
    assert f"grid_interval[0] − interval[0] = {allowance:.3g}" in text
    assert f"<dt>grid lo − box lo</dt><dd>{allowance:.6g}</dd>" in html
    assert "lower_bound.winner = kac_rice" in text
    # the quadrature allowance of each output, rounded up (it is part of an upper bound)
    for k in lower["kac_rice"]:
        shown = bound_text(k["quadrature_allowance"], "up")
        assert Decimal(shown) >= Decimal(k["quadrature_allowance"]) and shown in text
        assert bound_text(k["sup_abs_exceedance_bound"], "up") in text
    # per output: the box interval and the grid-only one
    for d in pb["per_dimension"]:
        assert interval_text(d["interval"]) in text and interval_text(d["grid_interval"]) in text
    assert "box lower end: " + lower["method"][:60] in text


def test_a_grid_certificate_keeps_the_grid_caveat(made) -> None:
    spec = small_paper_spec()
    spec["montecarlo"]["domain"] = "grid"
    statement = certify(spec).statement
    pb = statement["predicate"]["probabilistic_bound"]
    assert pb["domain"] == "grid" and "lower_bound" not in pb
    assert pb["interval"] == pb["grid_interval"]
    page = render_report(statement, Signature(False), figures=False)
    first = verdict_text(page)
    assert "for every x on the 21×21 grid over X" in first and "optimistic for the box" in first
    assert "continuous box X and" not in first and "Kac–Rice" not in first
    assert "Grid only" not in first
    assert 'id="box-bound"' not in page and "conforms to" in words(page)


def test_a_box_certificate_missing_its_lower_bound_names_the_field(made) -> None:
    st = copy.deepcopy(made["statement"])
    pb = st["predicate"]["probabilistic_bound"]
    pb["lower_bound"]["kac_rice"][1]["quadrature_allowance"] = "small"
    with pytest.raises(ReportError, match=r"lower_bound\.kac_rice\.1\.quadrature_allowance"):
        render_report(st, Signature(False), figures=False)
    del pb["lower_bound"]
    with pytest.raises(ReportError, match=r"probabilistic_bound\.lower_bound"):
        render_report(st, Signature(False), figures=False)
    pb["domain"] = "moon"
    with pytest.raises(ReportError, match=r"probabilistic_bound\.domain"):
        render_report(st, Signature(False), figures=False)


def test_the_page_says_whether_the_statement_conforms_to_the_schema(made) -> None:
    good = words(made["html"])
    assert "conforms to docs/certificate.schema.json" in good and "does not conform" not in good
    evil = words(made["evil_html"])
    assert "does not conform to the published certificate schema" in evil
    assert "predicate." in evil.split("does not conform", 1)[1][:300]  # names the field


def test_the_box_curve_recomputes_the_certified_lower_end_from_the_model(made) -> None:
    """Fig. 4 on request: the Kac–Rice bound over β from the model section alone."""
    pred = made["statement"]["predicate"]
    pb = pred["probabilistic_bound"]
    figs = report_figures(pred, box_curve=True, random_starts=0)
    curve = figs.box_curve
    assert curve is not None and curve.repeats_certified_value
    assert curve.recomputed == pytest.approx(pb["lower_bound"]["candidates"]["kac_rice"], abs=1e-12)
    beta = np.asarray(pb["beta"])
    scales = np.linspace(1.0, 2.0, 11)
    box = np.array([curve.bound.lower(s * beta) for s in scales])
    assert np.all(np.diff(box) >= 0) and box[-1] > box[0]
    # sound against the grid: box lower end ≤ the grid's Clopper–Pearson upper end at every β
    from certify.bounds.stats import bound_for_beta

    T = np.asarray(made["result"].montecarlo.T)
    for s, lo in zip(scales, box, strict=True):
        assert lo <= bound_for_beta(T, s * beta, pb["confidence"]).interval.hi
    fig4 = next(f for f in figs.figures if f.key == "probability")
    assert f"{curve.recomputed:.6f}" in fig4.alt and "Kac–Rice box lower end" in fig4.alt
    page = render_report(made["statement"], Signature(False), figures=lambda p: figs)
    assert 'id="box-curve-check"' in page and "✔" in page.split('id="box-curve-check"')[1][:80]


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        (("probabilistic_bound", "interval"), [0.9, 0.2], "probabilistic_bound.interval"),
        (("probabilistic_bound", "interval"), "high", "probabilistic_bound.interval"),
        (("probabilistic_bound", "confidence"), 1.0, "probabilistic_bound.confidence"),
        (("controller", "reach_time"), None, "controller.reach_time"),
        (("sets", "state"), [[0, 1, 2]], "sets.state"),
    ],
)
def test_malformed_certificates_name_the_field(made, path, value, field) -> None:
    st = copy.deepcopy(made["statement"])
    st["predicate"][path[0]][path[1]] = value
    with pytest.raises(ReportError, match=re.escape(f"predicate.{field}")):
        render_report(st, Signature(False), figures=False)
    del st["predicate"]["controller"]
    with pytest.raises(ReportError, match=r"predicate\.controller"):
        render_report(st, Signature(False), figures=False)


def test_figures_come_from_the_model_section_and_repeat_the_certified_count(made) -> None:
    result = made["result"]
    pred = made["statement"]["predicate"]
    pb = pred["probabilistic_bound"]
    figs = report_figures(pred)
    # S = 2000 ≤ the limit: the whole certified run is drawn again from the certificate alone
    assert figs.resample.repeats_certified_run
    assert figs.resample.successes == pb["successes"]
    # above the limit, the first chunks of the same streams: the pipeline's first 256 draws
    part = report_figures(pred, resample_limit=256, random_starts=0)
    T = np.asarray(result.montecarlo.T)[:256]
    k = int(np.count_nonzero((T <= np.asarray(pb["beta"])).all(axis=1)))
    assert not part.resample.repeats_certified_run
    assert part.resample.realizations == 256 and part.resample.successes == k
    # drawn again, the figures are the same bytes as those in the page
    embedded = [
        base64.b64decode(a["src"].split(",", 1)[1]) for a in Parsed(made["html"]).all("img")
    ]
    assert [f.svg for f in figs.figures] == embedded


def test_a_certificate_without_a_model_still_reports_and_says_why_no_figures(made) -> None:
    st = copy.deepcopy(made["statement"])
    del st["predicate"]["model"]
    page = Parsed(render_report(st, Signature(False)))
    assert not page.all("img")
    assert "The figures could not be regenerated" in "".join(page.text)
    assert interval_text(st["predicate"]["probabilistic_bound"]["interval"]) in "".join(page.text)


def test_three_dimensions_draw_the_chosen_slices() -> None:
    spec = get_system("coupled3").spec(
        N=40,
        seed=1,
        gp={"restarts": 1},
        bound={"beta": [3.5] * 3},
        # the grid domain: the slices and figures are this test's point; the 3-D box bound
        # (minutes: tests/test_kacrice.py and tests/test_box_*.py test it) is not
        montecarlo={"realizations": 256, "grid": [7, 7, 7], "seed": 0, "domain": "grid"},
        validation={"starts": 0},
    )
    statement = certify(spec).statement
    drawn = []

    def draw(pred: dict) -> Any:
        drawn.append(report_figures(pred, random_starts=0))
        return drawn[-1]

    page = Parsed(render_report(statement, Signature(False), figures=draw))
    figs = drawn[0].figures
    titles = [f.title for f in figs]
    assert [f.key for f in figs] == ["model"] * 2 + ["trajectories"] * 2 + ["funnel", "probability"]
    assert sum("(x1, x2)" in t for t in titles) == 2 and sum("(x2, x3)" in t for t in titles) == 2
    assert all("(x2, x3)" in f.alt for f in figs if "(x2, x3)" in f.title)
    assert len(page.all("img")) == 6 and "x3" in "".join(page.text)


def test_read_certificate_verifies_or_says_not_verified(made) -> None:
    raw = made["cert"].read_bytes()
    st, sig = read_certificate(raw, [pub_key(made["pub"])], against="k.pem")
    assert sig.verified and sig.keyid == made["keyid"] and st == made["statement"]
    st2, sig2 = read_certificate(raw, None)
    assert not sig2.verified and sig2.claimed_keyid == made["keyid"] and st2 == st
    from certify.base.errors import SignatureError

    with pytest.raises(SignatureError):
        read_certificate(raw, [generate_private_key().public_key()])


# --------------------------------------------------------------------------------------------
# CLI


def cli(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    return subprocess.run([EXE, *args], capture_output=True, text=True, env=env, timeout=300)


def test_cli_report_verdicts_and_exit_codes(made, tmp_path, capsys) -> None:
    """``certify report`` in process (the executable itself runs in the next test)."""
    from certify.cli import main

    cert, pub = str(made["cert"]), str(made["pub"])
    lo = made["statement"]["predicate"]["probabilistic_bound"]["interval"][0]
    code = main(["report", cert, "--key", pub, "--min-probability", f"{lo - 0.01:.6f}",
                 "--out", str(tmp_path / "ok.html"), "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["verdict"] == "pass" and doc["signature"]["keyid"] == made["keyid"]
    assert "PASS" in (tmp_path / "ok.html").read_text(encoding="utf-8")

    code = main(["report", cert, "--key", pub, "--min-probability", f"{lo + 0.01:.6f}",
                 "--out", str(tmp_path / "fail.html")])  # fmt: skip
    assert code == 1
    assert "does not meet" in (tmp_path / "fail.html").read_text(encoding="utf-8")

    other = tmp_path / "other.pem"
    write_keypair(other, generate_private_key())
    code = main(["report", cert, "--key", str(tmp_path / "other.pub.pem"),
                 "--out", str(tmp_path / "forged.html")])  # fmt: skip
    assert code == 3 and not (tmp_path / "forged.html").exists()

    from certify.statement.keys import KeyRing, load_private_key

    jwks = tmp_path / "keys.json"
    jwks.write_text(json.dumps(KeyRing(load_private_key(made["priv"])).jwks()))
    code = main(["report", cert, "--key", str(jwks), "--out", str(tmp_path / "jwks.html")])
    jwks_page = (tmp_path / "jwks.html").read_text(encoding="utf-8")
    assert code == 0 and made["keyid"] in jwks_page and "box-curve-check" not in jwks_page

    code = main(["report", cert, "--out", str(tmp_path / "curve.html"), "--box-curve"])
    curve = (tmp_path / "curve.html").read_text(encoding="utf-8")
    assert code == 0 and 'id="box-curve-check"' in curve and "dashed curve is the Kac–Rice" in curve

    bare = made["dir"] / "statement.json"  # a statement alone: shown, never "verified"
    assert main(["report", str(bare), "--out", str(tmp_path / "bare.html")]) == 0
    assert "Signature NOT verified" in (tmp_path / "bare.html").read_text(encoding="utf-8")
    assert main(["report", str(bare), "--key", pub, "--out", str(tmp_path / "b2.html")]) == 2

    (tmp_path / "junk.json").write_text("{}")
    code = main(["report", str(tmp_path / "junk.json"), "--out", str(tmp_path / "junk.html")])
    assert code in (2, 3) and not (tmp_path / "junk.html").exists()


def test_cli_run_report_writes_a_verified_page_and_report_says_unverified(made, tmp_path) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(small_paper_spec()))
    r = cli("run", str(spec), "--key", str(made["priv"]), "--out", str(tmp_path / "out"),
            "--report", "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    files = json.loads(r.stdout)["files"]
    page = Path(files["report"]).read_text(encoding="utf-8")
    assert Path(files["report"]) == tmp_path / "out" / "report.html"
    assert "Signature verified" in page and "NOT verified" not in page

    unsigned = cli("report", files["certificate"], "--out", str(tmp_path / "unverified.html"))
    assert unsigned.returncode == 0 and "not verified" in unsigned.stderr
    assert "Signature NOT verified" in (tmp_path / "unverified.html").read_text(encoding="utf-8")


def test_cli_demo_report(tmp_path, monkeypatch, capsys) -> None:
    """``certify demo --report``: the page beside the demo's certificate, verified."""
    from certify.cli import main

    monkeypatch.setenv("CERTIFY_DATA_DIR", str(tmp_path / "data"))
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--realizations", "2400", "--jobs", "1", "--report"]
    assert main([*args, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["report"] == str(out / "report.html")
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "Signature verified" in page and "truth" in page  # the demo validates the true plant


# --------------------------------------------------------------------------------------------
# In a real browser


@pytest.fixture(scope="module")
def browser():
    require_chromium()
    with Browser() as b:
        yield b


VISIBLE = """(() => {
  const out = {};
  for (const id of ["verdict-title", "signature", "interval", "claim", "outcome"]) {
    const e = document.getElementById(id);
    if (!e) { out[id] = null; continue; }
    const r = e.getBoundingClientRect();
    out[id] = {text: e.innerText, visible: e.checkVisibility({opacityProperty: true,
      visibilityProperty: true}), top: r.top, bottom: r.bottom, width: r.width,
      color: getComputedStyle(e).color};
  }
  out.viewport = [innerWidth, innerHeight];
  out.scrollWidth = document.documentElement.scrollWidth;
  out.scripts = document.querySelectorAll("script").length;
  out.images = [...document.images].map(i => [i.complete, i.naturalWidth, i.alt.length]);
  out.pwned = typeof window.__pwned;
  out.body = document.body.innerText;
  return out;
})()"""


def _check_page(page, made_keyid: str | None, expect_label: str, interval: str) -> dict:
    dom = page.evaluate(VISIBLE)
    width, height = dom["viewport"]
    for key in ("verdict-title", "signature", "interval", "claim"):
        e = dom[key]
        assert e is not None and e["visible"], key
        assert e["width"] > 0 and 0 <= e["top"] < e["bottom"] <= height, (key, e, height)
    assert expect_label in dom["verdict-title"]["text"]
    assert dom["interval"]["text"] == interval
    if made_keyid:
        assert "Signature verified" in dom["signature"]["text"]
        assert made_keyid in dom["signature"]["text"].replace("\n", "")
    else:
        assert "Signature NOT verified" in dom["signature"]["text"]
        assert "NOT VERIFIED" in dom["verdict-title"]["text"]  # beside the verdict, in words
    assert dom["scrollWidth"] <= width  # nothing wider than the phone: tables scroll inside
    assert dom["scripts"] == 0 and dom["pwned"] == "undefined"
    assert len(dom["images"]) == 4 and all(c and w > 0 and n > 60 for c, w, n in dom["images"])
    assert page.exceptions() == []
    return dom


def _no_request_left(page, document: str) -> None:
    urls = page.requests()
    assert urls[0] == document
    left = [u for u in urls if u != document and not u.startswith("data:")]
    assert left == [], left
    assert sum(u.startswith("data:image/svg+xml") for u in urls) == 4  # the counter sees them


@pytest.mark.parametrize("size", [DESKTOP, PHONE], ids=["desktop", "phone"])
def test_report_in_chromium(made, browser, size, tmp_path) -> None:
    width, height, mobile = size
    page = browser.page(width, height, mobile=mobile)
    doc = (made["dir"] / "report.html").as_uri()
    page.goto(doc)
    interval = interval_text(made["statement"]["predicate"]["probabilistic_bound"]["interval"])
    _check_page(page, made["keyid"], "What this certificate guarantees", interval)
    _no_request_left(page, doc)
    shot = page.screenshot(tmp_path / f"report-{width}.png")
    import matplotlib.image

    img = matplotlib.image.imread(shot)
    assert img.shape[1] == width and img.shape[0] > 3 * height
    keep = os.environ.get("CERTIFY_REPORT_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(keep) / shot.name)
        page.screenshot(Path(keep) / f"report-{width}-top.png", full_page=False)
    # printed: navigation hidden, the verdict still there
    browser.call("Emulation.setEmulatedMedia", page.session, media="print")
    hidden = page.evaluate("getComputedStyle(document.querySelector('nav')).display")
    assert hidden == "none"
    assert page.evaluate("document.getElementById('verdict').checkVisibility()") is True
    page.close()


def test_injected_script_does_not_run_in_chromium(made, browser) -> None:
    page = browser.page(*PHONE[:2], mobile=True)
    doc = (made["dir"] / "evil.html").as_uri()
    page.goto(doc)
    interval = interval_text(made["evil"]["predicate"]["probabilistic_bound"]["interval"])
    dom = _check_page(page, None, "What this certificate guarantees", interval)
    assert dom["body"].count("window.__pwned = 1") >= 10  # the text is shown, not run
    assert page.console() == []
    _no_request_left(page, doc)  # the injected <img src=x> was never requested
    page.close()


def test_the_request_counter_sees_a_request_that_leaves(browser, tmp_path) -> None:
    """Guards the test above: a page without the policy that loads an image is counted."""
    hits: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            hits.append(self.path)
            self.send_response(404)
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        leak = f"http://127.0.0.1:{server.server_port}/pixel.png"
        path = tmp_path / "leaky.html"
        path.write_text(f'<!DOCTYPE html><p>x</p><img src="{leak}" alt="">', encoding="utf-8")
        page = browser.page(*DESKTOP[:2])
        page.goto(path.as_uri())
        assert leak in page.requests() and hits == ["/pixel.png"]
        page.close()
    finally:
        server.shutdown()
        server.server_close()
