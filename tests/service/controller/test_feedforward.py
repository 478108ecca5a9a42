"""The OCP and its solvers: closed-form optimum on a linear-Gaussian toy, bounds, fallbacks,
agreement of every solver variant, thread safety, input validation."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from controllerkit import linear_toy
from koopline.bench.synthetic import NOMINAL, r2r_like_schema, random_cases, synthetic_mean_path
from koopline.service.controller import ControllerConfig, FeedforwardController
from scipy.optimize import lsq_linear

SOLVERS = ["fast", "ipopt", "ipopt_compiled"]


def _ctl(schema, mp, nominal, cache_dir, **cfg):
    return FeedforwardController(mp, ControllerConfig(cache_dir=cache_dir, **cfg), schema=schema,
                                 nominal_inputs=nominal)


def _y_downstream(mp, schema, k, h_k, nominal, delta, coupling=None):
    """Reference: the model's numpy mean path, downstream qualities for adjustments `delta`
    (with `coupling`, dependent inputs move by gain × their set point's adjustment)."""
    ys, h = [], h_k
    for ls in range(k + 1, schema.n_stages + 1):
        st = schema.stage(ls)
        dl = dict(delta.get(ls, {}))
        for dep, gains in (coupling[ls - 1] if coupling else {}).items():
            dl[dep] = sum(g * delta.get(ls, {}).get(c, 0.0) for c, g in gains.items())
        x = np.array([nominal[ls - 1][n] + dl.get(n, 0.0) for n in st.input_names])
        h = mp.propagate_np(ls - 1, h, x)
        ys.append(mp.predict_np(ls - 1, h))
    return np.concatenate(ys)


def _linear_reference(schema, mp, nominal, k, h_k, target, r_weight, box, coupling=None):
    """Closed form of min Σ ((y−τ)/σ)² + r Σ (ΔX/s)² for an affine model, with optional box."""
    dec = [(ls, i.name, i.max_delta) for ls in range(k + 1, schema.n_stages + 1)
           for i in schema.stage(ls).controllable]
    y0 = _y_downstream(mp, schema, k, h_k, nominal, {})
    A = np.column_stack([_y_downstream(mp, schema, k, h_k, nominal, {ls: {n: 1.0}}, coupling) - y0
                         for ls, n, _ in dec])
    sig = np.concatenate([mp.stages[ls - 1].y_std for ls in range(k + 1, schema.n_stages + 1)])
    s = np.array([md for _, _, md in dec])
    M = np.vstack([A / sig[:, None], math.sqrt(r_weight) * np.diag(1 / s)])
    rhs = np.concatenate([-(y0 - target) / sig, np.zeros(len(dec))])
    if box:
        lo = np.array([max(-md, -50 - nominal[ls - 1][n]) for ls, n, md in dec])
        hi = np.array([min(md, 50 - nominal[ls - 1][n]) for ls, n, md in dec])
        sol = lsq_linear(M, rhs, bounds=(lo, hi), method="bvls", tol=1e-14).x
    else:
        sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return {(ls, n): v for (ls, n, _), v in zip(dec, sol, strict=True)}, sol


def _h(mp, schema, nominal, k, disturbance):
    h = None
    for j in range(1, k + 1):
        x = np.array([nominal[j - 1][n] for n in schema.stage(j).input_names]) + disturbance
        h = mp.propagate_np(j - 1, h, x)
    return h


@pytest.mark.parametrize("solver", SOLVERS)
def test_linear_gaussian_closed_form_unconstrained(solver, cache_dir):
    schema, mp, nominal = linear_toy(max_delta=1e3)  # box far away: the unconstrained optimum
    ctl = _ctl(schema, mp, nominal, cache_dir, solver=solver, r_default=1e-2)
    h1 = _h(mp, schema, nominal, 1, 0.7)
    y_nom = _y_downstream(mp, schema, 1, _h(mp, schema, nominal, 1, 0.0), nominal, {})
    ref, sol = _linear_reference(schema, mp, nominal, 1, h1, y_nom, 1e-2, box=False)
    assert np.max(np.abs(sol)) > 1e-2  # the disturbance does need compensating
    res = ctl.solve(1, h1, deadline_s=10.0)
    assert res.status == "optimal" and not res.fallback
    for (ls, n), v in ref.items():
        assert res.delta[ls][n] == pytest.approx(v, rel=1e-6, abs=1e-8)
    # predicted deviations with the commands shrink, and match the reference model
    y_with = _y_downstream(mp, schema, 1, h1, nominal, res.delta)
    got = [res.predicted_with[ls][f"y{ls}"] for ls in (2, 3)]
    np.testing.assert_allclose(got, y_with - y_nom, rtol=1e-9, atol=1e-9)
    assert sum(v**2 for v in got) < sum(res.predicted_without[ls][f"y{ls}"] ** 2 for ls in (2, 3))


@pytest.mark.parametrize("solver", SOLVERS)
def test_bounds_are_honoured_when_the_optimum_lies_outside(solver, cache_dir):
    schema, mp, nominal = linear_toy(max_delta=0.05, track=True)
    ctl = _ctl(schema, mp, nominal, cache_dir, solver=solver)
    h1 = _h(mp, schema, nominal, 1, 2.0)
    y1 = 3.0  # a measured y1 far from the prediction: both stages want more than 0.05
    ref_free, free = _linear_reference(schema, mp, nominal, 1, h1, np.array([y1, y1]), 1e-3, box=False)
    assert np.all(np.abs(free) > 0.05)
    ref, _ = _linear_reference(schema, mp, nominal, 1, h1, np.array([y1, y1]), 1e-3, box=True)
    res = ctl.solve(1, h1, tracked={"y1": y1}, deadline_s=10.0)
    assert res.status == "optimal"
    for (ls, n), v in ref.items():
        assert abs(res.delta[ls][n]) <= 0.05
        assert res.delta[ls][n] == pytest.approx(v, abs=1e-7)
        assert res.setpoint[ls][n] == pytest.approx(nominal[ls - 1][n] + res.delta[ls][n])


def test_rate_limits_and_infeasible_boxes(cache_dir):
    schema, mp, nominal = linear_toy(max_delta=5.0, track=True)
    ctl = _ctl(schema, mp, nominal, cache_dir, rate_limits={"u2": 0.1, "u3": 0.1})
    h1 = _h(mp, schema, nominal, 1, 2.0)
    prev = {2: {"u2": 1.0}, 3: {"u3": -1.0}}
    res = ctl.solve(1, h1, tracked={"y1": 3.0}, previous=prev, deadline_s=10.0)
    assert res.status == "optimal"
    assert abs(res.delta[2]["u2"] - 1.0) <= 0.1 + 1e-12 and abs(res.delta[3]["u3"] + 1.0) <= 0.1 + 1e-12
    # a previous command the box can no longer reach: infeasible, ΔX = 0 flagged
    bad = ctl.solve(1, h1, tracked={"y1": 3.0}, previous={2: {"u2": 9.0}}, deadline_s=10.0)
    assert bad.status == "infeasible" and bad.fallback
    assert bad.delta == {2: {"u2": 0.0}, 3: {"u3": 0.0}}
    assert "u2" in bad.message


@pytest.mark.parametrize("error", [RuntimeError, np.linalg.LinAlgError])
@pytest.mark.parametrize("solver", SOLVERS)
def test_injected_failure_gives_the_flagged_zero_fallback(solver, error, cache_dir, monkeypatch):
    """Any error inside a solver, a ValueError subclass such as LinAlgError included, is the
    flagged ΔX = 0 fallback; only bad arguments raise."""
    schema, mp, nominal = linear_toy(track=True)
    ctl = _ctl(schema, mp, nominal, cache_dir, solver=solver)
    ctl.warm()
    h1 = _h(mp, schema, nominal, 1, 1.0)
    from koopline.service.controller import solvers

    def boom(*a, **kw):
        raise error("injected")

    monkeypatch.setattr(solvers.IpoptSolver, "solve", boom)
    monkeypatch.setattr("koopline.service.controller.controller.fast_solve", boom)
    res = ctl.solve(1, h1, tracked={"y1": 1.0}, deadline_s=10.0)
    assert res.status == "failed" and res.fallback and "injected" in res.message
    assert all(v == 0.0 for d in res.delta.values() for v in d.values())
    assert res.predicted_with == res.predicted_without


def test_unknown_solver_is_refused_naming_it(cache_dir):
    schema, mp, nominal = linear_toy(track=True)
    ctl = _ctl(schema, mp, nominal, cache_dir)
    with pytest.raises(ValueError, match="'simplex'"):
        ctl.solve(1, _h(mp, schema, nominal, 1, 1.0), tracked={"y1": 1.0}, solver="simplex")


def test_a_broken_model_never_yields_nan(cache_dir):
    schema, mp, nominal = linear_toy(track=True)
    ctl0 = _ctl(schema, mp, nominal, cache_dir)
    h1 = _h(mp, schema, nominal, 1, 1.0)
    st = mp.stages[2]
    broken = type(mp)([*mp.stages[:2], type(st)(st.encoder, [type(st.head[0])(
        np.full_like(st.head[0].W, np.nan), st.head[0].b, "identity")], st.K, st.x_mean, st.x_std,
        st.y_mean, st.y_std)])
    ctl = FeedforwardController(broken, ctl0.config, schema=schema)  # no nominal: track targets only
    res = ctl.solve(1, h1, tracked={"y1": 1.0},
                    nominal={ls: nominal[ls - 1] for ls in (2, 3)}, deadline_s=10.0)
    assert res.fallback and res.status == "failed"
    values = [v for part in (res.delta, res.setpoint, res.predicted_with, res.predicted_without)
              for d in part.values() for v in d.values()]
    assert all(math.isfinite(v) for v in values)
    assert 3 not in res.predicted_with  # the non-finite prediction is left out, not NaN
    assert res.objective is None or math.isfinite(res.objective)


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_deadline_too_short_to_solve_falls_back(solver, cache_dir):
    schema, mp, nominal = linear_toy(track=True)
    ctl = _ctl(schema, mp, nominal, cache_dir, solver=solver)
    ctl.warm()
    res = ctl.solve(1, _h(mp, schema, nominal, 1, 1.0), tracked={"y1": 1.0}, deadline_s=1e-7)
    assert res.status == "deadline" and res.fallback and not res.deadline_met
    assert all(v == 0.0 for d in res.delta.values() for v in d.values())


def test_last_stage_has_no_commands(cache_dir):
    schema, mp, nominal = linear_toy()
    ctl = _ctl(schema, mp, nominal, cache_dir)
    res = ctl.solve(3, _h(mp, schema, nominal, 3, 0.0))
    assert res.status == "optimal" and res.delta == {} and res.setpoint == {} and not res.fallback


@pytest.fixture(scope="module")
def r2r():
    schema = r2r_like_schema()
    return schema, synthetic_mean_path(schema, seed=3)


def _case_state(ctl, case):
    h, tracked = None, {}
    for j, x in enumerate(case.inputs, start=1):
        h = ctl.propagate(j, h, x)
        tracked.update(ctl.predict(j, h))
    return h, {"l1": tracked["l1"] + 20.0}


def test_every_solver_and_compiled_uncompiled_agree_on_the_r2r_sized_line(r2r, cache_dir):
    schema, mp = r2r
    variants = {
        "fast": dict(solver="fast"),
        "fast_uncompiled": dict(solver="fast", compile=False),
        "ipopt": dict(solver="ipopt"),
        "ipopt_compiled": dict(solver="ipopt_compiled"),
    }
    ctls = {n: _ctl(schema, mp, NOMINAL, cache_dir, **kw) for n, kw in variants.items()}
    assert ctls["fast"].warm().compiled and not ctls["fast_uncompiled"].warm().compiled
    assert ctls["ipopt_compiled"].warm().compiled
    for case in random_cases(schema, 12, seed=5):
        h, tracked = _case_state(ctls["fast"], case)
        res = {n: c.solve(case.k, h, tracked=tracked, deadline_s=30.0) for n, c in ctls.items()}
        assert all(r.status == "optimal" for r in res.values()), {n: r.message for n, r in res.items()}
        f = {n: r.objective for n, r in res.items()}
        # compiled fast path (newton.c over the C library) and uncompiled one (newton.py over
        # CasADi's virtual machine): the same algorithm on the same numbers
        assert f["fast"] == pytest.approx(f["fast_uncompiled"], rel=1e-9)
        # in as many iterations (±1: rounding near a stopping test), so newton.c switches from
        # Gauss-Newton to the exact Hessian where newton.py does (Gauss-Newton alone: 3-5×)
        assert abs(res["fast"].iterations - res["fast_uncompiled"].iterations) <= 1
        for ls, d in res["fast"].delta.items():
            for n, v in d.items():
                assert v == pytest.approx(res["fast_uncompiled"].delta[ls][n], rel=1e-6, abs=1e-6)
        assert f["ipopt"] == pytest.approx(f["ipopt_compiled"], rel=1e-6)
        # the fast path is never worse than IPOPT from the same start beyond 1e-6
        assert f["fast"] <= f["ipopt"] * (1 + 1e-6) + 1e-12
        for ls, d in res["fast"].delta.items():
            for n, v in d.items():
                inp = next(i for i in schema.stage(ls).inputs if i.name == n)
                assert abs(v) <= inp.max_delta
                assert inp.bounds[0] <= res["fast"].setpoint[ls][n] <= inp.bounds[1]


def test_compiled_mean_path_matches_the_numpy_reference(r2r, cache_dir):
    schema, mp = r2r
    compiled = _ctl(schema, mp, NOMINAL, cache_dir)
    assert compiled.build().compiled
    assert compiled._thread_state()["mean"] is not None  # evaluated from the compiled library
    plain = _ctl(schema, mp, NOMINAL, cache_dir, compile=False)
    plain.build()
    rng = np.random.default_rng(3)
    for _ in range(20):
        h = None
        for k in range(1, schema.n_stages + 1):
            names = schema.stage(k).input_names
            x = np.array([NOMINAL[k - 1][n] for n in names]) * (1 + 0.02 * rng.normal(size=len(names)))
            hc, yc = compiled.evaluate_stage(k, h, x)
            hp, yp = plain.evaluate_stage(k, h, x)
            h_ref = mp.propagate_np(k - 1, h, x)
            np.testing.assert_allclose(hc, h_ref, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(yc, mp.predict_np(k - 1, h_ref), rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(hp, h_ref)  # no compiler: the numpy path itself
            assert yp.shape == yc.shape
            h = hc


def test_one_controller_serves_many_threads(r2r, cache_dir):
    schema, mp = r2r
    ctl = _ctl(schema, mp, NOMINAL, cache_dir)
    ctl.warm()
    cases = random_cases(schema, 16, seed=9)
    states = [_case_state(ctl, c) for c in cases]
    expected = [ctl.solve(c.k, h, tracked=t, deadline_s=30.0).objective
                for c, (h, t) in zip(cases, states, strict=True)]
    got: dict[int, list] = {}

    def work(tid):
        got[tid] = [ctl.solve(c.k, h, tracked=t, deadline_s=30.0).objective
                    for c, (h, t) in zip(cases, states, strict=True)]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for tid in range(4):
        assert got[tid] == expected


def test_bad_requests_name_the_problem(cache_dir):
    schema, mp, nominal = linear_toy(track=True)
    ctl = _ctl(schema, mp, nominal, cache_dir)
    h1 = _h(mp, schema, nominal, 1, 0.0)
    with pytest.raises(ValueError, match="shape"):
        ctl.solve(1, h1[:2], tracked={"y1": 0.0})
    with pytest.raises(ValueError, match="NaN"):
        ctl.solve(1, np.full_like(h1, np.nan), tracked={"y1": 0.0})
    with pytest.raises(ValueError, match="unknown inputs"):
        ctl.solve(1, h1, tracked={"y1": 0.0}, nominal={2: {"nope": 1.0}})
    with pytest.raises(ValueError, match="not a finite number"):
        ctl.solve(1, h1, tracked={"y1": float("inf")})
    with pytest.raises(ValueError, match="stage 9"):
        ctl.solve(9, h1)
    with pytest.raises(ValueError, match="y1"):  # track target of an upstream quality, unknown
        FeedforwardController(mp, ctl.config, schema=schema, nominal_inputs=nominal).solve(2, _h(
            mp, schema, nominal, 2, 0.0))
    with pytest.raises(ValueError, match="q_weights"):
        _ctl(schema, mp, nominal, cache_dir, q_weights={"nope": 1.0})
    with pytest.raises(ValueError, match="a1"):
        ctl.propagate(1, None, {"a1": float("nan")})


@pytest.mark.parametrize("k,targets", [(1, {}), (2, {}), (1, {"l3": {"kind": "track", "quality": "l2"}})])
def test_structured_hessian_equals_generic_ad(r2r, k, targets):
    """The fast path's second-order forward mode against CasADi's reverse-then-forward AD,
    including a tracked quality inside the horizon (target depends on the decisions)."""
    from koopline.model_store.schema import QualityTarget
    from koopline.service.controller.problem import FeedforwardProblem
    from koopline.service.controller.second_order import structured_functions

    schema, mp = r2r
    pr = FeedforwardProblem(mp, schema, k, schema.n_stages - k,
                            {n: QualityTarget(**t) for n, t in targets.items()}, {})
    fast = structured_functions(pr, "s")[0]
    ad = pr.ad_functions("a")[0]
    rng = np.random.default_rng(k)
    nom = np.concatenate([[NOMINAL[ls - 1][n] for n in schema.stage(ls).input_names] for ls in pr.stages])
    for _ in range(3):
        p = np.concatenate([rng.normal(size=pr.latent_dim), nom, 1e5 + 50 * rng.normal(size=pr.n_q),
                            rng.random(pr.n_q), 1e-3 * np.ones(pr.n_z)])
        z = rng.uniform(-0.7, 0.7, pr.n_z)
        for a, b in zip(fast(z, p), ad(z, p), strict=True):
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.max(np.abs(b)))


@pytest.mark.parametrize("k", [1, 2])
def test_gauss_newton_matrix_is_two_jt_w_j(r2r, k):
    """The Gauss-Newton fgh: f and ∇f exact (as generic AD), H = 2 JᵀWJ + 2 diag(r) from the
    Jacobian J of the deviations (CasADi AD), and positive semi-definite."""
    import casadi as ca
    from koopline.service.controller.problem import FeedforwardProblem
    from koopline.service.controller.second_order import structured_functions

    schema, mp = r2r
    pr = FeedforwardProblem(mp, schema, k, schema.n_stages - k, {}, {})
    gn = structured_functions(pr, "g", "gauss_newton")[0]
    ad = pr.ad_functions("a")[0]
    z, p, _, d = pr.expressions(ca.MX)
    jac = ca.Function("dev_jacobian", [z, p], [ca.densify(ca.jacobian(d, z))])
    sy = np.array([q.scale for q in pr.qualities])
    rng = np.random.default_rng(10 + k)
    nom = np.concatenate([[NOMINAL[ls - 1][n] for n in schema.stage(ls).input_names] for ls in pr.stages])
    for _ in range(3):
        qw, rw = rng.random(pr.n_q), 1e-3 * np.ones(pr.n_z)
        p_ = np.concatenate([rng.normal(size=pr.latent_dim), nom, 1e5 + 50 * rng.normal(size=pr.n_q),
                             qw, rw])
        z_ = rng.uniform(-0.7, 0.7, pr.n_z)
        f, g, H = (np.asarray(v) for v in gn(z_, p_))
        fa, ga, Ha = (np.asarray(v) for v in ad(z_, p_))
        assert abs(f - fa).max() <= 1e-12 * max(1.0, abs(fa).max())
        assert abs(g - ga).max() <= 1e-12 * max(1.0, abs(ga).max())
        J = np.asarray(jac(z_, p_))
        want = 2 * J.T @ np.diag(qw / sy**2) @ J + 2 * np.diag(rw)
        assert abs(H - want).max() <= 1e-10 * max(1.0, abs(want).max())
        assert abs(H - Ha).max() > 1e-9 * abs(Ha).max()  # not the exact Hessian
        assert np.linalg.eigvalsh(H).min() >= -1e-12 * abs(H).max()


def test_a_horizon_without_controllable_inputs_returns_predictions_only(cache_dir):
    schema, mp, nominal = linear_toy(fixed=(2,), track=True)
    short = _ctl(schema, mp, nominal, cache_dir, horizon=1)  # stage 2 only: nothing to decide
    h1 = _h(mp, schema, nominal, 1, 1.0)
    res = short.solve(1, h1, tracked={"y1": 0.5})
    assert res.status == "optimal" and not res.fallback and res.delta == {}
    assert set(res.predicted_with) == {2} and res.predicted_with == res.predicted_without
    full = _ctl(schema, mp, nominal, cache_dir).solve(1, h1, tracked={"y1": 0.5}, deadline_s=10.0)
    assert full.status == "optimal" and set(full.delta) == {3}  # only u3 decides, for y2 and y3


@pytest.mark.parametrize("solver", SOLVERS)
def test_input_coupling_moves_dependent_inputs_with_the_command(solver, cache_dir):
    """A measured input that follows a set point (R2R: torque u_k holding t_k_sp) moves with the
    command in the model's prediction: the optimum is the coupled closed form, not the plain one."""
    schema, mp, nominal = linear_toy(max_delta=1e3, track=True)
    coupling = [{}, {"w2": {"u2": 0.7}}, {"w3": {"u3": -0.4}}]
    ctl = FeedforwardController(mp, ControllerConfig(cache_dir=cache_dir, solver=solver),
                                schema=schema, nominal_inputs=nominal, input_coupling=coupling)
    h1 = _h(mp, schema, nominal, 1, 0.7)
    y1 = 1.5
    ref, _ = _linear_reference(schema, mp, nominal, 1, h1, np.array([y1, y1]), 1e-3, False, coupling)
    plain, _ = _linear_reference(schema, mp, nominal, 1, h1, np.array([y1, y1]), 1e-3, False)
    res = ctl.solve(1, h1, tracked={"y1": y1}, deadline_s=10.0)
    assert res.status == "optimal"
    for (ls, n), v in ref.items():
        assert res.delta[ls][n] == pytest.approx(v, rel=1e-6, abs=1e-8)
    assert max(abs(ref[key] - plain[key]) for key in ref) > 1e-3  # the coupling matters here
    with pytest.raises(ValueError, match="input_coupling"):
        FeedforwardController(mp, ctl.config, schema=schema, nominal_inputs=nominal,
                              input_coupling=[{}, {"u2": {"w2": 1.0}}, {}])
