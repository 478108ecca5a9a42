"""gRPC of a real `koopline serve` process, through each gRPC front (the compiled one and
grpcio's asyncio server): parity with HTTP, error codes, health, reflection."""

from __future__ import annotations

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from koopline.service.grpc_api.codegen import stubs
from servicekit import API_TOKEN, post, stage_inputs

pytestmark = [pytest.mark.e2e]

pb2, pb2_grpc = stubs()
MD = (("authorization", f"Bearer {API_TOKEN}"),)


@pytest.fixture(scope="module")
def service(grpc_service):
    return grpc_service


@pytest.fixture(scope="module")
def channel(service):
    ch = grpc.insecure_channel(service.grpc)
    grpc.channel_ready_future(ch).result(timeout=10)
    yield ch
    ch.close()


def _call(channel, k, pid, x, md=MD, **kw):
    stub = pb2_grpc.QualityControlStub(channel)
    return stub.PostMeasurements(pb2.MeasurementRequest(stage=k, product_id=pid, measurements=x,
                                                        **kw), metadata=md, timeout=10)


def test_grpc_matches_http_on_the_same_inputs(service, channel):
    for k in (1, 2, 3):
        x = stage_inputs(k, shift=1.5)
        h = post(service, k, {"product_id": "par-http", "measurements": x,
                              **({"quality": {"q1": 52.0}} if k == 1 else {})}).json()
        g = _call(channel, k, "par-grpc", x, **({"quality": {"q1": 52.0}} if k == 1 else {}))
        assert g.stage == h["stage"] == k and g.model_version == h["model_version"]
        assert g.solver.status == h["solver"]["status"]
        assert g.fallback == h["fallback"] and g.deadline_met == h["deadline_met"]
        assert {int(s) for s in h["commands"]} == set(g.commands)
        for s, cmds in h["commands"].items():
            for name, c in cmds.items():
                gc = g.commands[int(s)].inputs[name]
                assert gc.delta == pytest.approx(c["delta"], abs=1e-9)
                assert gc.setpoint == pytest.approx(c["setpoint"], abs=1e-9)
        for s, devs in h["predicted_deviation"].items():
            for q, d in devs.items():
                gd = g.predicted_deviation[int(s)].qualities[q]
                assert gd.without == pytest.approx(d["without"], abs=1e-9)
                assert gd.with_commands == pytest.approx(d["with"], abs=1e-9)


def _error(fn):
    with pytest.raises(grpc.RpcError) as e:
        fn()
    trailing = dict(e.value.trailing_metadata() or ())
    return e.value.code(), e.value.details(), trailing


def test_grpc_errors_map_to_status_codes(channel):
    code, details, md = _error(lambda: _call(channel, 1, "g-err", {"a1": float("nan"), "b1": 50.0}))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and md["koopline-field"] == "measurements.a1"
    code, _, md = _error(lambda: _call(channel, 1, "g-err", {"a1": 5.0}))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and md["koopline-error"] == "missing_measurement"
    code, _, md = _error(lambda: _call(channel, 2, "g-err", stage_inputs(2)))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and md["koopline-expected-stage"] == "1"
    code, _, _ = _error(lambda: _call(channel, 7, "g-err", stage_inputs(1)))
    assert code == grpc.StatusCode.NOT_FOUND
    code, _, _ = _error(lambda: _call(channel, 1, "g-err", stage_inputs(1), md=()))
    assert code == grpc.StatusCode.UNAUTHENTICATED
    code, _, _ = _error(lambda: _call(channel, 1, "g-err", stage_inputs(1),
                                      md=(("authorization", "Bearer nope-nope-nope-nope"),)))
    assert code == grpc.StatusCode.PERMISSION_DENIED
    big = {f"x{i}": 1.0 for i in range(5000)}
    code, _, _ = _error(lambda: _call(channel, 1, "g-err", big))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
    # none of these created the product: its stage 1 still goes through
    assert _call(channel, 1, "g-err", stage_inputs(1)).stage == 1


def test_grpc_idempotent_retry(channel):
    md = (*MD, ("idempotency-key", "g-idem-1"))
    a = _call(channel, 1, "g-idem", stage_inputs(1), md=md)
    b = _call(channel, 1, "g-idem", stage_inputs(1), md=md)
    assert a == b
    code, _, _ = _error(lambda: _call(channel, 1, "g-idem", stage_inputs(1)))
    assert code == grpc.StatusCode.FAILED_PRECONDITION


def test_health_and_reflection(channel):
    h = health_pb2_grpc.HealthStub(channel)
    for name in ("", "koopline.v1.QualityControl"):
        r = h.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
        assert r.status == health_pb2.HealthCheckResponse.SERVING
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    resp = next(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        list_services="")]), timeout=5))
    names = {s.name for s in resp.list_services_response.service}
    assert {"koopline.v1.QualityControl", "grpc.health.v1.Health"} <= names
