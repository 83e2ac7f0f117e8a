"""One stop mechanism (certify.base.deadline): every stage polls it, mid-stage; a time limit ends a
run naming the stage; loky tasks stop through the relayed flag; the CLI's ``--timeout``."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time

import joblib
import numpy as np
import pytest
from _stop_tasks import polling_task
from specs import deadline_spec

from certify.base.deadline import NEVER, Checkpoint, RemoteStop, relay
from certify.base.errors import CanceledError, SimulationError, TimedOutError
from certify.pipeline import STAGES, certify


def test_checkpoint_says_why_and_where() -> None:
    with pytest.raises(CanceledError) as e:
        Checkpoint(cancel=lambda: True).check("fit")
    assert e.value.stage == "fit" and "fit" in str(e.value)
    past = Checkpoint(expires=time.monotonic() - 1, limit_s=5.0)
    with pytest.raises(TimedOutError) as t:
        past.at("simulate")()
    assert (t.value.stage, t.value.limit_s) == ("simulate", 5.0)
    assert "simulate" in str(t.value) and "5 s" in str(t.value)
    assert isinstance(t.value, TimeoutError)
    # both survive pickling with their stage (joblib and Dask send them between processes)
    again = pickle.loads(pickle.dumps(t.value))
    assert (again.stage, again.limit_s, str(again)) == ("simulate", 5.0, str(t.value))
    assert pickle.loads(pickle.dumps(e.value)).stage == "fit"
    assert NEVER.poll("fit") is None and Checkpoint.within(None).poll("fit") is None
    Checkpoint.within(60).check("fit")  # not yet
    with pytest.raises(ValueError):
        Checkpoint.within(0)


@pytest.mark.parametrize("stage", ["fit", "sigma_bar", "montecarlo", "box_bound", "simulate"])
def test_every_stage_polls_inside_itself(stage) -> None:
    """Once a stage has begun, the third poll says stop: the run must end in that very
    stage — a stage that only polled at its start or end would end in the next one."""
    entered, polls = [], []

    def progress(name: str, done: int, total: int) -> None:
        if name == stage:
            entered.append(name)

    def cancel() -> bool:
        if entered:
            polls.append(1)
        return len(polls) >= 3

    with pytest.raises(CanceledError) as e:
        certify(
            deadline_spec("box" if stage == "box_bound" else "grid"),
            progress=progress,
            checkpoint=Checkpoint(cancel=cancel),
        )
    assert e.value.stage == stage


def test_a_time_limit_ends_the_run_naming_the_stage() -> None:
    limit = 0.5
    t0 = time.monotonic()
    with pytest.raises(TimedOutError) as e:
        certify(deadline_spec(montecarlo={"realizations": 400_000, "grid": [41, 41], "seed": 0}),
                checkpoint=Checkpoint.within(limit))  # fmt: skip
    late = time.monotonic() - t0 - limit
    assert e.value.stage in STAGES and e.value.limit_s == limit
    assert late < 2.0, f"TimedOutError came {late:.2f} s after the limit"


def test_relay_stops_tasks_in_other_processes_with_the_callers_reason() -> None:
    """Loky workers cannot call the caller's poll: the relay's flag stops them, and the block
    raises what the caller's poll raised (here the time limit), within a fraction of a second."""
    idle = RemoteStop(os.devnull + ".absent", "warm-up")
    joblib.Parallel(n_jobs=2)(joblib.delayed(polling_task)(idle, 0) for _ in range(2))  # warm
    cp = Checkpoint.within(1.0)
    t0 = time.monotonic()
    with pytest.raises(TimedOutError) as e, relay(cp.at("montecarlo"), "montecarlo") as remote:
        assert remote is not None and remote.origin == os.getpid()
        joblib.Parallel(n_jobs=2)(joblib.delayed(polling_task)(remote, 30) for _ in range(2))
    assert e.value.stage == "montecarlo"
    assert time.monotonic() - t0 < 1.0 + 1.5
    with relay(None, "x") as nothing:
        assert nothing is None


def test_a_horizon_beyond_the_step_budget_is_refused_before_integrating() -> None:
    from certify.control.funnel import Controller
    from certify.control.simulate import MAX_STEPS, simulate_many
    from certify.statement.spec import parse_spec

    res = certify(deadline_spec(montecarlo={"realizations": 500, "grid": [11, 11], "seed": 0,
                                   "domain": "grid"}))  # fmt: skip
    controller = Controller(res.controller.params, res.model)
    t0 = time.monotonic()
    with pytest.raises(SimulationError, match=r"funnel\.decay"):
        simulate_many(controller, lambda X: np.zeros_like(X), [[-2.5, -2.5]], 1e4 * MAX_STEPS)
    assert time.monotonic() - t0 < 1.0
    assert parse_spec(deadline_spec()).n == 2


def test_cli_run_timeout_exits_2_naming_the_stage(tmp_path) -> None:
    path = tmp_path / "spec.json"
    long_run = {"realizations": 2_000_000, "grid": [41, 41], "seed": 0}
    path.write_text(json.dumps(deadline_spec(montecarlo=long_run)))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env.update({"NO_COLOR": "1", "CERTIFY_DATA_DIR": str(tmp_path / "data")})
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "certify.cli", "run", str(path), "--out", str(tmp_path / "o"),
         "--timeout", "1.5"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "timed out in stage" in r.stderr and "--timeout" in r.stderr
    assert time.monotonic() - t0 < 60
    bad = subprocess.run(
        [sys.executable, "-m", "certify.cli", "run", str(path), "--timeout", "-1"],
        capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "positive number of seconds" in bad.stderr
