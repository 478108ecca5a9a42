"""The HTTP API of a real `koopline serve` process on loopback: the stage sequence, every
error case (each changes nothing), idempotent retries, metrics and logs."""

from __future__ import annotations

import re

import httpx
import pytest
from koopline.service.contracts import MeasurementResponse, ProductRecord
from servicekit import ADMIN, API_TOKEN, API_TOKEN_2, AUTH, post, stage_inputs, toy_schema

pytestmark = [pytest.mark.e2e]


def _product(svc, pid: str, line: str = "default") -> httpx.Response:
    return httpx.get(f"{svc.url}/products/{pid}", params={"line_id": line}, headers=AUTH,
                     timeout=10)


def test_full_stage_sequence(service):
    schema = toy_schema()
    r1 = post(service, 1, {"product_id": "seq-1", "measurements": stage_inputs(1, 2.0),
                           "quality": {"q1": 55.0}})
    assert r1.status_code == 200, r1.text
    a1 = r1.json()
    assert a1["stage"] == 1 and a1["model_version"] == "v1" and a1["line_id"] == "default"
    assert set(a1["commands"]) == {"2", "3"}
    assert set(a1["commands"]["2"]) == {"u2"} and set(a1["commands"]["3"]) == {"u3"}
    assert a1["solver"]["status"] == "optimal" and not a1["fallback"] and a1["deadline_met"]
    assert a1["solver"]["solve_ms"] > 0
    for stage, cmds in a1["commands"].items():
        for name, c in cmds.items():
            lo, hi = next(i.bounds for i in schema.stage(int(stage)).inputs if i.name == name)
            assert lo <= c["setpoint"] <= hi
    # the commands do what they are for: the predicted tracking error shrinks
    for stage in ("2", "3"):
        (q, dev), = a1["predicted_deviation"][stage].items()
        assert abs(dev["with"]) < abs(dev["without"])

    r2 = post(service, 2, {"product_id": "seq-1", "measurements": stage_inputs(2)})
    assert r2.status_code == 200, r2.text
    assert set(r2.json()["commands"]) == {"3"}
    r3 = post(service, 3, {"product_id": "seq-1", "measurements": stage_inputs(3),
                           "quality": {"q3": 54.0}})
    assert r3.status_code == 200, r3.text
    a3 = r3.json()
    assert a3["commands"] == {} and a3["solver"]["status"] == "none"

    # the service builds its answers without re-validating them: every one must still pass
    # the contract's models, strictly, and say the same after the round trip
    for r in (r1, r2, r3):
        again = MeasurementResponse.model_validate_json(r.content, strict=True)
        assert again.model_dump(mode="json", by_alias=True) == r.json()

    m = httpx.get(f"{service.url}/metrics", timeout=10).text
    assert 'koopline_measured_deviation{quality="q3",stage="3"} -1.0' in m  # 54 - 55
    rec = _product(service, "seq-1").json()
    ProductRecord.model_validate_json(_product(service, "seq-1").content, strict=True)
    assert rec["last_stage"] == 3 and rec["complete"] and rec["n_stages"] == 3
    assert [s["stage"] for s in rec["stages"]] == [1, 2, 3]
    assert rec["stages"][0]["quality"] == {"q1": 55.0}
    assert rec["stages"][0]["commands"] == a1["commands"]
    assert rec["stages"][2]["quality"] == {"q3": 54.0}
    assert set(rec["stages"][2]["predicted_quality"]) == {"q3"}


def test_downstream_nominal_sets_the_baseline(service):
    planned = {"2": {"u2": 3.0}}
    r = post(service, 1, {"product_id": "plan-1", "measurements": stage_inputs(1),
                          "downstream_nominal": planned})
    assert r.status_code == 200, r.text
    c = r.json()["commands"]["2"]["u2"]
    assert c["setpoint"] == pytest.approx(3.0 + c["delta"], abs=1e-9)


def _raw(svc, k: int, content: bytes | str, headers: dict | None = None) -> httpx.Response:
    return httpx.post(f"{svc.url}/stages/{k}/measurements", content=content,
                      headers={**AUTH, "Content-Type": "application/json", **(headers or {})},
                      timeout=10)


