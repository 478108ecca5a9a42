"""Packaging glue that pyproject.toml cannot express.

- The repository's top-level folders (``service/``, ``simulator/``, ``model_store/``,
  ``bench/``, ``gateway/``) are installed under one ``koopline`` namespace, so the distribution claims no
  generic top-level name.
- The gRPC stubs are generated from ``service/grpc_api/koopline.proto`` at build time (a
  build requirement pins grpcio-tools) and shipped; nothing is generated at run time.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).resolve().parent
AREAS = ("service", "simulator", "model_store", "bench", "gateway")


def _packages() -> tuple[list[str], dict[str, str]]:
    packages = ["koopline"]
    for area in AREAS:
        packages += ["koopline." + p for p in find_packages(include=[area, area + ".*"])]
    return packages, {"koopline": "koopline", **{f"koopline.{a}": a for a in AREAS}}


def _generate_stubs() -> None:
    """The gRPC stubs, into the source tree (idempotent: a stamp keys them on the .proto and
    the grpcio-tools version), before setuptools looks for the packages."""
    spec = importlib.util.spec_from_file_location(
        "_koopline_codegen", HERE / "service" / "grpc_api" / "codegen.py")
    codegen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(codegen)
    codegen.ensure_generated()


_generate_stubs()
packages, package_dir = _packages()
setup(packages=packages, package_dir=package_dir)
