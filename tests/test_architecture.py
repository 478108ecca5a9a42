"""Import direction: the plant is never the model, and the serving process never loads torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# torch-free modules of model_store that the simulator/service may read
MODEL_STORE_TORCH_FREE = {"model_store.schema", "model_store.mean_path", "model_store.bundle",
                          "model_store.registry", "model_store.results"}


def _imports(pkg: str) -> list[tuple[Path, str]]:
    out = []
    for path in (ROOT / pkg).rglob("*.py"):
        if "generated" in path.parts:
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                out += [(path, a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                out.append((path, node.module))
                out += [(path, f"{node.module}.{a.name}") for a in node.names]
    return out


def test_simulator_imports_neither_model_nor_controller():
    bad = []
    for path, mod in _imports("simulator"):
        top = mod.split(".")[0]
        if top == "torch" or top == "sklearn":
            bad.append((path, mod))
        # the line-description format and the results-file helper only
        allowed = ("model_store.schema", "model_store.results")
        if top == "model_store" and mod != "model_store" and not any(
            mod == m or mod.startswith(m + ".") for m in allowed
        ):
            bad.append((path, mod))
        # the service's wire contracts only: JSON models and the generated gRPC stubs
        if top == "service" and not (mod == "service" or mod.startswith("service.contracts")
                                     or mod.startswith("service.grpc_api.codegen")):
            bad.append((path, mod))
    assert not bad, f"simulator imports model/controller code: {bad}"


def test_service_never_imports_torch_statically():
    bad = []
    for path, mod in _imports("service"):
        top = mod.split(".")[0]
        if top in ("torch", "sklearn"):
            bad.append((path, mod))
        if top == "model_store" and mod != "model_store" and not any(
            mod == m or mod.startswith(m + ".") for m in MODEL_STORE_TORCH_FREE
        ):
            bad.append((path, mod))
    assert not bad, f"service imports torch or torch-side model_store modules: {bad}"


def test_importing_every_service_module_loads_no_torch():
    mods = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for p in (ROOT / "service").rglob("*.py")
        if "generated" not in p.parts and p.name != "__main__.py"
    )
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'sklearn'))\n"
        "print(','.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"torch loaded by service modules: {r.stdout}"


def test_model_store_readers_are_torch_free():
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in sorted(MODEL_STORE_TORCH_FREE) if (ROOT / (m.replace('.', '/') + '.py')).exists())
        + "print('torch' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
