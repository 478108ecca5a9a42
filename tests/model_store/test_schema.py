"""The one check of values against a stage schema (StageSchema.values): vectors in schema
order, and refusals that say why and which variable."""

from __future__ import annotations

import math

import pytest
from koopline.model_store.schema import SchemaError, ValueRejected

# press-bake line: stage 1 inputs force [0, 100] kN, dwell [0, 10] s, die_temp [20, 200] degC


def test_values_are_a_vector_in_schema_order(toy_schema):
    x = toy_schema.values(1, {"die_temp": 30.0, "force": 5.0, "dwell": 1.0})
    assert x.tolist() == [5.0, 1.0, 30.0]
    partial = toy_schema.values(1, {"dwell": 2.0}, exact=False)
    assert math.isnan(partial[0]) and partial[1] == 2.0 and math.isnan(partial[2])
    q = toy_schema.values(1, {"thickness": 1.0}, kind="quality", exact=False)
    assert q.tolist() == [1.0]
    assert toy_schema.stage(1).input_index == {"force": 0, "dwell": 1, "die_temp": 2}


@pytest.mark.parametrize("values,exact,reason,name,words", [
    ({"force": 5, "dwell": 1, "die_temp": 30, "zz": 1}, True, "unknown", "zz", "has no input 'zz'"),
    ({"force": 5}, True, "missing", "dwell", "needs ['dwell', 'die_temp'] as well"),
    ({"force": 500, "dwell": 1, "die_temp": 30}, True, "invalid", "force", "outside the physical range"),
    ({"dwell": math.inf}, False, "invalid", "dwell", "not finite"),
    ({"dwell": True}, False, "invalid", "dwell", "expected a number"),
    # an unknown name is reported before a missing one or a bad value, whatever the order
    ({"force": 500, "zz": 1}, True, "unknown", "zz", "expected exactly"),
])
def test_refusals_say_why_and_which_variable(toy_schema, values, exact, reason, name, words):
    with pytest.raises(ValueRejected, match=words.replace("[", r"\[").replace("]", r"\]")) as e:
        toy_schema.values(1, values, exact=exact)
    assert (e.value.reason, e.value.name, e.value.stage) == (reason, name, 1)
    assert isinstance(e.value, SchemaError)


def test_the_named_checks_are_this_check(toy_schema):
    with pytest.raises(ValueRejected, match="missing|needs"):
        toy_schema.check_inputs(1, {"force": 5.0})
    with pytest.raises(ValueRejected, match="thickness"):
        toy_schema.check_qualities(1, {"thickness": -1.0})
    with pytest.raises(SchemaError, match="stage 9"):
        toy_schema.values(9, {})
