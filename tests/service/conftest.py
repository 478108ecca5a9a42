"""Fixtures of the service tests (helpers live in servicekit.py, next to this file)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from koopline.model_store.registry import Registry  # noqa: E402
from servicekit import ServeProcess, write_toy_bundle  # noqa: E402


@pytest.fixture(scope="session")
def solver_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("solver-cache")


@pytest.fixture(scope="session")
def toy_registry(tmp_path_factory) -> Path:
    """A registry with toy bundles v1 (active) and v2; a corrupt copy v-bad."""
    root = tmp_path_factory.mktemp("registry") / "bundles"
    write_toy_bundle(root, "v1", seed=1)
    write_toy_bundle(root, "v2", seed=2)
    write_toy_bundle(root, "v-bad", seed=3)
    w = root / "v-bad" / "weights.npz"
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0xFF
    w.write_bytes(bytes(data))
    Registry(root).activate("v1")
    return root


@pytest.fixture
def spawn(toy_registry, solver_cache, tmp_path):
    """Factory of serve processes (stopped at teardown)."""
    procs: list[ServeProcess] = []

    def make(registry: Path | None = None, **env: str) -> ServeProcess:
        p = ServeProcess(registry or toy_registry, solver_cache, tmp_path / "logs", **env)
        procs.append(p)
        return p

    yield make
    for p in procs:
        p.stop()


@pytest.fixture(scope="module")
def service(toy_registry, solver_cache, tmp_path_factory):
    """One ready serve process (memory state) shared by a test module."""
    p = ServeProcess(toy_registry, solver_cache, tmp_path_factory.mktemp("logs"),
                     KOOPLINE_LINES="default,line-b")
    try:
        p.wait_ready()
        yield p
    finally:
        p.stop()


@pytest.fixture(scope="session")
def native_front() -> Path:
    """The compiled gRPC front (built by `make test`, which requires it where Debian's gRPC
    C++ packages are or can be installed: KLTEST_REQUIRE_LOADGEN=1); skipped elsewhere."""
    import os

    from koopline.model_store.settings import KooplineSettings
    from koopline.service.grpc_api.native import NativeBuildError, build_front

    try:
        return build_front(KooplineSettings().tools_dir)
    except NativeBuildError as e:
        if os.environ.get("KLTEST_REQUIRE_LOADGEN"):
            raise
        pytest.skip(f"the compiled gRPC front cannot be built here: {e}")


@pytest.fixture(scope="module", params=["native", "python"])
def grpc_service(request, toy_registry, solver_cache, tmp_path_factory):
    """One ready serve process (memory state) per gRPC front, shared by a test module."""
    if request.param == "native":
        request.getfixturevalue("native_front")
    p = ServeProcess(toy_registry, solver_cache, tmp_path_factory.mktemp("logs"),
                     KOOPLINE_LINES="default,line-b", KOOPLINE_GRPC_FRONT=request.param)
    try:
        p.wait_ready()
        yield p
    finally:
        p.stop()
