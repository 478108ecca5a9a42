"""Bundle format: write, open, verify; every kind of damage is refused with a clear message."""

from __future__ import annotations

import json

import numpy as np
import pytest
from koopline.model_store.bundle import Bundle, BundleError, BundleManifest, write_bundle
from koopline.model_store.mean_path import random_mean_path


def _write(tmp_path, schema, name="b", **kw):
    mp = random_mean_path(schema, latent_dim=[5, 7], seed=kw.pop("seed", 0))
    return write_bundle(tmp_path / name, schema=schema, mean_path=mp, kind="sdk", **kw), mp


def test_roundtrip_is_bit_identical(tmp_path, toy_schema):
    path, mp = _write(tmp_path, toy_schema, training={"epochs": 3}, metrics={"press.thickness": 0.1},
                      extra_files={"notes/readme.txt": "hello", "state.bin": b"\x00\x01"})
    b = Bundle.open(path)
    assert isinstance(b.manifest, BundleManifest)
    assert b.kind == "sdk" and b.schema == toy_schema and b.path == path
    assert b.manifest.latent_dims == [5, 7]
    assert b.manifest.training == {"epochs": 3}
    assert b.manifest.metrics == {"press.thickness": 0.1}
    assert "casadi" in b.manifest.library_versions and "numpy" in b.manifest.library_versions
    assert b.file("state.bin").read_bytes() == b"\x00\x01"
    rng = np.random.default_rng(1)
    h0 = h1 = None
    for k in range(2):
        x = b.nominal_vector(k) * (1 + 0.05 * rng.standard_normal(len(toy_schema.stages[k].inputs)))
        h0 = mp.propagate_np(k, h0, x)
        h1 = b.mean_path.propagate_np(k, h1, x)
        assert np.array_equal(h0, h1)
        assert np.array_equal(mp.predict_np(k, h0), b.mean_path.predict_np(k, h1))


def test_nominal_inputs_default_to_training_means_and_can_be_given(tmp_path, toy_schema):
    path, mp = _write(tmp_path, toy_schema)
    b = Bundle.open(path)
    for k, st in enumerate(toy_schema.stages):
        assert list(b.nominal_inputs[k]) == st.input_names
        assert np.allclose(b.nominal_vector(k), mp.stages[k].x_mean)
    nom = [{"force": 40.0, "dwell": 2.0, "die_temp": 90.0}, {"oven_temp": 200.0, "belt_speed": 1.0}]
    b2 = Bundle.open(_write(tmp_path, toy_schema, name="c", nominal_inputs=nom)[0])
    assert b2.nominal_inputs == nom


def test_serialized_casadi_functions_match_numpy(tmp_path, toy_schema):
    path, mp = _write(tmp_path, toy_schema)
    fns = Bundle.open(path).casadi_functions()
    rng = np.random.default_rng(2)
    h = None
    for k, st in enumerate(toy_schema.stages):
        lo, hi = np.array([v.physical_range for v in st.inputs]).T
        x = rng.uniform(lo, hi)
        want = mp.propagate_np(k, h, x)
        got = np.asarray(fns.propagate[k](x) if k == 0 else fns.propagate[k](h, x)).ravel()
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
        assert np.allclose(np.asarray(fns.predict[k](want)).ravel(), mp.predict_np(k, want), rtol=1e-12)
        h = want


def test_content_hash_ignores_name_and_time_but_not_weights(tmp_path, toy_schema):
    a = Bundle.open(_write(tmp_path, toy_schema, name="a", version="v1")[0])
    b = Bundle.open(_write(tmp_path, toy_schema, name="b", version="v2")[0])
    c = Bundle.open(_write(tmp_path, toy_schema, name="c", version="v3", seed=5)[0])
    assert a.content_hash == b.content_hash
    assert a.content_hash != c.content_hash
    assert len(a.content_hash) == 64


def test_default_version_names_kind(tmp_path, toy_schema):
    b = Bundle.open(_write(tmp_path, toy_schema)[0])
    assert b.version.startswith("sdk-") and b.content_hash[:8] in b.version


