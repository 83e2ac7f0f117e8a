"""Files and keys (issue 12, class 5), through the real CLI executable and a real server.

- ``data.file`` is read only inside the spec's folder, only from a regular file, at most
  ``MAX_DATA_FILE_BYTES``; every refusal names the field, exits 2, and never shows a byte of
  any file (also in the ``::error::`` annotation); paths are also generated with hypothesis;
- CERT and ``--key`` of ``certify verify``/``report`` are regular files of bounded size (a FIFO
  or ``/dev/zero`` is refused at once, never read);
- a key with ``status: revoked`` never verifies (CLI with a JWKS or the data dir's
  ``keys/revoked``, the SDK's check against ``GET /keys``, ``POST /verify``), a retired one
  still does, a tampered certificate never does;
- off loopback the development key and short tokens are refused in every environment, and
  ``docker/compose.yaml`` as documented starts (and refuses what it should).
"""

from __future__ import annotations

import base64
import json
import os
import re
import secrets
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from specs import paper_spec, spec_on_data

from certify.base.errors import KeyLoadError, RevokedKeyError, SignatureMismatchError, SpecError
from certify.base.userfiles import MAX_CERTIFICATE_BYTES, MAX_DATA_FILE_BYTES, MAX_KEY_BYTES
from certify.sdk import core as sdk_core
from certify.statement import attest
from certify.statement.keys import (
    DEV_KEY_RELPATH,
    KeyRing,
    TrustedKeys,
    generate_private_key,
    load_keyring,
    public_jwk,
    write_keypair,
)
from certify.statement.spec import load_spec_file
from service.process import ServiceProcess, free_port
from service.settings import MIN_TOKEN_CHARS, InsecureSettingsError, ServiceSettings

ROOT = Path(__file__).resolve().parent.parent
SECRET = "TOPSECRET-" + secrets.token_hex(8)


def _cli(*args: str, env: dict[str, str] | None = None, timeout: float = 60) -> tuple:
    """The CLI in a fresh empty folder (nothing it might write lands in the checkout)."""
    import tempfile

    base = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    base.update({"NO_COLOR": "1", "GITHUB_ACTIONS": "true", **(env or {})})
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as cwd:
        r = subprocess.run(
            [sys.executable, "-m", "certify.cli", *args],
            capture_output=True, text=True, env=base, timeout=timeout, cwd=cwd,
        )  # fmt: skip
    return r, time.monotonic() - started


# ------------------------------------------------------------------------------ data.file


@pytest.fixture
def folders(tmp_path: Path) -> tuple[Path, Path]:
    """A spec folder and, beside it, a folder with a secret the spec must never reach."""
    spec_dir, outside = tmp_path / "spec", tmp_path / "outside"
    spec_dir.mkdir()
    outside.mkdir()
    (outside / "secret.txt").write_text(f"{SECRET}\nline two\n")
    return spec_dir, outside


def _setup_case(case: str, spec_dir: Path, outside: Path) -> object:
    """Make the file system state of `case`; return the value of data.file."""
    secret = outside / "secret.txt"
    if case == "absolute":
        return str(secret)
    if case == "dotdot":
        return "../outside/secret.txt"
    if case == "dotdot-inside":
        (spec_dir / "sub").mkdir()
        return "sub/../../outside/secret.txt"
    if case == "backslash-dotdot":
        return "..\\outside\\secret.txt"
    if case == "home":
        return "~/secret.txt"
    if case == "symlink-out":
        (spec_dir / "link.csv").symlink_to(secret)
        return "link.csv"
    if case == "dir-symlink-out":
        (spec_dir / "d").symlink_to(outside, target_is_directory=True)
        return "d/secret.txt"
    if case == "symlink-dev-zero":
        (spec_dir / "zero.csv").symlink_to("/dev/zero")
        return "zero.csv"
    if case == "dev-zero":
        return "/dev/zero"
    if case == "fifo":
        os.mkfifo(spec_dir / "pipe.csv")
        return "pipe.csv"
    if case == "directory":
        (spec_dir / "data.csv").mkdir()
        return "data.csv"
    if case == "device":
        if os.geteuid() != 0:
            pytest.skip("creating a device node needs root")
        os.mknod(spec_dir / "dev.csv", 0o600 | stat.S_IFCHR, os.makedev(1, 5))  # /dev/zero
        return "dev.csv"
    if case == "huge":
        with open(spec_dir / "huge.csv", "wb") as fh:  # sparse: no disk used
            fh.truncate(MAX_DATA_FILE_BYTES + 1)
        return "huge.csv"
    if case == "secret-first-line":
        (spec_dir / "leak.csv").write_text(f"{SECRET}\n1,2\n")
        return "leak.csv"
    if case == "secret-in-a-cell":
        (spec_dir / "cell.csv").write_text(f"x1,x2,y1,y2\n0,0,0,0\n0,{SECRET},0,0\n")
        return "cell.csv"
    if case == "not-utf8":
        (spec_dir / "bin.csv").write_bytes(b"\xff\xfe" + SECRET.encode())
        return "bin.csv"
    if case == "missing":
        return "missing.csv"
    if case == "not-a-string":
        return 42
    if case == "empty":
        return ""
    raise AssertionError(case)


