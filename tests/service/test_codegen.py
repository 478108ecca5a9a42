"""The gRPC code is generated from the .proto, idempotently, and never committed."""

from __future__ import annotations

import subprocess
from pathlib import Path

from koopline.service.grpc_api import codegen

ROOT = Path(__file__).resolve().parents[2]


def test_codegen_is_idempotent_and_stubs_load():
    codegen.ensure_generated()
    before = (codegen.GENERATED / "koopline_pb2.py").stat().st_mtime_ns
    assert codegen.ensure_generated() is False
    assert (codegen.GENERATED / "koopline_pb2.py").stat().st_mtime_ns == before
    pb2, pb2_grpc = codegen.stubs()
    assert "QualityControl" in pb2.DESCRIPTOR.services_by_name
    assert hasattr(pb2_grpc, "QualityControlStub")


def test_generated_code_is_ignored_by_git():
    r = subprocess.run(["git", "check-ignore", "-q", "service/grpc_api/generated/koopline_pb2.py"],
                       cwd=ROOT)
    assert r.returncode == 0
