"""The shipped reference bundles: present, verified, torch and CasADi agree, small."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from koopline.model_store.registry import SHIPPED_ROOT, Registry
from koopline.model_store.sdk import load_from_bundle


@pytest.fixture(scope="module")
def registry():
    reg = Registry(SHIPPED_ROOT)
    if reg.active_version() is None:
        pytest.skip(f"no reference bundles in {reg.root} (run `koopline model train-reference`)")
    return reg


def test_every_shipped_bundle_verifies_and_is_small(registry):
    for s in registry.list():
        b = registry.verify(s.version)
        size = sum(p.stat().st_size for p in b.path.rglob("*") if p.is_file())
        assert size < 2_000_000, f"{s.version} is {size / 1e6:.2f} MB"
    assert registry.open_active().kind == "sdk"
    assert {s.kind for s in registry.list()} >= {"sdk", "linear"}


def test_active_sdk_casadi_matches_torch(registry):
    b = registry.open_active()
    m = load_from_bundle(b)
    net64 = m._build().double()
    net64.load_state_dict({k: v.double() for k, v in m.net_.state_dict().items()})
    rng = np.random.default_rng(0)
    fns = b.casadi_functions()
    nominal = [b.nominal_vector(k) for k in range(b.schema.n_stages)]
    for _ in range(20):
        xs = [x * (1 + 0.02 * rng.standard_normal(len(x))) for x in nominal]
        with torch.no_grad():
            out = net64([torch.as_tensor(a[None, :]) for a in m.norm_.x(xs)])
        y_torch = m.norm_.y_inv([y.numpy() for y in out["y"]])
        h = None
        for k, x in enumerate(xs):
            h = fns.propagate[k](x) if k == 0 else fns.propagate[k](h, x)
            y = np.asarray(fns.predict[k](h)).ravel()
            assert np.max(np.abs(y - y_torch[k][0]) / m.norm_.y_std[k]) <= 1e-6
