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
    from koopline.demo import write_r2r_line_config

    logs = tmp_path_factory.mktemp("serve-logs")
    # the R2R line's config, as the benchmark serves it: the lagging chambers not commanded
    svc = ServeProcess(ROOT / "model_store" / "bundles", ROOT / ".cache" / "solvers", logs,
                       KOOPLINE_ACCESS_LOG="false",
                       KOOPLINE_LINE_CONFIG=str(write_r2r_line_config(logs / "lines.json")))
    try:
        svc.wait_ready(timeout=300)
        yield svc
    finally:
        svc.stop()


