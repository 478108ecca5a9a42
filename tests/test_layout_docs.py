"""The README's layout table matches the tree: one row per top-level folder, the namespace
mapping of setup.py, and every path it names exists; service/README.md names the files of
service/ that exist."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    nxt = text.find("\n## ", start + len(heading))
    return text[start:nxt if nxt >= 0 else None]


def _top_level_folders() -> set[str]:
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return {f.split("/")[0] for f in files if "/" in f and not f.startswith(".")}


def test_readme_layout_table_matches_the_tree():
    layout = _section((ROOT / "README.md").read_text(), "## Layout")
    rows = [line.split("|")[1:-1] for line in layout.splitlines()
            if line.startswith("| `") and line.split("|")[1].strip().endswith("/`")]
    folders = {r[0].strip().strip("`").rstrip("/") for r in rows}
    assert folders == _top_level_folders()
    setup = ast.parse((ROOT / "setup.py").read_text())
    (areas,) = [ast.literal_eval(n.value) for n in setup.body if isinstance(n, ast.Assign)
                and any(getattr(t, "id", None) == "AREAS" for t in n.targets)]
    installed = {r[0].strip().strip("`").rstrip("/"): r[1].strip().strip("`") for r in rows}
    assert set(areas) <= folders
    for area in areas:
        assert installed[area] == f"koopline.{area}"
    assert installed["koopline"] == "koopline"
    top = "|".join(sorted(folders))
    named = set(re.findall(rf"`((?:{top})/[A-Za-z0-9_./-]*)`", layout))
    assert {"koopline/serve_process.py", "model_store/settings.py", "service/settings.py"} <= named
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, f"the layout names paths that do not exist: {missing}"


def test_service_readme_names_existing_service_files():
    where = _section((ROOT / "service" / "README.md").read_text(), "## Where the code lives")
    names = set(re.findall(r"`([a-z_]+(?:\.py|/))`", where)) - {"service/", "bench/"}
    assert {"server.py", "engine.py", "settings.py", "controller/", "grpc_api/"} <= names
    missing = sorted(n for n in names if not (ROOT / "service" / n).exists())
    assert not missing, f"service/README.md names files service/ lacks: {missing}"
