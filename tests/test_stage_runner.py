"""The pipeline's stage runner: progress, cancellation, timing and error mapping, once."""

from __future__ import annotations

import pytest

from certify.base.deadline import Checkpoint
from certify.base.errors import CanceledError, ModelError, StageError
from certify.pipeline import StageRunner


def test_a_stage_reports_times_and_records_where_it_ran() -> None:
    seen: list[tuple[str, int, int]] = []
    run = StageRunner(lambda *a: seen.append(a), Checkpoint())
    with run.stage("fit", 2) as st:
        st.used(3)
    with run.stage("montecarlo", None):  # reports its own progress
        run.report("montecarlo", 5, 10)
    assert seen == [("fit", 0, 2), ("montecarlo", 5, 10)]
    assert [s.stage for s in run.stages] == ["fit", "montecarlo"]
    assert run.stages[0].processes == 3 and run.stages[0].threads == 1
    assert set(run.timings) == {"fit", "montecarlo"} and min(run.timings.values()) >= 0


def test_errors_are_mapped_once() -> None:
    run = StageRunner(None, Checkpoint())
    with pytest.raises(StageError, match="sigma_bar") as e, run.stage("sigma_bar"):
        raise ZeroDivisionError("x")
    assert isinstance(e.value.__cause__, ZeroDivisionError)
    with pytest.raises(ModelError), run.stage("fit"):  # a named error passes as raised
        raise ModelError("bad model")
    assert run.stages == []  # a failed stage records no time


def test_the_callbacks_errors_pass_through_and_cancel_names_the_stage() -> None:
    class StopError(Exception):
        pass

    def progress(stage: str, done: int, total: int) -> None:
        if done:
            raise StopError

    run = StageRunner(progress, Checkpoint())
    with pytest.raises(StopError), run.stage("montecarlo", None):
        run.report("montecarlo", 1, 2)
    canceled = StageRunner(None, Checkpoint(lambda: True))
    with pytest.raises(CanceledError, match="controller"), canceled.stage("controller"):
        pass
