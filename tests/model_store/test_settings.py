"""Offline/client settings: user directories by default, the environment read here only,
unknown KOOPLINE_* variables refused with the closest known name."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from koopline.model_store.settings import (
    KooplineSettings,
    UnknownVariableError,
    check_environment,
    environment_names,
    unknown_variables,
)
from koopline.service.settings import ServiceSettings
from pydantic_settings import BaseSettings, SettingsConfigDict

from koopline.cli import main

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "model_store"


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    """No KOOPLINE_* variables; the user's directories under tmp_path."""
    import os

    for k in list(os.environ):
        if k.startswith("KOOPLINE_"):
            monkeypatch.delenv(k)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path


def test_writable_defaults_are_the_users_directories(clean_env):
    s = KooplineSettings()
    assert s.model_store == clean_env / "data" / "koopline" / "models"
    assert s.datasets == clean_env / "data" / "koopline" / "datasets"
    assert s.solver_cache == clean_env / "cache" / "koopline" / "solvers"
    assert s.tools_dir == clean_env / "cache" / "koopline" / "tools"
    assert s.r2r_data("test") == s.datasets / "r2r" / "test"
    for p in (s.model_store, s.solver_cache, s.tools_dir, s.datasets):
        assert not p.is_relative_to(ROOT)  # never the source or install tree
    svc = ServiceSettings(auth="off")
    assert (svc.model_store, svc.solver_cache) == (s.model_store, s.solver_cache)
    assert s.progress is None and s.client_token() is None


def test_paths_and_tokens_from_the_environment(clean_env, monkeypatch):
    monkeypatch.setenv("KOOPLINE_MODEL_STORE", str(clean_env / "reg"))
    monkeypatch.setenv("KOOPLINE_SOLVER_CACHE", str(clean_env / "sc"))
    monkeypatch.setenv("KOOPLINE_API_TOKENS", " first-token-0123456789 , second-token-0123456789")
    monkeypatch.setenv("KOOPLINE_PROGRESS", "false")
    s = KooplineSettings()
    assert s.model_store == clean_env / "reg" and s.solver_cache == clean_env / "sc"
    assert s.client_token() == "first-token-0123456789" and s.progress is False
    monkeypatch.setenv("KOOPLINE_API_TOKEN", "client-token-0123456789")
    assert KooplineSettings().client_token() == "client-token-0123456789"
    assert "client-token" not in repr(KooplineSettings())  # secrets stay hidden


def test_known_variables_are_derived_from_every_settings_class():
    known = environment_names((KooplineSettings, ServiceSettings))
    assert {"KOOPLINE_HTTP_PORT", "KOOPLINE_MODEL_STORE", "KOOPLINE_API_TOKEN",
            "KOOPLINE_LOADTEST_SERVE_LOG", "KOOPLINE_PROGRESS", "KOOPLINE_SOLVER_CACHE"} <= known

    class Extra(BaseSettings):
        model_config = SettingsConfigDict(env_prefix="KOOPLINE_")
        brand_new: int = 0

    assert "KOOPLINE_BRAND_NEW" in environment_names((Extra,))  # a new field is known at once
    env = {"KOOPLINE_HTTP_PRT": "1", "KOOPLINE_HTTP_PORT": "2", "KOOPLINE_ZZZZZZZZZZZZ": "x",
           "PATH": "/bin"}
    assert unknown_variables(known, env) == [("KOOPLINE_HTTP_PRT", "KOOPLINE_HTTP_PORT"),
                                             ("KOOPLINE_ZZZZZZZZZZZZ", None)]
    with pytest.raises(UnknownVariableError, match=r"KOOPLINE_HTTP_PRT \(did you mean "
                       r"KOOPLINE_HTTP_PORT\?\)"):
        check_environment((KooplineSettings, ServiceSettings), env)
    check_environment((KooplineSettings, ServiceSettings), {"KOOPLINE_HTTP_PORT": "2"})


def test_cli_refuses_an_unknown_variable(clean_env, monkeypatch, capsys):
    monkeypatch.setenv("KOOPLINE_MODEL_STOR", str(clean_env / "reg"))
    assert main(["model", "list"]) == 2
    err = capsys.readouterr().err
    assert "KOOPLINE_MODEL_STOR (did you mean KOOPLINE_MODEL_STORE?)" in err
    assert not (clean_env / "reg").exists()


def test_serve_refuses_an_unknown_variable_at_start_up(clean_env):
    import os

    env = {**{k: v for k, v in os.environ.items() if not k.startswith("KOOPLINE_")},
           "KOOPLINE_AUTH": "off", "KOOPLINE_LATENCY_BUDGET": "5"}
    r = subprocess.run([sys.executable, "-m", "koopline", "serve"], env=env, cwd=clean_env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "KOOPLINE_LATENCY_BUDGET (did you mean KOOPLINE_LATENCY_BUDGET_MS?)" in r.stderr
    assert "listening" not in r.stdout + r.stderr  # refused before anything started


def _repo_variables() -> dict[str, list[str]]:
    """KOOPLINE_* names in the scripts, deployment files, docs and code of the repository
    (tests that spell unknown names on purpose excluded)."""
    files = [ROOT / "Makefile", *ROOT.glob("tests/*.sh"), *ROOT.glob("*.md"),
             *(p for d in ("deploy", "bench", "service", "model_store", "simulator", "koopline",
                           "tests") for p in (ROOT / d).rglob("*")
               if p.is_file() and p.suffix in (".py", ".sh", ".md", ".yaml", ".yml", ".json", ".toml", "")
               and "results" not in p.parts and "__pycache__" not in p.parts
               and p.name not in ("test_architecture.py", "test_settings.py"))]
    found: dict[str, list[str]] = {}
    for f in files:
        try:
            text = f.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        for name in set(re.findall(r"\bKOOPLINE_[A-Z0-9_]*[A-Z0-9]\b", text)):
            found.setdefault(name, []).append(str(f.relative_to(ROOT)))
    return found


def test_every_variable_the_repository_sets_is_known():
    """Makefile, test scripts, deploy files, benchmarks, docs: each KOOPLINE_* they name is
    read by a settings class (test-only switches use another prefix, e.g. KLTEST_)."""
    known = environment_names((KooplineSettings, ServiceSettings))
    found = _repo_variables()
    assert "KOOPLINE_API_TOKENS" in found and "KOOPLINE_MODEL_STORE" in found  # it looks
    unknown = {n: where for n, where in found.items() if n not in known}
    assert not unknown, f"KOOPLINE_* variables no settings class reads: {unknown}"
