"""Real `koopline serve` processes under overload and faults: admission control refuses at
once and stores nothing, every wait on Redis is bounded (a Redis server of the test's own,
stalled and restarted), lost state is detected, idempotency fingerprints are canonical, and
the HTTP protocol is strict (duplicate keys, Content-Type, stage paths, slow or vanished
clients)."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from koopline.service.grpc_api.codegen import stubs
from servicekit import API_TOKEN, AUTH, free_port, metric, post, stage_inputs, until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

pb2, pb2_grpc = stubs()
MD = (("authorization", f"Bearer {API_TOKEN}"),)


def _product(svc, pid: str) -> httpx.Response:
    return httpx.get(f"{svc.url}/products/{pid}", headers=AUTH, timeout=10)


def _raw_socket(svc) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", svc.http_port), timeout=10)
    return s


def _read_answer(s: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next((int(v) for k, v in (ln.split(b":", 1) for ln in head.split(b"\r\n")[1:])
                   if k.strip().lower() == b"content-length"), 0)
    while len(body) < length:
        chunk = s.recv(65536)
        if not chunk:
            break
        body += chunk
    return head + b"\r\n\r\n" + body


# --------------------------------------------------------------------------------------
# admission control
# --------------------------------------------------------------------------------------

def test_a_post_that_cannot_start_before_its_deadline_is_refused_at_once(spawn):
    svc = spawn()
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    body = json.dumps({"product_id": "late-1", "measurements": stage_inputs(1)}).encode()
    head = (f"POST /stages/1/measurements HTTP/1.1\r\nHost: x\r\n"
            f"Authorization: Bearer {API_TOKEN}\r\nContent-Type: application/json\r\n"
            f"X-Deadline-Ms: 50\r\nContent-Length: {len(body)}\r\n\r\n").encode()
    with _raw_socket(svc) as s:  # the body arrives 300 ms after the head: past the deadline
        s.sendall(head)
        time.sleep(0.3)
        s.sendall(body)
        answer = _read_answer(s)
    status_line, _, rest = answer.partition(b"\r\n")
    assert b" 503 " in status_line, answer
    assert b"\r\nretry-after: 1\r\n" in rest.lower(), answer
    err = json.loads(answer.partition(b"\r\n\r\n")[2])
    assert err["error"] == "deadline_exceeded" and "50.0 ms" in err["message"]
    assert _product(svc, "late-1").status_code == 404  # nothing stored
    assert metric(svc, "koopline_refused_total", protocol="http", reason="deadline") == 1
    # the same post in time is accepted; a malformed deadline is a 422 naming the header
    ok = post(svc, 1, {"product_id": "late-1", "measurements": stage_inputs(1)},
              {"X-Deadline-Ms": "5000"})
    assert ok.status_code == 200, ok.text
    bad = post(svc, 1, {"product_id": "late-2", "measurements": stage_inputs(1)},
               {"Request-Timeout": "0"})
    assert bad.status_code == 422 and bad.json()["field"] == "Request-Timeout", bad.text


def _burst_grpc(svc, n: int) -> list[grpc.StatusCode]:
    with grpc.insecure_channel(svc.grpc) as ch:
        stub = pb2_grpc.QualityControlStub(ch)
        futs = [stub.PostMeasurements.future(pb2.MeasurementRequest(
            stage=1, product_id=f"burst-g-{i}", measurements=stage_inputs(1)), metadata=MD,
            timeout=30) for i in range(n)]
        codes = []
        for f in futs:
            try:
                f.result()
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as e:
                codes.append(e.code())
                if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                    trailing = dict(e.trailing_metadata() or ())
                    assert trailing["koopline-error"] == "overloaded", trailing
        return codes


def test_posts_beyond_the_in_flight_bound_are_refused_and_store_nothing(spawn):
    # worker threads (as with Redis) so that posts overlap; one in flight at a time
    # (the gRPC core's own queue bound is lifted: it cancels calls before the gate sees them)
    svc = spawn(KOOPLINE_MAX_IN_FLIGHT="1", KOOPLINE_OFFLOAD="always",
                KOOPLINE_GRPC_WORKERS="4", KOOPLINE_GRPC_MAX_PENDING="1000")
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    codes = _burst_grpc(svc, 24)
    refused = [i for i, c in enumerate(codes) if c == grpc.StatusCode.RESOURCE_EXHAUSTED]
    assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}, codes
    assert refused and codes.count(grpc.StatusCode.OK) >= 1, codes
    for i in refused:
        assert _product(svc, f"burst-g-{i}").status_code == 404
    assert metric(svc, "koopline_refused_total", protocol="grpc",
                   reason="in_flight") == len(refused)

    def one(i: int) -> httpx.Response:
        return post(svc, 1, {"product_id": f"burst-h-{i}", "measurements": stage_inputs(1)})

    with ThreadPoolExecutor(24) as pool:
        answers = list(pool.map(one, range(24)))
    statuses = [r.status_code for r in answers]
    assert set(statuses) <= {200, 503} and 503 in statuses and 200 in statuses, statuses
    for i, r in enumerate(answers):
        if r.status_code == 503:
            assert r.json()["error"] == "overloaded" and r.headers["retry-after"] == "1"
            assert _product(svc, f"burst-h-{i}").status_code == 404
    assert metric(svc, "koopline_refused_total", protocol="http",
                   reason="in_flight") == statuses.count(503)


# --------------------------------------------------------------------------------------
# Redis: bounded waits, health, lost state (a Redis server of this test's own)
# --------------------------------------------------------------------------------------

class RedisServer:
    """A redis-server child process on its own port, without persistence."""

    def __init__(self, tmp_path, port: int | None = None) -> None:
        exe = shutil.which("redis-server")
        if exe is None:
            subprocess.run(["bash", "tests/ensure_services.sh"], check=False)
            exe = shutil.which("redis-server")
        if exe is None:
            pytest.skip("redis-server cannot be installed here")
        self.exe, self.dir = exe, tmp_path
        self.port = port or free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [self.exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(self.dir)], stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def redis_server(tmp_path):
    r = RedisServer(tmp_path)
    yield r
    r.stop()


def _health(svc) -> int:
    with grpc.insecure_channel(svc.grpc) as ch:
        return health_pb2_grpc.HealthStub(ch).Check(
            health_pb2.HealthCheckRequest(service="koopline.v1.QualityControl"), timeout=5).status


def _timed(fn):
    t0 = time.monotonic()
    out = fn()
    return out, time.monotonic() - t0


def test_a_stalled_redis_costs_no_long_wait_and_turns_health_not_serving(spawn, redis_server):
    svc = spawn(KOOPLINE_STATE_BACKEND="redis", KOOPLINE_REDIS_URL=redis_server.url,
                KOOPLINE_REDIS_TIMEOUT_MS="100")
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    assert post(svc, 1, {"product_id": "stall-1", "measurements": stage_inputs(1)}).status_code == 200
    assert _health(svc) == health_pb2.HealthCheckResponse.SERVING
    redis_server.proc.send_signal(signal.SIGSTOP)
    try:
        # before: posts up to 5.6 s, /readyz 2-3.3 s, /metrics 3.8 s (2 s timeouts, retried);
        # now 100 ms timeouts and the breaker: the bounds below leave room for a loaded host
        for i in range(5):
            r, dt = _timed(lambda i=i: post(svc, 1, {"product_id": f"stall-n{i}",
                                                     "measurements": stage_inputs(1)}))
            assert r.status_code == 503 and r.json()["error"] == "state_unavailable", r.text
            assert dt < 1.8, dt
        ready, dt = _timed(lambda: httpx.get(f"{svc.url}/readyz", timeout=10))
        assert dt < 1.8, dt
        until(lambda: httpx.get(f"{svc.url}/readyz", timeout=10).status_code == 503)
        doc = httpx.get(f"{svc.url}/readyz", timeout=10).json()
        assert doc["state"]["up"] is False and "state store" in doc["reason"]
        m, dt = _timed(lambda: httpx.get(f"{svc.url}/metrics", timeout=10))
        assert m.status_code == 200 and dt < 1.8, dt
        assert "koopline_state_store_up 0.0" in m.text
        until(lambda: _health(svc) == health_pb2.HealthCheckResponse.NOT_SERVING)
    finally:
        redis_server.proc.send_signal(signal.SIGCONT)
    until(lambda: httpx.get(f"{svc.url}/readyz", timeout=10).status_code == 200)
    until(lambda: _health(svc) == health_pb2.HealthCheckResponse.SERVING)
    r = until(lambda: (lambda r: r if r.status_code == 200 else None)(
        post(svc, 2, {"product_id": "stall-1", "measurements": stage_inputs(2)})))
    assert set(r.json()["commands"]) == {"3"}


def test_a_redis_restart_is_detected_and_products_in_the_line_get_state_lost(
        spawn, redis_server):
    svc = spawn(KOOPLINE_STATE_BACKEND="redis", KOOPLINE_REDIS_URL=redis_server.url,
                KOOPLINE_REDIS_TIMEOUT_MS="100")
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    assert post(svc, 1, {"product_id": "lost-1", "measurements": stage_inputs(1)},
                {"Idempotency-Key": "lost-1-s1"}).status_code == 200
    assert httpx.get(f"{svc.url}/readyz", timeout=10).json()["state"]["state_lost"] == 0
    redis_server.stop()
    redis_server.start()  # same port, empty
    doc = until(lambda: (lambda d: d if d["ready"] and d["state"]["state_lost"] == 1 else None)(
        httpx.get(f"{svc.url}/readyz", timeout=10).json()), timeout=15)
    assert doc["state"]["state_lost_s_ago"] >= 0
    r = post(svc, 2, {"product_id": "lost-1", "measurements": stage_inputs(2)})
    assert r.status_code == 409 and r.json()["error"] == "state_lost", r.text
    # a product never posted before still gets missing_stage? no: within a TTL of the loss
    # the service cannot tell, and says so; a new product starting at stage 1 is served
    assert post(svc, 1, {"product_id": "lost-new", "measurements": stage_inputs(1)}
                ).status_code == 200
    assert post(svc, 2, {"product_id": "lost-new", "measurements": stage_inputs(2)}
                ).status_code == 200
    assert metric(svc, "koopline_state_lost_total") == 1
    assert metric(svc, "koopline_measurements_total", outcome="state_lost") == 1
    errors = [r for r in svc.log_records() if r.get("level") == "ERROR"]
    assert any("lost its contents" in r["msg"] for r in errors), errors


def test_a_redis_restart_is_detected_by_a_post_before_the_background_check(
        spawn, redis_server):
    svc = spawn(KOOPLINE_STATE_BACKEND="redis", KOOPLINE_REDIS_URL=redis_server.url,
                KOOPLINE_REDIS_TIMEOUT_MS="100", KOOPLINE_STATE_PROBE_S="600")
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    assert post(svc, 1, {"product_id": "lost-2", "measurements": stage_inputs(1)}
                ).status_code == 200
    redis_server.stop()
    redis_server.start()
    r = until(lambda: (lambda r: r if r.status_code != 503 else None)(
        post(svc, 2, {"product_id": "lost-2", "measurements": stage_inputs(2)})))
    assert r.status_code == 409 and r.json()["error"] == "state_lost", r.text
    assert metric(svc, "koopline_state_lost_total") == 1


# --------------------------------------------------------------------------------------
# idempotency fingerprints
# --------------------------------------------------------------------------------------

def test_the_same_post_in_another_key_order_or_protocol_replays_the_stored_answer(service):
    x = stage_inputs(1)
    first = post(service, 1, {"product_id": "fp-1", "measurements": x},
                 {"Idempotency-Key": "fp-1-s1"})
    assert first.status_code == 200, first.text
    reordered = json.dumps({"measurements": dict(reversed(list(x.items()))),
                            "line_id": "default", "product_id": "fp-1"})
    again = httpx.post(f"{service.url}/stages/1/measurements", content=reordered,
                       headers={**AUTH, "Content-Type": "application/json",
                                "Idempotency-Key": "fp-1-s1"}, timeout=10)
    assert again.status_code == 200, again.text
    assert again.headers["idempotent-replayed"] == "true" and again.content == first.content
    # posted over gRPC, retried over HTTP (and the other way round): the stored answer
    with grpc.insecure_channel(service.grpc) as ch:
        stub = pb2_grpc.QualityControlStub(ch)
        g = stub.PostMeasurements(pb2.MeasurementRequest(
            stage=1, product_id="fp-2", measurements=x, quality={"q1": 50.0}),
            metadata=(*MD, ("idempotency-key", "fp-2-s1")), timeout=10)
        h = post(service, 1, {"product_id": "fp-2", "quality": {"q1": 50.0}, "measurements": x},
                 {"Idempotency-Key": "fp-2-s1"})
        assert h.status_code == 200 and h.headers["idempotent-replayed"] == "true", h.text
        assert h.json()["commands"]["2"]["u2"]["delta"] == pytest.approx(
            g.commands[2].inputs["u2"].delta, rel=1e-12)
        h3 = post(service, 1, {"product_id": "fp-3", "measurements": x, "quality": {}},
                  {"Idempotency-Key": "fp-3-s1"})
        g3 = stub.PostMeasurements.with_call(pb2.MeasurementRequest(
            stage=1, product_id="fp-3", measurements=x),
            metadata=(*MD, ("idempotency-key", "fp-3-s1")), timeout=10)
        assert h3.status_code == 200
        assert dict(g3[1].trailing_metadata())["idempotent-replayed"] == "true"
    other = post(service, 1, {"product_id": "fp-1", "measurements": stage_inputs(1, 1.0)},
                 {"Idempotency-Key": "fp-1-s1"})
    assert other.status_code == 409 and other.json()["error"] == "idempotency_key_reused"


# --------------------------------------------------------------------------------------
# strict HTTP protocol
# --------------------------------------------------------------------------------------

def _send(svc, path: str, content: bytes | str, ctype: str | None = "application/json"):
    headers = dict(AUTH)
    if ctype is not None:
        headers["Content-Type"] = ctype
    return httpx.post(f"{svc.url}{path}", content=content, headers=headers, timeout=10)


def test_duplicate_keys_content_type_and_stage_paths_are_strict(service):
    # duplicate keys: an out-of-range first value must not pass because the last wins
    dup = ('{"product_id": "strict-1", "measurements": {"a1": 500.0, "b1": 50.0, "a1": 5.0}}')
    r = _send(service, "/stages/1/measurements", dup)
    assert r.status_code == 422 and r.json()["error"] == "duplicate_key", r.text
    assert r.json()["field"] == "measurements.a1"
    r = _send(service, "/stages/1/measurements",
              '{"product_id": "strict-1", "product_id": "strict-2", '
              '"measurements": {"a1": 5.0, "b1": 50.0}}')
    assert r.status_code == 422 and r.json()["field"] == "product_id", r.text
    body = json.dumps({"product_id": "strict-1", "measurements": stage_inputs(1)})
    for ctype in ("text/plain", "application/x-www-form-urlencoded", None):
        r = _send(service, "/stages/1/measurements", body, ctype)
        assert r.status_code == 415 and r.json()["error"] == "unsupported_media_type", (ctype, r.text)
    for k in (" 1", "01", "+1", "1.0", "%201"):
        r = _send(service, f"/stages/{k}/measurements", body)
        assert r.status_code in (404, 422), (k, r.status_code, r.text)
    assert _product(service, "strict-1").status_code == 404  # nothing stored
    assert _product(service, "strict-2").status_code == 404
    r = _send(service, "/stages/1/measurements", body, "application/json; charset=utf-8")
    assert r.status_code == 200, r.text


def test_client_disconnects_and_slow_clients(spawn):
    svc = spawn(KOOPLINE_HTTP_HEADER_TIMEOUT_S="1", KOOPLINE_HTTP_BODY_TIMEOUT_S="1")
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    body = json.dumps({"product_id": "gone-1", "measurements": stage_inputs(1)}).encode()
    head = (f"POST /stages/1/measurements HTTP/1.1\r\nHost: x\r\n"
            f"Authorization: Bearer {API_TOKEN}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    # a client that goes away mid-body is not a server error
    with _raw_socket(svc) as s:
        s.sendall(head + body[:10])
        time.sleep(0.2)
    time.sleep(0.5)
    # slowloris: partial head, then a partial body; each connection is closed by the server
    for partial in (b"POST /stages/1/measurements HTTP/1.1\r\nHost: x\r\n", head + body[:10],
                    b""):
        with _raw_socket(svc) as s:
            s.sendall(partial)
            t0 = time.monotonic()
            s.settimeout(10)
            try:
                got = s.recv(1024)
            except ConnectionResetError:
                got = b""
            assert got == b"", got
            assert time.monotonic() - t0 < 5.0
    time.sleep(0.3)
    route = "/stages/{k}/measurements"
    assert metric(svc, "koopline_http_request_duration_seconds_count", route=route,
                   status="500") == 0
    assert metric(svc, "koopline_http_request_duration_seconds_count", route=route,
                   status="499") == 1
    assert metric(svc, "koopline_http_request_duration_seconds_count", route=route,
                   status="408") == 1
    assert not [r for r in svc.log_records() if r.get("level") == "ERROR"]
    assert _product(svc, "gone-1").status_code == 404


def test_the_openapi_document_says_what_the_server_does(service):
    doc = httpx.get(f"{service.url}/openapi.json", timeout=10).json()
    metrics = doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert list(metrics) == ["text/plain"]
    assert httpx.get(f"{service.url}/metrics", timeout=10).headers["content-type"].startswith(
        "text/plain")
    req = doc["paths"]["/stages/{k}/measurements"]["post"]["requestBody"]["content"][
        "application/json"]["schema"]
    dn = req["properties"]["downstream_nominal"]
    objects = [a for a in dn.get("anyOf", [dn]) if a.get("type") == "object"]
    assert objects and all(a["propertyNames"] == {"pattern": "^[0-9]+$"} for a in objects)
    post_responses = doc["paths"]["/stages/{k}/measurements"]["post"]["responses"]
    assert {"415", "503"} <= set(post_responses)
    assert "Retry-After" in post_responses["503"]["headers"]
    r = post(service, 1, {"product_id": "oa-1", "measurements": stage_inputs(1),
                          "downstream_nominal": {"x2": {"b2": 50.0}}})
    assert r.status_code == 422, r.text


def test_concurrent_refusals_leave_the_service_serving(spawn):
    """After a burst that was partly refused, every later post is served normally."""
    svc = spawn(KOOPLINE_MAX_IN_FLIGHT="2", KOOPLINE_OFFLOAD="always")
    svc.wait_ready(300)  # a first start in a session compiles the solver (slow on a shared host)
    stop = threading.Event()
    codes: list[int] = []

    def hammer(j: int) -> None:
        i = 0
        while not stop.is_set():
            codes.append(post(svc, 1, {"product_id": f"ham-{j}-{i}",
                                       "measurements": stage_inputs(1)}).status_code)
            i += 1

    threads = [threading.Thread(target=hammer, args=(j,)) for j in range(8)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    stop.set()
    for t in threads:
        t.join(30)
    assert set(codes) == {200, 503}, set(codes)  # some refused, none failed otherwise
    pid = f"after-{uuid.uuid4().hex[:6]}"
    for k in (1, 2, 3):
        r = post(svc, k, {"product_id": pid, "measurements": stage_inputs(k)})
        assert r.status_code == 200, r.text
    assert metric(svc, "koopline_posts_in_flight") == 0


# --------------------------------------------------------------------------------------
# several serve processes behind one port
# --------------------------------------------------------------------------------------

def test_two_serve_processes_share_one_port_and_the_products(spawn, redis_server):
    env = {"KOOPLINE_STATE_BACKEND": "redis", "KOOPLINE_REDIS_URL": redis_server.url,
           "KOOPLINE_REUSE_PORT": "true", "KOOPLINE_ACCESS_LOG": "true"}
    a = spawn(**env)
    a.wait_ready(300)
    b = spawn(**env, KOOPLINE_HTTP_PORT=str(a.http_port), KOOPLINE_GRPC_PORT=str(a.grpc_port))
    until(lambda: any(r.get("msg") == "ready" for r in b.log_records()), timeout=300)
    for i in range(40):  # a fresh connection each: the kernel spreads them over both
        pid = f"shared-{i}"
        for k in (1, 2):
            with httpx.Client() as c:
                r = c.post(f"{a.url}/stages/{k}/measurements", headers=AUTH, timeout=10,
                           json={"product_id": pid, "measurements": stage_inputs(k)})
            assert r.status_code == 200, r.text

    def posts(svc) -> int:
        return sum(1 for r in svc.log_records()
                   if r.get("msg") == "request" and r.get("route") == "/stages/{k}/measurements")

    # the access log is written by a queue listener thread: the last line may trail the answer
    until(lambda: posts(a) + posts(b) >= 80, timeout=10)
    assert posts(a) > 0 and posts(b) > 0, (posts(a), posts(b))
    assert posts(a) + posts(b) == 80
