"""Plant variants: each changes the physics (or a sensor) it names, scored from true pitches."""

from __future__ import annotations

import numpy as np
import pytest
from koopline.simulator.closed_loop import NoSupervisor, run_trial
from koopline.simulator.r2r_plant import R2RPlant
from koopline.simulator.scenarios import Scenario
from koopline.simulator.steady_state import nominal_operating_point, steady_state
from koopline.simulator.variants import PLANT_VARIANTS, plant_variant


def _steady_samples(p, variant, t_end=30.0):
    plant = R2RPlant(p, variant=plant_variant(variant))
    plant.run_until(t_end)
    return plant, [s for s in plant.pop_product_samples() if s.time_s > t_end - 8]


def _mean(samples, stage, name, true=False):
    return float(np.mean([(s.true_qualities if true else s.qualities)[name]
                          for s in samples if s.stage == stage]))


def test_there_are_four_variants_besides_the_nominal_plant():
    assert set(PLANT_VARIANTS) == {"nominal", "thermal_expansion", "thin_web",
                                   "pitch_sensor_offset", "ambient_drift"}
    with pytest.raises(ValueError, match="unknown plant variant 'hot'.*known"):
        plant_variant("hot")


@pytest.mark.parametrize("variant", ["thermal_expansion", "thin_web"])
def test_material_variants_move_the_pitch_as_the_physics_says(quiet, variant):
    v = plant_variant(variant)
    op = nominal_operating_point(quiet)  # the recipe is the nominal plant's
    want = steady_state(v.params(quiet), op).pitch * 1e6
    nominal = steady_state(quiet, op).pitch * 1e6
    _, samples = _steady_samples(quiet, variant)
    for k in (1, 2, 3):
        got = _mean(samples, k, f"l{k}")
        assert got == pytest.approx(want[k - 1], abs=0.05)
    # the variant is a different plant: pitches move by more than the test trials' tolerance
    assert np.min(np.abs(want - nominal)) > 10.0
    if variant == "thermal_expansion":  # +30 % of the thermal part α(θ − Γ0)·l0
        th = steady_state(quiet, op).web_temperature
        expect = 0.3 * quiet.alpha * (th - quiet.ambient) * quiet.pitch0 * 1e6
        np.testing.assert_allclose(want - nominal, expect, rtol=0.02)


def test_sensor_offset_shows_in_readings_only(quiet):
    _, samples = _steady_samples(quiet, "pitch_sensor_offset", 25.0)
    _, ref = _steady_samples(quiet, "nominal", 25.0)
    assert _mean(samples, 2, "l2") - _mean(samples, 2, "l2", true=True) == pytest.approx(2.0)
    assert _mean(samples, 1, "l1") == pytest.approx(_mean(samples, 1, "l1", true=True))
    assert _mean(samples, 2, "l2", true=True) == pytest.approx(_mean(ref, 2, "l2"), abs=1e-9)


def test_ambient_drift_warms_the_web_entering_the_line(quiet):
    v = plant_variant("ambient_drift")
    s = Scenario("drift", 120.0, nominal_operating_point(quiet))
    plant = R2RPlant(quiet, s, variant=v)
    plant.run_until(120.0)
    rec = plant.recording().values
    assert rec["ambient_dist"][-1] == pytest.approx(5.0)
    # θ1 relaxes towards (a·θ0 + Γ1/τw)/(a + 1/τw): +5 K at the inlet gives +5·a/(a+1/τw)
    a = quiet.nominal_line_speed / quiet.span_length[0]
    dth1 = 5.0 * a / (a + 1.0 / quiet.tau_web)
    assert rec["theta1"][-1] - rec["theta1"][0] == pytest.approx(dth1, rel=0.05)
    dl1 = rec["l1"][-1] - rec["l1"][0]
    assert dl1 == pytest.approx(quiet.alpha * dth1 * quiet.pitch0 * 1e6, rel=0.05)
    assert abs(rec["l3"][-1] - rec["l3"][0]) < 0.2 * dl1  # the chambers hold later spans


def test_trials_are_scored_from_true_pitches(params):
    s = Scenario("flat", 60.0, nominal_operating_point(params))
    out = run_trial(params, s, NoSupervisor(), seed=1, trial=0,
                    variant=plant_variant("pitch_sensor_offset"))
    d2 = np.array([r["dev2_um"] for r in out.products])
    m2 = np.array([r["measured_dev2_um"] for r in out.products])
    # the readings are off by the offset plus sensor noise; the score is not
    assert np.mean(m2 - d2) == pytest.approx(2.0, abs=0.3)
    assert np.std(m2 - d2) == pytest.approx(np.sqrt(2) * params.noise.pitch_sd_um, rel=0.3)
    assert out.summary()["max_dev2_um"] == pytest.approx(np.max(np.abs(d2)))


def test_chamber_setpoints_are_recorded_beside_the_measured_temperature(quiet):
    s = Scenario("sp", 90.0, nominal_operating_point(quiet))
    plant = R2RPlant(quiet, s)
    plant.set_input("Gamma2_sp", 60.0, at_s=15.0)  # stage-2 samples begin after ~10 s
    plant.run_until(90.0)
    st2 = [x for x in plant.pop_product_samples() if x.stage == 2]
    t = np.array([x.time_s for x in st2])
    sp = np.array([x.setpoints["Gamma2_sp"] for x in st2])
    g = np.array([x.inputs["Gamma2"] for x in st2])
    assert sp[t > 16].min() == pytest.approx(60.0) and sp[t < 14.8].max() == pytest.approx(50.0)
    # first order with tau_c: 1 − e^{−1} of the step one time constant after it
    i = np.argmin(np.abs(t - (15.0 + quiet.tau_chamber)))
    assert g[i] == pytest.approx(50.0 + 10.0 * (1 - np.exp(-(t[i] - 15.0) / quiet.tau_chamber)),
                                 abs=0.15)
