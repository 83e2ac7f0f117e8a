"""Held-out calibration (spec ``validation.holdout``, certify/bounds/calibration.py): the
coverage and its Clopper–Pearson interval against a direct numpy/scipy computation from the refit
posterior, a well-specified case passes, an understated noise is flagged (warning, failed check,
``--require-calibrated`` exit 1), and without holdout the certificate is unchanged."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.stats
from specs import data_spec

from certify import cli
from certify.base.errors import SpecError
from certify.bounds.calibration import clopper_pearson, holdout_rows, nominal_level
from certify.statement.checks import SignatureStatus, certificate_checks
from certify.statement.spec import parse_spec

SIGNAL, ELL, NOISE, BETA, N = 1.0, 2.0, 0.1, 3.0, 80


def gp_prior_data(seed: int, n: int = N) -> tuple[np.ndarray, np.ndarray]:
    """Two outputs drawn from the SE-kernel GP prior (signal SIGNAL, lengthscale ELL) plus noise."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-5, 5, (n, 2))
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    K = SIGNAL**2 * np.exp(-0.5 * d2 / ELL**2) + 1e-9 * np.eye(n)
    f = np.linalg.cholesky(K) @ rng.standard_normal((n, 2))
    return x, f + NOISE * rng.standard_normal((n, 2))


def calibration_spec(noise_std: float = NOISE, holdout: float | None = 0.5) -> dict[str, Any]:
    x, y = gp_prior_data(0)
    validation: dict[str, Any] = {"starts": 0}
    if holdout is not None:
        validation["holdout"] = holdout
    hyper = {"signal_std": SIGNAL, "lengthscales": [ELL, ELL]}
    return data_spec(
        x.tolist(),
        y.tolist(),
        noise_std=noise_std,
        gp={"hyperparameters": [hyper, hyper]},
        bound={"beta": [BETA, BETA]},
        montecarlo={"realizations": 200, "grid": [11, 11], "domain": "grid"},
        validation=validation,
    )


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> tuple[str, str]:
    d = tmp_path_factory.mktemp("calib-keys")
    with contextlib.redirect_stdout(io.StringIO()) as out:
        assert cli.main(["keygen", "--out", str(d / "k.pem"), "--json"]) == 0
    info = json.loads(out.getvalue())
    return info["private_key"], info["public_key"]


def cli_run(spec: dict[str, Any], out: Path, key: str, *extra: str) -> tuple[int, dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps(spec))
    args = ["run", str(out / "spec.json"), "--out", str(out), "--key", key, "--json", *extra]
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        code = cli.main(args)
    return code, json.loads(stdout.getvalue())


