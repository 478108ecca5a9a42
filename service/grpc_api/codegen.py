"""Generate the Python gRPC code of ``koopline.proto`` into ``generated/`` (idempotent).

Generation is a build step: ``setup.py``'s build_py calls :func:`ensure_generated` (so
``pip install``, ``pip wheel`` and an editable install all produce and ship the stubs), and
``python -m koopline.service.grpc_api.codegen`` (the Makefile's ``proto`` target) does the
same by hand.  It regenerates only when the .proto or the protoc version changed (a stamp
file records both); concurrent callers are serialised by a file lock and the files are moved
into place atomically.  At run time :func:`stubs` only imports: nothing is written into the
installed package (a read-only site-packages or root file system works).

This module is stdlib-only at import (``grpc_tools`` is imported inside the generator), so
``setup.py`` can load it by path before anything is installed.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path
from types import ModuleType

__all__ = ["GENERATED", "PROTO", "ensure_generated", "stubs"]

log = logging.getLogger(__name__)

HERE = Path(__file__).resolve().parent
PROTO = HERE / "koopline.proto"
GENERATED = HERE / "generated"
_PKG = "koopline.service.grpc_api.generated"
_STAMP = GENERATED / ".stamp"
_FILES = ("koopline_pb2.py", "koopline_pb2_grpc.py", "koopline_pb2.pyi")


def _wanted_stamp() -> str:
    try:
        from importlib.metadata import version

        tools = version("grpcio-tools")
    except Exception:  # noqa: BLE001 - not installed: the stamp cannot match, generation fails
        tools = "absent"
    return hashlib.sha256(PROTO.read_bytes()).hexdigest() + " grpcio-tools " + tools


def _up_to_date() -> bool:
    return (_STAMP.is_file() and _STAMP.read_text() == _wanted_stamp()
            and all((GENERATED / f).is_file() for f in _FILES[:2]))


def _have_files() -> bool:
    return all((GENERATED / f).is_file() for f in _FILES[:2])


def ensure_generated(force: bool = False) -> bool:
    """Generate the code if missing or stale; returns True if it (re)generated."""
    if not force and _up_to_date():
        return False
    GENERATED.mkdir(exist_ok=True)
    lock_path = GENERATED / ".lock"
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not force and _up_to_date():
            return False
        try:
            from grpc_tools import protoc
        except ImportError:
            if _have_files():  # a built image without the tools: use what the build made
                return False
            raise RuntimeError(
                "service/grpc_api/generated is missing and grpcio-tools is not installed: "
                "install it (it is a build requirement of koopline) and run `make proto`") from None
        import grpc_tools

        with tempfile.TemporaryDirectory(prefix="koopline-proto-") as tmp:
            # stage the .proto at its package path, so the generated imports are absolute
            src_dir = Path(tmp, "src", *_PKG.split("."))
            src_dir.mkdir(parents=True)
            shutil.copy(PROTO, src_dir / "koopline.proto")
            out = Path(tmp, "out")
            out.mkdir()
            include = Path(grpc_tools.__file__).parent / "_proto"
            rel = Path(*_PKG.split("."), "koopline.proto").as_posix()
            rc = protoc.main(["grpc_tools.protoc", f"-I{Path(tmp, 'src')}", f"-I{include}",
                              f"--python_out={out}", f"--pyi_out={out}",
                              f"--grpc_python_out={out}", rel])
            if rc != 0:
                raise RuntimeError(f"protoc failed on {PROTO} (exit status {rc})")
            made = Path(out, *_PKG.split("."))
            for name in _FILES:
                tmp_dest = GENERATED / f".{name}.tmp"
                shutil.copy(made / name, tmp_dest)
                os.replace(tmp_dest, GENERATED / name)
        init = GENERATED / "__init__.py"
        if not init.is_file():
            init.write_text('"""Generated from ../koopline.proto by codegen.py; do not edit."""\n')
        _STAMP.write_text(_wanted_stamp())
        log.info("generated gRPC code from %s", PROTO.name)
        return True


def stubs() -> tuple[ModuleType, ModuleType]:
    """``(koopline_pb2, koopline_pb2_grpc)`` as the build generated them."""
    try:
        pb2 = importlib.import_module(f"{_PKG}.koopline_pb2")
        pb2_grpc = importlib.import_module(f"{_PKG}.koopline_pb2_grpc")
    except ModuleNotFoundError as e:
        raise RuntimeError(
            f"the generated gRPC code is missing ({e.name}): it is made by the build; "
            "reinstall koopline (pip install .) or, in a source tree, run `make proto`") from None
    return pb2, pb2_grpc


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    changed = ensure_generated(force="--force" in argv)
    print(f"{GENERATED}: {'generated' if changed else 'up to date'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
