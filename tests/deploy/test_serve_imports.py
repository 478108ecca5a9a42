"""`koopline serve` runs without the packages the serving image leaves out (the `sim` and
`train` extras): a real serve process in which importing any of them raises, serving the
shipped bundle over HTTP."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
#: what the serving image does not install (requirements/serve.lock)
LEFT_OUT = ("torch", "scipy", "pyarrow", "tqdm", "matplotlib", "sklearn", "grpc_tools")

_BLOCKED_SERVE = f"""
import importlib.abc, sys
class _Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {LEFT_OUT!r}:
            raise ImportError(f"{{name}} is not in the serving image")
        return None
sys.meta_path.insert(0, _Blocked())
from koopline.cli import main
sys.exit(main(["serve"]))
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_answers_without_the_left_out_packages(tmp_path: Path):
    http = _port()
    env = {**os.environ, "KOOPLINE_HTTP_PORT": str(http), "KOOPLINE_GRPC_PORT": str(_port()),
           "KOOPLINE_AUTH": "off", "KOOPLINE_ACCESS_LOG": "false",
           "KOOPLINE_LATENCY_BUDGET_MS": "100"}
    log = tmp_path / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-c", _BLOCKED_SERVE], cwd=tmp_path, env=env,
                                stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{http}"
    try:
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, f"serve exited {proc.returncode}:\n{log.read_text()}"
            assert time.monotonic() - t0 < 180, f"not ready:\n{log.read_text()}"
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        nominal = httpx.get(f"{url}/schema", timeout=5).json()["nominal_inputs"]
        r = httpx.post(f"{url}/stages/1/measurements", timeout=10,
                       json={"product_id": "no-extras-1", "measurements": nominal["1"]})
        assert r.status_code == 200 and r.json()["commands"], r.text
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert "is not in the serving image" not in log.read_text()
