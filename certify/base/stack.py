"""The numerical stack this process computes with: what a certificate names under ``software``.

A number of the certificate depends on more than the spec: the BLAS kernel (OpenBLAS picks one
per CPU, ``OPENBLAS_CORETYPE`` overrides it), the thread counts, numpy, scipy and Python. This
module collects them once, as one immutable :class:`NumericalStack`, from
``threadpoolctl.threadpool_info()`` (the loaded BLAS/LAPACK libraries with their version,
kernel ``architecture`` and ``num_threads``), ``/proc/cpuinfo`` and the lock file the install
came from (``requirements.lock``: its SHA-256, or ``"unlocked"``).

It imports nothing of the library: :mod:`certify.statement.attest` writes it into every statement
and
:mod:`certify.replay` compares two of them.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

__all__ = [
    "LOCK_ENV",
    "LOCK_FILE",
    "UNLOCKED",
    "BlasLibrary",
    "NumericalStack",
    "collect",
    "cpu_model",
    "lock_digest",
    "stack_differences",
    "summary",
]

#: The lock's file name, looked for next to the package (the repository's root).
LOCK_FILE = "requirements.lock"
#: An environment variable naming the lock file explicitly (e.g. an install outside the tree).
LOCK_ENV = "CERTIFY_LOCK_FILE"
#: ``lock`` when no lock file is found: the install's versions were not pinned by us.
UNLOCKED = "unlocked"
#: Environment variables that choose threads or kernels; recorded when set.
THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "OPENBLAS_CORETYPE",
    "MKL_ENABLE_INSTRUCTIONS",
)


@dataclass(frozen=True)
class BlasLibrary:
    """One BLAS/LAPACK (or OpenMP) library loaded in this process (threadpoolctl's view)."""

    user_api: str  # "blas" | "openmp"
    internal_api: str  # "openblas" | "mkl" | "blis" | "flexiblas" | "openmp"
    version: str | None
    kernel: str | None  # OpenBLAS/BLIS `architecture` (the core type in use); None for MKL
    threading_layer: str | None
    num_threads: int
    prefix: str  # threadpoolctl's name of the library (e.g. libscipy_openblas)
    filename: str  # the shared object's file name (numpy's and scipy's differ)

    def to_json(self) -> dict[str, Any]:
        return {
            "user_api": self.user_api,
            "internal_api": self.internal_api,
            "version": self.version,
            "kernel": self.kernel,
            "threading_layer": self.threading_layer,
            "num_threads": self.num_threads,
            "prefix": self.prefix,
            "filename": self.filename,
        }


@dataclass(frozen=True)
class NumericalStack:
    """Everything below the library that can move a number (``software``'s added fields)."""

    python: str
    implementation: str
    numpy: str
    scipy: str
    blas: tuple[BlasLibrary, ...]
    #: the threads each user API would use now (``blas``, ``openmp``), and the machine's CPUs
    threads: Mapping[str, int]
    #: the environment variables of THREAD_ENV that are set
    environment: Mapping[str, str]
    cpu: str
    machine: str
    platform: str
    #: SHA-256 of the lock file the install came from, as ``sha256:<hex>``; or "unlocked"
    lock: str

    def to_json(self) -> dict[str, Any]:
        """The fields as the certificate's ``software`` carries them (beside name, version)."""
        return {
            "python": self.python,
            "implementation": self.implementation,
            "numpy": self.numpy,
            "scipy": self.scipy,
            "blas": [b.to_json() for b in self.blas],
            "threads": dict(self.threads),
            "environment": dict(self.environment),
            "cpu": self.cpu,
            "machine": self.machine,
            "platform": self.platform,
            "lock": self.lock,
        }


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's ``model name`` from /proc/cpuinfo (Linux); else what ``platform`` knows."""
    try:
        with cpuinfo.open(encoding="utf-8", errors="replace") as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip() in ("model name", "Model", "cpu model"):
                    return " ".join(value.split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _lock_candidates() -> list[Path]:
    named = os.environ.get(LOCK_ENV)
    if named:
        return [Path(named)]
    package = Path(__file__).resolve().parent.parent  # certify/, above certify/base/
    return [package.parent / LOCK_FILE, package / LOCK_FILE]


def lock_digest() -> str:
    """``sha256:<hex>`` of the lock file (CERTIFY_LOCK_FILE, else ``requirements.lock``
    beside the package: the repository root of an editable or container install), or
    ``"unlocked"`` when there is none."""
    for path in _lock_candidates():
        try:
            data = path.read_bytes()
        except OSError:
            continue
        return "sha256:" + hashlib.sha256(data).hexdigest()
    return UNLOCKED


def _libraries() -> tuple[BlasLibrary, ...]:
    import scipy.linalg  # noqa: F401  (loads scipy's own BLAS/LAPACK, if it ships one)
    from threadpoolctl import threadpool_info

    out = []
    for info in threadpool_info():
        out.append(
            BlasLibrary(
                user_api=str(info.get("user_api")),
                internal_api=str(info.get("internal_api")),
                version=None if info.get("version") is None else str(info["version"]),
                kernel=None if info.get("architecture") is None else str(info["architecture"]),
                threading_layer=(
                    None if info.get("threading_layer") is None else str(info["threading_layer"])
                ),
                num_threads=int(info.get("num_threads") or 0),
                prefix=str(info.get("prefix")),
                filename=Path(str(info.get("filepath") or "")).name,
            )
        )
    return tuple(
        sorted(out, key=lambda b: (b.user_api, b.internal_api, b.filename, str(b.version)))
    )


@lru_cache(maxsize=1)
def _static() -> tuple[str, str, str, str, str, str, str]:
    import numpy
    import scipy

    return (
        platform.python_version(),
        sys.implementation.name,
        numpy.__version__,
        scipy.__version__,
        cpu_model(),
        platform.machine(),
        platform.platform(),
    )


def collect() -> NumericalStack:
    """The stack of this process now (thread counts are read live: a ``threadpool_limits``
    block in force shows)."""
    python, impl, np_version, sp_version, cpu, machine, plat = _static()
    libs = _libraries()
    threads: dict[str, int] = {"cpus": os.cpu_count() or 1}
    for b in libs:
        threads[b.user_api] = max(threads.get(b.user_api, 0), b.num_threads)
    env = {k: os.environ[k] for k in THREAD_ENV if k in os.environ}
    return NumericalStack(
        python=python,
        implementation=impl,
        numpy=np_version,
        scipy=sp_version,
        blas=libs,
        threads=threads,
        environment=env,
        cpu=cpu,
        machine=machine,
        platform=plat,
        lock=lock_digest(),
    )


#: Fields of ``software`` whose difference means "another stack" for replay (the platform
#: string and the environment record how; the thread counts are part of it).
IDENTITY_FIELDS = ("python", "implementation", "numpy", "scipy", "blas", "threads", "cpu", "lock")


def _computing(field: str, value: Any) -> Any:
    """The part of a ``software`` field that computes the numbers: the BLAS libraries and their
    threads, not an OpenMP runtime some other package (scikit-learn, say) loaded into the same
    process, which certify never calls."""
    if field == "blas" and isinstance(value, list):
        return [b for b in value if not isinstance(b, Mapping) or b.get("user_api") == "blas"]
    if field == "threads" and isinstance(value, Mapping):
        return {k: v for k, v in value.items() if k != "openmp"}
    return value


def stack_differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> tuple[str, ...]:
    """The fields of IDENTITY_FIELDS in which two ``software`` sections differ (for ``blas`` and
    ``threads``, in their BLAS part); a section without them (a certificate older than these
    fields) differs in every one."""
    return tuple(
        k
        for k in IDENTITY_FIELDS
        if k not in a or k not in b or _computing(k, a[k]) != _computing(k, b[k])
    )


def summary(software: Mapping[str, Any]) -> str:
    """A certificate's ``software`` section in one line (its stack, or that it names none)."""
    if "numpy" not in software:
        return f"{software.get('name', '?')} {software.get('version', '?')} (no numerical stack)"
    blas = [
        " ".join(
            str(v)
            for v in (b.get("internal_api"), b.get("version"), b.get("kernel"))
            if v is not None
        )
        + f" ×{b.get('num_threads', '?')}"
        for b in software.get("blas") or []
        if b.get("user_api") == "blas"
    ]
    lock = str(software.get("lock", "?"))
    return (
        f"python {software.get('python')}, numpy {software.get('numpy')}, scipy "
        f"{software.get('scipy')}, BLAS {'; '.join(dict.fromkeys(blas)) or 'none found'}, "
        f"threads {software.get('threads')}, CPU {software.get('cpu')}, lock "
        f"{lock[:19] + '…' if lock.startswith('sha256:') else lock}"
    )
