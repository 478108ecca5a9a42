"""The line on the plant floor, against real `koopline serve` processes: the registered
operating point (durable, versioned, replicated), the envelope around it, poisoned readings,
the downstream quality post and the drift monitor."""

from __future__ import annotations

import json
import subprocess
import time

import httpx
import pytest
from koopline.model_store.bundle import write_bundle
from koopline.model_store.mean_path import random_mean_path
from koopline.model_store.registry import Registry
from koopline.model_store.schema import StageSchema
from servicekit import ADMIN, AUTH, free_port, post, stage_inputs, toy_schema

pytestmark = [pytest.mark.e2e]

MAX_DELTA, MAX_STEP = 1.5, 0.4
OP = {"u2": 3.0, "u3": 7.0}


def _v2_schema() -> StageSchema:
    """The toy line, format 2: each controllable input with max_delta and max_step."""
    doc = json.loads(toy_schema().model_dump_json())
    doc["format_version"] = 2
    for st in doc["stages"]:
        for v in st["inputs"]:
            if v.get("controllable"):
                v.update(max_delta=MAX_DELTA, max_step=MAX_STEP)
    return StageSchema.model_validate(doc)


@pytest.fixture(scope="module")
def line_registry(tmp_path_factory):
    """A registry with one format-2 toy bundle whose metrics give validation residuals."""
    root = tmp_path_factory.mktemp("line-registry") / "bundles"
    schema = _v2_schema()
    mp = random_mean_path(schema, seed=5, latent_dim=6, hidden=8)
    staged = root.parent / "staged"
    write_bundle(staged, schema=schema, mean_path=mp, kind="sdk", version="w1",
                 metrics={"test_nrmse": {"I.q1": 0.05, "II.q2": 0.05, "III.q3": 0.05}})
    Registry(root).publish(staged)
    Registry(root).activate("w1")
    return root


@pytest.fixture
def line_service(spawn, line_registry, tmp_path):
    def make(**env):
        # a generous solve budget: these tests are about planning, not latency (loaded hosts)
        svc = spawn(line_registry, KOOPLINE_LINE_DIR=str(tmp_path / "lines"),
                    KOOPLINE_LATENCY_BUDGET_MS="2000", **env)
        svc.wait_ready(timeout=300)  # the first compiles the bundle's solver (loaded host)
        return svc
    return make


def _put(svc, values, line="default", headers=ADMIN, **kw):
    return httpx.put(f"{svc.url}/lines/{line}/operating-point", json={"values": values, **kw},
                     headers=headers, timeout=10)


def _get(svc, path):
    r = httpx.get(f"{svc.url}{path}", headers=AUTH, timeout=10)
    assert r.status_code == 200, r.text
    return r.json()


def _inside(ans, last=None):
    """Every set point inside op ± max_delta ∩ bounds, and within max_step of `last`."""
    for cmds in ans["commands"].values():
        for name, c in cmds.items():
            sp = c["setpoint"]
            assert 1.0 - 1e-9 <= sp <= 9.0 + 1e-9
            assert abs(sp - OP[name]) <= MAX_DELTA + 1e-9, (name, sp)
            if last is not None and name in last:
                assert abs(sp - last[name]) <= MAX_STEP + 1e-9, (name, sp, last[name])


def test_first_product_plans_around_the_registered_operating_point(line_service):
    svc = line_service()
    before = _get(svc, "/lines/default/operating-point")
    assert before["version"] == 0 and before["sources"]["2"]["u2"] == "training_mean"
    assert any("training-data mean" in w for w in before["warnings"])
    r = _put(svc, OP, changed_by="ops-anna", comment="recipe 7")
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["version"] == 1 and got["values"]["2"]["u2"] == 3.0
    assert got["sources"]["2"]["u2"] == "registered" and got["changed_by"] == "ops-anna"
    svc.stop()
    svc = line_service()  # a restart keeps it: files, not cache
    assert _get(svc, "/lines/default/operating-point")["version"] == 1
    a = post(svc, 1, {"product_id": "first", "measurements": stage_inputs(1)}).json()
    assert a["solver"]["status"] == "optimal"
    _inside(a)
    line = _get(svc, "/lines/default")
    assert {e["input"]: e["last_setpoint"] for e in line["envelope"]} == {
        n: a["commands"][s][n]["setpoint"] for s, n in (("2", "u2"), ("3", "u3"))}
    audit = (svc.env["KOOPLINE_LINE_DIR"] + "/default/audit.jsonl")
    rec = json.loads(open(audit).read().splitlines()[-1])
    assert rec["version"] == 1 and rec["changed_by"] == "ops-anna" and rec["values"] == OP


