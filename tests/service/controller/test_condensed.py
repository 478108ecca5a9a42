"""The condensed form of the fast path (second_order.py) against the OCP as written
(``FeedforwardProblem.expressions``, generic CasADi AD): f, ∇f and both Hessians, f and the
deviations alone, on mean paths of several shapes — latent wider and narrower than the hidden
layers (We folded into G or not), an encoder whose last layer is nonlinear, heads of one and
of three layers, other activations, a stage without decisions, a linear SoV-like model, and
tracked qualities inside the horizon."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from controllerkit import linear_toy
from koopline.bench.synthetic import nominal_inputs, r2r_like_schema
from koopline.model_store.mean_path import Dense, MeanPath, StageWeights, random_mean_path
from koopline.model_store.schema import QualityTarget, StageSchema
from koopline.service.controller.problem import FeedforwardProblem
from koopline.service.controller.second_order import (
    condensed_plan,
    structured_functions,
    value_functions,
)


def _layer(rng, n_out, n_in, act):
    return Dense(rng.normal(0, 1 / np.sqrt(n_in), (n_out, n_in)), rng.normal(0, 0.1, n_out), act)


def _varied(schema: StageSchema, latent: int, hidden: int, seed: int) -> MeanPath:
    """A random mean path with stage 2's encoder ending in tanh (never folded), stage 3's head
    of three layers (softplus, sigmoid, identity), the last stage's head one linear layer,
    and silu / elu in the encoders of the others."""
    rng = np.random.default_rng(seed)
    mp = random_mean_path(schema, latent_dim=latent, hidden=hidden, seed=seed)
    stages = []
    for k, st in enumerate(mp.stages, start=1):
        enc, head = list(st.encoder), list(st.head)
        n_in, q = st.n_inputs, st.n_qualities
        if k == 2:
            enc = [_layer(rng, hidden, n_in, "tanh"), _layer(rng, latent, hidden, "tanh")]
        elif k > 3:
            enc = [_layer(rng, hidden, n_in, "silu" if k % 2 else "elu"),
                   _layer(rng, latent, hidden, "identity")]
        if k == 3:
            head = [_layer(rng, hidden, latent, "softplus"), _layer(rng, hidden, hidden, "sigmoid"),
                    _layer(rng, q, hidden, "identity")]
        elif k == schema.n_stages:
            head = [_layer(rng, q, latent, "identity")]
        stages.append(StageWeights(enc, head, st.K, st.x_mean, st.x_std, st.y_mean, st.y_std))
    return MeanPath(stages)


def _without_decisions(schema: StageSchema, stage: int) -> StageSchema:
    """`schema` with nothing controllable at `stage`."""
    data = schema.model_dump(mode="json")
    for inp in data["stages"][stage - 1]["inputs"]:
        inp["controllable"] = False
    return StageSchema.model_validate(data)


def _compare(pr: FeedforwardProblem, nominal: list[dict[str, float]], seed: int) -> None:
    ad, _, dev_ad = pr.ad_functions("a")
    fns = {h: structured_functions(pr, h, h)[0] for h in ("exact", "gauss_newton")}
    f_only, dev = value_functions(pr, "v")
    z_, p_, _, d_ = pr.expressions(ca.MX)
    jac = ca.Function("dev_jacobian", [z_, p_], [ca.densify(ca.jacobian(d_, z_))])
    sy = np.array([q.scale for q in pr.qualities])
    rng = np.random.default_rng(seed)
    nom = np.concatenate([[nominal[ls - 1][n] for n in pr.schema.stage(ls).input_names]
                          for ls in pr.stages])
    y_mean = np.array([pr.mean_path.stages[q.stage - 1].y_mean[q.index] for q in pr.qualities])
    for _ in range(3):
        qw, rw = rng.random(pr.n_q), 1e-3 + rng.random(pr.n_z)
        p = np.concatenate([rng.normal(size=pr.latent_dim), nom,
                            y_mean + 0.5 * sy * rng.normal(size=pr.n_q), qw, rw])
        z = rng.uniform(-0.7, 0.7, pr.n_z)
        want = [np.asarray(v) for v in ad(z, p)]
        scale = [max(1.0, float(np.max(np.abs(w)))) if w.size else 1.0 for w in want]
        for a, w, s in zip(fns["exact"](z, p), want, scale, strict=True):
            assert np.max(np.abs(np.asarray(a) - w), initial=0.0) <= 1e-12 * s
        f, g, H = (np.asarray(v) for v in fns["gauss_newton"](z, p))
        assert abs(f - want[0]).max() <= 1e-12 * scale[0]
        assert np.max(np.abs(g - want[1]), initial=0.0) <= 1e-12 * scale[1]
        J = np.asarray(jac(z, p))
        gn = 2 * J.T @ np.diag(qw / sy**2) @ J + 2 * np.diag(rw)
        assert np.max(np.abs(H - gn), initial=0.0) <= 1e-11 * max(1.0, np.abs(gn).max(initial=0))
        assert float(f_only(z, p)) == pytest.approx(want[0].item(), rel=1e-13, abs=1e-13)
        d_want = np.asarray(dev_ad(z, p)).ravel()
        # physical units: the reference forms y − τ of ≈ 1e5-sized numbers
        np.testing.assert_allclose(np.asarray(dev(z, p)).ravel(), d_want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("n_stages,latent,hidden", [(3, 12, 5), (4, 5, 12), (5, 9, 9)])
def test_condensed_functions_equal_generic_ad_on_varied_mean_paths(n_stages, latent, hidden):
    schema = r2r_like_schema(n_stages)
    mp = _varied(schema, latent, hidden, seed=n_stages)
    folded = set()
    for k in range(1, n_stages):
        pr = FeedforwardProblem(mp, schema, k, n_stages - k, {}, {})
        sources = condensed_plan(pr).sources
        assert not any(s.folded for s in sources if s.stage == 2)  # its last layer is tanh
        folded |= {s.folded for s in sources if s.stage != 2}
        _compare(pr, nominal_inputs(n_stages), seed=k)
    # latent wider than the hidden layers: We folded into G; narrower: kept apart where more
    # than one head uses the stage
    assert (folded == {True}) if latent >= hidden else (False in folded)


@pytest.mark.parametrize("k", [1, 2])
def test_a_stage_without_decisions_and_tracked_targets_inside_the_horizon(k):
    schema = _without_decisions(r2r_like_schema(5), 3)
    mp = _varied(schema, 7, 6, seed=11)
    targets = {"l4": QualityTarget(kind="track", quality="l3"),
               "l5": QualityTarget(kind="track", quality="l2" if k == 1 else "l4")}
    pr = FeedforwardProblem(mp, schema, k, 5 - k, targets, {})
    assert {d.stage for d in pr.decisions} == set(pr.stages) - {3}
    assert any(q.target_is_expression for q in pr.qualities)
    _compare(pr, nominal_inputs(5), seed=20 + k)


def test_a_shorter_horizon_and_the_linear_model():
    schema = r2r_like_schema(5)
    mp = _varied(schema, 6, 8, seed=4)
    _compare(FeedforwardProblem(mp, schema, 1, 2, {}, {}), nominal_inputs(5), seed=2)
    # one affine layer each (a linear SoV model), a stage with nothing to decide
    schema, mp, nominal = linear_toy(n_stages=4, fixed=(3,), track=True)
    for k in (1, 2, 3):
        _compare(FeedforwardProblem(mp, schema, k, 4 - k, {}, {}), nominal, seed=k)