M1 = '{"a1": 5.0, "b1": 50.0}'
BAD_BODIES = [
    # (stage, raw body, status, error code, field)
    (1, '{"product_id":"E","measurements":{"a1":NaN,"b1":50}}', 422, "not_finite", "measurements.a1"),
    (1, '{"product_id":"E","measurements":{"a1":Infinity,"b1":50}}', 422, "not_finite", "measurements.a1"),
    (1, '{"product_id":"E","measurements":{"a1":-1e999,"b1":50}}', 422, "not_finite", "measurements.a1"),
    (1, '{"product_id":"E","measurements":{"a1":5,"b1":50,"zz":1}}', 422, "unknown_measurement", "measurements.zz"),
    (1, '{"product_id":"E","measurements":{"a1":5}}', 422, "missing_measurement", "measurements.b1"),
    (1, '{"product_id":"E","measurements":{"a1":"5","b1":50}}', 422, "wrong_type", "measurements.a1"),
    (1, '{"product_id":"E","measurements":{"a1":true,"b1":50}}', 422, "wrong_type", "measurements.a1"),
    (1, '{"product_id":"E","measurements":{"a1":11,"b1":50}}', 422, "out_of_range", "measurements.a1"),
    (1, '{"product_id":"E","measurements":' + M1 + ',"quality":{"q9":1}}', 422, "unknown_quality", "quality.q9"),
    (1, '{"product_id":"E","measurements":' + M1 + ',"quality":{"q1":-5}}', 422, "out_of_range", "quality.q1"),
    (2, '{"product_id":"E","measurements":{"u2":5,"b2":50},"downstream_nominal":{"1":{"a1":1}}}', 422, "invalid_downstream_stage", "downstream_nominal.1"),
    (1, '{"product_id":"E","measurements":' + M1 + ',"downstream_nominal":{"3":{"u3":99}}}', 422, "out_of_range", "downstream_nominal.3.u3"),
    (1, '{"product_id":"E","measurements":' + M1 + ',"extra":1}', 422, "unknown_field", "extra"),
    (1, '{"product_id":"E","measurements":' + M1 + ',"timestamp":"yesterday"}', 422, "invalid_timestamp", "timestamp"),
    (1, '{"product_id":"E/1","measurements":' + M1 + '}', 422, "invalid_id", "product_id"),
    (1, '{"measurements":' + M1 + '}', 422, "missing_field", "product_id"),
    (1, '{"product_id":"E","measurements":', 422, "invalid_json", None),
    (1, "", 422, "missing_body", None),
    (4, '{"product_id":"E","measurements":' + M1 + '}', 404, "unknown_stage", "k"),
    (0, '{"product_id":"E","measurements":' + M1 + '}', 404, "unknown_stage", "k"),
    (1, '{"product_id":"E","line_id":"other","measurements":' + M1 + '}', 404, "unknown_line", "line_id"),
]


@pytest.mark.parametrize("k,raw,status,code,field", BAD_BODIES,
                         ids=[f"{c[3]}-{i}" for i, c in enumerate(BAD_BODIES)])
def test_bad_posts_are_refused_naming_the_field_and_change_nothing(service, k, raw, status, code,
                                                                   field):
    before = _product(service, "E")
    r = _raw(service, k, raw)
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"] == code
    assert body.get("field") == field
    if field == "k":
        assert f"stage {k}" in body["message"]
    elif field:
        assert field.split(".")[-1] in body["message"]
    after = _product(service, "E")
    assert (before.status_code, before.text) == (after.status_code, after.text)


