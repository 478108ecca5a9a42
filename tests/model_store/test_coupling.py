"""Input coupling: fitted gains of dependent inputs on set points, stored in bundles."""

from __future__ import annotations

import numpy as np
import pytest
from koopline.model_store.bundle import Bundle, BundleError, write_bundle
from koopline.model_store.coupling import first_order_response, fit_input_coupling, identify_lags
from koopline.model_store.dataset import LineDataset
from koopline.model_store.evaluate import deviation_sensitivities
from koopline.model_store.mean_path import random_mean_path
from koopline.model_store.toy_line import press_bake_data


def _coupled(n=2000, gain=-0.01, seed=0):
    """Press-bake products where the belt speed follows the oven set point (a loop)."""
    d = press_bake_data(n_batches=n // 50, seed=seed)
    rng = np.random.default_rng(seed)
    X2 = d.X[1].copy()
    X2[:, 1] = 2.5 + gain * (X2[:, 0] - 200) + rng.normal(0, 0.05, len(X2))
    return LineDataset(d.schema, [d.X[0], X2], d.Y, d.ids, d.groups, "coupled")


def test_fit_recovers_the_gain_and_skips_unrelated_inputs():
    c = fit_input_coupling(_coupled())
    assert c[0] == {}
    assert c[1]["belt_speed"]["oven_temp"] == pytest.approx(-0.01, rel=0.05)
    assert fit_input_coupling(press_bake_data()) == [{}, {}]  # independent inputs: no coupling


def test_bundle_stores_and_checks_coupling(tmp_path, toy_schema):
    mp = random_mean_path(toy_schema)
    c = fit_input_coupling(_coupled())
    b = Bundle.open(write_bundle(tmp_path / "a", schema=toy_schema, mean_path=mp, kind="sdk", input_coupling=c))
    assert b.manifest.input_coupling == c == b.input_coupling
    M = b.coupling_matrix(1)  # inputs: oven_temp (controllable), belt_speed (follows it)
    assert np.allclose(M, [[1.0, 0.0], [c[1]["belt_speed"]["oven_temp"], 1.0]])
    assert np.array_equal(b.coupling_matrix(0), np.eye(3))
    with pytest.raises(BundleError, match="'oven_temp' is not a non-controllable input"):
        write_bundle(tmp_path / "b", schema=toy_schema, mean_path=mp, kind="sdk",
                     input_coupling=[{}, {"oven_temp": {"oven_temp": 1.0}}])
    with pytest.raises(BundleError, match=r"\['force'\] are not controllable inputs of bake"):
        write_bundle(tmp_path / "c", schema=toy_schema, mean_path=mp, kind="sdk",
                     input_coupling=[{}, {"belt_speed": {"force": 1.0}}])


def test_total_sensitivity_includes_coupled_inputs(toy_schema):
    mp = random_mean_path(toy_schema, seed=4)
    nom = [{"force": 50.0, "dwell": 5.0, "die_temp": 110.0}, {"oven_temp": 200.0, "belt_speed": 2.0}]
    direct = deviation_sensitivities(mp, toy_schema, nom)
    same = deviation_sensitivities(mp, toy_schema, nom, coupling=[{}, {}])
    total = deviation_sensitivities(mp, toy_schema, nom, coupling=[{}, {"belt_speed": {"oven_temp": -0.01}}])
    lab = "final_thickness-thickness"
    assert same == direct
    # chain rule: total = ∂/∂oven + (−0.01)·∂/∂belt, with ∂/∂belt from a finite difference
    h = 1e-4
    def dev(x2):
        h1 = mp.propagate_np(0, None, np.array([50.0, 5.0, 110.0]))
        y1 = mp.predict_np(0, h1)
        return mp.predict_np(1, mp.propagate_np(1, h1, x2))[1] - y1[0]
    d_belt = (dev(np.array([200.0, 2.0 + h])) - dev(np.array([200.0, 2.0 - h]))) / (2 * h)
    assert total[lab]["oven_temp"] == pytest.approx(direct[lab]["oven_temp"] - 0.01 * d_belt, rel=1e-4, abs=1e-9)


@pytest.fixture(scope="module")
def r2r_setpoint_data():
    """16 training trials of the R2R plant under the schema with the chamber set points as
    the controllable inputs (the measured chamber temperatures follow them with τ_c)."""
    from koopline.simulator.campaign import product_rows, run_scenarios
    from koopline.simulator.params import R2RParams
    from koopline.simulator.r2r_schema import r2r_schema
    from koopline.simulator.scenarios import training_campaign

    p = R2RParams()
    res = run_scenarios(p, training_campaign(p, trials=16, duration_s=100.0, seed=5), 5,
                        workers=1, progress=False)
    rows = [product_rows(r) for r in res]
    cols = {c: np.concatenate([r[c] for r in rows]) for c in rows[0]}
    return p, LineDataset.from_columns(r2r_schema(chamber_setpoints=True, params=p), cols)


def _plant_gain(p, k):
    """∂Γ_k/∂Γ_k_sp of the plant in steady state (its physics, not a fit)."""
    from dataclasses import replace

    from koopline.simulator.steady_state import nominal_operating_point, steady_state

    op = nominal_operating_point(p)
    sp = list(op.chamber_sp)
    sp[k - 1] += 1.0
    return float(steady_state(p, replace(op, chamber_sp=tuple(sp))).chamber[k - 1]
                 - steady_state(p, op).chamber[k - 1])


@pytest.mark.slow
def test_lagged_chamber_coupling_is_the_steady_state_gain(r2r_setpoint_data):
    p, data = r2r_setpoint_data
    assert [st.inputs[-1].lag_s for st in data.schema.stages[1:]] == [p.tau_chamber] * 2
    declared = fit_input_coupling(data)
    static = fit_input_coupling(data, lags={n: 0.0 for n in ("t2_sp", "t3_sp", "Gamma2_sp", "Gamma3_sp")})
    for k in (2, 3):
        gain = _plant_gain(p, k)
        assert declared[k - 1][f"Gamma{k}"][f"Gamma{k}_sp"] == pytest.approx(gain, rel=0.05)
        # a static regression on the lagged samples under-estimates it (the 0.70)
        assert static[k - 1][f"Gamma{k}"][f"Gamma{k}_sp"] < 0.9 * gain


@pytest.mark.slow
def test_an_undeclared_lag_is_identified(r2r_setpoint_data):
    p, data = r2r_setpoint_data
    undeclared = data.schema.model_copy(deep=True)
    for st in undeclared.stages:
        for i, v in enumerate(st.inputs):
            if v.lag_s is not None:
                st.inputs[i] = v.model_copy(update={"lag_s": None})
    d = LineDataset(undeclared, data.X, data.Y, data.ids, data.groups, "", times=data.times)
    lags = identify_lags(d)
    assert lags["Gamma2_sp"] == lags["Gamma3_sp"] == p.tau_chamber
    c = fit_input_coupling(d)
    for k in (2, 3):
        assert c[k - 1][f"Gamma{k}"][f"Gamma{k}_sp"] == pytest.approx(_plant_gain(p, k), rel=0.05)


def test_first_order_response_is_the_lag_per_group():
    t = np.arange(0.0, 200.0, 1.0)
    x = np.where(t >= 10, 1.0, 0.0)
    g = np.repeat([0, 1], 100)
    r, decay = first_order_response(np.r_[x[:100], x[:100]], np.r_[t[:100], t[:100]], g, 20.0)
    # the second group restarts: same response, its own decay column
    np.testing.assert_allclose(r[:100], r[100:])
    i = 30  # 20 s after the step: 1 − e^{−1} (the trapezoid splits the step's sample)
    assert r[i] == pytest.approx(1 - np.exp(-(t[i] - 9.5) / 20.0), rel=0.02)
    assert decay.shape == (200, 2) and decay[100, 1] == 1.0 and decay[100, 0] == 0.0
    r0, d0 = first_order_response(x, t, None, 0.0)
    assert np.array_equal(r0, x) and d0.shape == (200, 0)
