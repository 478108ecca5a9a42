"""Registry: atomic publish, list, verify, activate; immutability and bad versions."""

from __future__ import annotations

import threading

import pytest
from koopline.model_store.bundle import Bundle, BundleError, write_bundle
from koopline.model_store.mean_path import random_mean_path
from koopline.model_store.registry import Registry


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


def _shipped(tmp_path, schema, versions=("v1", "v2"), active="v1"):
    """A shipped directory like the package's: bundles and their own alias, made read-only."""
    shipped = tmp_path / "shipped"
    reg = Registry(shipped)
    for i, v in enumerate(versions):
        reg.publish(_stage(tmp_path, schema, v, seed=i, name=f"shipped-{v}"))
    reg.activate(active)
    for p in sorted(shipped.rglob("*"), reverse=True):
        p.chmod(0o555 if p.is_dir() else 0o444)
    shipped.chmod(0o555)
    return shipped


def _snapshot(root):
    """Every path, mode, size and modification time under root (a write changes it; as root
    the read-only modes alone would not stop one)."""
    return sorted((str(p.relative_to(root)), p.stat().st_mode, p.stat().st_size,
                   p.stat().st_mtime_ns) for p in [root, *root.rglob("*")])


@pytest.fixture
def writable_after(tmp_path):
    yield
    for p in [tmp_path, *tmp_path.rglob("*")]:  # let pytest clean tmp_path up
        if p.is_dir():
            p.chmod(0o755)


def test_shipped_bundles_are_the_fallback_of_an_empty_user_registry(tmp_path, toy_schema,
                                                                     writable_after):
    shipped = _shipped(tmp_path, toy_schema)
    before = _snapshot(shipped)
    reg = Registry(tmp_path / "user" / "models", shipped=shipped)
    assert not reg.root.exists()
    assert reg.versions() == ["v1", "v2"] and reg.active_version() == "v1"
    assert reg.open_active().version == "v1"
    rows = {s.version: s for s in reg.list()}
    assert rows["v1"].active and rows["v1"].shipped and rows["v1"].path == shipped / "v1"
    # activating a shipped bundle writes the user's alias, never the shipped directory
    reg.activate("v2")
    assert (reg.root / "active").read_text().strip() == "v2"
    assert reg.active_version() == "v2" and reg.is_shipped("v2")
    assert reg.verify("v2").path == shipped / "v2"
    assert (shipped / "active").read_text().strip() == "v1"
    assert _snapshot(shipped) == before
    # publishing goes to the user's registry; a shipped version is immutable there too
    assert reg.publish(_stage(tmp_path, toy_schema, "v3", seed=7)) == "v3"
    assert (reg.root / "v3" / "manifest.json").is_file()
    assert reg.publish(_stage(tmp_path, toy_schema, "v1", seed=0, name="same")) == "v1"
    assert not (reg.root / "v1").exists()  # same content as the shipped v1: nothing copied
    with pytest.raises(BundleError, match="already published with different content"):
        reg.publish(_stage(tmp_path, toy_schema, "v2", seed=9, name="other"))
    assert _snapshot(shipped) == before
    assert Registry(shipped, shipped=shipped).shipped is None  # regenerating the shipped dir


def test_a_user_bundle_shadows_the_shipped_one_and_ends_the_fallback(tmp_path, toy_schema,
                                                                    writable_after):
    shipped = _shipped(tmp_path, toy_schema)
    before = _snapshot(shipped)
    user = tmp_path / "user"
    Registry(user).publish(_stage(tmp_path, toy_schema, "v1", seed=5, name="mine"))  # other content
    reg = Registry(user, shipped=shipped)
    assert reg.path_of("v1") == user / "v1" and not reg.is_shipped("v1")
    assert reg.is_shipped("v2") and reg.versions() == ["v1", "v2"]
    # the user's registry is not empty any more: the shipped alias no longer applies
    assert reg.active_version() is None
    with pytest.raises(BundleError, match="no active bundle"):
        reg.open_active()
    reg.activate("v2")
    assert reg.open_active().path == shipped / "v2"
    rows = {s.version: s for s in reg.list()}
    assert not rows["v1"].shipped and rows["v1"].path == user / "v1" and rows["v2"].shipped
    assert _snapshot(shipped) == before
    with pytest.raises(BundleError, match=r"no bundle 'v9' in .*user or .*shipped"):
        reg.open("v9")


def test_model_cli_lists_where_each_bundle_lives_and_activates_a_shipped_one(tmp_path, capsys):
    from koopline.model_store.registry import SHIPPED_ROOT

    from koopline.cli import main

    shipped = Registry(SHIPPED_ROOT)
    if shipped.active_version() is None:
        pytest.skip("no shipped reference bundles")
    before = _snapshot(SHIPPED_ROOT)
    user = ["--registry", str(tmp_path / "models")]
    assert main(["model", "list", *user]) == 0
    out = capsys.readouterr().out
    active = shipped.active_version()
    assert f"* {active}" in out and f"shipped  {SHIPPED_ROOT / active}" in out
    other = next(v for v in shipped.versions() if v != active)
    assert main(["model", "activate", other, *user]) == 0
    assert (tmp_path / "models" / "active").read_text().strip() == other
    capsys.readouterr()
    assert main(["model", "list", *user]) == 0
    assert f"* {other}" in capsys.readouterr().out
    assert _snapshot(SHIPPED_ROOT) == before
