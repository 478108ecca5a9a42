"""Input coupling: fitted gains of dependent inputs on set points, stored in bundles."""

from __future__ import annotations

import numpy as np
import pytest
from koopline.model_store.bundle import Bundle, BundleError, write_bundle
from koopline.model_store.coupling import fit_input_coupling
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