def test_stage_order_is_enforced_and_errors_change_nothing(service):
    r = post(service, 2, {"product_id": "ord-1", "measurements": stage_inputs(2)})
    assert r.status_code == 409 and r.json()["expected_stage"] == 1
    assert "stage 1" in r.json()["message"]
    assert _product(service, "ord-1").status_code == 404
    assert post(service, 1, {"product_id": "ord-1", "measurements": stage_inputs(1)}).status_code == 200
    before = _product(service, "ord-1").json()
    r = post(service, 3, {"product_id": "ord-1", "measurements": stage_inputs(3)})
    assert r.status_code == 409 and r.json()["error"] == "missing_stage"
    assert r.json()["expected_stage"] == 2 and "stage 2 is missing" in r.json()["message"]
    r = post(service, 1, {"product_id": "ord-1", "measurements": stage_inputs(1)})
    assert r.status_code == 409 and r.json()["error"] == "stage_already_recorded"
    # a refused stage-2 post (bad value) leaves the product at stage 1 ...
    r = post(service, 2, {"product_id": "ord-1", "measurements": {"u2": 5.0, "b2": 500.0}})
    assert r.status_code == 422
    assert _product(service, "ord-1").json() == before
    # ... and the valid one still goes through
    assert post(service, 2, {"product_id": "ord-1", "measurements": stage_inputs(2)}).status_code == 200


def test_oversized_body_is_413(service):
    big = '{"product_id":"big","measurements":{"a1":5,"b1":50},"pad":"' + "x" * 70_000 + '"}'
    r = _raw(service, 1, big)
    assert r.status_code == 413 and r.json()["error"] == "body_too_large"
    assert _product(service, "big").status_code == 404


def test_tokens(service):
    body = {"product_id": "tok-1", "measurements": stage_inputs(1)}
    url = f"{service.url}/stages/1/measurements"
    r = httpx.post(url, json=body, timeout=10)
    assert r.status_code == 401 and r.json()["field"] == "Authorization"
    assert r.headers["www-authenticate"] == "Bearer"
    r = httpx.post(url, json=body, headers={"Authorization": "Basic abc"}, timeout=10)
    assert r.status_code == 401
    r = httpx.post(url, json=body, headers={"Authorization": "Bearer wrong-token-123456789"},
                   timeout=10)
    assert r.status_code == 403 and r.json()["error"] == "invalid_token"
    # the admin token is not an API token, and an API token cannot activate models
    assert httpx.post(url, json=body, headers=ADMIN, timeout=10).status_code == 403
    r = httpx.post(f"{service.url}/models/v1/activate", headers=AUTH, timeout=10)
    assert r.status_code == 403
    assert _product(service, "tok-1").status_code == 404
    # every configured API token works
    r = httpx.post(url, json=body, headers={"Authorization": f"Bearer {API_TOKEN_2}"}, timeout=10)
    assert r.status_code == 200


def test_idempotent_retry(service):
    body = {"product_id": "idem-1", "measurements": stage_inputs(1)}
    h = {"Idempotency-Key": "idem-1-stage-1"}
    r1 = post(service, 1, body, h)
    assert r1.status_code == 200 and "idempotent-replayed" not in r1.headers
    r2 = post(service, 1, body, h)
    assert r2.status_code == 200 and r2.headers["idempotent-replayed"] == "true"
    assert r2.content == r1.content
    assert len(_product(service, "idem-1").json()["stages"]) == 1
    # the stored answer survives the product moving on
    assert post(service, 2, {"product_id": "idem-1", "measurements": stage_inputs(2)}).status_code == 200
    assert post(service, 1, body, h).content == r1.content
    # the same key for another request is refused
    other = {"product_id": "idem-2", "measurements": stage_inputs(1)}
    r = post(service, 1, other, h)
    assert r.status_code == 409 and r.json()["error"] == "idempotency_key_reused"
    assert _product(service, "idem-2").status_code == 404
    r = post(service, 1, other, {"Idempotency-Key": "bad key with spaces"})
    assert r.status_code == 422 and r.json()["field"] == "Idempotency-Key"


def test_schema_models_and_health(service):
    r = httpx.get(f"{service.url}/schema", headers=AUTH, timeout=10)
    assert r.status_code == 200
    doc = r.json()
    assert doc["model_version"] == "v1" and doc["schema"]["line"] == "toy3"
    assert set(doc["nominal_inputs"]["2"]) == {"u2", "b2"}
    assert httpx.get(f"{service.url}/schema", timeout=10).status_code == 401
    m = httpx.get(f"{service.url}/models", headers=AUTH, timeout=10).json()
    assert m["serving"] == "v1"
    by = {e["version"]: e for e in m["models"]}
    assert by["v1"]["serving"] and by["v1"]["active_in_registry"]
    assert httpx.get(f"{service.url}/healthz", timeout=10).json() == {"status": "ok"}
    assert httpx.get(f"{service.url}/readyz", timeout=10).json() == {
        "ready": True, "model_version": "v1",
        "state": {"backend": "memory", "up": True, "state_lost": 0}}
    spec = httpx.get(f"{service.url}/openapi.json", timeout=10).json()
    op = spec["paths"]["/stages/{k}/measurements"]["post"]
    assert op["operationId"] == "post_stage_measurements"
    assert "measurements" in op["requestBody"]["content"]["application/json"]["schema"]["properties"]


