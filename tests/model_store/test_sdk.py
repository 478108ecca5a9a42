"""The SDK model: shapes, the propagation equations, training, persistence and export."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch
from koopline.model_store.bundle import Bundle
from koopline.model_store.mean_path import Dense, _mlp_ca, _mlp_np
from koopline.model_store.sdk import SDKRegressor, export_bundle, load_from_bundle, with_linear_skip
from koopline.model_store.toy_line import press_bake_data

FAST = dict(latent_dim=[6, 8], hidden=24, max_epochs=60, patience=60, progress=False)


@pytest.fixture(scope="module")
def fitted():
    data = press_bake_data()
    return SDKRegressor(data.schema, **FAST).fit(data), data, press_bake_data(n_batches=4, seed=7)


def test_shapes_and_dimensions(fitted):
    m, _, test = fitted
    P = m.predict(test)
    assert [p.shape for p in P] == [(len(test), 1), (len(test), 2)]
    lat = m.propagate(test)
    assert [s.mu.shape for s in lat] == [(len(test), 6), (len(test), 8)]
    assert all(np.all(s.sigma > 0) for s in lat)
    draws = m.sample(test, n_samples=5)
    assert [d.shape for d in draws] == [(5, len(test), 1), (5, len(test), 2)]
    mp = m.to_mean_path()
    assert [st.latent_dim for st in mp.stages] == [6, 8] and mp.stages[1].K.shape == (8, 6)


def test_generic_line_learns_its_qualities(fitted):
    """Normalised test RMSE well below predicting the mean (1.0) on every quality."""
    m, _, test = fitted
    for k, (p, y) in enumerate(zip(m.predict(test), test.Y, strict=True)):
        nrmse = np.sqrt(((p - y) ** 2).mean(0)) / y.std(0)
        assert np.all(nrmse < 0.3), (k, nrmse)


def test_loss_decreases(fitted):
    m, _, _ = fitted
    h = m.history_
    assert h[-1]["loss"] < 0.5 * h[0]["loss"]
    assert min(r["val_pred"] for r in h) < 0.5 * h[0]["val_pred"]


def test_propagation_equations_hold_exactly_on_internals(fitted):
    m, _, test = fitted
    net = m.net_
    with torch.no_grad():
        for K in [*net.K_mu, *net.K_sigma]:  # make sure the check is not vacuous
            assert float(K.abs().max()) > 0
        xs = m._inputs(test)
        eps = [torch.randn(len(test), d) for d in (6, 8)]
        out = net(xs, eps)
        assert torch.equal(out["mu"][0], out["mu_hat"][0])
        assert torch.equal(out["mu"][1], out["mu_hat"][1] + out["mu"][0] @ net.K_mu[0].T)
        assert torch.equal(out["logsig"][1], out["logsig_hat"][1] + out["logsig"][0] @ net.K_sigma[0].T)
        for k in range(2):
            assert torch.equal(out["H"][k], out["mu"][k] + eps[k] * torch.exp(out["logsig"][k]))
            assert torch.equal(out["y"][k], net.heads[k](out["H"][k]))


def test_casadi_export_matches_torch(fitted, tmp_path):
    m, _, test = fitted
    net64 = type(m.net_)([3, 2], [1, 2], [6, 8], 24, 2, 1, m.config.activation).double()
    net64.load_state_dict({k: v.double() for k, v in m.net_.state_dict().items()})
    xs = [torch.as_tensor(a) for a in m.norm_.x(test.X)]
    with torch.no_grad():
        out = net64(xs)
    want = m.norm_.y_inv([y.numpy() for y in out["y"]])
    b = Bundle.open(export_bundle(m, tmp_path / "b"))
    for fns in (m.to_mean_path().casadi_functions(), b.casadi_functions()):
        for i in range(0, len(test), 37):
            h = None
            for k in range(2):
                x = test.X[k][i]
                h = fns.propagate[k](x) if k == 0 else fns.propagate[k](h, x)
                assert np.allclose(np.asarray(h).ravel(), out["mu"][k][i].numpy(), rtol=0, atol=1e-6)
                y = np.asarray(fns.predict[k](h)).ravel()
                assert np.max(np.abs(y - want[k][i]) / m.norm_.y_std[k]) <= 1e-6


def test_save_load_bit_identical(fitted, tmp_path):
    m, _, test = fitted
    again = SDKRegressor.from_state_bytes(m.state_bytes())
    for a, b in zip(m.predict(test), again.predict(test), strict=True):
        assert np.array_equal(a, b)
    b = Bundle.open(export_bundle(m, tmp_path / "b", data_fingerprint="abc", metrics={"x": 1}))
    assert b.manifest.training["config"]["latent_dim"] == [6, 8]
    for a, c in zip(m.predict(test), load_from_bundle(b).predict(test), strict=True):
        assert np.array_equal(a, c)


def test_seed_reproducible_and_variants_run(fitted):
    _, data, test = fitted
    small = {**FAST, "max_epochs": 3}
    a = SDKRegressor(data.schema, **small, seed=3).fit(data).predict(test)
    b = SDKRegressor(data.schema, **small, seed=3).fit(data).predict(test)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    for variant in ({"training": "two_step"}, {"optimizer": "sgd", "lr": 0.01}):
        m = SDKRegressor(data.schema, **{**small, **variant}).fit(data)
        assert m.history_[-1]["loss"] < m.history_[0]["loss"] * 1.5 and np.isfinite(m.history_[-1]["loss"])
    two = SDKRegressor(data.schema, **{**small, "training": "two_step"}).fit(data)
    assert {r["phase"] for r in two.history_} == {"step 1 (stages)", "step 2 (Koopman)"}


def test_bad_input_is_refused(fitted):
    m, _, test = fitted
    with pytest.raises(ValueError, match="stage 2 inputs must be"):
        m.predict([test.X[0], test.X[1][:, :1]])
    with pytest.raises(ValueError, match="expected inputs for 2 stages"):
        m.predict([test.X[0]])
    with pytest.raises(RuntimeError, match="not fitted"):
        SDKRegressor(test.schema).predict(test)
    with pytest.raises(ValueError, match="rho has 3 entries"):
        SDKRegressor(test.schema, rho=[1, 2, 3])


@pytest.mark.parametrize("act,hidden_layers,n_in,n_out", [
    ("silu", 1, 5, 4), ("silu", 3, 3, 6), ("relu", 2, 5, 4), ("silu", 2, 4, 4)])
def test_with_linear_skip_is_exact(act, hidden_layers, n_in, n_out):
    rng = np.random.default_rng(hidden_layers)
    sizes = [n_in] + [7] * hidden_layers + [n_out]
    layers = [Dense(rng.normal(size=(o, i)), rng.normal(size=o), act if j < hidden_layers else "identity")
              for j, (i, o) in enumerate(zip(sizes[:-1], sizes[1:], strict=True))]
    S = rng.normal(size=(n_out, n_in))
    wide = with_linear_skip(layers, S)
    assert [L.W.shape[0] for L in wide[:-1]] == [7 + 2 * min(n_in, n_out)] * hidden_layers
    for z in rng.normal(scale=3.0, size=(20, n_in)):
        want = _mlp_np(layers, z) + S @ z
        assert np.allclose(_mlp_np(wide, z), want, rtol=1e-12, atol=1e-12)
        assert np.allclose(np.asarray(_mlp_ca(wide, ca.DM(z))).ravel(), want, rtol=1e-12, atol=1e-12)


def test_with_linear_skip_refuses_what_it_cannot_carry():
    rng = np.random.default_rng(0)
    tanh = [Dense(rng.normal(size=(3, 2)), np.zeros(3), "tanh"), Dense(rng.normal(size=(1, 3)), np.zeros(1))]
    with pytest.raises(ValueError, match="skip can be carried only through"):
        with_linear_skip(tanh, np.ones((1, 2)))
    silu = [Dense(L.W, L.b, "silu" if L.activation == "tanh" else "identity") for L in tanh]
    with pytest.raises(ValueError, match="does not map"):
        with_linear_skip(silu, np.ones((2, 2)))
    with pytest.raises(ValueError, match="linear_skip needs activation"):
        SDKRegressor(press_bake_data().schema, linear_skip=True, activation="tanh")


def test_linear_skip_sdk_exports_exactly_and_contains_the_linear_model(tmp_path):
    data, test = press_bake_data(), press_bake_data(n_batches=4, seed=7)
    for training in ("end_to_end", "two_step"):
        m = SDKRegressor(data.schema, **{**FAST, "max_epochs": 8}, linear_skip=True, training=training).fit(data)
        assert all(float(s.weight.detach().abs().max()) > 0 for s in [*m.net_.enc_skip, *m.net_.head_skip])
        want = m.predict(test)
        b = Bundle.open(export_bundle(m, tmp_path / training))
        for mp in (m.to_mean_path(), b.mean_path):
            for i in range(0, len(test), 41):
                h = None
                for k in range(2):
                    h = mp.propagate_np(k, h, test.X[k][i])
                    y = mp.predict_np(k, h)
                    assert np.max(np.abs(y - want[k][i]) / m.norm_.y_std[k]) <= 1e-5
        fns = b.casadi_functions()
        h = fns.propagate[0](test.X[0][0])
        y = np.asarray(fns.predict[1](fns.propagate[1](h, test.X[1][0]))).ravel()
        assert np.max(np.abs(y - want[1][0]) / m.norm_.y_std[1]) <= 1e-5
    # with the MLP outputs zeroed only the skip paths (and K) remain: the mean path is affine
    with torch.no_grad():
        for seq in [*m.net_.encoders, *m.net_.heads]:
            seq[-1].weight.zero_()
    mp = m.to_mean_path()
    x0, dx = test.X[0][0], 0.5 * m.norm_.x_std[0]

    def y_of(x):
        return mp.predict_np(1, mp.propagate_np(1, mp.propagate_np(0, None, x), test.X[1][0]))

    curvature = y_of(x0 + dx) - 2 * y_of(x0) + y_of(x0 - dx)
    assert np.max(np.abs(curvature) / m.norm_.y_std[1]) <= 1e-9
    assert np.max(np.abs(y_of(x0 + dx) - y_of(x0)) / m.norm_.y_std[1]) > 1e-4
