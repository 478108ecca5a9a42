"""The house rules, enforced: import direction, one namespace, settings in one place.

- the plant is never the model (the simulator reads only the line format and the wire
  contracts);
- the serving process never loads torch;
- nothing in the runtime packages (``service``, ``model_store``, ``simulator``) imports the
  benchmark and load tooling (``bench``) or the edges (``koopline.cli``, ``koopline.demo``,
  ``koopline.serve_process``);
- every import of the project's own code goes through the ``koopline`` namespace;
- ``KOOPLINE_*`` variables are read only by the ``settings.py`` modules.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
AREAS = ("service", "model_store", "simulator", "bench", "koopline", "gateway")
RUNTIME = ("service", "model_store", "simulator", "gateway")
EDGES = ("koopline.cli", "koopline.demo", "koopline.serve_process", "koopline.bench",
         "koopline.shadow")

# torch-free modules of model_store that the simulator/service may read
MODEL_STORE_TORCH_FREE = {"koopline.model_store.schema", "koopline.model_store.mean_path",
                          "koopline.model_store.bundle", "koopline.model_store.registry",
                          "koopline.model_store.provenance", "koopline.model_store.settings",
                          "koopline.model_store.dataset", "koopline.model_store.units",
                          "koopline.model_store.drafting", "koopline.model_store.scoring",
                          "koopline.model_store.evaluate"}


def _files(area: str) -> list[Path]:
    return [p for p in (ROOT / area).rglob("*.py") if "generated" not in p.parts]


def _imports(area: str) -> list[tuple[Path, str]]:
    out = []
    for path in _files(area):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                out += [(path, a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                out.append((path, node.module))
                out += [(path, f"{node.module}.{a.name}") for a in node.names]
    return out


def _within(mod: str, prefixes) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in prefixes)


def test_own_code_is_imported_through_the_koopline_namespace():
    bad = [(p, m) for area in AREAS + ("tests",) for p, m in _imports(area)
           if m.split(".")[0] in ("service", "simulator", "model_store", "bench")]
    assert not bad, f"imports outside the koopline namespace: {bad}"


def test_simulator_imports_neither_model_nor_controller():
    bad = []
    for path, mod in _imports("simulator"):
        if mod.split(".")[0] in ("torch", "sklearn"):
            bad.append((path, mod))
        # the line-description format, provenance and the offline settings only
        if _within(mod, ["koopline.model_store"]) and mod != "koopline.model_store" and not _within(
                mod, ["koopline.model_store.schema", "koopline.model_store.provenance",
                      "koopline.model_store.settings"]):
            bad.append((path, mod))
        # the service's wire contracts only: JSON models and the generated gRPC stubs
        if _within(mod, ["koopline.service"]) and mod != "koopline.service" and not _within(
                mod, ["koopline.service.contracts", "koopline.service.grpc_api.codegen"]):
            bad.append((path, mod))
    assert not bad, f"simulator imports model/controller code: {bad}"


def test_gateway_reads_only_the_wire_contracts_and_the_line_format():
    """The gateway is a client: the service's wire contracts and stubs, the schema format and
    its own modules; never the controller, the model or the plant (and nothing R2R)."""
    allowed = ["koopline.gateway", "koopline.model_store.schema", "koopline.service.contracts",
               "koopline.service.grpc_api.codegen"]
    bad = [(p, m) for p, m in _imports("gateway") if m.split(".")[0] in ("koopline", "torch",
           "sklearn", "casadi") and m != "koopline" and not _within(m, allowed)
           and m not in ("koopline.service", "koopline.model_store")]
    assert not bad, f"gateway imports beyond the wire contracts: {bad}"
    text = " ".join(p.read_text() for p in _files("gateway")).lower()
    for word in ("r2r", "pitch", "tension", "gamma"):
        assert word not in text, f"the gateway's code mentions {word!r}: it must stay line-agnostic"


def test_service_never_imports_torch_statically():
    bad = []
    for path, mod in _imports("service"):
        if mod.split(".")[0] in ("torch", "sklearn"):
            bad.append((path, mod))
        if _within(mod, ["koopline.model_store"]) and mod != "koopline.model_store" and not _within(
                mod, MODEL_STORE_TORCH_FREE):
            bad.append((path, mod))
        if _within(mod, ["koopline.simulator"]):
            bad.append((path, mod))
    assert not bad, f"service imports torch, torch-side model_store or the simulator: {bad}"


def test_model_store_imports_neither_service_nor_simulator():
    bad = [(p, m) for p, m in _imports("model_store")
           if _within(m, ["koopline.service", "koopline.simulator"])]
    assert not bad, f"model_store imports the online side or the plant: {bad}"


def test_runtime_packages_never_import_bench_or_the_edges():
    bad = [(p, m) for area in RUNTIME for p, m in _imports(area) if _within(m, EDGES)]
    assert not bad, f"runtime packages import bench tooling or the CLI/demo: {bad}"


def _environment_reads(path: Path) -> list[str]:
    """``KOOPLINE_*`` names read through os.environ / os.getenv in one file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = []
    # module constants naming a variable (ENV = "KOOPLINE_X"; os.environ.get(ENV))
    constants = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign)
                 and isinstance(n.value, ast.Constant) and isinstance(n.value.value, str)
                 for t in n.targets if isinstance(t, ast.Name)}

    def koopline_str(node) -> str | None:
        if isinstance(node, ast.Name):
            value = constants.get(node.id)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            value = node.value
        else:
            return None
        return value if value.startswith("KOOPLINE_") else None

    def is_environ(node) -> bool:
        return (isinstance(node, ast.Attribute) and node.attr == "environ") or (
            isinstance(node, ast.Name) and node.id == "environ")

    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and node.args:
            f = node.func
            getter = (isinstance(f, ast.Attribute) and f.attr in ("get", "pop", "setdefault")
                      and is_environ(f.value)) or (
                isinstance(f, ast.Attribute) and f.attr == "getenv") or (
                isinstance(f, ast.Name) and f.id == "getenv")
            if getter and (n := koopline_str(node.args[0])):
                names.append(n)
        elif isinstance(node, ast.Subscript) and is_environ(node.value) \
                and isinstance(node.ctx, ast.Load) and (n := koopline_str(node.slice)):
            names.append(n)
        elif isinstance(node, ast.Compare) and any(is_environ(c) for c in node.comparators) \
                and (n := koopline_str(node.left)):
            names.append(n)
    return names


