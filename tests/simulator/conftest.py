"""Fixtures of the simulator tests: default parameters, a noise-free copy, tiny datasets."""

from __future__ import annotations

import pytest
from koopline.simulator.params import R2RParams


@pytest.fixture(scope="session")
def params() -> R2RParams:
    return R2RParams()


@pytest.fixture(scope="session")
def quiet(params) -> R2RParams:
    """The same plant without process or sensor noise."""
    return params.without_noise()
