"""Schema format 2 (per-input nominal, lag_s, max_step); format-1 schemas stay readable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from koopline.model_store.bundle import Bundle
from koopline.model_store.schema import FORMAT_VERSION, SchemaError, StageSchema

BUNDLES = Path(__file__).resolve().parents[2] / "model_store" / "bundles"


def _v1_doc() -> dict:
    b = Bundle.open(BUNDLES / (BUNDLES / "active").read_text().strip())
    return json.loads(b.schema.model_dump_json())


def test_shipped_format_1_bundles_load_and_dump_unchanged():
    for d in sorted(p for p in BUNDLES.iterdir() if p.is_dir()):
        raw = json.loads((d / "manifest.json").read_text())["schema"]
        b = Bundle.open(d)
        assert b.schema.format_version == 1
        # byte for byte the same document: the bundle's content hash does not move
        assert json.loads(b.schema.model_dump_json()) == raw


def test_format_2_fields_round_trip():
    doc = _v1_doc()
    doc["format_version"] = 2
    t2 = next(v for v in doc["stages"][1]["inputs"] if v["name"] == "t2_sp")
    t2.update(nominal=23.76, max_step=5.0, lag_s=0.3)
    s = StageSchema.from_json(json.dumps(doc))
    v = s.stage(2).inputs[[i.name for i in s.stage(2).inputs].index("t2_sp")]
    assert (v.nominal, v.max_step, v.lag_s) == (23.76, 5.0, 0.3)
    assert StageSchema.from_json(s.to_json()) == s
    assert FORMAT_VERSION == 2 and StageSchema(line="x", stages=s.stages).format_version == 2


@pytest.mark.parametrize("change, message", [
    (lambda d, v: v.update(nominal=25.0), r"uses \['nominal'\], which need format_version 2"),
    (lambda d, v: (d.update(format_version=2), v.update(nominal=95.0)),
     r"nominal 95.0 must lie inside bounds \[10.0, 90.0\]"),
    (lambda d, v: (d.update(format_version=2), v.update(max_step=0.0)), "max_step"),
    (lambda d, v: (d.update(format_version=2), v.update(lag_s=-1.0)), "lag_s"),
    (lambda d, v: d.update(format_version=3), r"format_version 3 is not supported"),
])
def test_bad_format_2_fields_are_refused_naming_them(change, message):
    doc = _v1_doc()
    change(doc, next(v for v in doc["stages"][1]["inputs"] if v["name"] == "t2_sp"))
    with pytest.raises(SchemaError, match=message):
        StageSchema.from_json(json.dumps(doc))


def test_lag_and_max_step_need_a_controllable_input():
    doc = _v1_doc()
    doc["format_version"] = 2
    doc["stages"][1]["inputs"][0]["lag_s"] = 3.0  # v2: measured
    with pytest.raises(SchemaError, match=r"v2: \['lag_s'\] apply to controllable inputs only"):
        StageSchema.from_json(json.dumps(doc))
