"""A task for loky workers that imports next to nothing (so a worker starts at once)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path


def polling_task(stop: Callable[[], None], seconds: float) -> str:
    """Poll ``stop`` every 10 ms for ``seconds`` seconds."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        stop()
        time.sleep(0.01)
    return "finished"


def stuck_or_quick(spec, *, signer, progress, cancel, limits, **_):  # type: ignore[no-untyped-def]
    """A pipeline for service tests: ``montecarlo.seed`` 1 hangs and never polls (a stuck
    run), 3 sleeps 4 s without polling, 5 hangs (polling cancel) on its first run only (the
    file named by CERTIFY_TEST_ONCE marks that it ran), any other seed returns a small signed
    statement."""
    from types import SimpleNamespace

    from certify.statement import attest
    from certify.statement.spec import parse_spec

    problem = parse_spec(spec, limits)
    progress("fit", 0, problem.n)
    if problem.montecarlo.seed == 1:
        while True:
            time.sleep(3600)  # deaf to cancel, delete and the time limit
    if problem.montecarlo.seed == 5:
        marker = Path(os.environ["CERTIFY_TEST_ONCE"])
        if not marker.exists():
            marker.write_text("ran")
            while not cancel():
                time.sleep(0.05)
    if problem.montecarlo.seed == 3:
        time.sleep(4.0)  # deaf for a while, then done (its result must be fenced out)
    statement = attest.build_statement(
        data=problem.data.source, spec=problem.spec, predicate={"quick": True}
    )
    envelope = attest.sign_statement(statement, signer)
    return SimpleNamespace(statement=statement, envelope=envelope, timings={})
