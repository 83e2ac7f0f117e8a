"""``certify demo``: the paper's case study end to end, and figures from any statement.

``certify demo --trajectories`` goes the way of real data instead: it logs noisy runs of the
case-study plant (:meth:`certify.control.systems.System.log_runs`), writes them as a CSV beside a
spec
that names it, and certifies from that spec alone (ẋ estimated by certify.model.derivatives).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from certify.base.errors import ConvergenceWarning
from certify.bounds import stats
from certify.bounds.stats import ConfidenceInterval, round_outward
from certify.control.simulate import validate
from certify.control.systems import LoggedRun, get_system
from certify.model import derivatives
from certify.pipeline import CertificationResult, Progress, RunOptions, certify
from certify.report.lower_parts import part_named
from certify.statement import attest
from certify.statement.certificate import controller_from_predicate
from certify.statement.keys import public_pem
from certify.statement.spec import load_spec_file
from certify.statement.spec_tables import trajectory_csv

#: The paper's reported σ̄ and band (docs/method.md §3, §5), printed beside ours.
PAPER_SIGMA_BAR = (0.022, 0.0616)
PAPER_BAND = (0.04, 0.04)
DEMO_PROBABILITY = 0.99
#: The trajectory demo's log: runs of the case-study plant at 100 Hz
#: (certify.control.systems.LOG_*).
TRAJECTORY_RUNS = 20
TRAJECTORY_CSV = "trajectories.csv"
#: One derivative kept per 40 samples (0.4 s; more than the window, so errors stay
#: independent): N ≈ 150 points keeps the demo within a minute or two.
TRAJECTORY_STRIDE = 40
#: The demo's rkhs.lipschitz: a constant L_i with |f_i(x) − f_i(x')| ≤ L_i sqrt(‖x − x'‖_∞) on
#: X. The case study's true constants are 8.37 and 3.48 (sup over a 61×61 grid of X), but
#: Lemma 5 needs B_i² ≥ y_iᵀ(K_i + σ_f² I)⁻¹y_i − N, which the fitted f_2 meets only from
#: L_2 ≈ 37 (the estimate from the data, 3.43, gives the radicand −5.92: no β̃). 50 for both is
#: a valid over-estimate of the true constants with room for that (radicands ≈ 7 and 5).
DEMO_LIPSCHITZ = (50.0, 50.0)


def demo_spec(realizations: int, seed: int = 0) -> dict[str, Any]:
    """The case study of §5: 50 points from simulated runs, fitted GP, 101×101 grid.

    The bound asks for the smallest common β certified at probability ≥ 0.99 (the paper's
    fixed band 0.04 is evaluated from the same realizations and reported beside it); the
    deterministic β̃ comes from the given :data:`DEMO_LIPSCHITZ`.
    """
    return get_system("paper").spec(
        N=50,
        seed=seed,
        gp={"hyperparameters": None, "restarts": 5},
        bound={"probability": DEMO_PROBABILITY},
        rkhs={"lipschitz": list(DEMO_LIPSCHITZ)},
        montecarlo={
            "realizations": realizations,
            "confidence": 1.0 - 1e-10,
            "grid": [101, 101],
            "seed": seed,
        },
        validation={"starts": 16, "seed": seed},
    )


def _write(path: Path, obj: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
    return path


def run_demo(
    out: Path,
    *,
    realizations: int,
    signer: Any,
    progress: Progress | None = None,
    info: Callable[[str], None] = print,
    options: RunOptions | None = None,
) -> dict[str, Any]:
    """Run the case study into ``out`` and return a summary (also printed through ``info``)."""
    system = get_system("paper")
    spec = demo_spec(realizations)
    _write(out / "spec.json", spec)
    # the true plant is known here: the validation runs it beside μ and the adversarial plant
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported through `info` below
        result = certify(spec, signer=signer, progress=progress, options=options, truth=system.f)
    written = attest.write_certificate_files(out, result.statement, result.envelope)
    files = [out / "spec.json", *written.values()]
    if result.envelope is not None:
        (out / "public-key.pem").write_bytes(public_pem(signer))
        files.append(out / "public-key.pem")

    figures = figures_for(result, out / "figures", truth=system.f)
    summary = demo_summary(result)
    summary["files"] = [str(p) for p in files]
    summary["figures"] = [str(p) for p in figures]
    summary["warnings"] = list(result.warnings)
    for line in summary_text(summary) + written_text(out, files, figures):
        info(line)
    for note in result.warnings:
        info(f"warning: {note}")
    return summary


def trajectory_noise_std(logs: tuple[LoggedRun, ...]) -> float:
    """The GP's output noise for estimated derivatives: the largest predicted RMS error of ẋ
    over the states (:class:`certify.model.derivatives.DerivativeRecord`), rounded up to 2
    digits."""
    runs = [derivatives.Run(r.t, r.x, r.u) for r in logs]
    rec = derivatives.estimate(runs, derivatives.DerivativeRule()).record
    worst = max(rec.derivative_error_std or (0.0,))
    digits = 1 - int(np.floor(np.log10(worst)))
    return float(np.ceil(worst * 10**digits) / 10**digits)


def trajectory_demo_spec(
    logs: tuple[LoggedRun, ...], realizations: int, seed: int = 0
) -> dict[str, Any]:
    """The case study's task certified from logs: the spec names the CSV (``data.file``); the
    bound asks for the smallest common β certified at probability ≥ 0.99, as the demo does."""
    spec = get_system("paper").trajectory_spec(
        logs,
        trajectory_noise_std(logs),
        seed=seed,
        gp={"hyperparameters": None, "restarts": 3},
        bound={"probability": DEMO_PROBABILITY},
        montecarlo={
            "realizations": realizations,
            "confidence": 1.0 - 1e-10,
            "grid": [101, 101],
            "seed": seed,
        },
        validation={"starts": 16, "seed": seed},
    )
    spec["data"] = {"file": TRAJECTORY_CSV, "derivative": {"stride": TRAJECTORY_STRIDE}}
    return spec


def run_trajectory_demo(
    out: Path,
    *,
    realizations: int,
    signer: Any,
    runs: int = TRAJECTORY_RUNS,
    progress: Progress | None = None,
    info: Callable[[str], None] = print,
    options: RunOptions | None = None,
) -> dict[str, Any]:
    """Log ``runs`` runs of the case-study plant, write OUT/trajectories.csv and OUT/spec.json
    (which names the CSV), certify from the spec file alone; return a summary."""
    system = get_system("paper")
    logs = system.log_runs(runs, seed=0)
    out.mkdir(parents=True, exist_ok=True)
    labels = [f"run{i + 1:02d}" for i in range(len(logs))]
    csv_path = out / TRAJECTORY_CSV
    csv_path.write_text(trajectory_csv([r.to_json() for r in logs], labels), encoding="utf-8")
    spec_path = _write(out / "spec.json", trajectory_demo_spec(logs, realizations))
    spec = load_spec_file(spec_path)  # the CSV comes in through data.file, as for any user
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported through `info` below
        result = certify(spec, signer=signer, progress=progress, options=options, truth=system.f)
    written = attest.write_certificate_files(out, result.statement, result.envelope)
    files = [csv_path, spec_path, *written.values()]
    if result.envelope is not None:
        (out / "public-key.pem").write_bytes(public_pem(signer))
        files.append(out / "public-key.pem")
    figures = figures_for(result, out / "figures", truth=system.f)
    summary = demo_summary(result)
    summary["data"] = result.predicate["data"]
    summary["noise_std"] = result.problem.noise_std
    summary["files"] = [str(p) for p in files]
    summary["figures"] = [str(p) for p in figures]
    summary["warnings"] = list(result.warnings)
    for line in trajectory_summary_text(summary, csv_path, spec_path) + written_text(
        out, files, figures
    ):
        info(line)
    for note in result.warnings:
        info(f"warning: {note}")
    return summary


def written_text(out: Path, files: list[Path], figures: list[Path]) -> list[str]:
    """Where the demo wrote its files: the folder (absolute), then each file in it."""
    names = ", ".join(str(p.relative_to(out)) for p in files)
    where = f"{figures[0].parent.relative_to(out)}/ ({len(figures)} figures)" if figures else ""
    return [
        f"  wrote              {out.resolve()}/",
        f"                     {names}{', ' + where if where else ''}",
        f"  verify             certify verify {out / attest.CERTIFICATE_FILE} --key "
        f"{out / 'public-key.pem'}"
        if out / "public-key.pem" in files
        else "  unsigned           (no signing key: nothing to verify)",
    ]


def trajectory_summary_text(s: Mapping[str, Any], csv_path: Path, spec_path: Path) -> list[str]:
    d = s["data"]
    der = d["derivative"]
    if der["method"] == "savgol":
        how = (
            f"Savitzky-Golay, window {', '.join(map(str, der['window']))} ({der['window_source']}),"
            f" order {der['polyorder']}, dt {der['dt'][0]:.4g} s, stride {der['stride']}"
        )
    else:
        how = f"smoothing spline, lam {der.get('lam', 'by GCV')}, stride {der['stride']}"
    err = ", ".join(f"{v:.3g}" for v in der.get("derivative_error_std", []))
    lines = summary_text(s)
    lines[1] = "paper case study (docs/method.md §5) certified from logged trajectories"
    return [
        lines[0],
        lines[1],
        f"  log                {csv_path} ({d['runs']} runs, {d['rows']} rows: run,t,x1,x2,u1,u2)",
        f"  spec               {spec_path} (data.file names the CSV; rerun: certify run "
        f"{spec_path})",
        f"  derivative         {how}",
        f"  data points        {d['points']} pairs (x, y = xdot - g u) of {d['rows']} rows; "
        f"noise_std {s['noise_std']:.3g} (predicted xdot error {err})",
        *lines[2:],
    ]


def figures_for(result: CertificationResult, out: Path, *, truth: Any = None) -> list[Path]:
    from certify.report.plots import write_figures

    return write_figures(
        out,
        model=result.model,
        params=result.controller.params,
        state=result.problem.sets.state,
        trajectories=result.validation.trajectories,
        truth=truth,
        sup_stats=result.montecarlo.T,
    )


def demo_summary(result: CertificationResult) -> dict:
    p = result.predicate
    pb = p["probabilistic_bound"]
    sbar = tuple(d["sigma_bar"] for d in p["gp"]["dimensions"])
    paper_beta = np.array(PAPER_BAND) / np.array(sbar)
    paper_band = stats.bound_for_beta(result.montecarlo.T, paper_beta, pb["confidence"])
    paper_interval = paper_band.interval.to_list()
    if result.box is not None:  # the box lower end at the paper's band
        paper_interval[0] = min(result.box.lower(paper_beta), paper_interval[1])
    return {
        "sigma_bar": list(sbar),
        "paper_sigma_bar": list(PAPER_SIGMA_BAR),
        "beta": pb["beta"],
        "band": pb["band"],
        "interval": pb["interval"],
        "domain": pb["domain"],
        "grid_interval": pb["grid_interval"],
        "paper_band_grid_interval": paper_band.interval.to_list(),
        "successes": pb["successes"],
        "realizations": pb["realizations"],
        "confidence": pb["confidence"],
        "paper_band_interval": paper_interval,
        "deterministic_bound": p["deterministic_bound"],
        "reach_time": p["controller"]["reach_time"],
        "validation": p["validation"],
        "timings": dict(result.timings),
    }


def summary_text(s: Mapping[str, Any]) -> list[str]:
    det = s["deterministic_bound"]
    det_line = (
        f"beta_tilde*sigma_bar = {', '.join(f'{v:.4g}' for v in det['beta_tilde_sigma_bar'])}"
        if "beta_tilde_sigma_bar" in det
        else f"not available ({det['error']})"
    )
    lo, hi = round_outward(ConfidenceInterval(*s["interval"]), 5).to_list()
    plo, phi = round_outward(ConfidenceInterval(*s["paper_band_interval"]), 5).to_list()
    glo, ghi = round_outward(ConfidenceInterval(*s["grid_interval"]), 5).to_list()
    gplo, gphi = round_outward(ConfidenceInterval(*s["paper_band_grid_interval"]), 5).to_list()
    where = part_named(s["domain"]).place
    tv = s["validation"]
    return [
        "",
        "paper case study (docs/method.md §5), 50 points from simulated runs, fitted GP",
        f"  sigma_bar          {', '.join(f'{v:.4g}' for v in s['sigma_bar'])}"
        f"   (paper: {', '.join(map(str, s['paper_sigma_bar']))}; its 50 points are unpublished)",
        f"  certified band     {', '.join(f'{v:.4g}' for v in s['band'])}  (beta "
        f"{', '.join(f'{v:.4g}' for v in s['beta'])}) with P in [{lo:.5f}, {hi:.5f}], "
        f"{s['successes']}/{s['realizations']} realizations, confidence {s['confidence']:.10g}, "
        f"{where}",
        f"  grid points only   P in [{glo:.5f}, {ghi:.5f}] (the same beta, the grid's statement)",
        f"  paper's band 0.04  P in [{plo:.5f}, {phi:.5f}] on this model {where} "
        f"(grid points only: [{gplo:.5f}, {gphi:.5f}])",
        f"  RKHS bound         {det_line}",
        f"  reach time T       {s['reach_time']:.4g} s",
        f"  closed loop        {tv['reached']}/{tv['trajectories']} trajectories (true plant, "
        f"mean, adversarial) reached X_b, {tv['funnel_violations']} funnel violations",
        f"  time               {sum(s['timings'].values()):.1f} s "
        f"(Monte-Carlo {s['timings'].get('montecarlo', 0.0):.1f} s)",
    ]


def plot_statement(statement: Mapping[str, Any], out: Path) -> list[Path]:
    """Figures from a statement alone: rebuild μ, σ and the controller, re-simulate."""
    from certify.report.plots import write_figures

    pred = statement["predicate"]
    controller = controller_from_predicate(pred)
    sets = pred["sets"]
    run = validate(
        controller,
        controller.model,
        initial=np.asarray(sets["initial"]),
        target=np.asarray(sets["target"]),
        k=8,
        seed=0,
    )
    return write_figures(
        out,
        model=controller.model,
        params=controller.params,
        state=np.asarray(sets["state"]),
        trajectories=run.trajectories,
    )