def test_bad_operating_point_changes_nothing(line_service):
    svc = line_service()
    assert _put(svc, OP).status_code == 200
    cases = [
        ({"nope": 1.0}, {}, ADMIN, 422, "unknown_input"),
        ({"u2": 9.5}, {}, ADMIN, 422, "out_of_bounds"),
        ({"u2": 11.0}, {}, ADMIN, 422, "out_of_range"),
        ({"u2": 2.0}, {}, AUTH, 403, None),
        ({"u2": 2.0}, {"expected_version": 0}, ADMIN, 409, "operating_point_version"),
    ]
    for values, extra, headers, status, code in cases:
        r = _put(svc, values, headers=headers, **extra)
        assert r.status_code == status, r.text
        if code:
            assert r.json()["error"] == code
    r = httpx.put(f"{svc.url}/lines/default/operating-point", headers={**ADMIN,
                  "Content-Type": "application/json"}, content=b'{"values": {"u2": NaN}}')
    assert r.status_code == 422 and r.json()["field"] == "values.u2"
    now = _get(svc, "/lines/default/operating-point")
    assert now["version"] == 1 and now["values"]["2"]["u2"] == 3.0
    # the contract is in the OpenAPI document, with the strict request bodies
    spec = httpx.get(f"{svc.url}/openapi.json", timeout=10).json()
    ops = {(path, m): op["operationId"] for path, item in spec["paths"].items()
           for m, op in item.items()}
    assert ops[("/lines/{line_id}/operating-point", "put")] == "put_operating_point"
    assert ops[("/lines/{line_id}/operating-point", "get")] == "get_operating_point"
    assert ops[("/lines/{line_id}", "get")] == "get_line"
    assert ops[("/products/{product_id}/stages/{k}/quality", "post")] == "post_product_quality"
    put = spec["paths"]["/lines/{line_id}/operating-point"]["put"]
    assert "values" in put["requestBody"]["content"]["application/json"]["schema"]["properties"]


def test_echo_gateway_never_leaves_the_envelope(line_service):
    svc = line_service()
    assert _put(svc, OP).status_code == 200
    last: dict[str, float] = {}
    for i in range(150):
        planned = {"2": {"u2": last["u2"]}, "3": {"u3": last["u3"]}} if last else None
        body = {"product_id": f"echo-{i}", "measurements": stage_inputs(1, (i % 7) - 3),
                "quality": {"q1": 30.0 + (i % 11) * 4}}
        if planned:
            body["downstream_nominal"] = planned
        r = post(svc, 1, body)
        assert r.status_code == 200, r.text
        a = r.json()
        _inside(a, last)
        last = {n: a["commands"][s][n]["setpoint"] for s, n in (("2", "u2"), ("3", "u3"))}


def test_a_poisoned_reading_does_not_disable_control(line_service):
    svc = line_service()
    assert _put(svc, OP).status_code == 200
    post(svc, 1, {"product_id": "p0", "measurements": stage_inputs(1)})
    # inside the physical range [0, 10], outside the set-point bounds [1, 9]
    r = post(svc, 2, {"product_id": "p0", "measurements": {"u2": 9.9, "b2": 50.0}})
    assert r.status_code == 200, r.text
    assert any("measurements.u2 = 9.9 is outside its bounds" in w for w in r.json()["warnings"])
    for i in range(5):
        a = post(svc, 1, {"product_id": f"p{i + 1}", "measurements": stage_inputs(1)}).json()
        assert a["solver"]["status"] == "optimal" and not a["fallback"], a
        assert any("line_latest.2.u2 = 9.9" in w for w in a["warnings"])
        _inside(a)
    m = httpx.get(f"{svc.url}/metrics", timeout=10).text
    assert 'koopline_envelope_clips_total{input="u2",source="measurements",stage="2"} 1.0' in m
    assert 'koopline_envelope_clips_total{input="u2",source="line_latest",stage="2"} 5.0' in m
    # a downstream_nominal outside the envelope: clipped for planning and flagged too
    a = post(svc, 1, {"product_id": "p9", "measurements": stage_inputs(1),
                      "downstream_nominal": {"2": {"u2": 8.5}}}).json()
    assert any("downstream_nominal.2.u2 = 8.5" in w for w in a["warnings"])
    _inside(a)


def _predicted(svc, pid, k, q):
    r = httpx.get(f"{svc.url}/products/{pid}", headers=AUTH, timeout=10).json()
    return r["stages"][k - 1]["predicted_quality"][q]


