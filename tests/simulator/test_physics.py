"""The plant equations, the cascade and the integrator, checked against the physics."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from koopline.simulator.campaign import build_simulation
from koopline.simulator.plant import RECORD_NAMES, solve_ivp_hold_step
from koopline.simulator.r2r_plant import R2RPlant
from koopline.simulator.scenarios import Scenario, SetpointChange
from koopline.simulator.steady_state import nominal_operating_point, pitch, steady_state

IDX = {n: i for i, n in enumerate(RECORD_NAMES)}


def _last(rec, name):
    return rec.values[name][-1]


def test_nominal_point_is_registered(params):
    op = nominal_operating_point(params)
    ss = steady_state(params, op)
    assert np.ptp(ss.pitch) < 1e-12  # l1 = l2 = l3
    # the thermal offset the trims cancel: the web warms along the line
    assert ss.web_temperature[0] < ss.web_temperature[1] < ss.web_temperature[2]
    assert op.tension_sp[1] < op.tension_sp[0] and op.tension_sp[2] < op.tension_sp[1]
    # design-doc sanity numbers: θ ≈ 45.8, 49.3, 49.9 degC
    np.testing.assert_allclose(ss.web_temperature, [45.8, 49.3, 49.9], atol=0.1)


def test_steady_state_matches_analytic_relations(quiet):
    p = replace(quiet, tau_chamber=3.0)  # settle quickly; the relations do not involve τ_c
    op = nominal_operating_point(p)
    sc = Scenario("ss", 60.0, op, (
        SetpointChange("line_speed", 1.0, 0.13, 4.0),
        SetpointChange("t1_sp", 2.0, 36.0),
        SetpointChange("t2_sp", 2.0, 55.0),
        SetpointChange("t3_sp", 3.0, 18.0),
        SetpointChange("Gamma1_sp", 1.0, 62.0),
        SetpointChange("Gamma3_sp", 1.0, 41.0),
    ))
    plant = R2RPlant(p, sc)
    plant.run_until(60.0)
    rec = plant.recording()
    v = np.array([_last(rec, f"v{i}") for i in range(4)])
    t = np.array([_last(rec, f"t{k}") for k in (1, 2, 3)])
    th = np.array([_last(rec, f"theta{k}") for k in (1, 2, 3)])
    eps = np.array([_last(rec, f"eps{k}") for k in (1, 2, 3)])
    l_um = np.array([_last(rec, f"l{k}") for k in (1, 2, 3)])
    # tensions reach their set points, roller 1 the line speed
    np.testing.assert_allclose(t, [36.0, 55.0, 18.0], atol=1e-6)
    assert v[1] == pytest.approx(0.13, abs=1e-9)
    # pitch = (t/AE + 1)·l0 + α(θ − Γ0)·l0
    np.testing.assert_allclose(l_um, pitch(p, t, th) * 1e6, atol=1e-6)
    # tensions from speed ratios: 1 + ε_k = (1 + ε_{k−1}) v_k / v_{k−1}
    eps_up = np.concatenate([[p.wound_in_strain], eps[:2]])
    eps_from_speeds = (1.0 + eps_up) * v[1:] / v[:3] - 1.0
    t_from_speeds = p.ae * (eps_from_speeds - p.alpha * (th - p.ambient))
    np.testing.assert_allclose(t_from_speeds, t, atol=1e-6)
    # and the whole state equals the closed-form steady state
    ss = steady_state(p, replace(op, line_speed=0.13, tension_sp=(36.0, 55.0, 18.0),
                                 chamber_sp=(62.0, 50.0, 41.0)))
    np.testing.assert_allclose(th, ss.web_temperature, atol=1e-6)
    np.testing.assert_allclose(v, ss.speed, rtol=1e-9)
    np.testing.assert_allclose(l_um, ss.pitch * 1e6, atol=1e-5)
    np.testing.assert_allclose([_last(rec, f"u{i}") for i in range(4)], ss.torque, atol=1e-6)


def test_gamma1_step_moves_l1_by_alpha_times_web_temperature(quiet):
    p = replace(quiet, tau_chamber=3.0)  # settle quickly; the relation does not involve τ_c
    plant = R2RPlant(p)
    l1_0 = plant.recording().values["l1"][0]
    th1_0 = plant.recording().values["theta1"][0]
    plant.set_setpoint("Gamma1_sp", p.nominal_chamber + 10.0, at_s=1.0)
    plant.run_until(40.0)  # 13 τ_c
    rec = plant.recording()
    dl1 = (_last(rec, "l1") - l1_0) * 1e-6
    dth1 = _last(rec, "theta1") - th1_0
    assert dl1 == pytest.approx(p.alpha * dth1 * p.pitch0, rel=1e-4)
    # the web lags the chamber: Δθ1 = ΔΓ1·(1/τw)/(v/L + 1/τw) ≈ 0.83·10 K
    a = p.nominal_line_speed / p.span_length[0]
    assert dth1 == pytest.approx(10.0 * (1 / p.tau_web) / (a + 1 / p.tau_web), rel=2e-3)
    assert 0.8 * p.alpha * 10 * p.pitch0 < dl1 < p.alpha * 10 * p.pitch0
    assert _last(rec, "t1") == pytest.approx(p.nominal_tension, abs=1e-6)


def test_mass_conservation_of_the_web(params):
    op = nominal_operating_point(params)
    sc = Scenario("mass", 20.0, op, (
        SetpointChange("line_speed", 2.0, 0.15, 3.0),
        SetpointChange("t2_sp", 4.0, 70.0),
        SetpointChange("Gamma1_dist", 1.0, 20.0),
        SetpointChange("t1_sp", 9.0, 22.0),
    ))
    plant = R2RPlant(params, sc, seed=3)
    plant.run_until(20.0)
    rec = plant.recording().values
    for k in (1, 2, 3):
        # unstretched web in span k equals what entered minus what left
        inside = rec[f"M{k - 1}"] - rec[f"M{k}"]
        expected = params.span_length[k - 1] / (1.0 + rec[f"eps{k}"])
        np.testing.assert_allclose(inside, expected, rtol=1e-9, atol=0)
    # and the web moved: products were carried through
    assert rec["M3"][-1] - rec["M3"][0] > 1.5


def test_torque_limits_honoured_and_no_windup(quiet):
    p = replace(quiet, record_s=quiet.gains.sample_s)  # record every controller sample
    plant = R2RPlant(p)
    plant.set_setpoint("line_speed", 0.6, at_s=1.0)  # a violent speed step
    plant.run_until(15.0)
    rec = plant.recording().values
    u = np.array([rec[f"u{i}"] for i in range(4)])
    assert np.max(np.abs(u)) <= quiet.gains.torque_max + 1e-12
    assert np.max(np.abs(u)) == pytest.approx(quiet.gains.torque_max)  # it did saturate
    # anti-windup: the line reaches the new speed, overshooting (relative to the step) no
    # more than the unsaturated loop does for a small step
    assert rec["v1"][-1] == pytest.approx(0.6, abs=1e-4)
    small = R2RPlant(p)
    small.set_setpoint("line_speed", 0.11, at_s=1.0)
    small.run_until(15.0)
    v_small = small.recording().values["v1"]
    assert np.max(np.abs(small.recording().values["u1"])) < 0.5 * quiet.gains.torque_max
    over_small = (v_small.max() - 0.11) / 0.01
    over_big = (rec["v1"].max() - 0.6) / 0.5
    assert over_big <= over_small + 0.02
    assert rec["t2"][-1] == pytest.approx(plant.initial.tension_sp[1], abs=0.05)


def test_zero_noise_runs_are_deterministic_and_stay_at_rest(quiet):
    a, b = R2RPlant(quiet, seed=1), R2RPlant(quiet, seed=2)
    a.run_until(10.0)
    b.run_until(10.0)
    ra, rb = a.recording().values, b.recording().values
    for name in RECORD_NAMES:
        np.testing.assert_array_equal(ra[name], rb[name])
    # started at steady state, nothing commanded: nothing moves
    for name in ("t1", "t2", "t3", "l1", "l2", "l3", "v0", "u3", "theta2"):
        assert np.ptp(ra[name]) < 1e-8 * max(1.0, abs(ra[name][0]))


def test_noise_is_reproducible_from_the_seed(params):
    runs = []
    for seed in (5, 5, 6):
        plant = R2RPlant(params, seed=seed)
        plant.run_until(20.0)
        runs.append((plant.recording().values["t2"], plant.pop_product_samples()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    assert not np.array_equal(runs[0][0], runs[2][0])
    # process noise is there, and small: tension within a few tenths of a newton
    assert 0.01 < np.std(runs[0][0]) < 0.5


def test_fixed_step_rk4_matches_tight_solve_ivp(params):
    p = replace(params, record_s=params.gains.sample_s)
    op = nominal_operating_point(p)
    sc = Scenario("acc", 3.0, op, (
        SetpointChange("Gamma1_dist", 0.2, 10.0),
        SetpointChange("t2_sp", 0.5, 45.0),
        SetpointChange("line_speed", 1.0, 0.12, 1.5),
        SetpointChange("t3_sp", 2.0, 15.0),
    ))
    fast = build_simulation(p, [sc], 0, [0])
    ref = build_simulation(p, [sc], 0, [0])
    ref.hold_step = solve_ivp_hold_step
    fast.advance(300)
    ref.advance(300)
    a, b = fast.recording()[1][:, :, 0], ref.recording()[1][:, :, 0]
    for name, tol in (("t1", 0.01), ("t2", 0.01), ("t3", 0.01), ("l1", 0.03), ("l2", 0.03),
                      ("l3", 0.03), ("v0", 2e-6), ("u2", 1e-3), ("theta1", 1e-5)):
        err = np.max(np.abs(a[:, IDX[name]] - b[:, IDX[name]]))
        assert err < tol, f"{name}: RK4 differs from the reference by {err}"
    # the scenario was not trivial: tension moved by tens of newtons
    assert np.ptp(b[:, IDX["t2"]]) > 15


def test_nominal_stage_values_are_what_the_plant_measures_at_rest(quiet):
    from koopline.simulator.r2r_schema import r2r_schema
    from koopline.simulator.steady_state import nominal_stage_values

    xs, ys = nominal_stage_values(quiet)
    schema = r2r_schema()
    for k in (1, 2, 3):
        schema.check_inputs(k, xs[k - 1])
        schema.check_qualities(k, ys[k - 1])
    plant = R2RPlant(quiet)
    plant.run_until(30.0)
    samples = plant.pop_product_samples()
    assert {s.stage for s in samples} == {1, 2, 3}
    for s in samples:
        for name, v in s.inputs.items():
            assert v == pytest.approx(xs[s.stage - 1][name], abs=1e-9), name
        for name, v in s.qualities.items():
            assert v == pytest.approx(ys[s.stage - 1][name], abs=1e-7), name


def test_pitch_inverses_recover_tension_and_web_temperature():
    from koopline.simulator.params import R2RParams
    from koopline.simulator.steady_state import tension_for_pitch, web_temperature_for_pitch

    p = R2RParams()
    for t, th in [(30.0, 45.8), (12.5, 70.0), (80.0, 25.0)]:
        lp = float(pitch(p, t, th))
        assert tension_for_pitch(p, lp, th) == pytest.approx(t, rel=1e-9)
        assert web_temperature_for_pitch(p, lp, t) == pytest.approx(th, rel=1e-9)


def test_recording_grows_without_changing_what_was_returned(quiet):
    sim = build_simulation(quiet, [Scenario("rec", 30.0, nominal_operating_point(quiet), ())], 0, [0])
    ticks = round(1.0 / quiet.gains.sample_s)
    sim.advance(ticks)
    t1, v1 = sim.recording()
    kept_t, kept_v = t1.copy(), v1.copy()
    with pytest.raises(ValueError, match="read-only"):
        v1[0, 0, 0] = 1.0  # a view of the plant's buffer: nobody may write through it
    sim.advance(20 * ticks)  # the buffers are reallocated on the way (capacity doubles)
    t2, v2 = sim.recording()
    np.testing.assert_array_equal(t1, kept_t)
    np.testing.assert_array_equal(v1, kept_v)
    assert len(t2) > len(t1) and v2.shape[1:] == v1.shape[1:]
    np.testing.assert_array_equal(t2[:len(t1)], kept_t)  # the same rows, then more
    np.testing.assert_array_equal(v2[:len(t1)], kept_v)
    assert np.all(np.diff(t2) > 0)