def test_write_refuses_existing_dir_and_mismatched_schema(tmp_path, toy_schema):
    path, mp = _write(tmp_path, toy_schema)
    with pytest.raises(BundleError, match="already exists"):
        write_bundle(path, schema=toy_schema, mean_path=mp, kind="sdk")
    d = toy_schema.model_dump()
    d["stages"][0]["inputs"].pop()  # schema says 2 inputs, weights take 3
    from koopline.model_store.schema import StageSchema
    with pytest.raises(BundleError, match=r"stage 1 \(press\): weights take 3 inputs"):
        write_bundle(tmp_path / "x", schema=StageSchema.model_validate(d), mean_path=mp, kind="sdk")
    assert not (tmp_path / "x").exists()
    with pytest.raises(BundleError, match="nominal_inputs of stage 2"):
        write_bundle(tmp_path / "y", schema=toy_schema, mean_path=mp, kind="sdk",
                     nominal_inputs=[{"force": 1, "dwell": 1, "die_temp": 30}, {"oven_temp": 200}])
    with pytest.raises(BundleError, match="reserved"):
        write_bundle(tmp_path / "z", schema=toy_schema, mean_path=mp, kind="sdk",
                     extra_files={"weights.npz": b""})
    with pytest.raises(BundleError, match="inside the bundle"):
        write_bundle(tmp_path / "z", schema=toy_schema, mean_path=mp, kind="sdk",
                     extra_files={"../evil": b""})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no temp dirs left behind


def _manifest(path):
    return json.loads((path / "manifest.json").read_text())


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: (p / "weights.npz").write_bytes((p / "weights.npz").read_bytes()[:-7] + b"garbage"),
         "weights.npz is corrupt"),
        (lambda p: (p / "casadi" / "predict_2.casadi").unlink(), "casadi/predict_2.casadi is missing"),
        (lambda p: (p / "manifest.json").unlink(), "manifest.json is missing"),
        (lambda p: (p / "manifest.json").write_text("{not json"), "not valid JSON"),
        (lambda p: (p / "stray.txt").write_text("x"), "unlisted file stray.txt"),
        (lambda p: (p / "manifest.json").write_text(json.dumps({**_manifest(p), "format_version": 99})),
         "format_version 99 is incompatible"),
        (lambda p: (p / "manifest.json").write_text(json.dumps({**_manifest(p), "latent_dims": [5, 8]})),
         r"latent_dims \[5, 8\] do not match"),
        (lambda p: (p / "manifest.json").write_text(json.dumps({k: v for k, v in _manifest(p).items() if k != "files"})),
         "files: Field required"),
    ],
    ids=["corrupt-weights", "missing-function", "no-manifest", "bad-json", "stray-file",
         "format-version", "dims", "no-files"],
)
def test_damaged_bundle_is_refused_with_reason(tmp_path, toy_schema, damage, message):
    path, _ = _write(tmp_path, toy_schema)
    damage(path)
    with pytest.raises(BundleError, match=message):
        Bundle.open(path)


def test_swapped_casadi_function_is_detected(tmp_path, toy_schema):
    """Files re-hashed consistently but with functions from another model: still refused."""
    import hashlib
    a, _ = _write(tmp_path, toy_schema, name="a")
    b, _ = _write(tmp_path, toy_schema, name="b", seed=9)
    f = "casadi/predict_1.casadi"
    (a / f).write_bytes((b / f).read_bytes())
    m = _manifest(a)
    m["files"][f] = hashlib.sha256((a / f).read_bytes()).hexdigest()
    (a / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="predict_1 does not match the weights"):
        Bundle.open(a)


def test_cache_dir_is_not_content(tmp_path, toy_schema):
    path, _ = _write(tmp_path, toy_schema)
    h = Bundle.open(path).content_hash
    (path / "cache").mkdir()
    (path / "cache" / "solver.so").write_bytes(b"\x7fELF")
    assert Bundle.open(path).content_hash == h


def test_open_missing_directory(tmp_path):
    with pytest.raises(BundleError, match="does not exist"):
        Bundle.open(tmp_path / "nope")


def test_unverified_open_skips_hashes_but_not_structure(tmp_path, toy_schema):
    path, _ = _write(tmp_path, toy_schema)
    (path / "stray.txt").write_text("x")
    Bundle.open(path, verify=False)
    (path / "weights.npz").unlink()
    with pytest.raises(BundleError, match="weights.npz is missing"):
        Bundle.open(path, verify=False)
