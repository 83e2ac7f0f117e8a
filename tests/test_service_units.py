"""Service pieces without HTTP: settings refusals, tokens, problem mapping (store: test_store)."""

from __future__ import annotations

import hashlib

import pytest

from certify.base.errors import (
    ArgumentError,
    BoxBoundError,
    BoxBoundUnresolvedError,
    CanceledError,
    FieldProblem,
    InfeasibleError,
    KeyLoadError,
    ModelError,
    SignatureMismatchError,
    SimulationError,
    SpecError,
    SpecMismatchError,
)
from service.auth import Authenticator
from service.problems import (
    AuthRequiredError,
    IdempotencyConflictError,
    QueueFullError,
    ReplayBusyError,
    problem_for,
)
from service.routes.certify import prefer_wait
from service.settings import InsecureSettingsError, ServiceSettings, is_loopback, parse_tokens

TOKENS = "submit:s-" + "x" * 30 + ",admin:a-" + "y" * 30


def settings(**kw) -> ServiceSettings:
    base = {"api_tokens": TOKENS, "host": "127.0.0.1", "data_dir": "/nonexistent-never-created"}
    return ServiceSettings(**{**base, **kw})


# ------------------------------------------------------------------------------------ settings


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.8.9.10", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("10.0.0.5", False),
        ("example.org", False),
    ],
)
def test_is_loopback(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_tokens_are_kept_as_sha256_only() -> None:
    entries = parse_tokens(" submit:abc , admin:def ")
    assert [e.role for e in entries] == ["submit", "admin"]
    assert entries[0].digest == hashlib.sha256(b"abc").digest()
    assert "abc" not in repr(entries) and "abc" not in entries[0].identity
    assert entries[0].identity != entries[1].identity


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("submit", "role:token"),
        ("submit:", "role:token"),
        ("root:abc", "role 'root'"),
        ("submit:abc,admin:abc", "repeats a token"),
    ],
)
def test_bad_token_lists_are_refused(text: str, fragment: str) -> None:
    with pytest.raises(InsecureSettingsError, match=fragment):
        parse_tokens(text)


def test_secure_settings_pass() -> None:
    settings().check()
    settings(no_auth=True, api_tokens="").check()  # explicit, on loopback


@pytest.mark.parametrize(
    ("kw", "fragment"),
    [
        ({"api_tokens": ""}, "no API tokens"),
        ({"api_tokens": "", "host": "0.0.0.0"}, "no API tokens"),
        ({"no_auth": True, "host": "0.0.0.0"}, "loopback"),
        ({"no_auth": True, "environment": "production"}, "production"),
        ({"environment": "production"}, "CERTIFY_SIGNING_KEY"),
        (
            {"environment": "production", "signing_key": "/k.pem", "api_tokens": "submit:short"},
            "shorter than",
        ),
        ({"database_url": "mysql://db/certify"}, "sqlite:///PATH or postgresql://"),
    ],
)
def test_insecure_settings_are_refused(kw: dict, fragment: str) -> None:
    with pytest.raises(InsecureSettingsError, match=fragment):
        settings(**kw)  # cannot even be constructed
    ok = settings()
    with pytest.raises(InsecureSettingsError, match=fragment):
        ok.model_copy(update=kw).check()  # and check() still refuses a copy made insecure


def test_database_url_names_the_store(tmp_path) -> None:
    assert settings(data_dir=tmp_path).store_url() == f"sqlite:///{tmp_path / 'certify.sqlite3'}"
    assert settings(database_url=f"sqlite:///{tmp_path}/x.db").store_url().endswith("/x.db")
    pg = "postgresql://u:p@db:5432/certify"
    assert settings(database_url=pg).store_url() == pg


