"""Registry: atomic publish, list, verify, activate; immutability and bad versions."""

from __future__ import annotations

import threading

import pytest
from koopline.model_store.bundle import Bundle, BundleError, write_bundle
from koopline.model_store.mean_path import random_mean_path
from koopline.model_store.registry import Registry, default_root


def _stage(tmp_path, schema, version, seed=0, name=None):
    return write_bundle(tmp_path / "staging" / (name or version), schema=schema,
                        mean_path=random_mean_path(schema, seed=seed), kind="sdk", version=version)


def test_publish_list_open_activate(tmp_path, toy_schema):
    reg = Registry(tmp_path / "store")
    assert reg.list() == [] and reg.active_version() is None
    with pytest.raises(BundleError, match="no active bundle"):
        reg.open_active()
    assert reg.publish(_stage(tmp_path, toy_schema, "v1")) == "v1"
    assert reg.publish(Bundle.open(_stage(tmp_path, toy_schema, "v2", seed=1))) == "v2"
    assert [s.version for s in reg.list()] == ["v1", "v2"]
    assert all(s.line == "press-bake" and s.kind == "sdk" and not s.active for s in reg.list())
    reg.activate("v2")
    assert reg.active_version() == "v2"
    assert reg.open_active().version == "v2"
    assert [s.active for s in reg.list()] == [False, True]
    reg.activate("v1")
    assert reg.open_active().version == "v1"
    assert reg.verify("v2").version == "v2"


def test_publish_is_immutable_and_idempotent(tmp_path, toy_schema):
    reg = Registry(tmp_path / "store")
    reg.publish(_stage(tmp_path, toy_schema, "v1"))
    assert reg.publish(_stage(tmp_path, toy_schema, "v1", name="again")) == "v1"  # same content
    with pytest.raises(BundleError, match="already published with different content"):
        reg.publish(_stage(tmp_path, toy_schema, "v1", seed=3, name="other"))


def test_corrupt_staging_bundle_is_not_published(tmp_path, toy_schema):
    reg = Registry(tmp_path / "store")
    src = _stage(tmp_path, toy_schema, "v1")
    (src / "weights.npz").write_bytes(b"junk")
    with pytest.raises(BundleError, match="corrupt"):
        reg.publish(src)
    assert reg.versions() == []
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").iterdir())


def test_corrupted_published_bundle_is_refused_by_verify_and_activate(tmp_path, toy_schema):
    reg = Registry(tmp_path / "store")
    reg.publish(_stage(tmp_path, toy_schema, "v1"))
    reg.activate("v1")
    p = reg.path_of("v1") / "casadi" / "propagate_1.casadi"
    p.write_bytes(p.read_bytes() + b" ")
    with pytest.raises(BundleError, match="propagate_1.casadi is corrupt"):
        reg.verify("v1")
    with pytest.raises(BundleError, match="corrupt"):
        reg.open_active()
    reg.publish(_stage(tmp_path, toy_schema, "v2", seed=2))
    (reg.path_of("v2") / "weights.npz").unlink()
    with pytest.raises(BundleError, match="missing"):
        reg.activate("v2")
    assert reg.active_version() == "v1"  # a refused activation changes nothing
    problems = {s.version: s.problem for s in reg.list()}  # list checks structure, not hashes
    assert problems["v1"] is None and "weights.npz is missing" in problems["v2"]


def test_half_written_bundles_are_invisible(tmp_path, toy_schema):
    reg = Registry(tmp_path / "store")
    reg.publish(_stage(tmp_path, toy_schema, "v1"))
    (reg.root / ".publish-v9-deadbeef").mkdir()  # a crashed publish
    (reg.root / "v8").mkdir()  # a directory without manifest: not a bundle
    assert reg.versions() == ["v1"]
    with pytest.raises(BundleError, match=r"no bundle 'v8'.*published: \['v1'\]"):
        reg.open("v8")


def test_concurrent_publish_of_one_version(tmp_path, toy_schema):
    reg = Registry(tmp_path / "store")
    srcs = [_stage(tmp_path, toy_schema, "v1", name=f"s{i}") for i in range(4)]
    out, errs = [], []

    def go(s):
        try:
            out.append(reg.publish(s))
        except Exception as e:  # noqa: BLE001
            errs.append(e)

    ts = [threading.Thread(target=go, args=(s,)) for s in srcs]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert errs == [] and out == ["v1"] * 4
    assert reg.versions() == ["v1"] and reg.verify("v1")
    assert not [p for p in reg.root.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("bad", ["active", "../x", "", "a/b", ".hidden"])
def test_bad_versions_are_refused(tmp_path, bad):
    with pytest.raises(BundleError, match="not a valid bundle version"):
        Registry(tmp_path).open(bad)


def test_default_root_env(monkeypatch, tmp_path):
    monkeypatch.setenv("KOOPLINE_MODEL_STORE", str(tmp_path))
    assert Registry().root == tmp_path
    monkeypatch.delenv("KOOPLINE_MODEL_STORE")
    assert default_root().parts[-2:] == ("model_store", "bundles")
