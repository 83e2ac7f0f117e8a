"""Run the Monte-Carlo batches on a Dask cluster through joblib's Dask backend.

``with dask_backend("tcp://scheduler:8786"): certify(spec)`` sends every batch of
:func:`certify.bounds.montecarlo.sample_sup_statistics` to the cluster unchanged: the sampler only
speaks joblib. The sampling payload (the correlation factors, the large arrays) is one object
passed to every task; joblib's Dask backend scatters an argument once per ``Parallel`` call
when Dask's ``sizeof`` says it is large, so we register the payload's real size through
:func:`certify.bounds.montecarlo.register_payload_size`; otherwise it would look like a 56-byte
object
and be pickled into every task. Streams are defined per fixed
chunk of realizations, so a cluster gives the same ``T`` as a local run; a task lost with a
killed worker is recomputed by the scheduler from the same seeds, and its rows are written
exactly once.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import Any

import joblib


def _register_payload_size() -> None:
    from dask.sizeof import sizeof

    from certify.bounds.montecarlo import register_payload_size

    register_payload_size(sizeof.register)


def backend_for(address: str | None) -> AbstractContextManager[Any]:
    """:func:`dask_backend` when a scheduler address is configured, else a no-op (local)."""
    return dask_backend(address) if address else nullcontext()


@contextmanager
def dask_backend(address: str | Any, *, timeout: float = 60.0) -> Iterator[Any]:
    """Context in which joblib (hence the Monte-Carlo engine) runs on the Dask cluster.

    ``address``: a scheduler address (``tcp://host:8786``) or an existing
    ``distributed.Client``. Yields the client.
    """
    from distributed import Client

    _register_payload_size()
    owned = not isinstance(address, Client)
    client = address if isinstance(address, Client) else Client(address, timeout=timeout)
    try:
        with joblib.parallel_config(backend="dask", wait_for_workers_timeout=timeout):
            yield client
    finally:
        if owned:
            client.close()
