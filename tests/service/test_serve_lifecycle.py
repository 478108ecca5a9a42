"""Model lifecycle and deployment shapes of real `koopline serve` processes: readiness and
health transitions, hot model switch under concurrent load, bad bundles refused, two
replicas sharing one Redis."""

from __future__ import annotations

import shutil
import signal
import threading
import time
import uuid

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from koopline.model_store.registry import Registry
from servicekit import ADMIN, AUTH, post, stage_inputs, write_toy_bundle

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _health(addr: str) -> int:
    with grpc.insecure_channel(addr) as ch:
        return health_pb2_grpc.HealthStub(ch).Check(
            health_pb2.HealthCheckRequest(service="koopline.v1.QualityControl"), timeout=5).status


@pytest.fixture
def registry_copy(toy_registry, tmp_path):
    """A private registry (activation changes its alias)."""
    dest = tmp_path / "bundles"
    shutil.copytree(toy_registry, dest)
    return dest


def test_readiness_and_health_transitions(spawn, tmp_path):
    empty = tmp_path / "empty-registry"
    empty.mkdir()
    svc = spawn(registry=empty, KOOPLINE_SHIPPED_BUNDLES="false")  # no fallback either
    svc.wait_listening()
    # live, not ready: no bundle yet
    assert httpx.get(f"{svc.url}/healthz").status_code == 200
    r = httpx.get(f"{svc.url}/readyz")
    assert r.status_code == 503 and "no active bundle" in r.json()["reason"]
    assert _health(svc.grpc) == health_pb2.HealthCheckResponse.NOT_SERVING
    r = post(svc, 1, {"product_id": "r-1", "measurements": stage_inputs(1)})
    assert r.status_code == 503 and r.json()["error"] == "not_ready"
    # publish a bundle; an operator activates it
    write_toy_bundle(empty, "v1", seed=1)
    r = httpx.post(f"{svc.url}/models/v1/activate", headers=ADMIN, timeout=60)
    assert r.status_code == 200, r.text
    assert r.json()["serving"] == "v1" and r.json()["previous"] is None and r.json()["persisted"]
    assert Registry(empty).active_version() == "v1"
    assert httpx.get(f"{svc.url}/readyz").status_code == 200
    assert _health(svc.grpc) == health_pb2.HealthCheckResponse.SERVING
    assert post(svc, 1, {"product_id": "r-1", "measurements": stage_inputs(1)}).status_code == 200
    # SIGTERM: not ready while draining (0.5 s), then a clean exit
    svc.proc.send_signal(signal.SIGTERM)
    time.sleep(0.15)
    assert _health(svc.grpc) == health_pb2.HealthCheckResponse.NOT_SERVING
    assert svc.proc.wait(20) == 0
    assert any(rec.get("msg") == "stopped" for rec in svc.log_records())


