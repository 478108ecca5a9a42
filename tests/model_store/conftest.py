"""Fixtures of the model_store tests: the small press-bake line (not the R2R one)."""

from __future__ import annotations

import pytest
from koopline.model_store.schema import StageSchema
from koopline.model_store.toy_line import press_bake_data, press_bake_schema


@pytest.fixture
def toy_schema() -> StageSchema:
    return press_bake_schema()


@pytest.fixture
def toy_data():
    return press_bake_data()
