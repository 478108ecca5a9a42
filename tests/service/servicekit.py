"""Helpers of the service tests: a toy 3-stage line, toy bundles, and real `koopline serve`
processes on free loopback ports (imported by the tests as ``servicekit``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from koopline.model_store.bundle import write_bundle
from koopline.model_store.mean_path import random_mean_path
from koopline.model_store.registry import Registry
from koopline.model_store.schema import StageSchema

ROOT = Path(__file__).resolve().parents[2]
API_TOKEN = "tok-api-0123456789abcdef"
API_TOKEN_2 = "tok-api-second-0123456789"
ADMIN_TOKEN = "tok-admin-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {API_TOKEN}"}
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def toy_schema() -> StageSchema:
    """A 3-stage line shaped like the R2R one: stage 1 uncontrolled, stages 2 and 3 with one
    controllable input each, q2 and q3 tracking q1 (measured at stage 1 if posted)."""
    def inp(name, lo, hi, **kw):
        return {"name": name, "unit": "u", "physical_range": [lo, hi], **kw}

    return StageSchema.model_validate({
        "line": "toy3",
        "stages": [
            {"name": "I", "inputs": [inp("a1", 0, 10), inp("b1", 20, 80)],
             "qualities": [{"name": "q1", "unit": "um", "physical_range": [0, 100]}]},
            {"name": "II", "inputs": [inp("u2", 0, 10, controllable=True, bounds=[1, 9]),
                                      inp("b2", 20, 80)],
             "qualities": [{"name": "q2", "unit": "um", "physical_range": [0, 100],
                            "target": {"kind": "track", "quality": "q1"}}]},
            {"name": "III", "inputs": [inp("u3", 0, 10, controllable=True, bounds=[1, 9]),
                                       inp("b3", 20, 80)],
             "qualities": [{"name": "q3", "unit": "um", "physical_range": [0, 100],
                            "target": {"kind": "track", "quality": "q1"}}]},
        ],
    })


def stage_inputs(k: int, shift: float = 0.0) -> dict[str, float]:
    """Valid measurements of stage k near the nominal point (mid-range)."""
    return {1: {"a1": 5.0 + shift, "b1": 50.0}, 2: {"u2": 5.0, "b2": 50.0 + shift},
            3: {"u3": 5.0, "b3": 50.0}}[k]


def write_toy_bundle(root: Path, version: str, seed: int) -> None:
    reg = Registry(root)
    staged = root.parent / f"staged-{version}"
    write_bundle(staged, schema=toy_schema(), mean_path=random_mean_path(toy_schema(), seed=seed,
                 latent_dim=6, hidden=8), kind="sdk", version=version)
    reg.publish(staged)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServeProcess:
    """A real `koopline serve` child process on free loopback ports."""

    def __init__(self, registry: Path, solver_cache: Path, log_dir: Path, **env: str) -> None:
        self.http_port, self.grpc_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.grpc = f"127.0.0.1:{self.grpc_port}"
        self.env = {
            **os.environ,
            "KOOPLINE_MODEL_STORE": str(registry),
            "KOOPLINE_SOLVER_CACHE": str(solver_cache),
            "KOOPLINE_HTTP_PORT": str(self.http_port),
            "KOOPLINE_GRPC_PORT": str(self.grpc_port),
            "KOOPLINE_API_TOKENS": f"{API_TOKEN},{API_TOKEN_2}",
            "KOOPLINE_ADMIN_TOKEN": ADMIN_TOKEN,
            "KOOPLINE_DRAIN_S": "0.5",
            # the test machine is shared: no post is refused for its load (a test of
            # admission control sets its own deadline)
            "KOOPLINE_DEFAULT_DEADLINE_MS": "10000", "KOOPLINE_GRPC_MAX_PENDING": "1000",
            "KOOPLINE_REDIS_TIMEOUT_MS": "500",
            "PYTHONUNBUFFERED": "1",
            **env,
        }
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"serve-{self.http_port}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "koopline", "serve"], cwd=ROOT, env=self.env,
            stdout=self._log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 60.0) -> float:
        """Seconds until /readyz answers 200 (raises if the process dies or times out)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve exited with {self.proc.returncode}:\n{self.logs()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return time.monotonic() - t0
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise TimeoutError(f"serve not ready after {timeout} s:\n{self.logs()}")

    def wait_listening(self, timeout: float = 30.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve exited with {self.proc.returncode}:\n{self.logs()}")
            try:
                httpx.get(f"{self.url}/healthz", timeout=1.0)
                return
            except httpx.TransportError:
                time.sleep(0.05)
        raise TimeoutError(f"serve not listening after {timeout} s:\n{self.logs()}")

    def logs(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def log_records(self) -> list[dict]:
        out = []
        for line in self.logs().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return out

    def stop(self, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode



def post(svc: ServeProcess, k: int, body: dict, headers: dict | None = None, **kw) -> httpx.Response:
    return httpx.post(f"{svc.url}/stages/{k}/measurements", json=body,
                      headers={**AUTH, **(headers or {})}, timeout=10.0, **kw)