def test_hot_switch_under_load_fails_no_request(spawn, registry_copy):
    svc = spawn(registry=registry_copy)
    svc.wait_ready()
    failures: list[str] = []
    versions: list[str] = []
    stop = threading.Event()

    def client(worker: int) -> None:
        j = 0
        with httpx.Client(headers=AUTH, timeout=30) as c:
            while not stop.is_set():
                pid = f"hs-{worker}-{j}"
                for k in (1, 2, 3):
                    r = c.post(f"{svc.url}/stages/{k}/measurements",
                               json={"product_id": pid, "measurements": stage_inputs(k)})
                    if r.status_code != 200:
                        failures.append(f"{pid} stage {k}: {r.status_code} {r.text[:200]}")
                    else:
                        versions.append(r.json()["model_version"])
                j += 1

    threads = [threading.Thread(target=client, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    try:
        time.sleep(0.5)
        r = httpx.post(f"{svc.url}/models/v2/activate", headers=ADMIN, timeout=60)
        assert r.status_code == 200, r.text
        assert r.json() | {"warm_s": 0} == {"serving": "v2", "previous": "v1", "persisted": True,
                                             "warm_s": 0}
        time.sleep(0.5)
        # a corrupt bundle is refused and v2 keeps serving; so is an unknown version
        r = httpx.post(f"{svc.url}/models/v-bad/activate", headers=ADMIN, timeout=60)
        assert r.status_code == 409 and r.json()["error"] == "bundle_refused"
        assert "corrupt" in r.json()["message"]
        r = httpx.post(f"{svc.url}/models/v9/activate", headers=ADMIN, timeout=60)
        assert r.status_code == 404 and r.json()["error"] == "unknown_model"
        time.sleep(0.3)
        assert httpx.post(f"{svc.url}/models/v1/activate", headers=ADMIN, timeout=60).status_code == 200
        time.sleep(0.5)
    finally:
        stop.set()
        for t in threads:
            t.join(30)
    assert not failures, failures[:5]
    assert len(versions) > 50
    assert "v2" in versions and versions[-1] == "v1"
    assert Registry(registry_copy).active_version() == "v1"
    m = httpx.get(f"{svc.url}/metrics").text
    assert 'koopline_model_activations_total{result="refused"} 2.0' in m


def test_two_replicas_share_product_state_through_redis(spawn):
    ns = f"test-{uuid.uuid4().hex[:8]}"
    env = {"KOOPLINE_STATE_BACKEND": "redis", "KOOPLINE_STATE_NAMESPACE": ns}
    a, b = spawn(**env), spawn(**env)
    a.wait_ready()
    b.wait_ready()
    try:
        pid = "rep-1"
        r1 = post(a, 1, {"product_id": pid, "measurements": stage_inputs(1)},
                  {"Idempotency-Key": "rep-1-s1"})
        assert r1.status_code == 200, r1.text
        # stage 2 on the other replica continues the same product
        r2 = post(b, 2, {"product_id": pid, "measurements": stage_inputs(2)})
        assert r2.status_code == 200, r2.text
        assert set(r2.json()["commands"]) == {"3"}
        # the stage-2 answer equals what a single replica gives for the same product
        post(a, 1, {"product_id": "rep-ref", "measurements": stage_inputs(1)})
        ref = post(a, 2, {"product_id": "rep-ref", "measurements": stage_inputs(2)}).json()
        assert r2.json()["commands"] == ref["commands"]
        # a retry of stage 1 on replica b replays a's stored answer; stage order holds across both
        r1b = post(b, 1, {"product_id": pid, "measurements": stage_inputs(1)},
                   {"Idempotency-Key": "rep-1-s1"})
        assert r1b.content == r1.content and r1b.headers["idempotent-replayed"] == "true"
        assert post(a, 2, {"product_id": pid, "measurements": stage_inputs(2)}).status_code == 409
        assert post(a, 3, {"product_id": pid, "measurements": stage_inputs(3)}).status_code == 200
        rec = httpx.get(f"{b.url}/products/{pid}", headers=AUTH).json()
        assert rec["last_stage"] == 3 and rec["complete"]
        # racing duplicates of one stage on both replicas: exactly one is accepted
        post(a, 1, {"product_id": "race-1", "measurements": stage_inputs(1)})
        codes: list[int] = []

        def dup(svc):
            codes.append(post(svc, 2, {"product_id": "race-1",
                                       "measurements": stage_inputs(2)}).status_code)

        threads = [threading.Thread(target=dup, args=(a if i % 2 else b,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert sorted(codes) == [200] + [409] * 7
        assert len(httpx.get(f"{a.url}/products/race-1", headers=AUTH).json()["stages"]) == 2
        assert httpx.get(f"{b.url}/readyz").json()["ready"] is True
        # gRPC on a replica with a network store runs posts on worker threads: the same
        # answers and errors as inline, and the product continues over HTTP on the other one
        from koopline.service.grpc_api.codegen import stubs

        pb2, pb2_grpc = stubs()
        md = (("authorization", AUTH["Authorization"]),)
        with grpc.insecure_channel(a.grpc) as ch:
            stub = pb2_grpc.QualityControlStub(ch)
            g1 = stub.PostMeasurements(pb2.MeasurementRequest(
                stage=1, product_id="rep-g", measurements=stage_inputs(1)), metadata=md, timeout=10)
            assert g1.stage == 1 and set(g1.commands) == {2, 3}
            with pytest.raises(grpc.RpcError) as e:
                stub.PostMeasurements(pb2.MeasurementRequest(
                    stage=3, product_id="rep-g", measurements=stage_inputs(3)), metadata=md,
                    timeout=10)
            assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        r = post(b, 2, {"product_id": "rep-g", "measurements": stage_inputs(2)})
        post(a, 1, {"product_id": "rep-g-ref", "measurements": stage_inputs(1)})
        ref_g = post(a, 2, {"product_id": "rep-g-ref", "measurements": stage_inputs(2)}).json()
        assert r.status_code == 200 and r.json()["commands"] == ref_g["commands"]
        # without KOOPLINE_LINES any line id is served (e.g. one per closed-loop run)
        r = post(a, 1, {"product_id": pid, "line_id": "sim-run-17", "measurements": stage_inputs(1)})
        assert r.status_code == 200 and r.json()["line_id"] == "sim-run-17"
    finally:
        import redis

        r = redis.Redis.from_url("redis://127.0.0.1:6379/0")
        keys = r.keys("{" + ns + "}*")
        if keys:
            r.delete(*keys)
        r.close()


def test_switch_mid_product_replays_its_state_under_the_new_model(spawn, registry_copy, tmp_path):
    from koopline.model_store.bundle import write_bundle
    from koopline.model_store.mean_path import random_mean_path
    from koopline.model_store.toy_line import press_bake_schema

    svc = spawn(registry=registry_copy)
    svc.wait_ready()
    x1, x2 = stage_inputs(1, 1.0), stage_inputs(2, -3.0)
    assert post(svc, 1, {"product_id": "mid-a", "measurements": x1}).json()["model_version"] == "v1"
    assert httpx.post(f"{svc.url}/models/v2/activate", headers=ADMIN, timeout=60).status_code == 200
    assert post(svc, 1, {"product_id": "mid-b", "measurements": x1}).json()["model_version"] == "v2"
    a = post(svc, 2, {"product_id": "mid-a", "measurements": x2}).json()
    b = post(svc, 2, {"product_id": "mid-b", "measurements": x2}).json()
    # product a's stage-1 latent was recomputed under v2 from its stored measurements
    assert a["model_version"] == b["model_version"] == "v2"
    assert a["commands"] == b["commands"]
    assert a["predicted_deviation"] == b["predicted_deviation"]
    # a bundle of another line layout is refused; v2 keeps serving
    other = tmp_path / "staged-other"
    write_bundle(other, schema=press_bake_schema(), kind="sdk", version="other-line",
                 mean_path=random_mean_path(press_bake_schema(), seed=0))
    Registry(registry_copy).publish(other)
    r = httpx.post(f"{svc.url}/models/other-line/activate", headers=ADMIN, timeout=60)
    assert r.status_code == 409 and r.json()["error"] == "incompatible_schema"
    assert httpx.get(f"{svc.url}/readyz").json()["model_version"] == "v2"


def test_replay_under_a_model_with_narrower_ranges_is_refused_and_changes_nothing(
        spawn, registry_copy):
    from koopline.model_store.bundle import write_bundle
    from koopline.model_store.mean_path import random_mean_path
    from koopline.model_store.schema import StageSchema
    from servicekit import toy_schema

    doc = toy_schema().model_dump(mode="json")
    doc["stages"][0]["inputs"][0]["physical_range"] = [4.0, 10.0]  # a1: was [0, 10]
    narrow = StageSchema.model_validate(doc)
    staged = registry_copy.parent / "staged-v-narrow"
    write_bundle(staged, schema=narrow, kind="sdk", version="v-narrow",
                 mean_path=random_mean_path(narrow, seed=4, latent_dim=6, hidden=8))
    Registry(registry_copy).publish(staged)
    svc = spawn(registry=registry_copy)
    svc.wait_ready()
    x1 = {**stage_inputs(1), "a1": 1.0}  # inside v1's range, outside v-narrow's
    assert post(svc, 1, {"product_id": "old-range", "measurements": x1}).status_code == 200
    r = httpx.post(f"{svc.url}/models/v-narrow/activate", headers=ADMIN, timeout=60)
    assert r.status_code == 200, r.text
    r = post(svc, 2, {"product_id": "old-range", "measurements": stage_inputs(2)})
    assert r.status_code == 409, r.text
    body = r.json()
    assert body["error"] == "replay_out_of_range" and body["field"] == "product_id"
    assert "stage 1" in body["message"] and "a1" in body["message"] and "v-narrow" in body["message"]
    state = httpx.get(f"{svc.url}/products/old-range", headers=AUTH, timeout=10).json()
    assert state["last_stage"] == 1 and state["model_version"] == "v1"  # nothing changed
