"""Compiled-solver cache (content-hash keys, rebuild on change, reuse when unchanged, no
compiler -> uncompiled with a warning) and the controller's config file."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from controllerkit import linear_toy
from koopline.service.controller import ControllerConfig, FeedforwardController
from koopline.service.controller.build import CFLAGS, compiler_flags


def _build(mp, schema, nominal, cache, **cfg):
    ctl = FeedforwardController(mp, ControllerConfig(cache_dir=cache, **cfg), schema=schema,
                                nominal_inputs=nominal)
    return ctl, ctl.warm()


@pytest.mark.parametrize("solver,units", [("fast", ["fast"]), ("ipopt_compiled", ["nlp_k1", "nlp_k2"])])
def test_unchanged_reuses_changed_rebuilds(tmp_path, solver, units):
    schema, mp, nominal = linear_toy(seed=1)
    _, a = _build(mp, schema, nominal, tmp_path, solver=solver)
    assert a.compiled and a.reused == {u: False for u in units}
    libs = {u: (a.directory / f"{u}.so").stat().st_mtime_ns for u in units}
    manifest = json.loads((a.directory / "manifest.json").read_text())
    assert manifest["casadi"] and manifest["compiler"] and manifest["weights_sha256"]

    _, b = _build(mp, schema, nominal, tmp_path, solver=solver)  # same bundle, new process-like
    assert b.key == a.key and b.reused == {u: True for u in units}
    assert {u: (b.directory / f"{u}.so").stat().st_mtime_ns for u in units} == libs

    _, mp2, _ = linear_toy(seed=2)  # same layout, other weights: a changed bundle
    _, c = _build(mp2, schema, nominal, tmp_path, solver=solver)
    assert c.key != a.key and c.reused == {u: False for u in units}

    _, d = _build(mp, schema, nominal, tmp_path, solver=solver, horizon=1)  # changed formulation
    assert d.key not in (a.key, c.key) and not any(d.reused.values())
    assert (a.directory / f"{units[0]}.so").stat().st_mtime_ns == libs[units[0]]  # untouched


def test_weights_do_not_change_the_key(tmp_path):
    """Q/R weights are NLP parameters: a re-weighted config reuses the compiled library."""
    schema, mp, nominal = linear_toy(seed=1)
    _, a = _build(mp, schema, nominal, tmp_path)
    _, b = _build(mp, schema, nominal, tmp_path, r_default=0.5, q_weights={"y2": 3.0})
    assert b.key == a.key and b.reused == {"fast": True}


def test_hessian_and_isa_are_in_the_key_and_both_hessians_agree(tmp_path):
    """A changed Hessian or instruction-set choice builds its own library; the Gauss-Newton
    library carries the exact Hessian to switch to; both reach the same optimum."""
    schema, mp, nominal = linear_toy(seed=1, track=True)
    gn, a = _build(mp, schema, nominal, tmp_path, hessian="gauss_newton")
    ex, b = _build(mp, schema, nominal, tmp_path, hessian="exact")
    _, c = _build(mp, schema, nominal, tmp_path, isa="baseline")
    assert len({a.key, b.key, c.key}) == 3
    assert json.loads((c.directory / "manifest.json").read_text())["cflags"] == list(CFLAGS)
    ev_gn = gn._thread_state()["fast"][1]
    assert ev_gn.has_exact_fallback and not ex._thread_state()["fast"][1].has_exact_fallback
    h = mp.propagate_np(0, None, np.array([0.5]))
    r_gn = gn.solve(1, h, tracked={"y1": 1.0}, deadline_s=10.0)
    r_ex = ex.solve(1, h, tracked={"y1": 1.0}, deadline_s=10.0)
    assert r_gn.status == r_ex.status == "optimal"
    assert r_gn.objective == pytest.approx(r_ex.objective, rel=1e-9, abs=1e-15)


def test_compiler_flags():
    assert compiler_flags("gcc", "baseline") == CFLAGS
    auto = compiler_flags("gcc", "auto")
    assert auto[: len(CFLAGS)] == CFLAGS and set(auto[len(CFLAGS):]) <= {"-march=x86-64-v3"}
    assert compiler_flags("no-such-cc-koopline", "auto") == CFLAGS  # never a guess
    with pytest.raises(ValueError, match="isa"):
        compiler_flags("gcc", "native")


def test_no_compiler_falls_back_with_a_warning(tmp_path, caplog):
    schema, mp, nominal = linear_toy(seed=1, track=True)
    with caplog.at_level(logging.WARNING, logger="koopline.service.controller"):
        ctl, info = _build(mp, schema, nominal, tmp_path, compiler="no-such-cc-koopline")
    assert not info.compiled
    assert any("uncompiled" in r.getMessage() and "no-such-cc" in r.getMessage() for r in caplog.records)
    ref, _ = _build(mp, schema, nominal, tmp_path)
    h = mp.propagate_np(0, None, np.array([0.5]))
    a = ctl.solve(1, h, tracked={"y1": 1.0}, deadline_s=10.0)
    b = ref.solve(1, h, tracked={"y1": 1.0}, deadline_s=10.0)
    assert a.status == b.status == "optimal"
    assert a.objective == pytest.approx(b.objective, rel=1e-9)
    assert not list(tmp_path.glob("*/*.tmp*"))  # no half-built leftovers


def test_default_cache_dir_is_the_users_cache_not_the_package(tmp_path, monkeypatch):
    """No cache_dir: the user's cache directory (platformdirs; KOOPLINE_SOLVER_CACHE is read
    by the settings and passed in as cache_dir, never by the controller)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("KOOPLINE_SOLVER_CACHE", str(tmp_path / "ignored-here"))
    schema, mp, nominal = linear_toy(seed=1)
    ctl = FeedforwardController(mp, ControllerConfig(), schema=schema, nominal_inputs=nominal)
    info = ctl.warm()
    assert info.directory.parent == tmp_path / "xdg" / "koopline" / "solvers"
    assert not (tmp_path / "ignored-here").exists()


