"""Wire contracts: strict finite numbers, no extra fields, pydantic/stdlib only."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from koopline.service.contracts import MeasurementRequest, MeasurementResponse, PredictedDeviation
from pydantic import ValidationError

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("raw,loc", [
    ('{"product_id":"p","measurements":{"a":NaN}}', ("measurements", "a")),
    ('{"product_id":"p","measurements":{"a":-Infinity}}', ("measurements", "a")),
    ('{"product_id":"p","measurements":{"a":1e999}}', ("measurements", "a")),
    ('{"product_id":"p","measurements":{"a":"1.0"}}', ("measurements", "a")),
    ('{"product_id":"p","measurements":{"a":true}}', ("measurements", "a")),
    ('{"product_id":"p","measurements":{},"extra":1}', ("extra",)),
    ('{"product_id":"p q","measurements":{}}', ("product_id",)),
    ('{"product_id":"p","measurements":{},"timestamp":"2026-01-01T00:00:00"}', ("timestamp",)),
])
def test_request_refuses_bad_values_naming_the_field(raw, loc):
    with pytest.raises(ValidationError) as e:
        MeasurementRequest.model_validate_json(raw)
    assert e.value.errors()[0]["loc"] == loc


def test_response_round_trips_with_the_with_alias():
    d = PredictedDeviation(without=2.0, with_=0.5)
    assert d.model_dump() == {"without": 2.0, "with": 0.5}
    r = MeasurementResponse.model_validate({
        "product_id": "p", "line_id": "default", "stage": 1, "model_version": "v",
        "timestamp": "2026-01-01T00:00:00Z", "commands": {"2": {"u": {"delta": 1, "setpoint": 2}}},
        "predicted_deviation": {"2": {"q": {"without": 1.0, "with": 0.1}}},
        "solver": {"status": "optimal", "iterations": 3, "solve_ms": 0.2},
        "deadline_met": True, "fallback": False})
    assert MeasurementResponse.model_validate_json(r.model_dump_json()) == r
    assert r.predicted_deviation[2]["q"].with_ == 0.1


def test_contracts_import_only_pydantic_and_stdlib():
    code = ("import sys, service.contracts\n"
            "heavy = {'fastapi', 'starlette', 'casadi', 'numpy', 'grpc', 'redis', 'torch'}\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