def test_koopline_variables_are_read_only_by_settings_modules():
    bad = [(str(p.relative_to(ROOT)), n) for area in AREAS for p in _files(area)
           if p.name != "settings.py" for n in _environment_reads(p)]
    assert not bad, f"KOOPLINE_* read outside a settings.py module: {bad}"


def test_the_environment_check_sees_reads():
    """The checker above would catch a read (it is not vacuous)."""
    probe = ROOT / "tests" / "_probe_env_read.py"
    probe.write_text("import os\nfrom os import environ, getenv\nENV = 'KOOPLINE_V'\n"
                     "a = os.environ.get('KOOPLINE_X')\nb = os.environ['KOOPLINE_Y']\n"
                     "c = getenv('KOOPLINE_Z')\nd = 'KOOPLINE_W' in environ\n"
                     "e = os.environ.get(ENV)\n")
    try:
        assert sorted(_environment_reads(probe)) == ["KOOPLINE_V", "KOOPLINE_W", "KOOPLINE_X",
                                                     "KOOPLINE_Y", "KOOPLINE_Z"]
    finally:
        probe.unlink()


def _no_heavy_modules(mods: list[str]) -> str:
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'sklearn'))\n"
        "print(','.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_importing_every_service_module_loads_no_torch():
    mods = sorted(
        ".".join(("koopline", *p.relative_to(ROOT).with_suffix("").parts)).removesuffix(".__init__")
        for p in _files("service") if p.name != "__main__.py"
    )
    assert _no_heavy_modules(mods) == "", "torch loaded by service modules"


def test_model_store_readers_are_torch_free():
    assert _no_heavy_modules(sorted(m for m in MODEL_STORE_TORCH_FREE if (
        ROOT / m.removeprefix("koopline.").replace(".", "/")).with_suffix(".py").exists())) == ""


def test_shadow_is_a_client_of_the_wire_contracts_only():
    """`koopline shadow` talks to a service like a gateway: the service's contracts, the
    torch-free line format and dataset readers, never the controller, the model or the plant."""
    path = ROOT / "koopline" / "shadow.py"
    bad = [m for p, m in _imports("koopline") if p == path and (
        m.split(".")[0] in ("torch", "sklearn", "casadi")
        or (_within(m, ["koopline.service"]) and not _within(m, ["koopline.service.contracts"])
            and m != "koopline.service")
        or (_within(m, ["koopline.model_store"]) and m != "koopline.model_store"
            and not _within(m, MODEL_STORE_TORCH_FREE))
        or _within(m, ["koopline.simulator", "koopline.bench"]))]
    assert not bad, f"koopline.shadow imports beyond the wire contracts: {bad}"
    assert _no_heavy_modules(["koopline.shadow"]) == "", "koopline.shadow loads torch"
