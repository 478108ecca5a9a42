"""The served OpenAPI document against the real server: schemathesis (pinned in the dev
extra) generates requests for every operation from /openapi.json and checks that no answer
is a server error and that every status code, content type, documented header and body
conforms to the document.  Bounded in time (--max-time) so that `make test` stays short."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from servicekit import AUTH

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

CHECKS = ("not_a_server_error,status_code_conformance,content_type_conformance,"
          "response_headers_conformance,response_schema_conformance")


def _schemathesis() -> list[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("schemathesis")
    if found is None:
        pytest.fail("schemathesis is not installed: it is in the dev extra (pip install -e '.[dev]')")
    return [found]


def test_schemathesis_finds_no_failure_against_the_served_openapi(spawn, tmp_path):
    svc = spawn()
    svc.wait_ready()
    report = tmp_path / "schemathesis.json"
    budget = os.environ.get("KOOPLINE_FUZZ_MAX_TIME_S", "60")
    cmd = [*_schemathesis(), "run", f"{svc.url}/openapi.json", "--checks", CHECKS,
           "--header", f"Authorization:{AUTH['Authorization']}",
           # a short deadline is refused with a (documented) 503 by design, which
           # not_a_server_error counts as a server error: the fuzzer's posts get a long one
           "--header", "X-Deadline-Ms:60000", "--mode", "positive",
           "--max-time", budget, "--max-examples", "25", "--seed", "17", "--workers", "1",
           "--request-timeout", "10", "--no-color", "--generation-database", "none",
           "--report", "json", "--report-json-path", str(report)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=float(budget) + 240,
                         cwd=tmp_path)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-6000:]
    assert "No issues found" in out or "passed" in out, out[-3000:]
    assert "500" not in json.dumps(_statuses(svc)), svc.logs()[-3000:]


def _statuses(svc) -> list[str]:
    """Every HTTP status label the server counted (none may be a 500)."""
    import httpx

    text = httpx.get(f"{svc.url}/metrics", timeout=10).text
    return sorted({line.split('status="', 1)[1].split('"', 1)[0] for line in text.splitlines()
                   if line.startswith("koopline_http_request_duration_seconds_count")})
