"""The tag map: the R2R example checks against the R2R schema; every error names its tag."""

from __future__ import annotations

from pathlib import Path

import pytest
from koopline.gateway.tagmap import TagMapError, check_against_schema, load_tag_map
from koopline.simulator.r2r_schema import r2r_schema

EXAMPLE = Path(__file__).resolve().parents[2] / "gateway" / "r2r_tags.toml"


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = EXAMPLE.read_text()
    assert old in text
    f = tmp_path / "tags.toml"
    f.write_text(text.replace(old, new, 1))
    return f


def test_the_r2r_example_maps_every_input_and_set_point():
    tm = load_tag_map(EXAMPLE)
    check_against_schema(tm, r2r_schema())
    nodes = tm.all_nodes()
    assert nodes["stages.2.setpoints.t2_sp.node"] == "nsu=urn:koopline:sim-plc;s=Stage2.Setpoints.t2_sp"
    assert sum(1 for t in nodes if ".measurements." in t) == sum(
        len(st.inputs) for st in r2r_schema().stages)


@pytest.mark.parametrize("old,new,tag", [
    ('u2 = "s=Stage2.Inputs.u2"', 'u9 = "s=Stage2.Inputs.u2"', "stages.2.measurements.u9"),
    ('u2 = "s=Stage2.Inputs.u2"\n', '', "stages.2.measurements.u2"),
    ('t1 = "s=Stage1.Qualities.t1"', 'q1 = "s=Stage1.Qualities.t1"', "stages.1.quality.q1"),
    ('t3_sp = { node', 'v3 = { node', "stages.3.setpoints.v3"),
    ('[stages.3.setpoints]\n', '[stages.3.setpointz]\n', "stages.3.setpointz"),
])
def test_errors_name_the_tag(tmp_path, old, new, tag):
    with pytest.raises(TagMapError, match=tag.replace(".", r"\.")):
        check_against_schema(load_tag_map(_variant(tmp_path, old, new)), r2r_schema())


def test_a_stage_with_set_points_needs_its_forecast_and_product_tag(tmp_path):
    f = _variant(tmp_path, 'forecast_method = "s=Stage3.ForecastArrival"\n', "")
    with pytest.raises(TagMapError, match=r"stages\.3 has set points but no forecast_method"):
        load_tag_map(f)


def test_unreadable_files_are_refused_clearly(tmp_path):
    with pytest.raises(TagMapError, match="does not exist"):
        load_tag_map(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plc\nclock = 1")
    with pytest.raises(TagMapError, match="not valid TOML"):
        load_tag_map(bad)
    nomap = tmp_path / "noplc.toml"
    nomap.write_text('namespace = "x"\n[stages.1]\nsource = "s=a"\nevent_type = "s=b"\n')
    with pytest.raises(TagMapError, match="plc"):
        load_tag_map(nomap)
