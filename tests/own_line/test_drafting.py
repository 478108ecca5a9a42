"""`line init` / `line check` logic (model_store.drafting), units and training presets, in
process and fast; the whole journey through the CLI is test_own_line_e2e.py."""

from __future__ import annotations

import json

import numpy as np
import pytest
from foil_line import QUALITY_PATTERN, edit_schema, foil_table, write_table
from koopline.model_store.drafting import check_line, draft_schema, read_stage_map
from koopline.model_store.units import format_value, ratio_unit, scale_for


@pytest.fixture(scope="module")
def table():
    return foil_table(n_trials=2, per_trial=40, seed=3)


def _good_schema(table, tmp_path):
    schema, _ = draft_schema(table, line="foil", quality_pattern=QUALITY_PATTERN)
    path = tmp_path / "schema.json"
    path.write_text(json.dumps(edit_schema(json.loads(schema.to_json()))))
    return path


def test_a_stage_map_file_sets_stages_and_roles(table, tmp_path):
    m = tmp_path / "stages.json"
    m.write_text(json.dumps({"front": {"inputs": ["cast_gap", "cast_melt_temp"], "qualities": ["cast_thickness"]},
                             "back": {"inputs": ["wind_tension"], "qualities": ["wind_width"]}}))
    schema, notes = draft_schema(table, line="x", stage_map=read_stage_map(m))
    assert [st.name for st in schema.stages] == ["front", "back"]
    assert schema.stages[0].input_names == ["cast_gap", "cast_melt_temp"]
    assert any("heat_power" in n for n in notes)  # what was left out is said
    m.write_text(json.dumps({"a": {"inputs": ["nope"], "qualities": ["wind_width"]}, "b": {}}))
    with pytest.raises(ValueError, match=r"not in the data: \['nope'\]"):
        draft_schema(table, line="x", stage_map=read_stage_map(m))


@pytest.mark.parametrize("kw, message", [
    ({}, "say which columns are qualities"),
    ({"quality_pattern": QUALITY_PATTERN, "stage_pattern": "^[a-z]+_"}, "needs a group naming the stage"),
    ({"quality_pattern": QUALITY_PATTERN, "stage_pattern": "(["}, "not a regular expression"),
    ({"quality_pattern": QUALITY_PATTERN, "stage_pattern": "^(?P<stage>x)?"}, "at least 2"),
    ({"qualities": ["wind_width", "nope"]}, r"--qualities \['nope'\] are not columns"),
    ({"quality_pattern": "thickness$", "id_column": "serial"}, "--id-column 'serial' is not a column"),
])
def test_line_init_refuses_what_it_cannot_draft(table, kw, message):
    with pytest.raises(ValueError, match=message):
        draft_schema(table, line="x", **kw)


def test_a_stage_without_quality_is_named(table):
    with pytest.raises(ValueError, match=r"stage 'heat' has 3 input and 0 quality columns"):
        draft_schema(table, line="x", quality_pattern="thickness$|wind_width$")


def test_line_check_names_schema_fields(table, tmp_path):
    path = _good_schema(table, tmp_path)
    _, problems = check_line(path)
    assert [p for p in problems if p.severity == "error"] == []
    doc = json.loads(path.read_text())
    doc["stages"][1]["inputs"][0]["bounds"] = [0.0, 99.0]  # outside the physical range
    doc["stages"][2]["qualities"][0]["target"] = {"kind": "track"}  # names no quality
    path.write_text(json.dumps(doc))
    _, problems = check_line(path)
    text = "\n".join(map(str, problems))
    assert "stages[1] (heat).inputs[0] (heat_power): " in text and "inside the physical range" in text
    assert "stages[2] (stretch).qualities[0] (stretch_thickness).target: " in text
    path.write_text('{"line": "x",\n "stages": [}')
    (p,) = check_line(path)[1]
    assert p.severity == "error" and "line 2" in p.where


