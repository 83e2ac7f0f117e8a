"""Monte-Carlo engine for the probabilistic bound (docs/method.md §3, Proposition 1).

Under the GP posterior, ``g_i(x) = (f_i(x) − μ_i(x)) / σ_i(x)`` is a centred Gaussian field with
unit variance whose correlation ``R_i = D^{-1/2} C_i D^{-1/2}`` (``C_i`` the posterior
covariance on the grid, ``D = diag C_i``) does not depend on the data values y. The event
E(β) holds for a realization iff ``T_i = max_x |g_i(x)| ≤ β_i`` for every output i, so the
engine stores ``T`` per realization and output; ``certify.bounds.stats`` turns T into certified
statements for any β, for a target probability, and for the scenario β.

The correlation of each g_i on the grid is factored once (``certify.bounds.correlation``,
columns from ``certify.bounds.covariance``) as ``R ≈ F Fᵀ`` with residual variances
``d_j = 1 − Σ_k F_jk² ≤ τ``; this module draws the realizations.

Residual. Each realization is ``g = F z + sqrt(d) ∘ e`` with z, e standard normal: the residual
field (covariance ``E = R − F Fᵀ``) is replaced by an independent per-point term of the same
variance, so every marginal is exactly N(0, 1) (up to the rounding of the product), and each
correlation changes by ``|E_ij| ≤ sqrt(d_i d_j) ≤ τ``. This is NOT guaranteed conservative:
by Slepian's lemma, lowering correlations raises the maximum only where every residual
correlation ``E_ij`` is ≥ 0, and E has negative entries in general. The change of T is
bounded by the sup of two fields of standard deviation ≤ sqrt(τ) (the true and the replaced
residual), about 5·sqrt(τ) on 10⁴ points: 5·10⁻⁴ at the default τ = 10⁻⁸.

Sampling the residual exactly without M normals per realization: with a cut c, the points
with ``|e_j| > c`` form an i.i.d. Bernoulli(2Φ(−c)) set. Their number is drawn first; for the
(rare) realizations where it is positive, all M residual terms are drawn. Otherwise every
``e_j ∈ [−c, c]``, so only points with ``|a_j| ≥ max|a| − 2 c max_j sqrt(d_j)`` can attain
the maximum (``a = F z``); their ``e_j`` are drawn from N(0,1) truncated to [−c, c]. Because e
is symmetric, ``|a_j|`` may replace ``a_j``. The law of T is exactly the one of
``max_j |a_j + sqrt(d_j) e_j|``.

Reproducibility. Realizations are cut into fixed chunks of ``CHUNK`` with independent streams
``SeedSequence(seed).spawn(n_chunks)``; each chunk is one GEMM of a fixed shape computed with
one BLAS thread. T is therefore bit-identical for any number of workers and any batch size
(on the same BLAS build and CPU). Parallelism is across chunks with ``joblib.Parallel``,
honouring an outer ``joblib.parallel_config`` (loky locally, Dask on a cluster).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import joblib
import numpy as np
import scipy.special
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_info, threadpool_limits

from certify.base.deadline import Poll, relay
from certify.base.errors import ArgumentError, CanceledError, ModelError
from certify.bounds.correlation import (
    DEFAULT_TOLERANCE,
    CorrelationFactor,
    FactorInfo,
    dense_correlation,
    dense_factor,
    factor_correlation,
)
from certify.model.gp import GPModel
from certify.model.grid import grid_points

Array = NDArray[np.float64]

#: Realizations per random stream and per GEMM. Part of the definition of the result: the same
#: seed gives the same T only with the same CHUNK.
CHUNK = 128
#: |e_j| > TAIL_CUT happens with probability 2Φ(−6) ≈ 2·10⁻⁹ per point (exact rare path).
TAIL_CUT = 6.0
#: Points per (interleaved) tile whose maxima locate the candidates of the residual step.
TILE = 16
#: Below this many flops in the products, n_jobs=None runs in-process (starting workers would
#: cost more than the sampling itself); T does not depend on it.
SMALL_WORK_FLOPS = 3e10
#: Chunks per task cap (granularity of progress and cancellation).
MAX_CHUNKS_PER_TASK = 64


ProgressFn = Callable[[int, int], None]
CancelFn = Callable[[], bool]
#: stop(T_chunk): called with the rows of each chunk in order; True stops after that chunk.
StopFn = Callable[[NDArray[np.float64]], bool]


# --------------------------------------------------------------------------------------------
# sampling kernel


@dataclass(frozen=True, eq=False)
class _Payload:
    """What every task needs: numpy arrays only, so joblib memory-maps them for loky workers."""

    Ft: tuple[np.ndarray, ...]  # (r_i, M) in the product dtype, C-contiguous
    s: tuple[Array, ...]  # residual standard deviations (M,)
    smax: tuple[float, ...]
    cut: float
    points: int  # real grid points; Ft and s are zero-padded to a multiple of TILE


def register_payload_size(register: Callable[[type], Callable[..., Any]]) -> None:
    """Public hook for schedulers that size task arguments (Dask's ``sizeof.register``).

    Every sampling task gets the same payload; a scheduler that sees its real size (the factor
    arrays) sends it to each worker once instead of pickling it into every task.
    """

    @register(_Payload)
    def _payload_nbytes(p: _Payload) -> int:
        return int(sum(a.nbytes for a in p.Ft) + sum(a.nbytes for a in p.s))


def _payload(factors: Sequence[CorrelationFactor], dtype: str) -> _Payload:
    M = len(factors[0].residual)
    Mp = -(-M // TILE) * TILE
    Ft, s = [], []
    for f in factors:
        Fp = np.zeros((f.rank, Mp), dtype=dtype)
        Fp[:, :M] = f.F.T
        sp = np.zeros(Mp)
        sp[:M] = np.sqrt(f.residual)
        Ft.append(Fp)
        s.append(sp)
    return _Payload(
        Ft=tuple(Ft),
        s=tuple(s),
        smax=tuple(float(v.max(initial=0.0)) for v in s),
        cut=TAIL_CUT,
        points=M,
    )


def _truncated_normal(rng: np.random.Generator, size: int, cut: float) -> Array:
    """N(0,1) conditioned on |e| ≤ cut (rejection; acceptance 1 − 2Φ(−cut))."""
    e = rng.standard_normal(size)
    bad = np.flatnonzero(np.abs(e) > cut)
    while bad.size:
        e[bad] = rng.standard_normal(bad.size)
        bad = bad[np.abs(e[bad]) > cut]
    return e


def _tail_normal(rng: np.random.Generator, size: int, cut: float) -> Array:
    """N(0,1) conditioned on |e| > cut (inverse CDF of the tail; random sign)."""
    q = (1.0 - rng.random(size)) * scipy.special.ndtr(-cut)  # ∈ (0, Φ(−cut)]
    sign = 2.0 * rng.integers(0, 2, size) - 1.0
    return -sign * scipy.special.ndtri(q)


def sup_abs_with_residual(
    A: np.ndarray,
    s: Array,
    smax: float,
    rng: np.random.Generator,
    cut: float = TAIL_CUT,
    points: int | None = None,
) -> Array:
    """``max_j |A_rj + s_j e_rj|`` per row r, e i.i.d. N(0,1), drawn exactly (module docstring).

    ``A`` (b, M') is overwritten with ``|A|``; M' must be a multiple of ``TILE`` (pad with
    zero columns and ``s_j = 0``). ``points`` is the number of real grid points (the first
    columns; default all). Returns float64 (b,).
    """
    b, Mp = A.shape
    M = Mp if points is None else int(points)
    np.abs(A, out=A)
    # interleaved tiles: tile t holds the columns t, t + n_t, t + 2 n_t, ... (TILE of them);
    # reducing over the middle axis is one fast pass over A
    n_t = Mp // TILE
    A3 = A.reshape(b, TILE, n_t)
    tile_max = A3.max(axis=1)  # (b, n_t)
    m = tile_max.max(axis=1).astype(np.float64)
    if smax == 0.0:
        return m
    K = rng.binomial(M, math.erfc(cut / math.sqrt(2.0)), size=int(b))  # points with |e_j| > cut
    # only points with |a_j| ≥ max|a| − 2 c smax can attain the max when every |e_j| ≤ c;
    # the margin covers the rounding of the threshold to A's dtype (extra candidates are harmless)
    thr = (m - 2.0 * cut * smax - 1e-6 * (1.0 + m)).astype(A.dtype)
    rows, tiles = np.nonzero(tile_max >= thr[:, None])
    k, q = np.nonzero(A3[rows, :, tiles] >= thr[rows][:, None])  # (candidate tiles, TILE)
    rows, cols = rows[k], q * n_t + tiles[k]
    e = _truncated_normal(rng, rows.size, cut)
    T = np.zeros(b)
    np.maximum.at(T, rows, np.abs(A[rows, cols].astype(np.float64) + s[cols] * e))
    for r in np.flatnonzero(K):  # rare: some |e_j| > cut in this realization; draw all M
        e = _truncated_normal(rng, M, cut)
        J = rng.choice(M, size=int(K[r]), replace=False)
        e[J] = _tail_normal(rng, J.size, cut)
        T[r] = np.max(np.abs(A[r, :M].astype(np.float64) + s[:M] * e))
    return T


def _chunk(
    payload: _Payload,
    size: int,
    seed: np.random.SeedSequence,
    dtype: str,
    buffers: list[np.ndarray] | None = None,
) -> Array:
    """T (size, n) of one chunk: one stream, outputs in order, one GEMM each."""
    rng = np.random.default_rng(seed)
    out = np.empty((size, len(payload.Ft)))
    for i, (Ft, s, smax) in enumerate(zip(payload.Ft, payload.s, payload.smax, strict=True)):
        Z = rng.standard_normal((size, Ft.shape[0])).astype(dtype, copy=False)
        A = np.empty((size, Ft.shape[1]), dtype) if buffers is None else buffers[i][:size]
        np.matmul(Z, Ft, out=A)  # (size, M'): row r is a = F z_r
        out[:, i] = sup_abs_with_residual(A, s, smax, rng, payload.cut, payload.points)
    return out


def _pin_one_blas_thread() -> None:
    """Limit BLAS to one thread in this process, without restoring it afterwards.

    The limit is process-wide. A context manager would restore the previous value when one
    task ends while another task of a thread-based worker (threading backend, a Dask worker
    with several threads) is still multiplying, whose GEMMs would then change their summation
    order. Worker processes keep one BLAS thread; in the calling process the caller's limit
    (see ``sample_sup_statistics``) is already 1 and restored by the caller.
    """
    if any(i["num_threads"] != 1 for i in threadpool_info() if i["user_api"] == "blas"):
        threadpool_limits(limits=1, user_api="blas")


def _task(
    payload: _Payload,
    sizes: list[int],
    seeds: list[np.random.SeedSequence],
    dtype: str,
    check: Poll | None = None,
) -> Array:
    _pin_one_blas_thread()  # fixed summation order: bitwise-reproducible T
    buffers = [np.empty((max(sizes), Ft.shape[1]), dtype) for Ft in payload.Ft]  # reused
    blocks = []
    for n, ss in zip(sizes, seeds, strict=True):
        if check is not None:  # a task holds up to MAX_CHUNKS_PER_TASK chunks: poll each
            check()
        blocks.append(_chunk(payload, n, ss, dtype, buffers))
    return np.concatenate(blocks)


# --------------------------------------------------------------------------------------------
# public API


@dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """Per-realization sup statistics ``T[r, i] = max_grid |g_i|`` and how they were made."""

    T: Array
    grid: tuple[int, ...]
    realizations: int
    seed: int
    dtype: str
    factors: tuple[FactorInfo, ...]
    elapsed: float
    flops: float
    factor_seconds: float = 0.0
    sampling_seconds: float = 0.0
    workers: int = 1
    chunk: int = CHUNK
    #: with a ``stop`` hook: the realizations asked for (the cap); ``realizations`` were drawn
    requested: int | None = None

    @property
    def sampling_gflops(self) -> float:
        """Achieved rate of the sampling products (GFLOP/s over the sampling phase)."""
        return self.flops / self.sampling_seconds / 1e9 if self.sampling_seconds > 0 else 0.0


STREAMS_NOTE = (
    "numpy.random.SeedSequence(seed).spawn(ceil(S/chunk)), PCG64, one per chunk of realizations"
)

RESIDUAL_NOTE = (
    "The correlation of g_i on the grid is factored as F F^T to a residual variance <= "
    "tolerance at every point; the residual is drawn as an independent N(0, d_j) term per "
    "point, so every marginal of g_i is exactly N(0, 1). Each correlation differs from the exact "
    "one by at most the tolerance. This substitution is not guaranteed to be conservative "
    "(Slepian's comparison would need every residual correlation to be >= 0); its effect on "
    "max|g_i| is bounded by the maximum of two fields of standard deviation <= sqrt(tolerance)."
)


def _broadcast(payload: _Payload) -> contextlib.AbstractContextManager[object]:
    """On a Dask backend, send the payload to every worker once, before the tasks.

    joblib's Dask backend would otherwise scatter it lazily to *one* worker (see
    ``certify.daskrun``); a replica on every worker means a killed worker loses no input, so
    the scheduler can re-run its tasks elsewhere. Elsewhere a no-op.
    """
    backend, _ = joblib.parallel.get_active_backend()
    if type(backend).__name__ != "DaskDistributedBackend":
        return contextlib.nullcontext()
    return joblib.parallel_config(backend="dask", scatter=[payload])


def _outer_config() -> tuple[bool, int | None]:
    """(an enclosing ``joblib.parallel_config`` names a backend, the n_jobs it sets or None)."""
    _, n_jobs = joblib.parallel.get_active_backend()
    try:  # joblib keeps the active configuration in a thread-local
        default = joblib.parallel.default_parallel_config
        config = getattr(joblib.parallel._backend, "config", default)
        named = config["backend"] is not default["backend"]
    except (AttributeError, KeyError, TypeError):
        named = n_jobs is not None
    return named, n_jobs


def _resolve_workers(n_jobs: int | None, flops: float) -> tuple[int, int]:
    """(n_jobs to pass to joblib, effective number of workers).

    ``None`` means: what an enclosing ``joblib.parallel_config`` says; without one, all cores
    — or one in-process worker for work below ``SMALL_WORK_FLOPS``, where starting worker
    processes costs more than the sampling (threads do not help: the long-double and small
    numpy steps hold the GIL). T does not depend on this choice.
    """
    if n_jobs is None:
        named, configured = _outer_config()
        if configured is not None:
            n_jobs = configured
        else:
            n_jobs = -1 if named or flops >= SMALL_WORK_FLOPS else 1
    return n_jobs, max(1, int(joblib.effective_n_jobs(n_jobs)))


def _validate(model: GPModel, realizations: int, seed: int, dtype: str) -> None:
    if isinstance(realizations, bool) or not isinstance(realizations, (int, np.integer)):
        raise ArgumentError("realizations: must be an integer")
    if realizations < 1:
        raise ArgumentError("realizations: must be a positive integer")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ArgumentError("seed: must be a non-negative integer")
    if dtype not in ("float32", "float64"):
        raise ValueError("dtype must be 'float32' or 'float64'")
    if model.n < 1:
        raise ModelError("the model has no outputs")


def sample_sup_statistics(
    model: GPModel,
    state_box: ArrayLike,
    grid: Sequence[int],
    realizations: int,
    seed: int,
    *,
    n_jobs: int | None = None,
    batch_size: int | None = None,
    dtype: str = "float32",
    tolerance: float = DEFAULT_TOLERANCE,
    max_rank: int | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelFn | None = None,
    stop: StopFn | None = None,
    check: Poll | None = None,
) -> MonteCarloResult:
    """Draw ``realizations`` realizations of every ``g_i`` on the grid and keep ``max |g_i|``.

    ``n_jobs``: joblib workers (None: the active ``parallel_config``, else all cores).
    ``batch_size``: realizations per task, rounded up to a multiple of ``CHUNK``; it changes
    only scheduling, never T. ``dtype``: precision of the GEMM (recorded). ``progress(done,
    total)`` is called after every task; ``cancel()`` is polled between tasks and a True
    answer raises :class:`CanceledError`. ``stop(T_chunk)`` (sequential sampling) sees the
    rows of every chunk in order; when it answers True the sampling ends after that chunk,
    outstanding tasks are aborted, and ``T`` is that prefix of the fixed-size run with the
    same seed (``realizations`` then counts the rows drawn, ``requested`` the cap).
    ``check`` (a stop poll, certify.base.deadline) runs in every factor column and before every
    chunk, in the tasks too (through :func:`certify.base.deadline.relay`); it raises to stop.
    """
    _validate(model, realizations, seed, dtype)
    S = int(realizations)
    t0 = time.perf_counter()
    check = _with_cancel(check, cancel)
    poll = check or (lambda: None)

    poll()
    P = grid_points(state_box, grid)
    factors = []
    with threadpool_limits(limits=1, user_api="blas"):  # the factor must not depend on threads
        for i, post in enumerate(model.outputs):
            factors.append(factor_correlation(post, P, tolerance, max_rank, output=i, check=check))
            poll()
    t1 = time.perf_counter()
    payload = _payload(factors, dtype)
    infos = tuple(dataclasses.replace(f.info, dtype=dtype) for f in factors)
    flops = float(sum(2.0 * len(P) * f.rank * S for f in factors))
    plan = _plan(S, seed, flops, n_jobs, batch_size, sequential=stop is not None)
    T, done = _draw(payload, plan, dtype, model.n, progress, stop, check)
    t2 = time.perf_counter()
    if stop is not None:
        flops *= done / S
    T.setflags(write=False)
    return MonteCarloResult(
        T=T,
        grid=tuple(int(g) for g in grid),
        realizations=done,
        seed=int(seed),
        dtype=dtype,
        factors=infos,
        elapsed=t2 - t0,
        flops=flops,
        factor_seconds=t1 - t0,
        sampling_seconds=t2 - t1,
        workers=plan.workers,
        requested=None if stop is None else S,
    )


@dataclass(frozen=True, eq=False)
class _Plan:
    """The chunks of a run (their sizes and streams) and how they are cut into tasks."""

    realizations: int
    sizes: list[int]
    seeds: list[np.random.SeedSequence]
    bounds: list[tuple[int, int]]  # chunk ranges [a, b) of the tasks
    jobs: int  # n_jobs for joblib
    workers: int


def _plan(
    S: int, seed: int, flops: float, n_jobs: int | None, batch_size: int | None, sequential: bool
) -> _Plan:
    """Chunks of CHUNK realizations with one stream each, ``per_task`` chunks per task (a ramp
    for a sequential run without a batch size)."""
    n_chunks = -(-S // CHUNK)
    sizes = [CHUNK] * (n_chunks - 1) + [S - CHUNK * (n_chunks - 1)]
    seeds = np.random.SeedSequence(int(seed)).spawn(n_chunks)
    jobs, workers = _resolve_workers(n_jobs, flops)
    if batch_size is None:
        per_task = max(1, min(MAX_CHUNKS_PER_TASK, -(-n_chunks // (4 * workers))))
    else:
        if batch_size < 1:
            raise ValueError("batch_size must be positive")
        per_task = -(-int(batch_size) // CHUNK)
    bounds = _task_bounds(n_chunks, per_task, ramp=sequential and batch_size is None)
    return _Plan(S, sizes, seeds, bounds, jobs, workers)


def _draw(
    payload: _Payload,
    plan: _Plan,
    dtype: str,
    outputs: int,
    progress: ProgressFn | None,
    stop: StopFn | None,
    check: Poll | None,
) -> tuple[Array, int]:
    """Run the tasks of ``plan`` (in order) and collect T, (S, outputs) or with ``stop`` the
    prefix drawn until it said stop; and the number of realizations drawn."""
    S = plan.realizations
    poll = check or (lambda: None)
    # sequential runs usually stop long before S: their rows are kept per chunk, not preallocated
    T = np.empty((S if stop is None else 0, outputs))
    drawn: list[Array] = []
    done, stopped = 0, False
    if progress is not None:
        progress(0, S)
    with (
        threadpool_limits(limits=1, user_api="blas"),
        _broadcast(payload),
        relay(check, "montecarlo") as remote,
    ):
        # (BLAS limit: tasks may run in this process, too)
        results = joblib.Parallel(n_jobs=plan.jobs, return_as="generator")(
            joblib.delayed(_task)(payload, plan.sizes[a:b], plan.seeds[a:b], dtype, remote)
            for a, b in plan.bounds
        )
        try:
            for block in results:
                if stop is None:
                    T[done : done + len(block)] = block
                    done += len(block)
                else:
                    done, stopped = _feed_chunks(drawn, done, block, stop)
                if progress is not None:
                    progress(done, S)
                if stopped:
                    break
                if done < S:
                    poll()
        finally:
            with warnings.catch_warnings():  # joblib warns that the aborted tasks were unused
                warnings.simplefilter("ignore", UserWarning)
                results.close()  # aborts outstanding tasks (loky: kills them; Dask: releases)
    if stop is not None:
        T = np.concatenate(drawn) if drawn else np.empty((0, outputs))
    return T, done


def _with_cancel(check: Poll | None, cancel: CancelFn | None) -> Poll | None:
    """The older ``cancel()`` hook (True = stop) as a poll, combined with ``check``."""
    if cancel is None:
        return check

    def both() -> None:
        if cancel():
            raise CanceledError("Monte-Carlo sampling was canceled", "montecarlo")
        if check is not None:
            check()

    return both


def _task_bounds(n_chunks: int, per_task: int, ramp: bool) -> list[tuple[int, int]]:
    """Chunk ranges ``[a, b)`` of the tasks. ``ramp``: sizes 1, 1, 2, 2, 4, 4, … up to
    ``per_task`` chunks, so a sequential run that decides early has little work in flight."""
    bounds, a, size = [], 0, 1 if ramp else per_task
    while a < n_chunks:
        for _ in range(2 if ramp and size < per_task else 1):
            if a < n_chunks:
                bounds.append((a, min(a + size, n_chunks)))
                a = bounds[-1][1]
        size = min(per_task, 2 * size)
    return bounds


def _feed_chunks(drawn: list[Array], done: int, block: Array, stop: StopFn) -> tuple[int, bool]:
    """Append ``block`` to ``drawn`` one chunk at a time, asking ``stop`` after each; (done, stop).

    Blocks start and end on chunk boundaries, so the chunks seen here, and hence the stopping
    point, do not depend on the task sizes or the number of workers.
    """
    for a in range(0, len(block), CHUNK):
        rows = block[a : a + CHUNK]
        drawn.append(rows)
        done += len(rows)
        if stop(rows):
            return done, True
    return done, False


# --------------------------------------------------------------------------------------------
# dense exact reference (small grids, tests)


def sample_sup_statistics_dense(
    model: GPModel,
    state_box: ArrayLike,
    grid: Sequence[int],
    realizations: int,
    seed: int,
    *,
    batch: int = 1024,
) -> Array:
    """Reference sampler: the exact dense square root of each R_i, no truncation. (S, n)."""
    P = grid_points(state_box, grid)
    rng = np.random.default_rng(seed)
    T = np.empty((int(realizations), model.n))
    for i, post in enumerate(model.outputs):
        L = dense_factor(dense_correlation(post, P))
        for a in range(0, len(T), batch):
            b = min(a + batch, len(T))
            T[a:b, i] = np.abs(rng.standard_normal((b - a, L.shape[1])) @ L.T).max(axis=1)
    return T