def test_quality_post_and_the_drift_monitor(line_service):
    svc = line_service()
    sigma = _get(svc, "/lines/default")  # no measured quality yet
    assert sigma["drift"]["state"] == "ok" and sigma["feedback"] == []
    for i in range(40):
        pid = f"d{i}"
        post(svc, 1, {"product_id": pid, "measurements": stage_inputs(1)})
        assert post(svc, 2, {"product_id": pid, "measurements": stage_inputs(2)}).status_code == 200
        pred = _predicted(svc, pid, 2, "q2")
        r = httpx.post(f"{svc.url}/products/{pid}/stages/2/quality", headers=AUTH, timeout=10,
                       json={"quality": {"q2": pred + 3.0}})  # the plant reads 3 higher
        assert r.status_code == 200, r.text
        assert r.json()["residual"]["q2"] == pytest.approx(3.0)
    line = _get(svc, "/lines/default")
    (fb,) = line["feedback"]
    assert fb["stage"] == 2 and fb["quality"] == "q2" and fb["samples"] == 40
    assert fb["raw_residual"] == pytest.approx(3.0) and fb["state"] in ("drifting", "out_of_model")
    assert fb["correction"] == pytest.approx(3.0, rel=0.01)
    assert abs(fb["corrected_residual"]) < 0.5  # the correction holds it; the state stays
    assert line["drift"]["state"] == fb["state"]
    m = httpx.get(f"{svc.url}/metrics", timeout=10).text
    assert 'koopline_drift_state{line="default",quality="q2",stage="2"}' in m
    assert 'koopline_drift_z{line="default",quality="q2",stage="2"}' in m
    # bad quality posts are refused naming the problem, and change nothing
    bad = [("d0", 2, {"quality": {"q2": 1.0}}, 409, "quality_already_recorded"),
           ("d0", 2, {"quality": {"zz": 1.0}}, 422, "unknown_quality"),
           ("d0", 2, {"quality": {"q2": 1e9}}, 422, "out_of_range"),
           ("nobody", 2, {"quality": {"q2": 1.0}}, 404, "unknown_product"),
           ("d0", 9, {"quality": {"q2": 1.0}}, 404, "unknown_stage"),
           ("d0", 3, {"quality": {"q3": 1.0}}, 409, "missing_stage")]
    for pid, k, body, status, code in bad:
        r = httpx.post(f"{svc.url}/products/{pid}/stages/{k}/quality", headers=AUTH,
                       json=body, timeout=10)
        assert (r.status_code, r.json()["error"]) == (status, code), r.text
    assert _get(svc, "/lines/default")["feedback"][0]["samples"] == 40


def test_on_the_model_there_is_no_drift(line_service):
    svc = line_service()
    for i in range(30):
        pid = f"n{i}"
        post(svc, 1, {"product_id": pid, "measurements": stage_inputs(1)})
        post(svc, 2, {"product_id": pid, "measurements": stage_inputs(2)})
        pred = _predicted(svc, pid, 2, "q2")
        noise = 0.5 * ((i * 7919) % 13 - 6) / 6  # zero-mean, small against sigma
        httpx.post(f"{svc.url}/products/{pid}/stages/2/quality", headers=AUTH, timeout=10,
                   json={"quality": {"q2": pred + noise}})
    line = _get(svc, "/lines/default")
    assert line["drift"]["state"] == "ok" and abs(line["feedback"][0]["z"]) < 5.0


@pytest.fixture
def own_redis(tmp_path):
    port = free_port()
    p = subprocess.Popen(["redis-server", "--port", str(port), "--save", "", "--appendonly",
                          "no", "--dir", str(tmp_path)], stdout=subprocess.DEVNULL)
    url = f"redis://127.0.0.1:{port}/0"
    for _ in range(100):
        try:
            import redis

            redis.Redis.from_url(url).ping()
            break
        except Exception:  # noqa: BLE001 - not up yet
            time.sleep(0.05)
    yield p, port, url
    p.terminate()
    p.wait(5)


def test_operating_point_changes_replicate_across_replicas(line_service, own_redis):
    _, port, url = own_redis
    env = {"KOOPLINE_STATE_BACKEND": "redis", "KOOPLINE_REDIS_URL": url,
           "KOOPLINE_LINE_REFRESH_S": "30"}  # only the Redis notice can be this fast
    a, b = line_service(**env), line_service(**env)
    assert _get(b, "/lines/default/operating-point")["version"] == 0
    assert _put(a, OP).status_code == 200
    t0 = time.monotonic()
    while _get(b, "/lines/default/operating-point")["version"] != 1:
        assert time.monotonic() - t0 < 5, "replica b never saw version 1"
        time.sleep(0.05)
    assert _get(b, "/lines/default/operating-point")["values"]["2"]["u2"] == 3.0
    assert _put(b, {"u2": 4.0}, expected_version=1).status_code == 200
    t0 = time.monotonic()
    while _get(a, "/lines/default/operating-point")["version"] != 2:
        assert time.monotonic() - t0 < 5, "replica a never saw version 2"
        time.sleep(0.05)
    # a replica started later reads the same version from the files
    c = line_service(**env)
    assert _get(c, "/lines/default/operating-point")["version"] == 2
