"""``GET /certificates/{id}/report`` end to end: a real ``certify serve`` (uvicorn, process pool,
the real pipeline), its auth, the link from the job, the page in headless Chromium, and
``certify submit --report``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from browser import Browser
from specs import case_study_spec
from system_deps import require_chromium

from certify.report.render import CSP, interval_text
from certify.sdk.client import Client
from certify.statement.keys import generate_private_key, jwks_to_public_keys, keyid, write_keypair
from service.process import ServiceProcess

pytestmark = pytest.mark.slow

OWNER, OTHER, ADMIN = "report-owner-token", "report-other-token", "report-admin-token"
TOKENS = f"submit:{OWNER},submit:{OTHER},admin:{ADMIN}"


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_report_endpoint_auth_link_and_browser(tmp_path) -> None:
    require_chromium()
    key = generate_private_key()
    write_keypair(tmp_path / "signing.pem", key)
    env = {
        "CERTIFY_N_JOBS": "1",
        "CERTIFY_PROGRESS_INTERVAL_S": "0.05",
        "CERTIFY_SIGNING_KEY": str(tmp_path / "signing.pem"),
    }
    with ServiceProcess(tmp_path / "data", tokens=TOKENS, env=env) as svc:
        with Client(svc.url, token=OWNER) as client:
            done = client.certify(case_study_spec(), poll_interval=0.1)
        job = httpx.get(f"{svc.url}/jobs/{done.job_id}", headers=bearer(OWNER)).json()
        assert job["report_url"] == f"{job['certificate_url']}/report"
        url = f"{svc.url}{job['report_url']}"

        # same access as the certificate: none without a token, 404 for another tenant
        anon = httpx.get(url)
        assert anon.status_code == 401
        assert anon.headers["content-type"].startswith("application/problem+json")
        other = httpx.get(url, headers=bearer(OTHER))
        assert other.status_code == 404
        cert_other = httpx.get(f"{svc.url}{job['certificate_url']}", headers=bearer(OTHER))
        assert cert_other.status_code == 404  # as for the certificate itself
        missing = httpx.get(f"{svc.url}/certificates/nope/report", headers=bearer(OWNER))
        assert missing.status_code == 404

        page = httpx.get(url, headers=bearer(OWNER), timeout=60)
        assert page.status_code == 200
        assert page.headers["content-type"].startswith("text/html")
        assert page.headers["content-security-policy"] == f"{CSP}; frame-ancestors 'none'"
        assert page.headers["x-content-type-options"] == "nosniff"
        jwks = httpx.get(f"{svc.url}/keys").json()
        assert keyid(jwks_to_public_keys(jwks)[0]) == keyid(key) == done.keyid
        assert "Signature verified" in page.text and done.keyid in page.text
        interval = interval_text(done.statement["predicate"]["probabilistic_bound"]["interval"])
        assert interval in page.text
        assert httpx.get(url, headers=bearer(ADMIN), timeout=60).text == page.text

        # the page as a browser gets it: the service's own headers, the token sent along
        with Browser() as browser:
            tab = browser.page(390, 844, mobile=True)
            tab.set_headers(bearer(OWNER))
            tab.goto(url)
            assert tab.evaluate("document.getElementById('interval').innerText") == interval
            sig = tab.evaluate("document.getElementById('signature').innerText")
            assert "Signature verified" in sig
            assert tab.evaluate("document.querySelectorAll('img').length") == 4
            urls = tab.requests()
            assert urls[0] == url
            assert [u for u in urls if u != url and not u.startswith("data:")] == []
            assert tab.exceptions() == []

        # the CLI: submit --report writes the same kind of page beside the certificate
        spec_path = tmp_path / "spec.json"
        spec_path.write_text(json.dumps(case_study_spec(mc_seed=1)))
        cli_env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
        r = subprocess.run(
            [sys.executable, "-m", "certify.cli", "submit", str(spec_path), "--server", svc.url,
             "--token", OWNER, "--out", str(tmp_path / "out"), "--report"],
            capture_output=True, text=True, env=cli_env, timeout=240,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        html = Path(tmp_path / "out" / "report.html").read_text(encoding="utf-8")
        assert "Signature verified" in html and f"{svc.url}/keys" in html