def test_line_check_names_columns_and_rows(table, tmp_path):
    path = _good_schema(table, tmp_path)
    bad = {k: v.copy() for k, v in table.items()}
    bad["heat_temp"][[7, 9]] = np.nan
    bad["wind_width"][3] = 50.0  # a width in mm where metres are expected
    bad["product_id"][5] = bad["product_id"][4]
    del bad["stretch_tension"]
    data = write_table(bad, tmp_path / "bad.csv")
    _, problems = check_line(path, data)
    text = "\n".join(map(str, problems))
    assert "columns ['stretch_tension'] of schema 'foil' are missing" in text
    assert "column heat_temp: column 'heat_temp' has 2 NaN/inf values (first at row 7) (rows 7, 9)" in text
    assert "column wind_width" in text and "outside the physical range" in text and "(rows 3)" in text
    assert "1 product ids appear more than once (rows 4)" in text
    assert all(p.severity == "error" for p in problems if "column" in p.where)


def test_units_are_scaled_for_reading():
    assert format_value(2.1e-6, "m") == "2.1 µm"
    assert format_value(0.0125, "m") == "12.5 mm"
    assert format_value(105000.0, "um") == "105 mm"
    assert format_value(12000.0, "N") == "12 kN"
    assert format_value(3.25, "degC") == "3.25 degC"  # not an SI-prefixable unit: as it is
    assert format_value(0.0278, "1") == "0.0278"
    s = scale_for("m", [1e-5, -3e-5])
    assert s.unit == "µm" and s(2e-5) == pytest.approx(20.0)
    assert ratio_unit("m", "kW") == "m/kW" and ratio_unit("m", "m/s") == "m/(m/s)"


def test_one_training_recipe_with_named_presets():
    from koopline.model_store.training import DEFAULT_PRESET, PRESETS, R2R_SDK_DEFAULTS, recipe

    assert DEFAULT_PRESET == "default" and recipe() == {}
    assert recipe("r2r") == R2R_SDK_DEFAULTS
    assert recipe("r2r", {"max_epochs": 3})["max_epochs"] == 3 and R2R_SDK_DEFAULTS["max_epochs"] == 300
    assert set(PRESETS) == {"default", "r2r"}
    with pytest.raises(ValueError, match="unknown training preset 'nope'"):
        recipe("nope")


def test_the_schema_reference_examples_are_valid_schemas():
    import re
    from pathlib import Path

    from koopline.model_store.schema import StageSchema

    page = (Path(__file__).resolve().parents[2] / "docs" / "schema.md").read_text()
    blocks = re.findall(r"```json\n(.*?)```", page, re.S)
    schemas = [StageSchema.from_json(b, source="docs/schema.md") for b in blocks]
    assert [s.n_stages for s in schemas] == [2, 4]
    assert any(q.target.kind == "track" for s in schemas for st in s.stages for q in st.qualities)


def test_cli_errors_are_one_clear_line_and_change_nothing(table, tmp_path, capsys):
    from servicekit import free_port

    from koopline.cli import main

    data = write_table(table, tmp_path / "line.csv")
    assert main(["line", "init", "--data", str(data)]) == 2
    assert "say which columns are qualities" in capsys.readouterr().err
    assert not (tmp_path / "schema.json").exists()
    assert main(["line", "init", "--data", str(data), "--quality-pattern", QUALITY_PATTERN]) == 0
    before = (tmp_path / "schema.json").read_text()
    assert main(["line", "init", "--data", str(data), "--quality-pattern", "x$"]) == 2
    assert "already exists: pass --force" in capsys.readouterr().err
    assert (tmp_path / "schema.json").read_text() == before
    assert main(["line", "check", str(tmp_path / "nope.json")]) == 1
    assert "the schema file does not exist" in capsys.readouterr().out
    port = free_port()
    assert main(["shadow", "--service", f"http://127.0.0.1:{port}", "--data", str(data),
                 "--out", str(tmp_path / "sh")]) == 2
    assert f"cannot reach the service at http://127.0.0.1:{port}" in capsys.readouterr().err
    assert not (tmp_path / "sh").exists()
    assert main(["model", "score", str(tmp_path / "no-bundle"), "--data", str(data)]) == 2