CASES = {
    "absolute": "absolute path is refused",
    "dotdot": "'..' is refused",
    "dotdot-inside": "'..' is refused",
    "backslash-dotdot": "'..' is refused",
    "home": "'~' is not expanded",
    "symlink-out": "resolves outside the spec's folder",
    "dir-symlink-out": "resolves outside the spec's folder",
    "symlink-dev-zero": "resolves outside the spec's folder",
    "dev-zero": "absolute path is refused",
    "fifo": "is a FIFO",
    "directory": "is a directory",
    "device": "is a character device",
    "huge": "larger than the cap of 64 MiB",
    "secret-first-line": "header (line 1) column 1 is not",
    "secret-in-a-cell": "line 3 column 2 is not a number",
    "not-utf8": "is not UTF-8 text (byte offset 0)",
    "missing": "no such file",
    "not-a-string": "as a non-empty string",
    "empty": "as a non-empty string",
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_cli_refuses_data_files_naming_the_field_and_showing_no_content(folders, case) -> None:
    spec_dir, outside = folders
    data_file = _setup_case(case, spec_dir, outside)
    spec_path = spec_dir / "spec.json"
    spec_path.write_text(json.dumps(spec_on_data({"file": data_file})))
    r, elapsed = _cli("run", str(spec_path), "--out", str(spec_dir / "out"), "--json")
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert SECRET not in out and "line two" not in out
    assert elapsed < 30  # a FIFO is not waited on
    assert "error: data.file: " in r.stderr and CASES[case] in r.stderr, r.stderr
    assert "::error title=certify::data.file: " in r.stderr  # the GitHub annotation
    doc = json.loads(r.stdout)
    assert [p["field"] for p in doc["problems"]] == ["data.file"]
    assert not (spec_dir / "out").exists()


def test_a_data_file_inside_the_folder_is_read_also_through_an_inner_symlink(folders) -> None:
    spec_dir, _ = folders
    text = "x1,x2,y1,y2\n0,0,0,0\n1,1,1,1\n"
    (spec_dir / "sub").mkdir()
    (spec_dir / "sub" / "d.csv").write_text(text)
    (spec_dir / "alias.csv").symlink_to("sub/d.csv")
    for name in ("sub/d.csv", "./sub/d.csv", "alias.csv"):
        (spec_dir / "s.json").write_text(json.dumps(spec_on_data({"file": name})))
        assert load_spec_file(spec_dir / "s.json")["data"] == {"csv": text}
    (spec_dir / "s.json").write_text(json.dumps(spec_on_data({"file": "sub/d.csv", "csv": text})))
    with pytest.raises(SpecError, match="not both"):
        load_spec_file(spec_dir / "s.json")


_PARTS = st.sampled_from(
    ["..", ".", "", "in.csv", "sub", "up", "inlink", "out.csv", "~", "/", "\\", "..\\", "%2e%2e"]
)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(parts=st.lists(_PARTS, min_size=1, max_size=5), sep=st.sampled_from(["/", "\\", "//"]))
def test_generated_paths_read_inside_or_are_refused_by_field(tmp_path_factory, parts, sep) -> None:
    """Whatever the path, the result is a file of the folder or a SpecError on data.file;
    the secret beside the folder is never read, through '..', symlinks or absolute paths."""
    root = tmp_path_factory.mktemp("gen")
    spec_dir, outside = root / "spec", root / "outside"
    (spec_dir / "sub").mkdir(parents=True)
    outside.mkdir()
    inside = "x1,x2,y1,y2\n0,0,0,0\n"
    for p in (spec_dir / "in.csv", spec_dir / "sub" / "in.csv"):
        p.write_text(inside)
    (outside / "in.csv").write_text(SECRET)
    (outside / "out.csv").write_text(SECRET)
    (spec_dir / "up").symlink_to(outside, target_is_directory=True)
    (spec_dir / "inlink").symlink_to(spec_dir / "sub", target_is_directory=True)
    (spec_dir / "out.csv").symlink_to(outside / "out.csv")
    name = sep.join(parts)
    (spec_dir / "s.json").write_text(json.dumps(spec_on_data({"file": name})))
    try:
        data = load_spec_file(spec_dir / "s.json")["data"]
    except SpecError as e:
        assert [p.field for p in e.problems] == ["data.file"]
        assert SECRET not in str(e)
        return
    assert data == {"csv": inside}, name


def test_spec_file_errors_give_positions_not_contents(tmp_path: Path) -> None:
    (tmp_path / "s.json").write_text('{"version": 1, "data": ' + SECRET + "}")
    (tmp_path / "s.yaml").write_text(f"version: 1\ndata: [{SECRET}\n")
    for name, where in (("s.json", "line 1 column 24"), ("s.yaml", "line 3")):
        with pytest.raises(SpecError, match=where) as e:
            load_spec_file(tmp_path / name)
        assert SECRET not in str(e.value)
    os.mkfifo(tmp_path / "fifo.json")
    with pytest.raises(SpecError, match="FIFO"):
        load_spec_file(tmp_path / "fifo.json")


# -------------------------------------------------------------------- certificate and keys


@pytest.fixture(scope="module")
def signed(tmp_path_factory):
    """One real statement, and the keys current / retired / revoked / unknown."""
    from certify.pipeline import RunOptions, certify

    spec = paper_spec(15, 2, restarts=0, realizations=500, grid=11)
    statement = certify(spec, options=RunOptions(n_jobs=1)).statement
    root = tmp_path_factory.mktemp("keys")
    keys = {name: generate_private_key() for name in ("current", "retired", "revoked", "other")}
    paths = {}
    for name, key in keys.items():
        paths[name] = write_keypair(root / f"{name}.pem", key)
    return statement, keys, paths, root


def _envelope(statement: dict, *keys) -> dict:
    return attest.sign_statement(statement, list(keys))


def _tampered(envelope: dict) -> dict:
    st_ = json.loads(base64.b64decode(envelope["payload"]))
    st_["predicate"]["probabilistic_bound"]["interval"][0] = 0.999999
    payload = base64.b64encode(json.dumps(st_).encode()).decode()
    return {**envelope, "payload": payload}


def _jwks(keys: dict, statuses: dict[str, str]) -> dict:
    return {"keys": [{**public_jwk(keys[n]), "status": s} for n, s in statuses.items()]}


STATUSES = {"current": "current", "retired": "retired", "revoked": "revoked"}


@pytest.mark.parametrize(
    ("signer", "expected"),
    [
        ("current", None),
        ("retired", None),
        ("revoked", RevokedKeyError),
        ("other", SignatureMismatchError),
        ("tampered", SignatureMismatchError),
        ("revoked+current", None),  # one trusted signature suffices
    ],
)
def test_key_status_rule_in_the_library_and_the_sdk(signed, signer, expected) -> None:
    statement, keys, _, _ = signed
    if signer == "tampered":
        env = _tampered(_envelope(statement, keys["current"]))
    else:
        env = _envelope(statement, *(keys[n] for n in signer.split("+")))
    jwks = _jwks(keys, STATUSES)
    retired, revoked = (keys["retired"].public_key(),), (keys["revoked"].public_key(),)
    sources = (
        jwks,  # GET /keys
        jwks["keys"],  # a list of JWKs
        TrustedKeys((keys["current"].public_key(), *retired), revoked),  # the CLI's data dir
        KeyRing(keys["current"], retired, revoked),  # the service's ring (POST /verify)
    )
    for source in sources:
        if expected is None:
            assert attest.verify_envelope(env, source).statement == statement
        else:
            with pytest.raises(expected):
                attest.verify_envelope(env, source)
    # the SDK checks a finished job's envelope against GET /keys the same way
    if expected is None:
        assert sdk_core.verified("j", "/certificates/j", env, jwks).statement == statement
    else:
        with pytest.raises(expected):
            sdk_core.verified("j", "/certificates/j", env, jwks)


def test_revocation_wins_and_unknown_statuses_are_refused(signed) -> None:
    statement, keys, _, _ = signed
    env = _envelope(statement, keys["retired"])
    both = {"keys": [{**public_jwk(keys["retired"]), "status": s} for s in ("retired", "revoked")]}
    with pytest.raises(RevokedKeyError):
        attest.verify_envelope(env, both)
    with pytest.raises(KeyLoadError, match="status 'compromised'"):
        attest.verify_envelope(
            env, {"keys": [{**public_jwk(keys["retired"]), "status": "compromised"}]}
        )
    assert attest.trusted_keys(both).accepted == ()
    with pytest.raises(KeyLoadError, match="every given key is revoked"):
        attest.verification_keys(both)
    ring = KeyRing(
        keys["current"], (keys["retired"].public_key(),), (keys["retired"].public_key(),)
    )
    assert [k["status"] for k in ring.jwks()["keys"]] == ["current", "revoked"]
    with pytest.raises(KeyLoadError, match="is revoked"):
        KeyRing(keys["current"], revoked=(keys["current"].public_key(),))


@pytest.mark.slow
def test_cli_verify_and_report_apply_the_key_status(signed, tmp_path: Path) -> None:
    statement, keys, paths, _ = signed
    jwks = tmp_path / "keys.json"
    jwks.write_text(json.dumps(_jwks(keys, STATUSES)))
    certs = {
        "current": _envelope(statement, keys["current"]),
        "retired": _envelope(statement, keys["retired"]),
        "revoked": _envelope(statement, keys["revoked"]),
        "tampered": _tampered(_envelope(statement, keys["current"])),
    }
    codes = {"current": 0, "retired": 0, "revoked": 3, "tampered": 3}
    for name, env in certs.items():
        cert = tmp_path / f"{name}.dsse.json"
        cert.write_text(json.dumps(env))
        r, _ = _cli("verify", str(cert), "--key", str(jwks))
        assert r.returncode == codes[name], (name, r.stderr)
        if name == "revoked":
            assert "revoked" in r.stderr
    # the configured keys: CERTIFY_SIGNING_KEY, keys/retired and keys/revoked of the data dir
    data = tmp_path / "data"
    for sub, name in (("retired", "retired"), ("revoked", "revoked")):
        (data / "keys" / sub).mkdir(parents=True)
        shutil.copy(paths[name][1], data / "keys" / sub / f"{name}.pem")
    env = {"CERTIFY_DATA_DIR": str(data), "CERTIFY_SIGNING_KEY": str(paths["current"][0])}
    for name in ("current", "retired", "revoked"):
        r, _ = _cli("verify", str(tmp_path / f"{name}.dsse.json"), env=env)
        assert r.returncode == codes[name], (name, r.stderr)
    r, _ = _cli(
        "report", str(tmp_path / "revoked.dsse.json"), "--key", str(jwks),
        "--out", str(tmp_path / "r.html"),
    )  # fmt: skip
    assert r.returncode == 3 and "revoked" in r.stderr and not (tmp_path / "r.html").exists()


@pytest.mark.slow
def test_post_verify_and_keys_on_a_real_server(signed, tmp_path: Path) -> None:
    statement, keys, paths, _ = signed
    data = tmp_path / "data"
    for sub, name in (("retired", "retired"), ("revoked", "revoked")):
        (data / "keys" / sub).mkdir(parents=True)
        shutil.copy(paths[name][1], data / "keys" / sub / f"{name}.pem")
    env = {"CERTIFY_SIGNING_KEY": str(paths["current"][0])}
    with ServiceProcess(data, tokens="submit:" + "t" * 32, env=env) as svc:
        jwks = httpx.get(f"{svc.url}/keys").json()
        assert [k["status"] for k in jwks["keys"]] == ["current", "retired", "revoked"]
        results = {}
        for name in ("current", "retired", "revoked", "other"):
            r = httpx.post(f"{svc.url}/verify", json=_envelope(statement, keys[name]))
            assert r.status_code == 200
            results[name] = (r.json()["valid"], r.json().get("error"))
        tampered = httpx.post(
            f"{svc.url}/verify", json=_tampered(_envelope(statement, keys["current"]))
        )
        assert tampered.json()["valid"] is False
    assert results == {
        "current": (True, None),
        "retired": (True, None),
        "revoked": (False, "RevokedKeyError"),
        "other": (False, "SignatureMismatchError"),
    }
    # the SDK's check against this server's /keys
    with pytest.raises(RevokedKeyError):
        sdk_core.verified("j", "/certificates/j", _envelope(statement, keys["revoked"]), jwks)


@pytest.mark.slow
@pytest.mark.parametrize("what", ["fifo", "dev-zero", "directory", "huge"])
@pytest.mark.parametrize("arg", ["CERT", "--key PEM", "--key JWKS"])
def test_cli_verify_reads_only_bounded_regular_files(signed, tmp_path: Path, what, arg) -> None:
    statement, keys, paths, _ = signed
    good_cert = tmp_path / "c.dsse.json"
    good_cert.write_text(json.dumps(_envelope(statement, keys["current"])))
    suffix = ".json" if arg != "--key PEM" else ".pem"
    bad = tmp_path / f"bad{suffix}"
    cap = {"CERT": MAX_CERTIFICATE_BYTES, "--key PEM": MAX_KEY_BYTES, "--key JWKS": 1 << 20}[arg]
    if what == "fifo":
        os.mkfifo(bad)
    elif what == "dev-zero":
        bad.symlink_to("/dev/zero")
    elif what == "directory":
        bad.mkdir()
    else:
        with open(bad, "wb") as fh:
            fh.truncate(cap + 1)
    if arg == "CERT":
        args = ["verify", str(bad), "--key", str(paths["current"][1])]
    else:
        args = ["verify", str(good_cert), "--key", str(bad)]
    r, elapsed = _cli(*args, timeout=60)
    assert r.returncode == 2, r.stderr
    assert elapsed < 30
    expected = {
        "fifo": "FIFO",
        "dev-zero": "character device",
        "directory": "directory",
        "huge": "larger than the cap",
    }[what]
    assert expected in r.stderr, r.stderr
    assert ("CERT:" in r.stderr) == (arg == "CERT"), r.stderr


# ------------------------------------------------------------------ tokens, dev key, compose

OFF_LOOPBACK = ["0.0.0.0", "::", "10.1.2.3", "192.168.0.7", "api.example.com"]


def _settings(tmp_path: Path, **kw) -> ServiceSettings:
    return ServiceSettings(**{"data_dir": tmp_path, **kw})


@pytest.mark.parametrize("environment", ["development", "production"])
@pytest.mark.parametrize("host", OFF_LOOPBACK)
def test_off_loopback_the_dev_key_and_short_tokens_are_refused(tmp_path, host, environment) -> None:
    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    good = f"submit:{'s' * MIN_TOKEN_CHARS},admin:{'a' * 40}"
    common = {"host": host, "environment": environment}
    _settings(tmp_path, api_tokens=good, signing_key=key, **common)  # a secure setup starts
    with pytest.raises(InsecureSettingsError, match="CERTIFY_SIGNING_KEY"):
        _settings(tmp_path, api_tokens=good, **common)  # the dev key (none configured)
    dev = tmp_path / DEV_KEY_RELPATH
    write_keypair(dev, generate_private_key())
    with pytest.raises(InsecureSettingsError, match="development key"):
        _settings(tmp_path, api_tokens=good, signing_key=dev, **common)
    short = f"submit:{'s' * (MIN_TOKEN_CHARS - 1)},admin:{'a' * 40}"
    with pytest.raises(InsecureSettingsError, match=f"entry 1 is shorter than {MIN_TOKEN_CHARS}"):
        _settings(tmp_path, api_tokens=short, signing_key=key, **common)


@settings(max_examples=60, deadline=None)
@given(length=st.integers(1, 80), host=st.sampled_from(["127.0.0.1", "::1", *OFF_LOOPBACK]))
def test_token_length_rule_by_host(length, host) -> None:
    tokens = f"admin:{'x' * length}"
    kw = {"host": host, "api_tokens": tokens, "signing_key": "/k.pem", "data_dir": "/nonexistent"}
    loopback = host in ("127.0.0.1", "::1")
    if loopback or length >= MIN_TOKEN_CHARS:
        ServiceSettings(**kw)
    else:
        with pytest.raises(InsecureSettingsError, match="shorter than"):
            ServiceSettings(**kw)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("tokens", "key", "fragment"),
    [
        ("submit:short", True, "shorter than"),
        ("submit:" + "s" * 40, False, "development key is refused"),
    ],
)
def test_certify_serve_off_loopback_refuses(tmp_path, tokens, key, fragment) -> None:
    env = {"CERTIFY_DATA_DIR": str(tmp_path / "data"), "CERTIFY_API_TOKENS": tokens}
    if key:
        write_keypair(tmp_path / "k.pem", generate_private_key())
        env["CERTIFY_SIGNING_KEY"] = str(tmp_path / "k.pem")
    r, _ = _cli("serve", "--host", "0.0.0.0", "--port", str(free_port()), env=env)
    assert r.returncode == 2 and fragment in r.stderr, r.stderr
    assert not (tmp_path / "data").exists()


