"""Fixtures of the model_store tests: tiny schemas of lines other than the R2R one."""

from __future__ import annotations

import pytest

from model_store.schema import StageSchema


def toy_schema_dict() -> dict:
    """A 2-stage 'press and bake' line: names and shapes unlike the R2R line."""
    return {
        "line": "press-bake",
        "id_column": "part",
        "group_column": "batch",
        "stages": [
            {
                "name": "press",
                "inputs": [
                    {"name": "force", "unit": "kN", "physical_range": [0.0, 100.0]},
                    {"name": "dwell", "unit": "s", "physical_range": [0.0, 10.0]},
                    {"name": "die_temp", "unit": "degC", "physical_range": [20.0, 200.0]},
                ],
                "qualities": [{"name": "thickness", "unit": "mm", "physical_range": [0.5, 3.0]}],
            },
            {
                "name": "bake",
                "inputs": [
                    {"name": "oven_temp", "unit": "degC", "physical_range": [100.0, 300.0],
                     "controllable": True, "bounds": [150.0, 250.0]},
                    {"name": "belt_speed", "unit": "m/min", "physical_range": [0.1, 5.0]},
                ],
                "qualities": [
                    {"name": "hardness", "unit": "HV", "physical_range": [50.0, 400.0]},
                    {"name": "final_thickness", "unit": "mm", "physical_range": [0.5, 3.0],
                     "target": {"kind": "track", "quality": "thickness"}},
                ],
            },
        ],
    }


@pytest.fixture
def toy_schema() -> StageSchema:
    return StageSchema.model_validate(toy_schema_dict())
