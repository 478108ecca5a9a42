"""Product tracking, and batch generation equal to the stepping API."""

from __future__ import annotations

import numpy as np
import pytest
from koopline.simulator.campaign import product_rows, run_scenarios
from koopline.simulator.line import STAGE_INPUTS, STAGE_QUALITIES
from koopline.simulator.r2r_plant import R2RPlant
from koopline.simulator.scenarios import training_campaign


@pytest.fixture(scope="module")
def campaign(params):
    return training_campaign(params, trials=3, duration_s=40.0, seed=11)


def test_products_reach_each_stage_one_transport_delay_later(quiet):
    plant = R2RPlant(quiet)
    plant.run_until(60.0)
    samples = plant.pop_product_samples()
    by = {}
    for s in samples:
        by.setdefault(s.product_id, {})[s.stage] = s
    complete = [v for v in by.values() if len(v) == 3]
    assert len(complete) > 30
    # a product is one printed repeat: at v = 0.1 m/s and l0 = 0.1 m, one per second
    t1 = np.array(sorted(v[1].time_s for v in complete))
    assert np.median(np.diff(t1)) == pytest.approx(quiet.pitch0 * 1.00225 / 0.1, rel=1e-3)
    # stage k+1 a span's transit later: L(1+ε)/v ≈ 10 s
    for v in complete:
        for k in (1, 2):
            assert v[k + 1].time_s - v[k].time_s == pytest.approx(10.0, rel=0.01)
    s = complete[0][2]
    assert set(s.inputs) == set(STAGE_INPUTS[1]) and set(s.qualities) == set(STAGE_QUALITIES[1])
    assert plant.pop_product_samples() == []  # popped samples are not returned twice


def test_a_product_carries_its_own_stage_values(quiet):
    # a Γ1 disturbance seen by a product at stage 1 shows in its own l1, not later products'
    plant = R2RPlant(quiet)
    plant.set_setpoint("Gamma1_dist", 20.0, at_s=0.0)
    plant.run_until(80.0)
    rec = plant.recording()
    for s in plant.pop_product_samples():
        k = s.stage
        want = np.interp(s.time_s, rec.time_s, rec.values[f"l{k}"])
        assert s.qualities[f"l{k}"] == pytest.approx(want, abs=1e-9)


def test_batch_equals_stepping_and_workers_do_not_matter(params, campaign):
    one = run_scenarios(params, campaign, seed=4, workers=1)
    two = run_scenarios(params, campaign, seed=4, workers=2)
    for a, b in zip(one, two, strict=True):
        ra, rb = product_rows(a), product_rows(b)
        for c in ra:
            np.testing.assert_array_equal(ra[c], rb[c])
    # trial 2 stepped by hand, with pops at irregular times, gives the same samples
    plant = R2RPlant(params, campaign[2], seed=4, trial=2)
    samples = []
    for t in (3.3, 17.0, 17.5, 40.0):
        plant.run_until(t)
        samples += plant.pop_product_samples()
    rows = product_rows(one[2])
    got = {(s.product_id, s.stage): s for s in samples}
    for i, pid in enumerate(rows["product_id"]):
        for k in (1, 2, 3):
            s = got[(pid, k)]
            assert s.time_s == rows[f"time_s_{k}"][i]
            for name, v in {**s.inputs, **s.qualities}.items():
                assert v == rows[name][i], f"{pid} stage {k} {name}"


def test_recording_exports_every_variable(params, tmp_path):
    import pyarrow.parquet as pq

    plant = R2RPlant(params)
    plant.run_until(2.0)
    path = plant.recording().save(tmp_path / "rec.parquet")
    table = pq.read_table(path)
    assert table.num_rows == 21
    for name in ("time_s", "v0", "u3", "t2", "l3", "theta1", "Gamma2_sp", "Gamma1_dist"):
        assert name in table.column_names


def test_arrival_forecast_matches_the_sample_time(params):
    plant = R2RPlant(params, seed=2)
    plant.run_until(5.0)
    forecast = {k: plant.arrival_time_s("t0000-p00020", k) for k in (1, 2, 3)}
    plant.run_until(50.0)
    got = {s.stage: s.time_s for s in plant.pop_product_samples() if s.product_id == "t0000-p00020"}
    for k in (1, 2, 3):
        assert forecast[k] == pytest.approx(got[k], abs=0.05)  # noise-level speed ripple only
        assert plant.arrival_time_s("t0000-p00020", k) == pytest.approx(got[k], abs=1e-9)
    with pytest.raises(ValueError, match="not a product id"):
        plant.arrival_time_s("widget-7", 1)
    with pytest.raises(ValueError, match="stages 1..3"):
        plant.arrival_time_s("t0000-p00001", 4)
