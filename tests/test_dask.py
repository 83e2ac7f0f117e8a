"""Monte-Carlo on a real distributed.LocalCluster (loopback): same seed, same result."""

from __future__ import annotations

import itertools
import os
import re
import signal

import numpy as np
import pytest
from specs import fixed_hyperparameter_spec

from certify.bounds.montecarlo import sample_sup_statistics
from certify.daskrun import dask_backend
from certify.model.gp import Hyperparameters, fit_model
from certify.pipeline import certify

distributed = pytest.importorskip("distributed")

BOX = np.array([[-5.0, 5.0], [-5.0, 5.0]])


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
    ) as c:
        yield c


@pytest.fixture(scope="module")
def model(paper_data):
    X, Y = paper_data
    return fit_model(
        X, Y, 0.01, [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]
    )


def test_payload_is_sent_once_per_worker_not_per_task(cluster, model, monkeypatch):
    """The factor (the big arrays) is pickled once per worker (broadcast), never per task."""
    from certify.bounds.montecarlo import _Payload

    pickled = []
    original = _Payload.__reduce_ex__

    def counting(self, protocol):
        pickled.append(protocol)
        return original(self, protocol)

    monkeypatch.setattr(_Payload, "__reduce_ex__", counting)
    with (
        dask_backend(cluster.scheduler_address) as client,
        distributed.get_task_stream(client) as stream,
    ):
        sample_sup_statistics(model, BOX, (25, 25), 20_000, 5, batch_size=1024)
    tasks = [t for t in stream.data if "batch_of" in t["key"] or "_task" in t["key"]]
    assert len(tasks) >= 10  # many tasks ...
    assert 1 <= len(pickled) <= 2  # ... one payload per worker (2), or one shared copy


@pytest.fixture(scope="module")
def local(paper_data):
    """The certification of fixed_hyperparameter_spec in this process (no cluster), made once:
    the reference of both cluster runs below."""
    return certify(fixed_hyperparameter_spec(*paper_data))


def test_certification_on_cluster_equals_local(cluster, paper_data, local):
    spec = fixed_hyperparameter_spec(*paper_data)
    with dask_backend(cluster.scheduler_address) as client:
        worker_pids = set(client.run(os.getpid).values())
        with distributed.get_task_stream(client) as stream:
            remote = certify(spec)
    # the batches really ran on the cluster's worker processes, not in this one
    assert any("_task" in t["key"] or "batch_of" in t["key"] for t in stream.data), stream.data
    assert os.getpid() not in worker_pids and len(worker_pids) == 2
    np.testing.assert_array_equal(local.montecarlo.T, remote.montecarlo.T)
    a, b = local.predicate["probabilistic_bound"], remote.predicate["probabilistic_bound"]
    assert a["successes"] == b["successes"] and a["interval"] == b["interval"]
    assert remote.montecarlo.workers == 2


def test_killed_worker_loses_and_doubles_nothing(cluster, model):
    reference = sample_sup_statistics(model, BOX, (25, 25), 20_000, 5, n_jobs=1)
    with dask_backend(cluster.scheduler_address) as client:
        victim = sorted(client.run(os.getpid).values())[0]  # a worker process's pid
        killed = []

        def progress(done: int, total: int) -> None:
            if 0 < done < total and not killed:
                killed.append(victim)
                os.kill(victim, signal.SIGKILL)  # the nanny restarts it; its tasks are lost

        seen = []
        result = sample_sup_statistics(
            model,
            BOX,
            (25, 25),
            20_000,
            5,
            batch_size=1024,
            progress=lambda d, t: (seen.append(d), progress(d, t)),
        )
    assert killed, "the worker was never killed: the test did not exercise anything"
    assert result.workers == 2  # it ran on the cluster, not in-process
    assert result.T.shape == reference.T.shape
    assert seen[-1] == 20_000 and all(a < b for a, b in itertools.pairwise(seen))
    np.testing.assert_array_equal(result.T, reference.T)


def test_cli_run_with_dask_flag_equals_local(cluster, paper_data, local, tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    spec = fixed_hyperparameter_spec(*paper_data)
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env["CERTIFY_DATA_DIR"] = str(tmp_path / "data")
    exe = str(Path(sys.executable).parent / "certify")
    args = [exe, "run", str(tmp_path / "spec.json"), "--out", str(tmp_path / "o")]
    r = subprocess.run([*args, "--dask", cluster.scheduler_address], capture_output=True,
                       text=True, env=env, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    remote = json.loads((tmp_path / "o" / "statement.json").read_text())["predicate"]
    for k in ("successes", "interval", "per_dimension", "scenario_beta"):
        assert remote["probabilistic_bound"][k] == local.predicate["probabilistic_bound"][k], k
    assert remote["probabilistic_bound"]["sampler"]["workers"] == 2  # it ran on the cluster


def test_a_decided_sequential_run_stops_its_outstanding_batches(cluster, model):
    """The stop hook ends the run after its first chunk: the cluster computes a few of the 80
    batches (those already dispatched), not all of them, and keeps nothing processing."""
    import time

    calls = []

    def stop(rows):
        calls.append(len(rows))
        return True  # decided after the first chunk

    with dask_backend(cluster.scheduler_address) as client:
        with distributed.get_task_stream(client) as ts:
            run = sample_sup_statistics(
                model, BOX, (25, 25), 80 * 128, 5, batch_size=128, stop=stop
            )
        deadline = time.monotonic() + 10
        while any(client.processing().values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(client.processing().values())
    assert calls == [128] and run.realizations == 128 and run.workers == 2
    # joblib groups calls into batches named batch_of__task_<calls>_calls-<hash>
    keys = [str(t.get("key", "")) for t in ts.data]
    computed = sum(int(m.group(1)) for k in keys if (m := re.match(r"batch_of__task_(\d+)_", k)))
    # joblib keeps a few batches dispatched ahead; how many ran before the stop reached the
    # scheduler depends on the machine's load (11 seen with both cores busy): without the stop
    # all 80 would run, so half of them is the bound that still tells the two apart
    assert 1 <= computed <= 40, keys
    reference = sample_sup_statistics(model, BOX, (25, 25), 128, 5, n_jobs=1)
    np.testing.assert_array_equal(run.T, reference.T)
