"""The virtual PLC's set-point handling, without a server: when a written set point takes
effect must not depend on when in the plant's step the write arrived (the wall clock)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from koopline.simulator.plc import PlcConfig, VirtualPlc
from koopline.simulator.products import product_id
from koopline.simulator.scenarios import Scenario
from koopline.simulator.steady_state import nominal_operating_point

pytest.importorskip("asyncua")


class _Node:
    """What the PLC reads and writes of a set-point node (the server's variable)."""

    def __init__(self, value):
        self.value = value

    async def read_value(self):
        return self.value

    async def write_value(self, v):
        self.value = getattr(v, "Value", v)


def _plc(params) -> VirtualPlc:
    scenario = Scenario("flat", 30.0, nominal_operating_point(params))
    plc = VirtualPlc(PlcConfig(allow_anonymous=True), scenario, seed=1, trial=0, params=params)
    for k, (group, lead) in plc._written.items():
        names = [v.name for v in plc.schema.stages[k - 1].controllable]
        plc._nodes[f"Stage{k}.sp.ProductId"] = _Node(group[0])
        plc._nodes[f"Stage{k}.sp.LeadTime"] = _Node(lead)
        for nm, v in zip(names, group[1:], strict=True):
            plc._nodes[f"Stage{k}.sp.{nm}"] = _Node(v)
    return plc


def _run(params, write_at_s: float, lead: float, t_end: float = 14.0):
    """The line to `t_end` with one stage-2 write (t2_sp + 4 N for the product due there
    after 12 s) arriving between the steps at `write_at_s`, polled as `run` polls."""
    plc = _plc(params)
    step = params.record_s
    n = next(i for i in range(100) if plc.plant.arrival_time_s(product_id(0, i), 2) > 12.0)
    pid = product_id(0, n)
    t = 0.0
    while t < t_end - 1e-9:
        if abs(t - write_at_s) < step / 2:
            plc._nodes["Stage2.sp.ProductId"].value = pid
            plc._nodes["Stage2.sp.t2_sp"].value = plc.recipe["t2_sp"] + 4.0
            plc._nodes["Stage2.sp.LeadTime"].value = lead
        asyncio.run(plc._apply_writes())
        t = round(t + step, 9)
        plc.plant.run_until(t)
        plc.plant.pop_product_samples()
    return plc, pid


def test_a_tagged_set_point_takes_effect_on_the_product_tracking_whenever_written(params):
    # the same write landing one, three or five steps apart (a busy host, network jitter)
    runs = [_run(params, at, lead=0.5) for at in (10.5, 10.8, 11.0)]
    applied = [[(w["t_s"], w["tag"]) for w in plc.report.applied] for plc, _ in runs]
    assert applied[0] == applied[1] == applied[2] and len(applied[0]) == 1
    plc, pid = runs[0]
    lead = plc.plant.arrival_time_s(pid, 2) - applied[0][0][0]
    # the first step within the lead on the forecast (a few ms off the sample it forecast)
    assert 0.5 - 0.02 <= lead < 0.5 + params.record_s
    assert plc.report.late_writes == plc.report.wrong_writes == 0
    ref = runs[0][0].plant.recording().values
    for other, _ in runs[1:]:
        for name in ("t2_sp", "t2", "l2", "l3"):
            np.testing.assert_array_equal(other.plant.recording().values[name], ref[name])


def test_without_a_lead_the_set_point_takes_effect_when_written(params):
    # what the plant did before the lead node: the step the write arrived in decides
    a, _ = _run(params, 10.5, lead=0.0)
    b, _ = _run(params, 10.8, lead=0.0)
    assert [w["t_s"] for w in a.report.applied] == [pytest.approx(10.5)]
    assert [w["t_s"] for w in b.report.applied] == [pytest.approx(10.8)]
    assert not np.array_equal(a.plant.recording().values["t2"], b.plant.recording().values["t2"])


def test_a_recipe_write_clears_what_waits(params):
    plc = _plc(params)
    n = next(i for i in range(100) if plc.plant.arrival_time_s(product_id(0, i), 2) > 12.0)
    nodes = plc._nodes
    nodes["Stage2.sp.ProductId"].value = product_id(0, n)
    nodes["Stage2.sp.t2_sp"].value = plc.recipe["t2_sp"] + 4.0
    nodes["Stage2.sp.LeadTime"].value = 0.5
    asyncio.run(plc._apply_writes())
    assert plc.report.applied == [] and len(plc._pending[2]) == 1
    nodes["Stage2.sp.ProductId"].value = ""
    nodes["Stage2.sp.t2_sp"].value = plc.recipe["t2_sp"]
    nodes["Stage2.sp.LeadTime"].value = 0.0
    asyncio.run(plc._apply_writes())
    assert [w["tag"] for w in plc.report.applied] == [""] and plc._pending[2] == []
