"""Helpers of the service tests: a toy 3-stage line, toy bundles, and real `koopline serve`
processes on free loopback ports (imported by the tests as ``servicekit``)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
from koopline.model_store.bundle import write_bundle
from koopline.model_store.mean_path import random_mean_path
from koopline.model_store.registry import Registry
from koopline.model_store.schema import StageSchema

from koopline import serve_process
from koopline.serve_process import free_port

__all__ = ["ADMIN", "ADMIN_TOKEN", "API_TOKEN", "API_TOKEN_2", "AUTH", "ROOT", "ServeProcess",
           "free_port", "in_process_runtime", "post", "stage_inputs", "toy_schema",
           "write_toy_bundle"]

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


class ServeProcess(serve_process.ServeProcess):
    """A real `koopline serve` child process on free loopback ports, serving `registry`
    with the test tokens; `env`: more KOOPLINE_* (or other) variables."""

    def __init__(self, registry: Path, solver_cache: Path, log_dir: Path, **env: str) -> None:
        # ports a test names (several processes on one port) win over fresh ones
        http_port = int(env.pop("KOOPLINE_HTTP_PORT", free_port()))
        ports = {"grpc_port": int(env.pop("KOOPLINE_GRPC_PORT"))} if "KOOPLINE_GRPC_PORT" in env else {}
        # the test machine is shared: no post is refused for its load (a test of admission
        # control sets its own deadline through `env`)
        env = {"KOOPLINE_DEFAULT_DEADLINE_MS": "10000", "KOOPLINE_GRPC_MAX_PENDING": "1000",
               "KOOPLINE_REDIS_TIMEOUT_MS": "500", **env}
        super().__init__(
            {"model_store": registry, "solver_cache": solver_cache, "http_port": http_port,
             "api_tokens": [API_TOKEN, API_TOKEN_2], "admin_token": ADMIN_TOKEN,
             "drain_s": 0.5, **ports},
            env=env, log_path=log_dir / f"serve-{http_port}-{uuid.uuid4().hex[:6]}.log", cwd=ROOT)

    def wait_ready(self, timeout: float = 60.0) -> float:
        return super().wait_ready(timeout)


def post(svc: ServeProcess, k: int, body: dict, headers: dict | None = None, **kw) -> httpx.Response:
    return httpx.post(f"{svc.url}/stages/{k}/measurements", json=body,
                      headers={**AUTH, **(headers or {})}, timeout=10.0, **kw)


@contextmanager
def in_process_runtime(registry: Path, solver_cache: Path, **settings) -> Iterator:
    """A ready :class:`ServiceRuntime` in this process over `registry` (`settings`: more
    ServiceSettings fields), closed afterwards."""
    import pytest
    from koopline.service.runtime import ServiceRuntime
    from koopline.service.settings import ServiceSettings

    mp = pytest.MonkeyPatch()
    mp.setenv("KOOPLINE_SOLVER_CACHE", str(solver_cache))
    rt = ServiceRuntime(ServiceSettings(model_store=registry, **settings))
    try:
        rt.start()
        rt._loader.join()
        assert rt.is_ready(), rt.slot.last_error
        yield rt
    finally:
        rt.close()
        mp.undo()


def until(pred, timeout: float = 10.0):
    """`pred()`'s first true value, polled every 50 ms; AssertionError after `timeout` s."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout} s")


def metric(svc: ServeProcess, name: str, **labels) -> float:
    """The sum of `name`'s samples in the service's /metrics whose labels include `labels`."""
    total = 0.0
    for line in httpx.get(f"{svc.url}/metrics", timeout=10).text.splitlines():
        head, _, value = line.rpartition(" ")
        if head.split("{", 1)[0] == name and all(f'{k}="{v}"' in head for k, v in labels.items()):
            total += float(value)
    return total
