"""Datasets round-trip with their schema; damaged ones are refused with a clear message."""

from __future__ import annotations

import json

import numpy as np
import pytest
from koopline.model_store.schema import StageSchema
from koopline.simulator.campaign import product_rows, run_scenarios
from koopline.simulator.dataset import (
    DATASET_FILE,
    MANIFEST_FILE,
    SCHEMA_FILE,
    load_dataset,
    write_dataset,
)
from koopline.simulator.r2r_schema import r2r_schema
from koopline.simulator.scenarios import training_campaign


@pytest.fixture(scope="module")
def tiny(params, tmp_path_factory):
    scen = training_campaign(params, trials=2, duration_s=30.0, seed=3)
    res = run_scenarios(params, scen, seed=3, workers=1)
    out = write_dataset(tmp_path_factory.mktemp("ds") / "tiny", res, params, 3, "training")
    return out, res


def test_dataset_round_trips_with_its_schema(tiny):
    out, res = tiny
    ds = load_dataset(out)
    assert ds.schema == r2r_schema()
    assert StageSchema.load(out / SCHEMA_FILE) == r2r_schema()
    want = ["product_id", "trial", "time_s_1", "time_s_2", "time_s_3"] + [
        n for st in ds.schema.stages for n in [*st.input_names, *st.quality_names]
    ] + ["Gamma2_sp", "Gamma3_sp"]  # the chamber set points, beside the schema's columns
    assert ds.table.column_names == want
    rows = [product_rows(r) for r in res]
    assert ds.table.num_rows == sum(len(r["trial"]) for r in rows)
    for c in want:
        got = ds.column(c)
        exp = np.concatenate([r[c] for r in rows])
        if c == "product_id":
            assert list(got) == list(exp)
        else:
            np.testing.assert_array_equal(got, exp)
    m = ds.manifest
    assert m["seed"] == 3 and m["trials"] == 2 and m["duration_s"] == [30.0]
    assert m["parameters"]["alpha"] == 6e-5 and len(m["scenarios"]) == 2
    # every value inside the schema's physical ranges (what the service would accept)
    for st in ds.schema.stages:
        for v in [*st.inputs, *st.qualities]:
            a = ds.column(v.name)
            assert np.all((a >= v.physical_range[0]) & (a <= v.physical_range[1])), v.name
    # trial view in product order
    t1 = ds.trial(1)
    assert np.all(np.diff(t1["time_s_1"]) > 0)
    with pytest.raises(ValueError, match="trial 7 not found"):
        ds.trial(7)


def test_damaged_datasets_are_refused(tiny, tmp_path):
    import shutil

    out, _ = tiny
    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    for missing in (DATASET_FILE, SCHEMA_FILE, MANIFEST_FILE):
        d = tmp_path / f"no-{missing}"
        shutil.copytree(out, d)
        (d / missing).unlink()
        with pytest.raises(ValueError, match=f"{missing} is missing"):
            load_dataset(d)
    d = tmp_path / "bad-parquet"
    shutil.copytree(out, d)
    (d / DATASET_FILE).write_bytes(b"not parquet")
    with pytest.raises(ValueError, match="cannot be read as Parquet"):
        load_dataset(d)
    d = tmp_path / "bad-schema"
    shutil.copytree(out, d)
    sch = json.loads((d / SCHEMA_FILE).read_text())
    sch["stages"][0]["inputs"][0]["name"] = "renamed"
    (d / SCHEMA_FILE).write_text(json.dumps(sch))
    with pytest.raises(ValueError, match="renamed"):
        load_dataset(d)
