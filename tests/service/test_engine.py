"""The engine in process: what it does with a product state it cannot continue from."""

from __future__ import annotations

import math

import pytest
from koopline.service.contracts import MeasurementRequest
from koopline.service.state import Commit
from servicekit import in_process_runtime, stage_inputs


@pytest.fixture(scope="module")
def runtime(toy_registry, solver_cache):
    with in_process_runtime(toy_registry, solver_cache, auth="off") as rt:
        yield rt


def _post(rt, k: int, pid: str):
    return rt.engine.post(k, MeasurementRequest(product_id=pid, measurements=stage_inputs(k, 0.3)))


@pytest.mark.parametrize("latent", [[math.nan, 0.0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]],
                         ids=["not finite", "wrong length"])
def test_an_unusable_stored_latent_is_recomputed_from_the_stored_measurements(runtime, latent):
    """Stored state damaged (another writer, a hand-edited Redis key): the latent is replayed
    from the stage's stored measurements, so the answer is the one an intact product gets."""
    _post(runtime, 1, f"intact-{len(latent)}")
    want = _post(runtime, 2, f"intact-{len(latent)}").response
    pid = f"damaged-{len(latent)}"
    _post(runtime, 1, pid)
    state, rev = runtime.store.load("default", pid)
    n = len(state.latent)
    bad = (latent * n)[:n] if len(latent) == 2 else latent  # NaN at the right length
    assert runtime.store.commit(Commit(state.model_copy(update={"latent": bad}), rev, 1, {}))
    got = _post(runtime, 2, pid).response
    assert not got.fallback and got.solver.status == want.solver.status
    assert got.commands.keys() == want.commands.keys()
    for j, cmds in want.commands.items():
        for name, c in cmds.items():
            assert got.commands[j][name].delta == pytest.approx(c.delta, rel=1e-9, abs=1e-12)


# --- the post's pure steps: admit (checked once, vectors) and plan (answer + record) ---------

def test_admit_checks_once_and_gives_vectors_in_schema_order(runtime):
    from koopline.service.plan import admit

    schema = runtime.slot.current.schema
    req = MeasurementRequest(product_id="A", measurements={"b1": 50.0, "a1": 5.5},
                             downstream_nominal={3: {"b3": 40.0}})
    post = admit(schema, 1, req, "key-1")
    assert post.inputs.tolist() == [5.5, 50.0]  # a1, b1: the schema's order, not the body's
    assert set(post.planned) == {3} and post.planned[3][1] == 40.0 and math.isnan(post.planned[3][0])
    assert post.idempotency_key == "key-1" and len(post.fingerprint) == 64
    assert admit(schema, 1, req, None).fingerprint == ""


@pytest.mark.parametrize("k,body,code,field", [
    (1, {"measurements": {"a1": 5, "b1": 50, "zz": 1}}, "unknown_measurement", "measurements.zz"),
    (1, {"measurements": {"a1": 5}}, "missing_measurement", "measurements.b1"),
    (1, {"measurements": {"a1": 11, "b1": 50}}, "out_of_range", "measurements.a1"),
    (1, {"measurements": {"a1": 5, "b1": 50}, "quality": {"q9": 1}}, "unknown_quality", "quality.q9"),
    (1, {"measurements": {"a1": 5, "b1": 50}, "quality": {"q1": -5}}, "out_of_range", "quality.q1"),
    (1, {"measurements": {"a1": 5, "b1": 50}, "downstream_nominal": {3: {"zz": 1}}},
     "unknown_input", "downstream_nominal.3.zz"),
    (2, {"measurements": {"u2": 5, "b2": 50}, "downstream_nominal": {1: {"a1": 1}}},
     "invalid_downstream_stage", "downstream_nominal.1"),
    (4, {"measurements": {"a1": 5, "b1": 50}}, "unknown_stage", "k"),
])
def test_admit_refuses_bad_values_naming_the_field(runtime, k, body, code, field):
    from koopline.service.errors import ServiceError
    from koopline.service.plan import admit

    with pytest.raises(ServiceError) as e:
        admit(runtime.slot.current.schema, k, MeasurementRequest(product_id="B", **body), None)
    assert e.value.code == code and e.value.body.field == field


def test_plan_is_pure_and_its_commit_is_what_a_post_stores(runtime):
    from koopline.service.errors import ServiceError
    from koopline.service.plan import admit, plan_post

    model = runtime.slot.current
    store = runtime.store

    def post(k):
        return admit(model.schema, k, MeasurementRequest(
            product_id="P", line_id="plan-line", measurements=stage_inputs(k, 0.3)), None)

    def never():
        raise AssertionError("the last stage plans nothing downstream")

    n_before = store.n_products()
    p1 = plan_post(model, post(1), None, 0, line_settings=dict, deadline_s=10.0)
    again = plan_post(model, post(1), None, 0, line_settings=dict, deadline_s=10.0)
    assert store.n_products() == n_before and store.load("plan-line", "P") == (None, 0)  # nothing stored
    assert p1.commit.state.latent == again.commit.state.latent
    assert p1.result.response.commands == again.result.response.commands
    assert p1.commit.expected_rev == 0 and p1.commit.state.last_stage == 1
    with pytest.raises(ServiceError) as e:  # the order check sees the state it is given
        plan_post(model, post(3), p1.commit.state, 1, line_settings=dict, deadline_s=10.0)
    assert e.value.code == "missing_stage" and e.value.body.expected_stage == 2
    p2 = plan_post(model, post(2), p1.commit.state, 1, line_settings=dict, deadline_s=10.0)
    p3 = plan_post(model, post(3), p2.commit.state, 2, line_settings=never, deadline_s=10.0)
    assert p3.commit.complete and p3.result.response.solver.status == "none"
    # the same posts through the engine store exactly the planned states
    for k in (1, 2, 3):  # (a line of its own: no other test's latest settings on it)
        runtime.engine.post(k, post(k).request)
    stored, _ = store.load("plan-line", "P")
    assert stored.latent == p3.commit.state.latent
    assert [r.commands for r in stored.stages] == [r.commands for r in p3.commit.state.stages]
