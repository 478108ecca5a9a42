"""Supervisory commands act lastingly, and only on their own stage and later ones."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from koopline.simulator.campaign import run_scenarios
from koopline.simulator.plant import RECORD_NAMES
from koopline.simulator.r2r_plant import R2RPlant
from koopline.simulator.r2r_schema import COMMAND_CHANNEL, r2r_schema
from koopline.simulator.scenarios import Scenario, SetpointChange
from koopline.simulator.steady_state import nominal_operating_point, steady_state

QUALITIES = ("t1", "l1", "t2", "l2", "t3", "l3")


COMMANDS = {  # scenario name -> (controllable input, absolute value)
    "t2_sp": ("t2_sp", 40.0), "t3_sp": ("t3_sp", 40.0), "Gamma2": ("Gamma2", 60.0),
    "Gamma3": ("Gamma3", 60.0), "t2_exact": ("t2_sp", 45.0), "Gamma2_lag": ("Gamma2", 62.0),
}


@dataclass(frozen=True)
class _Rec:
    time_s: np.ndarray
    values: dict


@pytest.fixture(scope="module")
def responses(quiet):
    """One vectorised batch: the unperturbed line and each command applied at 5 s, applied
    through the same channel mapping the stepping API uses."""
    op = nominal_operating_point(quiet)
    scen = [Scenario("base", 200.0, op)] + [
        Scenario(name, 200.0, op, (SetpointChange(COMMAND_CHANNEL[inp], 5.0, val),))
        for name, (inp, val) in COMMANDS.items()
    ]
    res = run_scenarios(quiet, scen, seed=0, workers=1, keep_recording=True)
    return {r.scenario.name: _Rec(r.times, {n: r.recording[:, i]
                                           for i, n in enumerate(RECORD_NAMES)})
            for r in res}


@pytest.mark.parametrize(
    "name,stage", [("t2_sp", 2), ("t3_sp", 3), ("Gamma2", 2), ("Gamma3", 3)],
)
def test_controllable_input_moves_its_stage_and_later_only(responses, name, stage):
    rec, base = responses[name], responses["base"]
    d = {q: rec.values[q] - base.values[q] for q in QUALITIES}
    late = rec.time_s > 120.0  # 4 τ_c after the command: lasting effect
    own = np.abs(d[f"l{stage}"][late])
    assert own.min() > 30.0, f"{name}: l{stage} moved only {own.min():.2f} um"
    for k in range(1, stage):  # upstream stages: no lasting change, small transients
        for q in (f"t{k}", f"l{k}"):
            assert np.max(np.abs(d[q][late])) < 1e-3, f"{name} changed {q} lastingly"
            assert np.max(np.abs(d[q])) < 0.06 * own.min(), f"{name} disturbs {q} too much"


def test_tension_command_is_honoured_exactly_in_steady_state(quiet, responses):
    p = quiet
    rec, base = responses["t2_exact"], responses["base"]
    dt = 45.0 - nominal_operating_point(p).tension_sp[1]
    late = rec.time_s > 30.0
    np.testing.assert_allclose(rec.values["t2"][late], 45.0, atol=1e-3)
    # Δl = Δt/AE·l0, and the roller-2 torque trim Δu ≈ R·Δt (Δu2 = R2·(Δt2 − Δt3), Δt3 = 0)
    dl = rec.values["l2"][late] - base.values["l2"][late]
    np.testing.assert_allclose(dl, dt / p.ae * p.pitch0 * 1e6, rtol=1e-4)
    du2 = rec.values["u2"][-1] - base.values["u2"][-1]
    assert du2 == pytest.approx(p.radius[2] * dt, rel=1e-3)


def test_chamber_command_moves_the_set_point_and_the_chamber_follows(quiet, responses):
    p = quiet
    rec = responses["Gamma2_lag"]
    assert rec.values["Gamma2_sp"][-1] == 62.0
    # first-order lag τ_c: 63 % of the step one τ_c after the command
    i = np.searchsorted(rec.time_s, 5.0 + p.tau_chamber)
    frac = (rec.values["Gamma2"][i] - 50.0) / 12.0
    assert frac == pytest.approx(1 - np.exp(-1), abs=0.01)
    op = nominal_operating_point(p)
    ss = steady_state(p, op.__class__(op.line_speed, op.tension_sp, (50.0, 62.0, 50.0)))
    # 6.5 τ_c after the command: within 0.5 % of the ≈ 60 um change
    assert rec.values["l2"][-1] == pytest.approx(ss.pitch[1] * 1e6, abs=0.3)


def test_stepping_api_applies_a_command_like_the_batch(quiet, responses):
    plant = R2RPlant(quiet)
    plant.run_until(5.0)
    plant.set_input("t2_sp", 40.0)
    plant.run_until(20.0)
    rec = plant.recording()
    ref = responses["t2_sp"]
    n = len(rec.time_s)
    for q in QUALITIES:
        np.testing.assert_allclose(rec.values[q], ref.values[q][:n], rtol=0, atol=1e-9)


def test_command_mapping_matches_the_schema():
    ctrl = {v.name for st in r2r_schema().stages for v in st.controllable}
    assert ctrl == {"t2_sp", "t3_sp", "Gamma2", "Gamma3"}
    sp = {v.name for st in r2r_schema(chamber_setpoints=True).stages for v in st.controllable}
    assert sp == {"t2_sp", "t3_sp", "Gamma2_sp", "Gamma3_sp"}
    assert ctrl | sp == set(COMMAND_CHANNEL)


def test_bad_commands_are_refused_and_change_nothing(quiet):
    plant = R2RPlant(quiet)
    plant.run_until(2.0)
    before = plant._sim.schedule.value_at(10.0).copy()
    with pytest.raises(ValueError, match="not a controllable input"):
        plant.set_input("t1_sp", 40.0)
    with pytest.raises(ValueError, match="outside the admissible bounds"):
        plant.set_input("t2_sp", 95.0)
    with pytest.raises(ValueError, match="not finite"):
        plant.set_setpoint("Gamma2_sp", float("nan"))
    with pytest.raises(ValueError, match="in the past"):
        plant.set_input("t2_sp", 40.0, at_s=1.0)
    with pytest.raises(ValueError, match="unknown set-point channel"):
        plant.set_setpoint("speed", 0.1)
    with pytest.raises(ValueError, match="back in time"):
        plant.run_until(1.0)
    np.testing.assert_array_equal(plant._sim.schedule.value_at(10.0), before)


def test_scheduled_ramp_is_followed(quiet):
    plant = R2RPlant(quiet)
    plant.set_input("t3_sp", 60.0, at_s=10.0, ramp_s=10.0)
    plant.run_until(15.0)
    mid = plant.setpoint("t3_sp")
    t3_0 = nominal_operating_point(quiet).tension_sp[2]
    assert mid == pytest.approx(t3_0 + 0.5 * (60.0 - t3_0))
    plant.run_until(40.0)
    assert plant.recording().values["t3"][-1] == pytest.approx(60.0, abs=1e-3)