def test_config_files_json_and_toml(tmp_path):
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"solver": "ipopt", "horizon": 1, "r_default": 0.01,
                             "targets": {"y3": {"kind": "track", "quality": "y1"}}}))
    cfg = ControllerConfig.load(j)
    assert cfg.solver == "ipopt" and cfg.horizon == 1 and cfg.targets["y3"].quality == "y1"
    t = tmp_path / "c.toml"
    t.write_text('solver = "fast"\ndeadline_s = 0.002\n[q_weights]\ny2 = 2.0\n')
    cfg = ControllerConfig.load(t)
    assert cfg.deadline_s == 0.002 and cfg.q_weights == {"y2": 2.0}
    bad = tmp_path / "bad.json"
    bad.write_text('{"solver": "magic"}')
    with pytest.raises(ValueError, match="solver"):
        ControllerConfig.load(bad)
    bad.write_text('{"deadline_s": -1}')
    with pytest.raises(ValueError, match="deadline_s"):
        ControllerConfig.load(bad)
    with pytest.raises(ValueError, match="does not exist"):
        ControllerConfig.load(tmp_path / "missing.toml")


def test_shipped_r2r_config_is_valid():
    from pathlib import Path

    import koopline.service.controller as pkg

    cfg = ControllerConfig.load(Path(pkg.__file__).parent / "r2r.json")
    assert cfg.solver == "fast" and cfg.horizon is None


def test_config_names_are_checked_against_the_schema(tmp_path):
    schema, mp, nominal = linear_toy(seed=1)
    for bad, word in ({"r_weights": {"w2": 1.0}}, "r_weights"), ({"rate_limits": {"u9": 1.0}}, "rate_limits"), \
                     ({"targets": {"y2": {"kind": "track", "quality": "y3"}}}, "y3"):
        with pytest.raises(ValueError, match=word):
            FeedforwardController(mp, ControllerConfig(cache_dir=tmp_path, **bad), schema=schema,
                                  nominal_inputs=nominal)
