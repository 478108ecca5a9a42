"""Baselines: each learns the toy line; the linear SoV is a servable bundle; the R2R hybrid."""

from __future__ import annotations

import numpy as np
import pytest
from koopline.model_store.baselines import (
    LinearSoV,
    R2RHybrid,
    StagewiseANN,
    StagewiseRF,
    export_linear_bundle,
)
from koopline.model_store.bundle import Bundle
from koopline.model_store.dataset import LineDataset
from koopline.model_store.schema import StageSchema
from koopline.model_store.toy_line import press_bake_data


def _nrmse(pred, data):
    return [np.sqrt(((p - y) ** 2).mean(0)) / y.std(0) for p, y in zip(pred, data.Y, strict=True)]


@pytest.mark.parametrize("cls, limit", [(StagewiseANN, 0.4), (StagewiseRF, 0.5), (LinearSoV, 0.5)])
def test_baselines_learn_the_toy_line(cls, limit):
    train, test = press_bake_data(), press_bake_data(n_batches=4, seed=5)
    m = cls(train.schema, seed=1).fit(train)
    errs = _nrmse(m.predict(test), test)
    assert [e.shape for e in errs] == [(1,), (2,)]
    assert all(np.all(e < limit) for e in errs), errs


def test_linear_sov_recovers_a_linear_line_and_exports(tmp_path):
    """On data that IS a linear stream of variation, the fit is near exact, and the bundle's
    CasADi functions reproduce the model's predictions."""
    schema = press_bake_data(n_batches=1).schema
    rng = np.random.default_rng(0)
    n = 800
    X1 = rng.uniform([20, 1, 60], [80, 9, 180], (n, 3))
    y1 = 1.0 + X1 @ [0.01, -0.02, 0.003]
    X2 = rng.uniform([150, 0.5], [250, 4.0], (n, 2))
    y2 = np.column_stack([50 + 30 * y1 + X2 @ [0.5, -3.0], 0.9 * y1 + X2 @ [1e-3, 0.01]])
    data = LineDataset(schema, [X1, X2], [y1[:, None], y2], np.arange(n), None, "lin")
    m = LinearSoV(schema).fit(data)
    for p, y in zip(m.predict(data), data.Y, strict=True):
        assert np.allclose(p, y, atol=1e-6 * np.abs(y).max())
    b = Bundle.open(export_linear_bundle(m, tmp_path / "lin", data_fingerprint="lin"))
    assert b.kind == "linear" and b.manifest.latent_dims == [1, 2]
    assert all(L.activation == "identity" for st in b.mean_path.stages for L in st.encoder + st.head)
    fns = b.casadi_functions()
    P = m.predict(data)
    for i in (0, 17, 400):
        h = fns.propagate[0](X1[i])
        assert np.allclose(np.asarray(fns.predict[0](h)).ravel(), P[0][i], rtol=1e-12)
        h = fns.propagate[1](h, X2[i])
        assert np.allclose(np.asarray(fns.predict[1](h)).ravel(), P[1][i], rtol=1e-12)


def _mini_r2r(n=1500, seed=0):
    """A 2-stage line with R2R names whose pitch follows l = (t/AE + 1) l0 + α(θ − Γ0) l0."""
    def var(name, unit, lo, hi):
        return {"name": name, "unit": unit, "physical_range": [lo, hi]}
    schema = StageSchema.model_validate({"line": "mini-r2r", "stages": [
        {"name": "I", "inputs": [var("u1", "N*m", -20, 20), var("Gamma1", "degC", 0, 150)],
         "qualities": [var("t1", "N", -5, 300), var("l1", "um", 9e4, 1.1e5)]},
        {"name": "II", "inputs": [var("u2", "N*m", -20, 20), var("Gamma2", "degC", 0, 150)],
         "qualities": [var("t2", "N", -5, 300), var("l2", "um", 9e4, 1.1e5)]}]})
    rng = np.random.default_rng(seed)
    AE, l0, alpha = 3e4, 1e5, 6e-5
    u1, u2 = rng.uniform(0.5, 2.5, n), rng.uniform(0.5, 2.5, n)
    g1, g2 = rng.uniform(35, 65, n), rng.uniform(35, 65, n)
    t1 = 20 * u1 + 0.02 * u1**3 + rng.normal(0, 0.2, n)
    t2 = t1 + 10 * np.tanh(u2) + rng.normal(0, 0.2, n)
    th1 = 25 + 0.83 * (g1 - 25)
    th2 = th1 + 0.83 * (g2 - th1)
    l1 = (t1 / AE + 1) * l0 + alpha * (th1 - 25) * l0 + rng.normal(0, 0.5, n)
    l2 = (t2 / AE + 1) * l0 + alpha * (th2 - 25) * l0 + rng.normal(0, 0.5, n)
    return LineDataset(schema, [np.column_stack([u1, g1]), np.column_stack([u2, g2])],
                       [np.column_stack([t1, l1]), np.column_stack([t2, l2])], np.arange(n), None, "mini")


def test_hybrid_uses_the_pitch_relation():
    train, test = _mini_r2r(), _mini_r2r(400, seed=1)
    for variant in ({"tension": "ann", "residual": True}, {}):
        hy = R2RHybrid(train.schema, seed=0, **variant).fit(train)
        # the fitted tension coefficient is the physical l0/AE = 3.33 um/N
        assert hy.coef_[1][0] == pytest.approx(1e5 / 3e4, rel=0.05)
        pitch_err = [np.sqrt(np.mean((p[:, 1] - y[:, 1]) ** 2))
                     for p, y in zip(hy.predict(test), test.Y, strict=True)]
        assert max(pitch_err) < 3.0, variant  # um, against a pitch std of ≈ 100 um
    with pytest.raises(ValueError, match="tension model must be"):
        R2RHybrid(train.schema, tension="rf")
    with pytest.raises(ValueError, match="R2R hybrid needs qualities t1, l1"):
        R2RHybrid(press_bake_data(n_batches=1).schema)
