"""Dataset loading: Parquet and CSV with a schema; clear errors for bad data."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
from koopline.model_store.dataset import DatasetError, load_dataset
from koopline.model_store.toy_line import press_bake_data, write_press_bake_dataset


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_roundtrip(tmp_path, fmt):
    write_press_bake_dataset(tmp_path / "d", fmt=fmt, n_batches=3)
    d = load_dataset(tmp_path / "d")
    ref = press_bake_data(n_batches=3)
    assert len(d) == 150 and d.schema == ref.schema
    for a, b in zip(d.X + d.Y, ref.X + ref.Y, strict=True):
        assert a.dtype == np.float64 and np.allclose(a, b, rtol=1e-15)
    assert len(d.fingerprint) == 64 and set(d.groups) == {0, 1, 2}
    assert np.array_equal(d.subset(d.groups == 1).ids, ref.ids[50:100])


def _table(tmp_path, mutate):
    write_press_bake_dataset(tmp_path / "d", n_batches=1)
    t = pacsv.read_csv(tmp_path / "d" / "dataset.csv")
    cols = {n: t.column(n).to_numpy() for n in t.column_names}
    mutate(cols)
    pacsv.write_csv(pa.table(cols), tmp_path / "d" / "dataset.csv")
    return tmp_path / "d"


def _nan(c):
    c["dwell"] = c["dwell"].copy()
    c["dwell"][3] = np.nan


def _units(c):
    c["oven_temp"] = c["oven_temp"] + 273.15


@pytest.mark.parametrize("mutate, message", [
    (lambda c: c.pop("hardness"), r"columns \['hardness'\] of schema 'press-bake' are missing"),
    (_nan, r"column 'dwell' has 1 NaN/inf values \(first at row 3\)"),
    (_units, r"column 'oven_temp' has 50 values outside the physical range .*wrong units"),
    (lambda c: c.update(force=np.array(["x"] * 50)), "column 'force' is not numeric"),
])
def test_bad_data_is_refused(tmp_path, mutate, message):
    with pytest.raises(DatasetError, match=message):
        load_dataset(_table(tmp_path, mutate))


def test_range_check_can_be_disabled(tmp_path):
    d = load_dataset(_table(tmp_path, _units), check_ranges=False)
    assert d.column("oven_temp").min() > 373


def test_schema_mismatch_and_missing_files(tmp_path):
    write_press_bake_dataset(tmp_path / "d", n_batches=1)
    other = json.loads((tmp_path / "d" / "schema.json").read_text())
    other["stages"][1]["inputs"].pop()
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(DatasetError, match="does not match the dataset's own schema.json"):
        load_dataset(tmp_path / "d", tmp_path / "other.json")
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no dataset.parquet or dataset.csv"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "d" / "schema.json").write_text("{")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(tmp_path / "d")
