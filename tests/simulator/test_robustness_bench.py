"""The robustness benchmark's measured reach: the products no feedback can have changed
(from the supervisor's own posts), the saturated ones, and when a target is unreachable."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from koopline.bench.robustness import (
    _agreement,
    _bound_fields,
    _learning_bound,
    _saturated,
    _target,
)
from koopline.simulator.closed_loop import ClosedLoopConfig, PostedSample


def _product(pid, t1, dev2, dev3):
    return {"product_id": pid, "time_s_1": t1, "time_s_2": t1 + 10.0, "time_s_3": t1 + 20.0,
            "dev2_um": dev2, "dev3_um": dev3}


# A enters at 1 s, B at 10.5 s, C at 12 s; a post goes in the first 10 s cycle after its
# sample; a set point reaches the plant 0.5 s before its product's sample at that stage
PRODUCTS = [_product("A", 1.0, -30.0, 40.0), _product("B", 10.5, 20.0, -25.0),
            _product("C", 12.0, 5.0, 3.0)]
BOTH = {2: {"t2_sp": 30.0}, 3: {"t3_sp": 30.0}}
POSTED = [PostedSample("A", 1, 1.0, True, BOTH),  # cycle 10
          PostedSample("B", 1, 10.5, True, BOTH),  # cycle 20, before the first stage-2 quality
          PostedSample("A", 2, 11.0, True, {3: {"t3_sp": 30.0}}),  # the first one: its answer
          # reaches the plant at 20.5 s, the first planned with a measured quality
          PostedSample("C", 1, 12.0, True, BOTH),
          PostedSample("B", 2, 20.5, True, {3: {"t3_sp": 30.0}}),  # cycle 30, before the first
          PostedSample("A", 3, 21.0, True),  # stage-3 quality
          PostedSample("C", 2, 22.0, True, {3: {"t3_sp": 30.0}})]


def test_the_bound_holds_the_products_the_plant_met_before_any_feedback_could_act():
    b = _learning_bound(SimpleNamespace(products=PRODUCTS), POSTED, ClosedLoopConfig())
    assert b["first_quality_s"] == 20.0 and b["first_changed_s"] == 20.5
    # sampled before 20.5 s: A at stage 2 only (B's stage-2 sample is at 20.5)
    assert b["unchanged"] == {2: {"A": -30.0}, 3: {}}
    assert b["before_quality"] == {2: {"A": -30.0}, 3: {}}
    # per stage: planned before the first quality of that stage (not a bound: see the doc)
    assert b["per_stage"] == {2: {"A": -30.0, "B": 20.0}, 3: {"A": 40.0, "B": -25.0}}
    f = _bound_fields(b)
    assert f["before_feedback_max_dev_um"] == 30.0 and f["before_feedback_products"] == {"2": 1, "3": 0}
    assert f["per_stage_before_feedback_max_dev_um"] == 40.0
    # posts without qualities teach nothing: the whole run is unchanged
    blind = [PostedSample(p.product_id, p.stage, p.time_s, False, p.commands) for p in POSTED]
    b = _learning_bound(SimpleNamespace(products=PRODUCTS), blind, ClosedLoopConfig())
    assert b["first_changed_s"] == float("inf") and len(b["unchanged"][3]) == 3


def test_the_two_runs_are_compared_product_by_product():
    nofb = _learning_bound(SimpleNamespace(products=PRODUCTS), POSTED, ClosedLoopConfig())
    moved = [{**r, "dev3_um": r["dev3_um"] + 0.25} for r in PRODUCTS]
    fb = _learning_bound(SimpleNamespace(products=moved), POSTED, ClosedLoopConfig())
    a = _agreement(nofb, fb)
    assert a["before_feedback_same_products"] and a["before_feedback_max_gap_um"] == 0.0
    assert a["per_stage_max_gap_um"] == pytest.approx(0.25)
    assert a["before_feedback_nofb_max_dev_um"] == 30.0


@pytest.mark.parametrize(("nofb", "fb", "limit", "reachable"),
                         [(40.0, 40.0, 20.0, False), (15.0, 15.0, 20.0, True)])
def test_a_target_is_unreachable_only_where_its_lower_bound_exceeds_the_limit(
        nofb, fb, limit, reachable):
    row = {"plant_variant": "v", "trial": 1, "before_feedback_max_dev_um": fb,
           "before_feedback_nofb_max_dev_um": nofb, "before_feedback_same_products": True,
           "before_feedback_max_gap_um": 0.0, "before_quality_max_dev_um": 1.0,
           "per_stage_before_feedback_max_dev_um": 1.0, "per_stage_nofb_max_dev_um": 1.0,
           "per_stage_max_gap_um": 0.0,
           "saturated_max_dev_um": 0.0, "settled_saturated_max_dev_um": 25.0}
    e = _target(row, "trial", "t", 30.0, limit, False)
    assert e["lower_bound"] == min(nofb, fb) and e["reachable"] is reachable and not e["met"]
    # where the two runs disagree the bound is not used
    off = _target({**row, "before_feedback_max_gap_um": 0.1}, "trial", "t", 30.0, limit, False)
    assert not off["lower_bound_holds"] and off["reachable"]
    assert _target(row, "trial", "t", 5.0, limit, True)["met"]  # a target met shows as met
    # settled: the saturated products and the oracle each may show a limit out of reach
    assert _target(row, "settled", "t", 30.0, limit, False)["reachable"] is False
    ok = {**row, "settled_saturated_max_dev_um": 5.0}
    assert _target(ok, "settled", "t", 30.0, limit, False, oracle=10.0)["reachable"] is True
    assert _target(ok, "settled", "t", 30.0, limit, False, oracle=21.0)["reachable"] is False
    # the oracle is no strict bound: a target met is reachable whatever it did
    assert _target(ok, "settled", "t", 8.0, limit, True, oracle=21.0)["reachable"] is True


def test_saturated_products_are_those_the_envelope_edge_could_not_help():
    env = {"t2_sp": (10.0, 84.0), "t3_sp": (10.0, 84.0)}
    posted = [PostedSample("A", 1, 1.0, True, {2: {"t2_sp": 84.0}, 3: {"t3_sp": 50.0}}),
              PostedSample("A", 2, 11.0, True, {3: {"t3_sp": 84.0}}),  # re-planned: at the edge
              PostedSample("B", 1, 10.5, True, {2: {"t2_sp": 84.0}, 3: {"t3_sp": 84.0}}),
              PostedSample("C", 1, 12.0, True, {2: {"t2_sp": 10.0}, 3: {"t3_sp": 10.0}})]
    # A: stage 2 too short at the highest tension; stage 3 too long there (less would help).
    # B: stage 2 too long at the highest, stage 3 too short there.  C: too long at the lowest
    o = SimpleNamespace(products=PRODUCTS)
    assert _saturated(o, posted, env) == 30.0  # A's stage 2; its stage 3 is too long
    assert _saturated(o, posted, env, entered_after_s=5.0) == 25.0  # B's stage 3 (and C)
    assert _saturated(o, posted, env, entered_after_s=11.0) == 5.0  # C's stage 2


def test_the_oracle_not_told_the_variant_is_recorded_beside_the_target_not_as_its_reach():
    row = {"plant_variant": "v", "trial": 1, "saturated_max_dev_um": 0.0,
           "settled_saturated_max_dev_um": 0.0}
    e = _target(row, "settled", "t", 30.0, 20.0, False, oracle=10.0, blind=45.0)
    assert e["oracle_nominal"] == 45.0 and e["oracle_nominal_meets"] is False
    # it knows less than the variant's oracle: it says what the missing knowledge costs, not
    # that the limit is out of reach
    assert e["reachable"] is True
    assert _target(row, "settled", "t", 30.0, 20.0, False, blind=12.0)["oracle_nominal_meets"]


def test_the_oracle_not_told_the_variant_misses_what_the_told_one_meets_on_a_thinner_web():
    """The nominal physics on the thin-web plant: a real difference the benchmark measures
    (the oracle's set points come from the physics it is given, not from the plant)."""
    from koopline.simulator.closed_loop import OracleSupervisor, calibrated_test_trials, run_trial
    from koopline.simulator.params import R2RParams
    from koopline.simulator.variants import PLANT_VARIANTS

    p = R2RParams()
    sc = calibrated_test_trials(p, None)[0]
    v = PLANT_VARIANTS["thin_web"]
    told = run_trial(p, sc, OracleSupervisor(v.params(p)), seed=0, trial=0,
                     duration_s=60.0, variant=v)
    blind = run_trial(p, sc, OracleSupervisor(p), seed=0, trial=0, duration_s=60.0, variant=v)

    def worst(o):
        return max(max(abs(r["dev2_um"]), abs(r["dev3_um"])) for r in o.products)
    assert worst(blind) > 2 * worst(told)
