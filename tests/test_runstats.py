"""Per-stage times, processes and threads of a run (certify.base.runstats), printed by `certify
run`."""

from __future__ import annotations

import json

import pytest
from specs import paper_spec

from certify import cli
from certify.base.runstats import StageRun, stage_lines, stages_json
from certify.pipeline import RunOptions, certify


def tiny_spec() -> dict:
    return paper_spec(
        30, 3, restarts=0, beta=3.0, realizations=500, grid=11, mc_seed=1, domain="grid", starts=1
    )


def test_lines_name_every_stage_its_processes_and_threads() -> None:
    stages = [StageRun("fit", 1.5, 1.25, 1, 2), StageRun("montecarlo", 3.0, 0.5, 2, 1)]
    lines = stage_lines(stages)
    assert "fit" in lines[1] and "1.50 s" in lines[1] and "1 x 2" in lines[1]
    assert "montecarlo" in lines[2] and "2 x 1" in lines[2]
    assert lines[-1].split()[:2] == ["total", "4.50"]
    assert stages_json(stages)[1] == {
        "stage": "montecarlo",
        "seconds": 3.0,
        "cpu_seconds": 0.5,
        "processes": 2,
        "threads": 1,
    }
    assert stage_lines([]) == []


def test_the_run_records_every_timed_stage() -> None:
    r = certify(tiny_spec(), options=RunOptions(n_jobs=1))
    assert [s.stage for s in r.stages] == list(r.timings)
    assert all(s.seconds == r.timings[s.stage] and s.seconds >= 0 for s in r.stages)
    assert all(s.processes >= 1 and s.threads >= 1 for s in r.stages)
    assert "stages" not in json.dumps(r.statement)  # a view of the run, never signed


def test_certify_run_prints_the_stage_times(
    tmp_path: pytest.TempPathFactory,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("CERTIFY_DATA_DIR", str(tmp_path))  # the dev key lives there
    spec = tmp_path / "spec.json"  # type: ignore[operator]
    spec.write_text(json.dumps(tiny_spec()))
    out = tmp_path / "out"  # type: ignore[operator]
    assert cli.main(["run", str(spec), "--out", str(out), "--jobs", "1"]) == 0
    text = capsys.readouterr().out
    assert "stage times" in text
    for stage in ("fit", "sigma_bar", "montecarlo", "simulate", "total"):
        assert any(line.strip().startswith(stage) for line in text.splitlines()), stage
    assert cli.main(["run", str(spec), "--out", str(out), "--jobs", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [s["stage"] for s in doc["stages"]][:2] == ["validate", "fit"]
