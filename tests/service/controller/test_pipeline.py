"""The controller's build steps (describe → generate → compile → load), each callable on
its own with its output re-used, and the cache keys: every source file of the controller
package, the generated C, the compiler and its flags."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from controllerkit import linear_toy
from koopline.model_store import mean_path as mean_path_module
from koopline.service.controller import (
    CompiledLibrary,
    ControllerConfig,
    FeedforwardController,
    GeneratedSource,
    compile_library,
    describe,
    generate,
    load,
)
from koopline.service.controller.build import CFLAGS
from koopline.service.controller.pipeline import sources_sha256

PACKAGE = Path(__file__).resolve().parents[3] / "service" / "controller"


def _desc(**cfg):
    schema, mp, nominal = linear_toy(seed=1, track=True)
    return describe(mp, ControllerConfig(isa="baseline", **cfg), schema=schema,
                    nominal_inputs=nominal), mp


def test_each_step_runs_on_its_own_and_its_output_is_reused(tmp_path):
    desc, mp = _desc()
    # describe: the problems, their dims and bounds, from the model and the config alone
    assert desc.units() == ["fast"] and desc.units("ipopt_compiled") == ["nlp_k1", "nlp_k2"]
    assert desc.units("ipopt") == []
    assert desc.manifest()["dims"]["1"]["n_z"] == desc.problems[1].n_z == 2
    assert list(desc.problems[1].bounds_lo) == [-50.0, -50.0]
    assert not list(tmp_path.iterdir())  # describing writes nothing

    # generate: C + manifest on disk, then found again instead of regenerated
    src = generate(desc, tmp_path)
    c_file = src.path("fast")
    assert src.reused == {"fast": False} and c_file.is_file()
    assert (src.directory / "manifest.json").is_file() and src.directory.name == f"gen-{desc.key()}"
    mtime = c_file.stat().st_mtime_ns
    again = generate(desc, tmp_path)
    assert again.reused == {"fast": True} and c_file.stat().st_mtime_ns == mtime

    # compile from the directory alone (a later process): the library and the exact C
    lib = compile_library(GeneratedSource.open(src.directory), "gcc", CFLAGS)
    assert lib.reused == {"fast": False} and lib.path("fast").is_file()
    assert (lib.directory / "fast.c").read_bytes() == c_file.read_bytes()
    so_mtime = lib.path("fast").stat().st_mtime_ns
    lib2 = compile_library(src, "gcc", CFLAGS)
    assert lib2.key == lib.key and lib2.reused == {"fast": True}
    assert lib.path("fast").stat().st_mtime_ns == so_mtime

    # load from the library directory alone: compiled evaluators that are the model
    ev = load(desc, CompiledLibrary.open(lib.directory))
    assert ev.compiled == {1, 2} and ev.mean is not None
    x = np.array([0.3])
    h, y = ev.mean(1, None, x)
    np.testing.assert_allclose(h, mp.propagate_np(0, None, x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(y, mp.predict_np(0, h), rtol=1e-12, atol=1e-12)

    # the controller's build is the composition of these steps: all found, nothing redone
    ctl = FeedforwardController(mp, desc.config.model_copy(update={"cache_dir": tmp_path}),
                                schema=desc.schema, nominal_inputs=[
                                    dict(zip(st.input_names, v.tolist(), strict=True))
                                    for st, v in zip(desc.schema.stages, desc.nominal, strict=True)])
    info = ctl.build()
    assert info.compiled and info.key == lib.key and info.reused == {"fast": True}
    assert info.generated == src.directory and c_file.stat().st_mtime_ns == mtime
    assert lib.path("fast").stat().st_mtime_ns == so_mtime


def test_uncompiled_load_needs_no_disk(tmp_path):
    desc, mp = _desc()
    ev = load(desc)
    assert ev.compiled == set() and ev.mean is None and set(ev.fast) == {1, 2}


def _copy_package(tmp_path: Path) -> tuple[Path, Path]:
    pkg = tmp_path / "controller"
    shutil.copytree(PACKAGE, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    mp_file = tmp_path / "mean_path.py"
    shutil.copy(mean_path_module.__file__, mp_file)
    return pkg, mp_file


def test_every_file_of_the_controller_package_is_in_the_key(tmp_path):
    pkg, mp_file = _copy_package(tmp_path)
    base = sources_sha256(pkg, (mp_file,))
    assert base == sources_sha256()  # the copy is the package: same hash
    files = sorted(p for p in pkg.rglob("*") if p.is_file()) + [mp_file]
    assert {p.name for p in files} >= {"problem.py", "second_order.py", "solvers.py", "build.py",
                                        "pipeline.py", "controller.py", "newton.c", "r2r.json",
                                        "mean_path.py"}
    seen = {base}
    for p in files:
        original = p.read_bytes()
        p.write_bytes(original + b"\n")
        h = sources_sha256(pkg, (mp_file,))
        assert h not in seen, f"editing {p.name} did not change the key"
        seen.add(h)
        p.write_bytes(original)
    assert sources_sha256(pkg, (mp_file,)) == base
    (pkg / "new_module.py").write_text("X = 1\n")  # a new file shapes the key too
    assert sources_sha256(pkg, (mp_file,)) != base
    (pkg / "new_module.py").rename(pkg / "renamed.py")
    assert sources_sha256(pkg, (mp_file,)) not in (base, h)

    # and so the formulation key and the generated code's directory
    desc, _ = _desc()
    changed = sources_sha256(pkg, (mp_file,))
    assert desc.key(changed) != desc.key()
    assert generate(desc, tmp_path / "cache", sources=changed).directory != \
        generate(desc, tmp_path / "cache").directory


def test_a_stale_library_is_never_reused(tmp_path):
    desc, _ = _desc()
    src = generate(desc, tmp_path)
    lib = compile_library(src, "gcc", CFLAGS)
    so_mtime = lib.path("fast").stat().st_mtime_ns

    # other generated code (another generator wrote it): another library, the old one untouched
    text = src.path("fast").read_bytes()
    src.path("fast").write_bytes(text + b"\n/* other code */\n")
    other = compile_library(src, "gcc", CFLAGS)
    assert other.key != lib.key and other.reused == {"fast": False}
    assert (other.directory / "fast.c").read_bytes().endswith(b"/* other code */\n")
    assert lib.path("fast").stat().st_mtime_ns == so_mtime
    src.path("fast").write_bytes(text)

    # other package sources: another generated directory and library, even for equal C
    moved = generate(desc, tmp_path, sources="0" * 64)
    assert moved.directory != src.directory
    assert compile_library(moved, "gcc", CFLAGS).key not in (lib.key, other.key)

    # other flags or another compiler identity: another library
    flags = compile_library(src, "gcc", (*CFLAGS, "-fno-fast-math"))
    assert flags.key not in (lib.key, other.key) and flags.reused == {"fast": False}
    assert compile_library(src, "gcc", CFLAGS).key == lib.key  # unchanged: the same one


def test_an_unknown_unit_is_refused_before_anything_is_written(tmp_path):
    desc, _ = _desc()
    with pytest.raises(ValueError, match="nlp_k9"):
        generate(desc, tmp_path, ["nlp_k9"])
    assert not list(tmp_path.iterdir())
