"""The compiled gRPC load generator (``grpc_loadgen.cc``) and its build.

The Python gRPC client costs a fraction of a millisecond of CPU and several thread hand-offs
per call on the same 2 cores as the service, which the benchmark then books as service
latency.  ``koopline-grpc-loadgen`` drives the same load (open loop, product sequences)
through gRPC's C++ callback API.  :func:`ensure_built` compiles it once per source, .proto
and compiler into ``<project>/.cache/loadgen/<hash>/`` with ``protoc``, ``grpc_cpp_plugin``
and ``pkg-config grpc++`` (Debian: ``make loadgen-deps``, or
``apt-get install libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
pkg-config``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import uuid
from pathlib import Path

__all__ = ["SOURCE", "LoadgenUnavailable", "ensure_built"]

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "grpc_loadgen.cc"
PROTO = HERE.parent / "grpc_api" / "koopline.proto"
_ROOT = HERE.parents[1] / ".cache" / "loadgen"
_DEBIAN = ("libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler pkg-config")


class LoadgenUnavailable(RuntimeError):
    """The native load generator cannot be built here (the message says what is missing)."""


def _run(cmd: list[str], what: str, cwd: Path | None = None) -> str:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=cwd)
    except (OSError, subprocess.SubprocessError) as e:
        raise LoadgenUnavailable(f"{what}: {e}") from None
    if r.returncode != 0:
        raise LoadgenUnavailable(f"{what} failed: {(r.stderr or r.stdout).strip()[-2000:]}")
    return r.stdout


def _tools() -> tuple[str, str, str, str]:
    protoc, plugin, pkg, cxx = (shutil.which(t) for t in
                                ("protoc", "grpc_cpp_plugin", "pkg-config",
                                 os.environ.get("CXX", "g++")))
    missing = [n for n, t in (("protoc", protoc), ("grpc_cpp_plugin", plugin),
                              ("pkg-config", pkg), ("a C++ compiler", cxx)) if t is None]
    if missing:
        raise LoadgenUnavailable(f"{', '.join(missing)} not found; install {_DEBIAN} "
                                 "(make loadgen-deps)")
    if subprocess.run([pkg, "--exists", "grpc++", "protobuf"]).returncode != 0:
        raise LoadgenUnavailable(f"pkg-config knows no grpc++/protobuf; install {_DEBIAN} "
                                 "(make loadgen-deps)")
    return protoc, plugin, pkg, cxx


def ensure_built(root: Path | None = None) -> Path:
    """The path of the built generator, compiling it first when needed (about 30 s).

    Raises :class:`LoadgenUnavailable` naming what is missing or what failed."""
    protoc, plugin, pkg, cxx = _tools()
    versions = _run([protoc, "--version"], "protoc --version") + _run(
        [pkg, "--modversion", "grpc++", "protobuf"], "pkg-config --modversion") + _run(
        [cxx, "--version"], f"{cxx} --version").splitlines()[0]
    h = hashlib.sha256(SOURCE.read_bytes() + PROTO.read_bytes() + versions.encode()).hexdigest()
    directory = (root or _ROOT) / h[:20]
    exe = directory / "koopline-grpc-loadgen"
    if exe.is_file():
        return exe
    work = directory / f"tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    try:
        _run([protoc, f"-I{PROTO.parent}", f"--cpp_out={work}", f"--grpc_out={work}",
              f"--plugin=protoc-gen-grpc={plugin}", str(PROTO)], "protoc (C++ code)")
        flags = _run([pkg, "--cflags", "--libs", "grpc++", "protobuf"], "pkg-config").split()
        _run([cxx, "-std=c++17", "-O2", f"-I{work}", str(SOURCE), str(work / "koopline.pb.cc"),
              str(work / "koopline.grpc.pb.cc"), "-o", str(work / exe.name), *flags,
              "-lpthread"], f"compiling {SOURCE.name}")
        os.replace(work / exe.name, exe)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return exe
