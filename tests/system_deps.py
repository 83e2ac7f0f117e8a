"""The system programs some tests need beyond Python: headless Chromium (the report and /docs in a
real browser), the PostgreSQL server binaries (the job store on PostgreSQL) and a C compiler
``cc`` (the exported C controller, tests/test_export.py).

Without them those tests skip, all with the same one-line reason naming the command that
installs them (pytest folds identical skips into one summary line). Where a skip would hide an
untested path, in CI (``CERTIFY_REQUIRE_SERVERS=1``, which .ci/run sets, or ``CI``), they fail.
"""

from __future__ import annotations

import inspect
import os
import shutil

import pytest

INSTALL = "sudo tools/test-deps.sh"


def _chromium() -> bool:
    from browser import chromium_available

    return chromium_available()


def _postgres() -> bool:
    from service.store.pglocal import PostgresNotInstalledError, find_bindir

    try:
        find_bindir()
    except PostgresNotInstalledError:
        return False
    return True


def _cc() -> bool:
    return shutil.which("cc") is not None


def required() -> bool:
    return os.environ.get("CERTIFY_REQUIRE_SERVERS") == "1" or bool(os.environ.get("CI"))


def _missing() -> None:
    # the same reason for every such test: pytest -ra then prints one line for all of them
    checks = (("chromium", _chromium()), ("postgresql", _postgres()), ("cc", _cc()))
    absent = [name for name, ok in checks if not ok]
    reason = f"needs {' and '.join(absent)}: {INSTALL} installs them"
    if required():
        pytest.fail(f"{reason} (CERTIFY_REQUIRE_SERVERS: a skip is a failure here)", pytrace=False)
    pytest.skip(reason)


def skip_location(reason: str) -> tuple[str, int, str]:
    """The one location tests/conftest.py reports for a skip of this module's (else empty)."""
    if f": {INSTALL} installs them" not in reason:
        return "", 0, reason
    return __file__, inspect.getsourcelines(_missing)[1], reason.removeprefix("Skipped: ")


def require_chromium() -> None:
    if not _chromium():
        _missing()


def require_postgres() -> None:
    if not _postgres():
        _missing()


def require_cc() -> None:
    if not _cc():
        _missing()