def _metric(text: str, name: str, **labels) -> float:
    total = 0.0
    for line in text.splitlines():
        if not line.startswith(name + "{") and not line.startswith(name + " "):
            continue
        if all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


def test_metrics_present_and_increasing(service):
    m0 = httpx.get(f"{service.url}/metrics", timeout=10).text
    for i in range(3):
        assert post(service, 1, {"product_id": f"met-{i}", "measurements": stage_inputs(1)}).status_code == 200
    post(service, 1, {"product_id": "met-bad", "measurements": {"a1": 5.0}})
    m1 = httpx.get(f"{service.url}/metrics", timeout=10).text
    ok = dict(api="http", stage="1", outcome="ok")
    assert _metric(m1, "koopline_measurements_total", **ok) == _metric(m0, "koopline_measurements_total", **ok) + 3
    bad = dict(api="http", stage="1", outcome="missing_measurement")
    assert _metric(m1, "koopline_measurements_total", **bad) >= _metric(m0, "koopline_measurements_total", **bad) + 1
    assert _metric(m1, "koopline_solve_duration_seconds_count", stage="1") >= \
        _metric(m0, "koopline_solve_duration_seconds_count", stage="1") + 3
    assert _metric(m1, "koopline_solves_total", stage="1", status="optimal") >= 3
    assert 'koopline_http_request_duration_seconds_bucket{le="0.0005",method="POST",' \
           'route="/stages/{k}/measurements",status="200"}' in m1
    assert re.search(r'koopline_model_info\{content_hash="[0-9a-f]{16}",kind="sdk",version="v1"\} 1', m1)
    assert _metric(m1, "koopline_ready") == 1
    assert _metric(m1, "koopline_products_in_state") >= 3
    assert 'koopline_predicted_deviation{commands="with",quality="q2",stage="2"}' in m1
    assert _metric(m1, "process_resident_memory_bytes") > 0
    assert "met-" not in m1  # never a product id in a label


def test_json_logs_carry_request_ids_and_never_tokens(service):
    r = post(service, 1, {"product_id": "log-1", "measurements": stage_inputs(1)},
             {"X-Request-ID": "trace-abc-123"})
    assert r.status_code == 200 and r.headers["x-request-id"] == "trace-abc-123"
    assert re.fullmatch(r"[0-9a-f]{32}", httpx.get(f"{service.url}/healthz").headers["x-request-id"])
    records = service.log_records()
    assert records and all({"ts", "level", "logger", "msg"} <= set(rec) for rec in records)
    mine = [rec for rec in records if rec.get("request_id") == "trace-abc-123"]
    assert mine and mine[0]["route"] == "/stages/{k}/measurements" and mine[0]["status"] == 200
    text = service.logs()
    assert API_TOKEN not in text and API_TOKEN_2 not in text and ADMIN["Authorization"][7:] not in text


def test_serve_process_never_loads_torch(service):
    maps = open(f"/proc/{service.proc.pid}/maps").read()
    assert "torch" not in maps and "casadi" in maps


def test_lines_keep_separate_products(service):
    r = post(service, 1, {"product_id": "ln-1", "line_id": "line-b", "measurements": stage_inputs(1)})
    assert r.status_code == 200 and r.json()["line_id"] == "line-b"
    r = post(service, 2, {"product_id": "ln-1", "measurements": stage_inputs(2)})
    assert r.status_code == 409 and r.json()["expected_stage"] == 1
    assert _product(service, "ln-1", line="line-b").json()["last_stage"] == 1
    assert _product(service, "ln-1").status_code == 404
