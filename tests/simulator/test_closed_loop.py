"""When the in-process closed loop applies a planned set point (simulator/closed_loop.py)."""

from __future__ import annotations

import pytest
from koopline.simulator import closed_loop
from koopline.simulator.closed_loop import (
    ClosedLoopConfig,
    PlannedSetpoint,
    Supervisor,
    run_trial,
)
from koopline.simulator.r2r_plant import R2RPlant, parse_product_id
from koopline.simulator.scenarios import Scenario
from koopline.simulator.steady_state import nominal_operating_point


class _PerProduct(Supervisor):
    """Plans for every product at its stage-1 sample a stage-2 tension of its own."""

    name = "per-product"

    def plan(self, samples):
        return [PlannedSetpoint(s.product_id, 2, "t2_sp", _value(s.product_id))
                for s in samples if s.stage == 1]


def _value(product: str) -> float:
    return 28.0 + 0.01 * parse_product_id(product)[1]


@pytest.mark.parametrize("track", [False, True])
def test_set_points_take_effect_within_the_lead_of_their_product(monkeypatch, params, track):
    applied: dict[float, float] = {}

    class Logged(R2RPlant):
        def set_input(self, name, value, at_s=None, ramp_s=0.0):
            applied[round(value, 6)] = self.time_s
            super().set_input(name, value, at_s, ramp_s)

    monkeypatch.setattr(closed_loop, "R2RPlant", Logged)
    cfg = ClosedLoopConfig(cycle_s=0.1, track_arrival=track)
    o = run_trial(params, Scenario("flat", 40.0, nominal_operating_point(params)), _PerProduct(),
                  seed=1, trial=0, config=cfg)
    leads = [r["time_s_2"] - applied[round(_value(r["product_id"]), 6)] for r in o.products]
    assert len(leads) >= 10
    # the first step within lead_s of the product (forecast and sample agree within 1 ms)
    assert all(cfg.lead_s - cfg.step_s - 1e-3 < lead <= cfg.lead_s + 1e-3 for lead in leads), leads