@pytest.fixture(scope="module")
def good(tmp_path_factory, keys) -> tuple[int, dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("calib-good")
    code, doc = cli_run(calibration_spec(), out, keys[0], "--require-calibrated")
    return code, doc, out


@pytest.fixture(scope="module")
def bad(tmp_path_factory, keys) -> tuple[int, dict[str, Any], Path]:
    """noise_std given 10× smaller than the noise the data carry."""
    out = tmp_path_factory.mktemp("calib-bad")
    code, doc = cli_run(calibration_spec(NOISE / 10), out, keys[0], "--require-calibrated")
    return code, doc, out


def untimed(d: Any) -> Any:
    """``d`` without its timing fields (seconds and rates of the sampler)."""
    timing = ("_s", "seconds", "gflops")
    if isinstance(d, dict):
        return {k: untimed(v) for k, v in d.items() if not k.endswith(timing)}
    return [untimed(v) for v in d] if isinstance(d, list) else d


def _se(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return SIGNAL**2 * np.exp(-0.5 * d2 / ELL**2)


def test_coverage_and_interval_equal_a_direct_computation(good):
    """Held-out rows, refit posterior (R&W eq. 2.25/2.26 by hand), coverage, Clopper–Pearson
    (scipy.stats.binomtest, exact) and the z summary: all as the certificate records them."""
    _, doc, _ = good
    c = doc["statement"]["predicate"]["calibration"]
    x, y = gp_prior_data(0)
    held = np.sort(np.random.default_rng(0).permutation(N)[: math.floor(0.5 * N)])
    train = np.setdiff1d(np.arange(N), held)
    assert c["indices"] == held.tolist() and c["held_out"] == 40 and c["rows_in"] == N
    A = _se(x[train], x[train]) + NOISE**2 * np.eye(len(train))
    Ks = _se(x[held], x[train])
    mu = Ks @ np.linalg.solve(A, y[train])
    var = SIGNAL**2 - np.einsum("ij,ji->i", Ks, np.linalg.solve(A, Ks.T))
    sd = np.sqrt(var + NOISE**2)
    nominal = 2 * scipy.stats.norm.cdf(BETA) - 1
    for i, o in enumerate(c["outputs"]):
        z = (y[held, i] - mu[:, i]) / sd
        k = int(np.sum(np.abs(z) <= BETA))
        ci = scipy.stats.binomtest(k, 40).proportion_ci(0.95, method="exact")
        assert o["covered"] == k and o["n"] == 40 and o["coverage"] == pytest.approx(k / 40)
        assert o["interval"] == pytest.approx([ci.low, ci.high], rel=1e-9, abs=1e-12)
        assert o["nominal"] == pytest.approx(nominal, rel=1e-12)
        assert o["ok"] == (ci.high >= nominal)
        assert o["z"]["mean"] == pytest.approx(np.mean(z), rel=1e-6, abs=1e-9)
        assert o["z"]["sd"] == pytest.approx(np.std(z, ddof=1), rel=1e-6)
        assert o["z"]["max_abs"] == pytest.approx(np.max(np.abs(z)), rel=1e-6)
        levels = (np.arange(21) + 0.5) / 21
        assert o["z"]["quantiles"] == pytest.approx(np.quantile(z, levels), rel=1e-6, abs=1e-9)


def test_clopper_pearson_ends_and_nominal_level():
    for k, n in ((0, 10), (10, 10), (7, 19), (40, 40)):
        ci = scipy.stats.binomtest(k, n).proportion_ci(0.9, method="exact")
        assert clopper_pearson(k, n, 0.9) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert nominal_level(1.0) == pytest.approx(0.6826894921370859, rel=1e-14)
    rows = holdout_rows(10, 0.3, 5)
    assert len(rows) == 3 and list(rows) == sorted(rows)


def test_well_specified_is_ok(good, keys):
    code, doc, out = good
    c = doc["statement"]["predicate"]["calibration"]
    assert code == 0 and c["ok"] is True and c["warnings"] == []
    assert all(o["ok"] for o in c["outputs"])
    assert not any("calibration" in w for w in doc["warnings"])
    cert = str(out / "certificate.dsse.json")
    assert cli.main(["verify", cert, "--key", keys[1], "--require-calibrated"]) == 0


def test_understated_noise_is_flagged_and_gated(bad, keys):
    code, doc, out = bad
    statement = doc["statement"]
    c = statement["predicate"]["calibration"]
    assert c["ok"] is False and c["warnings"]
    assert any(not o["ok"] and o["interval"][1] < o["nominal"] for o in c["outputs"])
    assert any("calibration of output" in w for w in doc["warnings"])
    assert code == 1  # --require-calibrated on run
    check = certificate_checks(statement, SignatureStatus(True)).by_name("calibration")
    assert check.status == "failed" and not check.gating  # report-only without the option
    cert = str(out / "certificate.dsse.json")
    assert cli.main(["verify", cert, "--key", keys[1]]) == 0
    assert cli.main(["verify", cert, "--key", keys[1], "--require-calibrated"]) == 1


def test_without_holdout_the_certificate_has_no_calibration(good, keys, tmp_path):
    code, doc = cli_run(calibration_spec(holdout=None), tmp_path, keys[0])
    plain = doc["statement"]["predicate"]
    assert code == 0 and "calibration" not in plain
    assert "calibration" not in [s["stage"] for s in doc["stages"]]
    assert "calibration" in [s["stage"] for s in good[1]["stages"]]
    held = good[1]["statement"]["predicate"]
    skip = {"calibration", "spec_digest", "created", "software"}
    assert untimed({k: v for k, v in held.items() if k not in skip}) == untimed(
        {k: v for k, v in plain.items() if k not in skip}
    )
    # without the section, --require-calibrated fails the gate with a message naming the fix
    check = certificate_checks(
        doc["statement"], SignatureStatus(True), require_calibrated=True
    ).by_name("calibration")
    assert check.status == "failed" and check.gating and "validation.holdout" in check.message
    cert = str(tmp_path / "certificate.dsse.json")
    assert cli.main(["verify", cert, "--key", keys[1], "--require-calibrated"]) == 1


@pytest.mark.parametrize(
    ("holdout", "words"),
    [(0.6, "(0, 0.5]"), (0.0, "(0, 0.5]"), (0.01, "holds out no row")],
)
def test_bad_holdout_names_the_field_and_the_fix(holdout, words):
    with pytest.raises(SpecError) as e:
        parse_spec(calibration_spec(holdout=holdout))
    text = str(e.value) + " ".join(str(p) for p in getattr(e.value, "problems", []))
    assert "validation.holdout" in text and words in text and "fix" in text


def test_report_has_the_qq_plot_and_the_table(good, bad, tmp_path):
    from certify.report.calibration_part import calibration_block
    from certify.report.figures import calibration_figures

    pred = bad[1]["statement"]["predicate"]
    figs = calibration_figures(pred, tmp_path)
    assert [f.key for f in figs] == ["calibration"] and figs[0].svg.lstrip().startswith(b"<")
    html = str(calibration_block(pred, figs))
    assert "Held-out calibration" in html and "clearly below" in html and "fig-calibration" in html
    assert "not below" in str(calibration_block(good[1]["statement"]["predicate"], []))
    plain = {k: v for k, v in pred.items() if k != "calibration"}
    assert calibration_figures(plain, tmp_path) == [] and calibration_block(plain, []) is None


def test_a_cancel_in_the_calibration_stage_names_it():
    """The stage polls the run's checkpoint like every other: a cancel requested when it
    starts ends the run with CanceledError naming ``calibration``."""
    from certify.base.deadline import Checkpoint
    from certify.base.errors import CanceledError
    from certify.pipeline import RunOptions, certify

    seen: list[str] = []
    with pytest.raises(CanceledError) as e:
        certify(
            calibration_spec(),
            progress=lambda stage, done, total: seen.append(stage),
            options=RunOptions(n_jobs=1),
            checkpoint=Checkpoint(cancel=lambda: "calibration" in seen),
        )
    assert e.value.stage == "calibration" and "controller" not in seen


def test_the_vsa_records_the_calibration_policy(bad, keys, tmp_path):
    import base64

    cert = str(bad[2] / "certificate.dsse.json")
    vsa = tmp_path / "vsa.json"
    base = ["verify", cert, "--key", keys[1], "--vsa", str(vsa), "--vsa-key", keys[0]]
    assert cli.main([*base, "--require-calibrated"]) == 1
    payload = json.loads(base64.b64decode(json.loads(vsa.read_text())["payload"]))
    pred = payload["predicate"]
    assert pred["policy"]["content"]["require_calibrated"] is True
    assert pred["verificationResult"] == "FAILED"
    assert cli.main(base) == 0  # report-only: the policy does not name it
    payload = json.loads(base64.b64decode(json.loads(vsa.read_text())["payload"]))
    assert "require_calibrated" not in payload["predicate"]["policy"]["content"]
