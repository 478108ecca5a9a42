"""The distribution: the wheel built from the repository holds only ``koopline`` (with the
gRPC stubs and the shipped bundles, without caches or the venv), and installed into a fresh
venv with a read-only site-packages it serves as a non-root user out of the box (shipped
bundles as the registry's fallback, compiled solvers in that user's cache)."""

from __future__ import annotations

import os
import pwd
import secrets
import shutil
import stat
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import httpx
import pytest
from koopline.model_store.registry import SHIPPED_ROOT, Registry

from koopline.serve_process import ServeProcess

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

ROOT = Path(__file__).resolve().parents[1]
PY = f"python{sys.version_info.major}.{sys.version_info.minor}"


@pytest.fixture(scope="module")
def workdir():
    """A temporary folder other users can traverse (pytest's tmp_path is private)."""
    d = Path(tempfile.mkdtemp(prefix="koopline-pkg-"))
    d.chmod(0o755)
    yield d
    for p in [d, *d.rglob("*")]:
        if p.is_dir() and not p.is_symlink():
            p.chmod(0o755)
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def wheel(workdir) -> Path:
    """``pip wheel . --no-deps`` on a copy of the working tree as a clone holds it (tracked
    files and untracked ones git does not ignore: no .venv, no build/ leftovers, no
    generated stubs), built with this venv's setuptools and grpcio-tools (nothing is
    downloaded)."""
    pytest.importorskip("grpc_tools", reason="the build needs grpcio-tools (the dev extra)")
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    src = workdir / "src"
    for f in filter(None, files):
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    assert not (src / "service" / "grpc_api" / "generated").exists()  # the build makes them
    out = workdir / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps",
                        "--no-build-isolation", "--no-index", "-q", "-w", str(out)], cwd=src,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    (whl,) = out.glob("koopline-*.whl")
    return whl


def test_the_wheel_holds_only_koopline_with_stubs_and_shipped_bundles(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    dist_info = next(n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info"))
    assert {n.split("/")[0] for n in names} == {"koopline", dist_info}
    assert zipfile.ZipFile(wheel).read(f"{dist_info}/top_level.txt").decode().split() == ["koopline"]
    junk = [n for n in names
            if {".venv", "__pycache__", ".cache", "build", ".git"} & set(n.split("/"))
            or n.endswith((".pyc", ".so", ".stamp", ".lock", ".o")) or "bench/results" in n]
    assert not junk, f"generated or local files in the wheel: {junk}"
    for stub in ("koopline_pb2.py", "koopline_pb2_grpc.py"):
        assert f"koopline/service/grpc_api/generated/{stub}" in names
    shipped = {"koopline/model_store/bundles/" + p.relative_to(SHIPPED_ROOT).as_posix()
               for p in SHIPPED_ROOT.rglob("*") if p.is_file()}
    assert "koopline/model_store/bundles/active" in shipped
    assert shipped <= set(names), sorted(shipped - set(names))
    for area in ("service", "simulator", "model_store", "bench"):
        assert f"koopline/{area}/__init__.py" in names


def _user() -> tuple[list[str], int, int]:
    """(command prefix, uid, gid) of a non-root user: this one when not root, else
    `nobody` (created as `koopline-test` where there is none)."""
    if os.geteuid() != 0:
        return [], os.getuid(), os.getgid()
    try:
        u = pwd.getpwnam("nobody")
    except KeyError:
        subprocess.run(["useradd", "--system", "--no-create-home", "koopline-test"], check=True)
        u = pwd.getpwnam("koopline-test")
    if shutil.which("setpriv"):
        return (["setpriv", f"--reuid={u.pw_uid}", f"--regid={u.pw_gid}", "--clear-groups"],
                u.pw_uid, u.pw_gid)
    return ["runuser", "-u", u.pw_name, "--"], u.pw_uid, u.pw_gid


def _interpreter(prefix: list[str]) -> str:
    """A Python of this version that the user can run (this one may lie in root's home)."""
    for exe in (getattr(sys, "_base_executable", sys.executable), shutil.which(PY),
                f"/usr/bin/{PY}"):
        if exe and Path(exe).is_file():
            r = subprocess.run([*prefix, exe, "-c", "import sys; print(sys.version_info[:2])"],
                               capture_output=True, text=True, cwd="/")
            if r.returncode == 0 and r.stdout.strip() == str(tuple(sys.version_info[:2])):
                return exe
    pytest.skip(f"no {PY} that a non-root user can run")


def _tree(root: Path) -> list[tuple[str, int, int]]:
    return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in root.rglob("*"))


@pytest.mark.timeout(1500)
def test_installed_read_only_as_a_non_root_user_serves_the_shipped_bundles(wheel, workdir):
    prefix, uid, gid = _user()
    python = _interpreter(prefix)
    venv = workdir / "venv"
    subprocess.run([python, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = Path(subprocess.run([venv / "bin" / "python", "-c",
                                "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # the dependencies: this venv's site-packages (nothing downloaded)
    deps = [p for p in sys.path if p.endswith(("site-packages", "dist-packages")) and Path(p).is_dir()]
    (site / "koopline-test-deps.pth").write_text("\n".join(deps) + "\n")
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"),
                        "install", "-q", "--no-deps", "--no-index", str(wheel)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for p in [venv, *venv.rglob("*")]:  # read-only for everyone
        if not p.is_symlink():
            p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    before = _tree(site)
    home = workdir / "home"
    home.mkdir()
    os.chown(home, uid, gid)
    env = {"PATH": "/usr/bin:/bin", "HOME": str(home), "LANG": "C.UTF-8"}

    def run(*args):
        return subprocess.run([*prefix, *args], env=env, cwd=home, capture_output=True,
                              text=True, timeout=300)

    r = run(str(venv / "bin" / "python"), "-c", "import koopline; print(koopline.__file__)")
    assert r.returncode == 0 and r.stdout.strip().startswith(str(site)), r.stdout + r.stderr
    r = run(str(venv / "bin" / "python"), "-m", "koopline", "--help")
    assert r.returncode == 0 and "usage: koopline" in r.stdout, r.stderr
    r = run(str(venv / "bin" / "koopline"), "model", "list")
    active = Registry(SHIPPED_ROOT).active_version()
    assert r.returncode == 0 and f"* {active}" in r.stdout and "shipped" in r.stdout, r.stdout + r.stderr

    token = "pkg-" + secrets.token_hex(16)
    with ServeProcess({"api_tokens": [token], "admin_token": "adm-" + secrets.token_hex(16)},
                      env=env, inherit_env=False, cwd=home, log_path=workdir / "serve.log",
                      command=[*prefix, str(venv / "bin" / "koopline"), "serve"]) as svc:
        svc.wait_ready(timeout=900)  # a cold cache: compiles the shipped bundle's solver
        ready = httpx.get(f"{svc.url}/readyz", timeout=5).json()
        assert ready["ready"] and ready["model_version"] == active, ready
        schema = httpx.get(f"{svc.url}/schema", timeout=5,
                           headers={"Authorization": f"Bearer {token}"})
        assert schema.status_code == 200 and schema.json()["model_version"] == active
        assert svc.stop() == 0, svc.logs()[-3000:]
    cache = home / ".cache" / "koopline" / "solvers"
    assert list(cache.glob("*/fast.so")), f"no compiled solver in the user's cache {cache}"
    assert all(p.stat().st_uid == uid for p in cache.rglob("*"))
    assert _tree(site) == before  # nothing written into the installed package
