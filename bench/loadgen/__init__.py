"""The compiled load generators (gRPC: ``grpc_loadgen.cc``; HTTP/1.1: ``http_loadgen.cc``), a
canned-answer C++ gRPC server (``canned_server.cc``, for the latency floor), and their build.

The Python gRPC client costs a fraction of a millisecond of CPU and several thread hand-offs
per call on the same 2 cores as the service, which the benchmark then books as service
latency.  ``koopline-grpc-loadgen`` drives the same load (open loop, product sequences)
through gRPC's C++ callback API.  :func:`ensure_built` compiles both programs once per
sources, .proto and compiler into ``<tools_dir>/loadgen/<hash>/`` (the settings'
``tools_dir``: ``KOOPLINE_TOOLS_DIR``, else ``user_cache_dir('koopline')/tools``) with
``protoc``, ``grpc_cpp_plugin`` and ``pkg-config grpc++`` (Debian: ``make loadgen`` installs :data:`DEBIAN_PACKAGES` when
missing, then builds).

``koopline-http-loadgen`` (:data:`HTTP_GENERATOR`) is the same load over HTTP/1.1 keep-alive
connections (POSIX sockets and epoll, the C++ standard library alone): it needs only a C++
compiler (``$CXX``, else ``g++``) and is built apart, into ``<tools_dir>/loadgen/http-<hash>/``.
Both generators read one plan format (``plan.h``: a fixed rate, or phases) and print one
result line per post; see the header comments of the ``.cc`` files and
:mod:`koopline.bench.overload`.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import uuid
from pathlib import Path

from koopline.model_store.settings import default_tools_dir
from koopline.service.grpc_api.native import (
    DEBIAN_PACKAGES,
    NativeBuildError,
    build_programs,
    grpc_build_tools,
)

__all__ = ["CANNED", "DEBIAN_PACKAGES", "GENERATOR", "HTTP_GENERATOR", "LoadgenUnavailable",
           "drive", "ensure_built", "missing_tools"]

HERE = Path(__file__).resolve().parent
GENERATOR = "koopline-grpc-loadgen"
CANNED = "koopline-grpc-canned"
HTTP_GENERATOR = "koopline-http-loadgen"
_SOURCES = {GENERATOR: HERE / "grpc_loadgen.cc", CANNED: HERE / "canned_server.cc"}
_HTTP_SOURCES = {HTTP_GENERATOR: HERE / "http_loadgen.cc"}
#: headers every program's hash covers
_HEADERS = (HERE / "plan.h",)


class LoadgenUnavailable(NativeBuildError):
    """The native load generator cannot be built here (the message says what is missing)."""


def drive(exe: Path, plan: str, timeout_s: float, on_warm=None) -> tuple[str, int | None]:
    """Run a compiled generator on `plan` (its stdin protocol): wait for its "warm" line, call
    `on_warm` (e.g. to read the server's metrics), say "go" and return (its stdout, its exit
    status).  RuntimeError with the generator's own message when it refuses the plan or
    exits before the warm-up ends; it is killed if it outlives `timeout_s` after "go"."""
    import subprocess
    import tempfile

    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=err, text=True)
        try:
            try:
                proc.stdin.write(plan)
                proc.stdin.flush()
            except BrokenPipeError:  # it refused the plan: its message says why
                pass
            if proc.stdout.readline().strip() != "warm":
                proc.wait(10)
                err.seek(0)
                raise RuntimeError(f"{exe.name} exited with status {proc.returncode}: "
                                   f"{err.read().strip()[-1000:]}")
            if on_warm is not None:
                on_warm()
            out, _ = proc.communicate("go\n", timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    return out, proc.returncode


def _run(cmd: list[str], what: str, cwd: Path | None = None) -> str:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=cwd)
    except (OSError, subprocess.SubprocessError) as e:
        raise LoadgenUnavailable(f"{what}: {e}") from None
    if r.returncode != 0:
        raise LoadgenUnavailable(f"{what} failed: {(r.stderr or r.stdout).strip()[-2000:]}")
    return r.stdout


def missing_tools() -> str | None:
    """Why the programs cannot be built here, or None when the tools are all there."""
    try:
        grpc_build_tools("make loadgen")
    except NativeBuildError as e:
        return str(e)
    return None


def ensure_built(name: str = GENERATOR, tools_dir: Path | None = None) -> Path:
    """The path of program `name` (:data:`GENERATOR` or :data:`CANNED`: compiling both first
    when needed, about 30 s; :data:`HTTP_GENERATOR`: a few seconds, a C++ compiler alone)
    in `tools_dir` (default: the user's cache; the tools are probed once per process).

    Raises :class:`LoadgenUnavailable` naming what is missing or what failed."""
    if name not in _SOURCES and name not in _HTTP_SOURCES:
        raise ValueError(f"unknown program {name!r}; known: "
                         f"{sorted([*_SOURCES, *_HTTP_SOURCES])}")
    root = Path(tools_dir) if tools_dir is not None else default_tools_dir()
    return (_built(root) if name in _SOURCES else _built_http(root)) / name


def _compiler() -> str:
    cxx = os.environ.get("CXX", "g++")
    path = shutil.which(cxx)
    if path is None:
        raise LoadgenUnavailable(f"no C++ compiler: {cxx!r} not found (set CXX or install g++)")
    return path


def _sources_hash(sources, extra: str) -> str:
    return hashlib.sha256(b"".join(src.read_bytes() for src in (*sources, *_HEADERS))
                          + extra.encode()).hexdigest()


@functools.cache
def _built_http(tools_dir: Path) -> Path:
    """The build directory of the HTTP generator, built now where it is not yet."""
    cxx = _compiler()
    version = _run([cxx, "--version"], f"{cxx} --version").splitlines()[0]
    h = _sources_hash(_HTTP_SOURCES.values(), version)
    directory = tools_dir / "loadgen" / f"http-{h[:20]}"
    if all((directory / exe).is_file() for exe in _HTTP_SOURCES):
        return directory
    work = directory / f"tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    try:
        for exe, src in _HTTP_SOURCES.items():
            _run([cxx, "-std=c++17", "-O2", f"-I{HERE}", str(src), "-o", str(work / exe)],
                 f"compiling {src.name}")
        for exe in _HTTP_SOURCES:
            os.replace(work / exe, directory / exe)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return directory


@functools.cache
def _built(tools_dir: Path) -> Path:
    """The build directory holding every program, built now where it is not yet."""
    try:
        directory = build_programs(_SOURCES, tools_dir / "loadgen", headers=_HEADERS,
                                   hint="make loadgen")
    except NativeBuildError as e:
        raise LoadgenUnavailable(str(e)) from None
    assert directory is not None
    return directory
