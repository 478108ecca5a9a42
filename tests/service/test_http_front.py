"""The stage post's ASGI front (service/http_front.py): it answers exactly what FastAPI's
route answers, and hands FastAPI every request it does not serve itself."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
from koopline.service.http_api import create_app
from koopline.service.http_front import StagePostFront
from servicekit import API_TOKEN, AUTH, in_process_runtime, stage_inputs

TIMING = ("timestamp",)


def _scrub(node):
    """The answer without what differs between two runs of the same post (timings)."""
    if isinstance(node, dict):
        return {k: _scrub(v) for k, v in node.items() if k not in TIMING and not k.endswith("_ms")}
    if isinstance(node, list):
        return [_scrub(v) for v in node]
    return node


def _requests() -> list[tuple[str, str, dict, bytes]]:
    """(label, path, headers, body): good posts, a replay, and every kind of bad one."""
    ok = {**AUTH, "Content-Type": "application/json"}

    def body(pid: str, k: int, **extra) -> bytes:
        return json.dumps({"product_id": pid, "measurements": stage_inputs(k, 0.2), **extra}).encode()

    return [
        ("stage 1", "/stages/1/measurements", {**ok, "Idempotency-Key": "a-1"}, body("a", 1)),
        ("stage 2", "/stages/2/measurements", {**ok, "Idempotency-Key": "a-2"}, body("a", 2)),
        ("replay", "/stages/2/measurements", {**ok, "Idempotency-Key": "a-2"}, body("a", 2)),
        ("key reused", "/stages/2/measurements", {**ok, "Idempotency-Key": "a-2"}, body("b", 2)),
        ("out of order", "/stages/2/measurements", ok, body("c", 2)),
        ("unknown stage", "/stages/9/measurements", ok, body("d", 1)),
        ("stage 0", "/stages/0/measurements", ok, body("d", 1)),
        ("stage 01", "/stages/01/measurements", ok, body("d", 1)),
        ("stage x", "/stages/x/measurements", ok, body("d", 1)),
        ("no token", "/stages/1/measurements", {"Content-Type": "application/json"}, body("e", 1)),
        ("bad token", "/stages/1/measurements",
         {**ok, "Authorization": "Bearer not-a-token-0123456789"}, body("e", 1)),
        ("text body", "/stages/1/measurements", {**AUTH, "Content-Type": "text/plain"}, body("e", 1)),
        ("bad deadline", "/stages/1/measurements", {**ok, "X-Deadline-Ms": "soon"}, body("e", 1)),
        ("not json", "/stages/1/measurements", ok, b"{not json"),
        ("empty", "/stages/1/measurements", ok, b""),
        ("duplicate key", "/stages/1/measurements", ok,
         b'{"product_id": "f", "product_id": "g", "measurements": {}}'),
        ("NaN", "/stages/1/measurements", ok,
         body("h", 1).replace(b'"measurements": {', b'"measurements": {"zz": NaN, ', 1)),
        ("unknown field", "/stages/1/measurements", ok, body("i", 1, colour="red")),
        ("too large", "/stages/1/measurements", ok, b" " * 70_000 + body("j", 1)),
        ("with deadline", "/stages/1/measurements", {**ok, "X-Deadline-Ms": "5000"}, body("k", 1)),
    ]


def _metric_counts(text: str) -> dict[str, float]:
    """The stage post's request counts by status, from /metrics."""
    out = {}
    for line in text.splitlines():
        if line.startswith("koopline_http_request_duration_seconds_count") \
                and 'route="/stages/{k}/measurements"' in line:
            status = line.split('status="', 1)[1].split('"', 1)[0]
            out[status] = float(line.rsplit(" ", 1)[1])
    return out


def test_the_front_answers_what_fastapis_route_answers(spawn):
    """Two real serve processes, one with the front and one without, get the same requests:
    the same status, body (timings aside), headers and metrics."""
    front, plain = spawn(), spawn(KOOPLINE_HTTP_FRONT="false")
    front.wait_ready()
    plain.wait_ready()
    answers = {}
    for svc in (front, plain):
        got = []
        with httpx.Client(base_url=svc.url, timeout=10.0) as c:
            for label, path, headers, content in _requests():
                r = c.post(path, headers=headers, content=content)
                try:
                    doc = _scrub(r.json())
                except ValueError:
                    doc = r.text
                heads = {k: v for k, v in r.headers.items()
                         if k not in ("date", "x-request-id", "content-length")}
                got.append((label, r.status_code, doc, heads, "x-request-id" in r.headers))
            metrics = _metric_counts(c.get("/metrics").text)
        answers[svc] = (got, metrics)
    (a, ma), (b, mb) = answers[front], answers[plain]
    for x, y in zip(a, b, strict=True):
        assert x == y, f"{x[0]}: front {x[1:]} != FastAPI {y[1:]}"
    statuses = {x[0]: x[1] for x in a}
    assert statuses["stage 1"] == statuses["stage 2"] == statuses["replay"] == 200
    assert {statuses[k] for k in ("not json", "duplicate key", "NaN", "bad deadline")} == {422}
    assert statuses["text body"] == 415 and statuses["too large"] == 413
    assert dict(a[2][3]).get("idempotent-replayed") == "true"
    assert ma == mb and sum(ma.values()) >= 15


class _Recorder:
    """Stands in for the FastAPI app: records what reaches it."""

    def __init__(self) -> None:
        self.paths: list[str] = []

    async def __call__(self, scope, receive, send):
        self.paths.append(scope["path"])
        await send({"type": "http.response.start", "status": 599, "headers": []})
        await send({"type": "http.response.body", "body": b""})


@pytest.fixture(scope="module")
def runtime(toy_registry, solver_cache):
    with in_process_runtime(toy_registry, solver_cache, api_tokens=[API_TOKEN]) as rt:
        yield rt


def test_the_front_serves_well_formed_posts_and_hands_on_the_rest(runtime):
    app = _Recorder()
    front = StagePostFront(app, runtime)
    cases = {label: (path, headers, content) for label, path, headers, content in _requests()}

    async def run() -> dict[str, int]:
        out = {}
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=front),
                                     base_url="http://front") as c:
            for label, (path, headers, content) in cases.items():
                out[label] = (await c.post(path, headers=headers, content=content)).status_code
            out["GET"] = (await c.get("/readyz")).status_code
        return out

    status = asyncio.run(run())
    handed_on = {label for label, s in status.items() if s == 599}
    # what FastAPI must answer: a head the front does not serve, and every other route
    assert handed_on == {"stage 0", "stage 01", "stage x", "no token", "bad token", "text body",
                         "bad deadline", "too large", "GET"}, status
    # the rest the front answered itself, body errors included
    assert status["stage 1"] == status["replay"] == 200 and status["not json"] == 422
    assert status["duplicate key"] == 422 and status["out of order"] == 409
    assert len(app.paths) == len(handed_on)


def test_the_fastapi_app_alone_still_serves_the_route(runtime):
    """With the front off (``KOOPLINE_HTTP_FRONT=false``) the route is FastAPI's own."""
    path, headers, content = _requests()[0][1:]

    async def run() -> int:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=create_app(runtime)),
                                     base_url="http://plain") as c:
            return (await c.post(path, headers={**headers, "Idempotency-Key": "plain-1"},
                                 content=content.replace(b'"a"', b'"plain"'))).status_code

    assert asyncio.run(run()) == 200
