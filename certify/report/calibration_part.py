"""The report's held-out calibration (predicate ``calibration``, spec ``validation.holdout``):
a table of each output's coverage against its nominal level and a QQ plot of the standardized
residuals z = (y − μ)/√(σ² + σ_n²) against N(0, 1). Nothing here when the section is absent."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import scipy.stats

from certify.report.blocks import figures_block, section_block, status_mark, table_block
from certify.report.fields import g6, list_of, section_of
from certify.report.html import Markup, tag
from certify.report.plots import _save

__all__ = ["calibration_block", "figure_qq"]

_OK_TEXT = "coverage not below the nominal level"
_BELOW_TEXT = "coverage clearly below the nominal level: the model may be misspecified"


def figure_qq(path: Path, section: Mapping[str, Any]) -> Path:
    """The recorded quantiles of z per output against the N(0, 1) quantiles at their levels."""
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    reach = 2.0
    for i, o in enumerate(list_of(section, "outputs")):
        z = section_of(o, "z")
        q = np.asarray(z.get("quantiles", []), dtype=float)
        ref = scipy.stats.norm.ppf(np.asarray(z.get("levels", []), dtype=float))
        ax.plot(ref, q, "o-", ms=3.5, lw=1, label=f"f{i + 1}")
        reach = max(reach, float(np.max(np.abs(ref), initial=0.0)) + 0.25)
    ax.plot([-reach, reach], [-reach, reach], "k--", lw=0.8, label="N(0, 1)")
    ax.set_xlim(-reach, reach)
    ax.set_xlabel("standard normal quantile")
    ax.set_ylabel("quantile of z = (y − μ)/√(σ² + σₙ²)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def calibration_block(pred: Mapping[str, Any], figs: Sequence[Any]) -> Markup | None:
    c = pred.get("calibration")
    if not isinstance(c, Mapping):
        return None
    rows = []
    for i, o in enumerate(list_of(c, "outputs")):
        o = o if isinstance(o, Mapping) else {}
        z = section_of(o, "z")
        rows.append(
            (
                f"f{i + 1}",
                f"{g6(o.get('covered'))}/{g6(o.get('n'))}",
                g6(o.get("coverage")),
                g6(o.get("interval")),
                g6(o.get("nominal")),
                f"{g6(z.get('mean'))} / {g6(z.get('sd'))} / {g6(z.get('max_abs'))}",
                "ok" if o.get("ok") else "below",
            )
        )
    ok = bool(c.get("ok"))
    return section_block(
        "calibration",
        "Held-out calibration",
        tag(
            "p",
            f"{g6(c.get('held_out'))} of {g6(c.get('rows_in'))} data rows (fraction "
            f"{g6(c.get('holdout'))}, seed {g6(c.get('seed'))}) were held out and the GP "
            "refitted on the rest; at the held-out points the band |y − μ| ≤ β√(σ² + σₙ²) "
            "must hold at least at the pointwise level 2Φ(β) − 1. Intervals: exact "
            f"Clopper–Pearson at {g6(c.get('confidence'))}.",
        ),
        tag(
            "p",
            status_mark(ok),
            tag("strong", _OK_TEXT if ok else _BELOW_TEXT),
            class_="ok" if ok else "bad",
        ),
        table_block(
            ["output", "covered", "coverage", "interval", "nominal", "z mean / sd / max|z|", ""],
            rows,
        ),
        figures_block(figs),
    )
