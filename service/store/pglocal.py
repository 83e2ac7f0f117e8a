"""A throwaway PostgreSQL server on 127.0.0.1 (tests, benchmarks, local development).

Uses the machine's PostgreSQL binaries (Debian's ``postgresql`` package: ``/usr/lib/
postgresql/<major>/bin``, or ``CERTIFY_PG_BINDIR``), a temporary data directory and a free
port; password authentication (SCRAM) with a random password, loopback only. PostgreSQL
refuses to run as root, so as root the server runs as the ``postgres`` user (created by the
Debian package) through ``runuser``. ::

    with LocalPostgres() as pg:
        url = pg.create_database("jobs")        # postgresql://certify:...@127.0.0.1:PORT/jobs
        ...
        pg.stop_server(); pg.start_server()     # an outage; same port, same data

``python -m service.store.pglocal`` starts one and prints its URL until interrupted.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import secrets
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from service.process import free_port

SUPERUSER = "certify"


class PostgresNotInstalledError(RuntimeError):
    """No PostgreSQL server binaries on this machine."""


def find_bindir() -> Path:
    """The directory of ``initdb``/``pg_ctl``: CERTIFY_PG_BINDIR, then the newest Debian
    install, then PATH. Raises PostgresNotInstalledError saying what to install."""
    configured = os.environ.get("CERTIFY_PG_BINDIR")
    candidates = [Path(configured)] if configured else []
    debian = sorted(
        glob.glob("/usr/lib/postgresql/*/bin"),
        key=lambda p: int(Path(p).parent.name) if Path(p).parent.name.isdigit() else 0,
    )
    candidates += [Path(p) for p in reversed(debian)]
    found = shutil.which("initdb")
    if found:
        candidates.append(Path(found).resolve().parent)
    for d in candidates:
        if (d / "initdb").exists() and (d / "pg_ctl").exists():
            return d
    raise PostgresNotInstalledError(
        "no PostgreSQL server binaries (initdb, pg_ctl) found; install them "
        "(Debian: apt-get install postgresql) or set CERTIFY_PG_BINDIR"
    )


def _run_as() -> str | None:
    """The unprivileged user the server runs as when we are root (None: run as ourselves)."""
    if os.geteuid() != 0:
        return None
    user = os.environ.get("CERTIFY_PG_USER", "postgres")
    try:
        pwd.getpwnam(user)
    except KeyError:
        raise PostgresNotInstalledError(
            f"running as root and there is no user {user!r} to run PostgreSQL as; install "
            "Debian's postgresql package (it creates one) or set CERTIFY_PG_USER"
        ) from None
    return user


class LocalPostgres:
    """A PostgreSQL server of its own, in a temporary directory, on 127.0.0.1."""

    def __init__(self, *, durable: bool = False, port: int | None = None) -> None:
        self.bindir = find_bindir()
        self.user = _run_as()
        self.durable = durable  # False: fsync off (tests are fast; a crash loses the data)
        self.port = port or free_port()
        self.password = secrets.token_urlsafe(18)
        self.root: Path | None = None
        self.running = False

    # -- paths and commands ---------------------------------------------------------------

    @property
    def datadir(self) -> Path:
        assert self.root is not None
        return self.root / "data"

    @property
    def logfile(self) -> Path:
        assert self.root is not None
        return self.root / "server.log"

    def _cmd(self, *args: str) -> list[str]:
        return ["runuser", "-u", self.user, "--", *args] if self.user else list(args)

    def _run(self, *args: str, timeout: float = 60) -> None:
        r = subprocess.run(self._cmd(*args), capture_output=True, text=True, timeout=timeout)
        if r.returncode != 0:
            raise RuntimeError(f"{Path(args[0]).name} failed ({r.returncode}): {r.stderr[-2000:]}")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://{SUPERUSER}:{self.password}@127.0.0.1:{self.port}/{database}"

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> LocalPostgres:
        # under /tmp (not pytest's 0700 tmp_path) so that the unprivileged user can reach it
        self.root = Path(tempfile.mkdtemp(prefix="certify-pg-"))
        pwfile = self.root / "pw"
        pwfile.write_text(self.password + "\n")
        if self.user:
            info = pwd.getpwnam(self.user)
            os.chown(self.root, info.pw_uid, info.pw_gid)
            os.chown(pwfile, info.pw_uid, info.pw_gid)
        pwfile.chmod(0o600)
        self._run(
            str(self.bindir / "initdb"), "-D", str(self.datadir), "-U", SUPERUSER,
            f"--pwfile={pwfile}", "--auth-host=scram-sha-256", "--auth-local=peer",
            "-E", "UTF8", "--locale=C", "--no-sync",
        )  # fmt: skip
        pwfile.unlink()
        self.start_server()
        return self

    def start_server(self, timeout: float = 60) -> None:
        """Start (or restart after :meth:`stop_server`) the server on the same port."""
        opts = [
            f"-p {self.port}",
            "-c listen_addresses=127.0.0.1",
            f"-c unix_socket_directories={self.root}",
            "-c max_connections=200",
        ]
        if not self.durable:
            opts += ["-c fsync=off", "-c synchronous_commit=off", "-c full_page_writes=off"]
        self._run(
            str(self.bindir / "pg_ctl"), "-D", str(self.datadir), "-l", str(self.logfile),
            "-o", " ".join(opts), "-w", "-t", str(int(timeout)), "start",
            timeout=timeout + 10,
        )  # fmt: skip
        self.running = True

    def stop_server(self, mode: str = "fast") -> None:
        """Stop the server (``fast``: disconnects every client; ``immediate``: like a crash)."""
        if self.running:
            self._run(str(self.bindir / "pg_ctl"), "-D", str(self.datadir), "-m", mode, "stop")
            self.running = False

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.stop_server("immediate")
        if self.root is not None:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None

    def log(self, tail: int = 4000) -> str:
        try:
            return self.logfile.read_text(errors="replace")[-tail:]
        except OSError:
            return ""

    def __enter__(self) -> LocalPostgres:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- databases ------------------------------------------------------------------------

    def create_database(self, name: str | None = None) -> str:
        """A new empty database; returns its URL."""
        import psycopg

        name = name or f"t_{secrets.token_hex(6)}"
        if not name.replace("_", "").isalnum():
            raise ValueError(f"database name {name!r}: use letters, digits and _")
        with psycopg.connect(self.url(), autocommit=True, connect_timeout=10) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)


def main() -> None:  # pragma: no cover - a developer's convenience
    with LocalPostgres(durable=True) as pg:
        print(pg.create_database("certify"), flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":  # pragma: no cover
    main()