def test_a_revoked_signing_key_is_refused_at_start(tmp_path) -> None:
    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    (tmp_path / "keys" / "revoked").mkdir(parents=True)
    shutil.copy(tmp_path / "k.pub.pem", tmp_path / "keys" / "revoked" / "k.pem")
    with pytest.raises(KeyLoadError, match="is revoked"):
        load_keyring(key, tmp_path)


_VAR = re.compile(r"\$\{(\w+)(?:(:?[-?])([^}]*))?\}")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's variable syntax: ${V}, ${V:-default}, ${V-default}, ${V:?error}, ${V?error}."""

    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2) or "", m.group(3) or ""
        value = env.get(name)
        unset = value is None or (op.startswith(":") and value == "")
        if op.endswith("?") and unset:
            raise LookupError(f"{name}: {arg}")
        if op.endswith("-") and unset:
            return arg
        return value or ""

    return _VAR.sub(one, text.replace("$$", "\0")).replace("\0", "$")


def _compose(env: dict[str, str]) -> dict:
    return yaml.safe_load(interpolate((ROOT / "docker" / "compose.yaml").read_text(), env))


def test_compose_as_documented_starts_and_refuses_weak_setups(tmp_path, monkeypatch) -> None:
    """docker/README.md's setup (`openssl rand -hex 24` tokens, a keygen key as the secret)
    gives API replicas whose settings pass every check off loopback; nothing in the file
    supplies a token or a key itself, and a short token is refused."""
    readme = (ROOT / "docker" / "README.md").read_text()
    assert "openssl rand -hex 24" in readme and "certify keygen" in readme
    documented = {
        "CERTIFY_API_TOKENS": f"submit:{secrets.token_hex(24)},admin:{secrets.token_hex(24)}",
        "CERTIFY_DB_PASSWORD": secrets.token_hex(24),
    }
    for missing in documented:
        with pytest.raises(LookupError, match=missing):
            _compose({k: v for k, v in documented.items() if k != missing})
    doc = _compose(documented)
    key = tmp_path / "signing.pem"
    write_keypair(key, generate_private_key())

    def replica_settings(name: str, env_over: dict[str, str]) -> ServiceSettings:
        service = doc["services"][name]
        command = service["command"]
        host = command[command.index("--host") + 1]
        for k in list(os.environ):
            if k.startswith("CERTIFY_"):
                monkeypatch.delenv(k)
        for k, v in {**service["environment"], **env_over}.items():
            monkeypatch.setenv(k, str(v))
        # the secret's mount point stands for the key file; the volume for the data dir
        assert service["environment"]["CERTIFY_SIGNING_KEY"] == "/run/secrets/signing_key"
        monkeypatch.setenv("CERTIFY_SIGNING_KEY", str(key))
        monkeypatch.setenv("CERTIFY_DATA_DIR", str(tmp_path / name))
        return ServiceSettings(host=host)

    for name in ("api-a", "api-b"):
        s = replica_settings(name, {})
        assert s.host == "0.0.0.0" and s.environment == "production"
        assert s.store_url().startswith("postgresql://")
        for development in ({}, {"CERTIFY_ENVIRONMENT": "development"}):
            with pytest.raises(InsecureSettingsError, match="shorter than"):
                replica_settings(name, {**development, "CERTIFY_API_TOKENS": "submit:abc"})
    assert "signing_key" in doc["secrets"] and "file" in doc["secrets"]["signing_key"]