def test_settings_come_from_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("CERTIFY_QUEUE_SIZE", "7")
    monkeypatch.setenv("CERTIFY_MAX_BODY_BYTES", "1234")
    monkeypatch.setenv("CERTIFY_MAX_POINTS", "17")
    monkeypatch.setenv("CERTIFY_API_TOKENS", TOKENS)
    s = ServiceSettings()
    assert (s.queue_size, s.max_body_bytes) == (7, 1234)
    assert s.limits().max_points == 17  # the library gets the limits as a plain value
    monkeypatch.delenv("CERTIFY_API_TOKENS")
    with pytest.raises(InsecureSettingsError, match="no API tokens"):
        ServiceSettings()


# ------------------------------------------------------------------------------------ auth


def test_authenticator_roles_and_rejections() -> None:
    auth = Authenticator(parse_tokens("submit:alpha,admin:beta"))
    assert auth.authenticate("alpha").role == "submit"
    assert auth.authenticate("beta").is_admin
    assert auth.authenticate("alpha").identity != auth.authenticate("beta").identity
    for bad in (None, "", "alph", "alpha ", "beta2"):
        with pytest.raises(AuthRequiredError):
            auth.authenticate(bad)
    assert Authenticator((), no_auth=True).authenticate(None).is_admin


# ------------------------------------------------------------------------------------ problems


@pytest.mark.parametrize(
    ("exc", "status", "slug"),
    [
        (SpecError([FieldProblem("a", "x"), FieldProblem("b", "y")]), 422, "spec-invalid"),
        (InfeasibleError("no funnel"), 422, "infeasible"),
        (ModelError("singular"), 422, "model-error"),
        (BoxBoundError("degenerate gradient"), 422, "box-bound-unavailable"),
        (BoxBoundUnresolvedError("peak of width 1e-9"), 422, "box-bound-unresolved"),
        (CanceledError("stop"), 409, "canceled"),
        (SignatureMismatchError("bad"), 422, "signature-invalid"),
        (QueueFullError(3, 3, 9), 429, "queue-full"),
        (SpecMismatchError(FieldProblem("spec", "digest")), 422, "spec-mismatch"),
        (ReplayBusyError(10), 429, "replay-busy"),
        (IdempotencyConflictError("x"), 422, "idempotency-conflict"),
        (AuthRequiredError("x"), 401, "unauthorized"),
        (SimulationError("closed-loop integration failed: step size"), 500, "simulation-failed"),
        (ArgumentError("x0: bad shape"), 500, "internal"),  # a bug of ours, not spec-invalid
    ],
)
def test_named_errors_map_to_one_status(exc: Exception, status: int, slug: str) -> None:
    p = problem_for(exc)
    body = p.to_dict("/x")
    assert (p.status, body["status"]) == (status, status)
    assert body["type"].endswith("/" + slug)
    assert set(body) >= {"type", "title", "status", "detail", "instance"}


def test_spec_problem_lists_every_field() -> None:
    body = problem_for(SpecError([FieldProblem("a", "x"), FieldProblem("b.c", "y")])).to_dict()
    assert body["errors"] == [{"field": "a", "message": "x"}, {"field": "b.c", "message": "y"}]


def test_headers_of_problems() -> None:
    assert problem_for(QueueFullError(5, 5, 17)).headers["Retry-After"] == "17"
    assert problem_for(ReplayBusyError(7)).headers["Retry-After"] == "7"
    assert problem_for(AuthRequiredError("x")).headers["WWW-Authenticate"].startswith("Bearer")


def test_unexpected_and_key_errors_hide_their_message() -> None:
    for exc in (
        RuntimeError("/secret/path/x.py line 3"),
        KeyLoadError("/etc/keys/k.pem: bad"),
        ArgumentError("/secret/path: bad argument"),
    ):
        body = problem_for(exc).to_dict()
        assert body["status"] == 500
        assert "/secret" not in str(body) and "/etc/keys" not in str(body)


@pytest.mark.parametrize(
    ("header", "expected"),
    [
        (None, None),
        ("respond-async", None),
        ("wait=10", 10.0),
        ("respond-async, wait=5", 5.0),
        ("wait=1000", 60.0),
        ("handling=lenient; wait=2.5", 2.5),
    ],
)
def test_prefer_wait(header: str | None, expected: float | None) -> None:
    assert prefer_wait(header, 60.0) == expected
