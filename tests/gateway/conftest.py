"""Fixtures of the gateway tests: a real `koopline serve` on the shipped SDK bundle
(servicekit's ServeProcess), secrets, a short Γ1-step scenario (helpers: gatewaykit.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))

from gatewaykit import QUICK, ROOT  # noqa: E402
from koopline.bench.opcua_loop import Secrets  # noqa: E402
from servicekit import API_TOKEN, ServeProcess  # noqa: E402


@pytest.fixture(scope="session")
def scenario_file(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("scenario") / "quick.json"
    f.write_text(json.dumps([QUICK]))
    return f


@pytest.fixture(scope="session")
def secrets_(tmp_path_factory) -> Secrets:
    return Secrets.create(tmp_path_factory.mktemp("secrets"), token=API_TOKEN)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = ServeProcess(ROOT / "model_store" / "bundles", ROOT / ".cache" / "solvers",
                       tmp_path_factory.mktemp("serve-logs"), KOOPLINE_ACCESS_LOG="false")
    try:
        svc.wait_ready(timeout=300)
        yield svc
    finally:
        svc.stop()


