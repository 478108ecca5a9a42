"""The stage post's HTTP path, shared by its FastAPI route and by the ASGI front that serves it.

The stage post is the service's hot path, and on it FastAPI's own layers cost more CPU than
the post itself.  Measured on a 2-core AMD EPYC host at 300 req/s (the shipped R2R bundle,
in-process store): the serve process spent ≈ 1.4 ms of CPU per post, of which the engine's
post (validation, plan, solve, store) was about a third; the rest went to the error and
telemetry middlewares, route matching, dependency solving and the response object.  Past
≈ 620 req/s the one interpreter thread was busy and posts queued.

So :class:`StagePostFront` sits in front of the FastAPI app and answers
``POST /stages/{k}/measurements`` itself whenever the request is well-formed at its head (a
plain stage number, accepted bearer token, JSON content type, well-formed deadline headers,
a declared length within the limit); everything else, and every other route, goes to FastAPI
unchanged, which gives the canonical error answers.  Both paths run :func:`run_stage_post`
(the route's body) and the same checks, so they answer the same bytes, headers and metrics
(the tests post to both and compare).  The route stays declared in FastAPI: the OpenAPI
document describes this path too.
"""

from __future__ import annotations

import functools
import json
import logging
import re
import time
from collections.abc import Awaitable, Callable

from koopline.service.admission import Refused, parse_deadline_header
from koopline.service.contracts import ErrorBody, MeasurementRequest
from koopline.service.errors import ServiceError, check_bearer, pydantic_error
from koopline.service.logs import new_request_id, request_id_var
from koopline.service.runtime import ServiceRuntime
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

__all__ = ["ARRIVAL", "ROUTE", "TIMED_OUT", "BodyTooLarge", "StagePostFront", "check_json_content_type",
           "error_headers", "internal_error_body", "late_refusal", "observe_request",
           "refusal_response", "reject_body_too_large", "run_stage_post"]

log = logging.getLogger("koopline.service")
access_log = logging.getLogger("koopline.access")

#: scope keys set by the HTTP protocol (:func:`~service.http_api.http_protocol`)
ARRIVAL = "koopline.arrival"  # time.perf_counter() when the loop read the request's first byte
TIMED_OUT = "koopline.timed_out"  # the server closed the connection: the body was too slow
#: the stage post's route, as metrics label it
ROUTE = "/stages/{k}/measurements"
#: the header patterns the route declares (X-Deadline-Ms, Request-Timeout)
DEADLINE_PATTERN = r"^[0-9]{1,9}(\.[0-9]{1,6})?$"

_PATH = re.compile(r"^/stages/([^/]*)/measurements$")
_PLAIN_STAGE = re.compile(r"^[1-9][0-9]{0,9}$")
_DEADLINE = re.compile(DEADLINE_PATTERN)
_HEADERS = {b"authorization", b"content-type", b"content-length", b"idempotency-key",
            b"x-deadline-ms", b"request-timeout", b"x-request-id", b"transfer-encoding"}


# --------------------------------------------------------------------------------------
# the checks and the post (one implementation for both paths)
# --------------------------------------------------------------------------------------

class _Pairs(list):
    """A JSON object as its (key, value) pairs, duplicates kept (json.loads' pairs hook)."""


def _duplicate_key(node, path: str = "") -> str | None:
    """The dotted path of the first key that occurs twice in one JSON object, if any."""
    if isinstance(node, _Pairs):
        seen = set()
        for key, value in node:
            where = f"{path}.{key}" if path else key
            if key in seen:
                return where
            seen.add(key)
            found = _duplicate_key(value, where)
            if found:
                return found
    elif isinstance(node, list):
        for i, value in enumerate(node):
            found = _duplicate_key(value, f"{path}.{i}" if path else str(i))
            if found:
                return found
    return None


_KEY = re.compile(rb'"\s*:')


def _n_keys(body: MeasurementRequest) -> int:
    """How many object keys the JSON of `body` had, if none was repeated."""
    n = len(body.model_fields_set) + len(body.measurements) + len(body.quality or ())
    for values in (body.downstream_nominal or {}).values():
        n += 1 + len(values)
    return n


def check_unique_keys(raw: bytes, body: MeasurementRequest) -> None:
    """422 ``duplicate_key`` for a body with a name twice in one object (JSON parsers
    disagree on which one wins, and an out-of-range first value must not pass unseen).

    Every key of a JSON text ends with a quote, maybe white space, and a colon; a string
    value can add such a match but never hide one, so when the matches are no more than the
    parsed body's keys no key was repeated, and the body is parsed again only otherwise."""
    if len(_KEY.findall(raw)) <= _n_keys(body):
        return
    try:
        tree = json.loads(raw, object_pairs_hook=_Pairs)
    except ValueError:  # not JSON: pydantic's parser says where
        return
    where = _duplicate_key(tree)
    if where is not None:
        raise ServiceError(422, "duplicate_key",
                           f"{where}: this key occurs twice in the JSON body", field=where)


def check_json_content_type(ctype: str | None) -> None:
    """415 ``unsupported_media_type`` unless the media type is application/json."""
    media = (ctype or "").split(";", 1)[0].strip().lower()
    if media != "application/json":
        raise ServiceError(415, "unsupported_media_type",
                           f"Content-Type must be application/json, not {ctype or 'missing'!r}",
                           field="Content-Type")


async def run_stage_post(rt: ServiceRuntime, k: int, *, arrival: float,
                         deadline_s: float | None, idempotency_key: str | None,
                         read_body: Callable[[], Awaitable[bytes]]) -> tuple[bytes, bool]:
    """The stage post behind both HTTP paths: admission, body parse and validation, the
    engine's post; returns (the answer's JSON, replayed).  Raises :class:`ServiceError`."""
    gate = rt.admission
    gate.enter("http", arrival, deadline_s)
    try:
        # the body is parsed and validated in one pass by pydantic's JSON parser, which also
        # reads the non-standard NaN/Infinity tokens so that they are refused naming the field
        raw = await read_body()
        try:
            body = MeasurementRequest.model_validate_json(raw)
        except ValidationError as e:
            raise ServiceError(422, **pydantic_error(e.errors(), where="body")) from None
        check_unique_keys(raw, body)
        run = functools.partial(gate.run, "http", arrival, deadline_s, functools.partial(
            rt.engine.post, k, body, idempotency_key=idempotency_key, api="http"))
        if rt.offload:  # the store does blocking network I/O: keep it off the event loop
            out = await run_in_threadpool(run)
        else:  # in-process store: the sub-millisecond CPU work is cheaper than a thread hop
            turns = rt.turns
            await turns.acquire()
            try:
                out = run()
            finally:
                turns.release()
    finally:
        gate.leave()
    return out.body.encode(), out.replayed


def error_headers(exc: ServiceError) -> dict[str, str] | None:
    """The headers of an error answer: WWW-Authenticate on 401, Retry-After on a refusal."""
    if isinstance(exc, Refused):
        return {"Retry-After": str(exc.retry_after_s)}
    return {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None


def internal_error_body() -> ErrorBody:
    return ErrorBody(error="internal_error", message="internal error (logged with this "
                     "request's id); nothing was stored")


# --------------------------------------------------------------------------------------
# ASGI pieces shared with the FastAPI side's middleware
# --------------------------------------------------------------------------------------

def late_refusal(rt: ServiceRuntime, scope) -> Refused | None:
    """The refusal of a post that can no longer start in time, if it cannot (its deadline
    header is read here; a malformed one is left to the route's 422)."""
    arrival = scope.get(ARRIVAL)
    if arrival is None:
        return None
    x_ms = timeout = None
    for k, v in scope["headers"]:
        if k == b"x-deadline-ms":
            x_ms = v.decode("latin-1")
        elif k == b"request-timeout":
            timeout = v.decode("latin-1")
    try:
        deadline = parse_deadline_header(x_ms, timeout)
    except ServiceError:
        return None
    try:
        rt.admission.check_start("http", arrival, deadline, observe=False)
    except Refused as e:
        return e
    return None


async def send_json(send, status: int, body: bytes,
                    headers: dict[str, str] | None = None, *extra: tuple[bytes, bytes]) -> None:
    """One complete JSON answer on an ASGI `send`."""
    raw = [(b"content-length", str(len(body)).encode()), (b"content-type", b"application/json")]
    raw += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": [*raw, *extra]})
    await send({"type": "http.response.body", "body": body})


async def refusal_response(rt: ServiceRuntime, send, e: Refused, t0: float) -> None:
    """503 for a post refused before it was read (a refusal must cost far less than a post)."""
    await send_json(send, 503, e.body.model_dump_json(exclude_none=True).encode(),
                    error_headers(e))
    m = rt.metrics
    m.child(m.http_duration, ROUTE, "POST", "503").observe(time.perf_counter() - t0)


def observe_request(rt: ServiceRuntime, scope, route: str, status: int, t0: float) -> None:
    """A finished request's metrics (duration, residence) and access-log line."""
    now = time.perf_counter()
    dt = now - t0
    m = rt.metrics
    m.child(m.http_duration, route, scope["method"], str(status)).observe(dt)
    arrival = scope.get(ARRIVAL)
    if arrival is not None:
        m.child(m.http_residence, route).observe(now - arrival)
    if rt.settings.access_log:
        access_log.info("request", extra={
            "method": scope["method"], "route": route, "path": scope["path"],
            "status": status, "duration_ms": round(dt * 1e3, 3)})


class _Disconnected(Exception):
    pass


class BodyTooLarge(Exception):
    """The body grew past the limit while it was read."""


async def reject_body_too_large(send, limit: int, *extra: tuple[bytes, bytes]) -> None:
    """413 ``body_too_large``, closing the connection."""
    await send_json(send, 413, ErrorBody(
        error="body_too_large", message=f"request body exceeds {limit} bytes"
    ).model_dump_json(exclude_none=True).encode(), {"Connection": "close"}, *extra)


# --------------------------------------------------------------------------------------
# the front
# --------------------------------------------------------------------------------------

class StagePostFront:
    """ASGI app: well-formed stage posts served here, everything else by `app` (FastAPI)."""

    def __init__(self, app, runtime: ServiceRuntime) -> None:
        self.app = app
        self.runtime = runtime
        self.limit = runtime.settings.max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "POST":
            m = _PATH.match(scope["path"])
            if m is not None:
                head = self._head(m.group(1), scope)
                if head is not None:
                    return await self._serve(scope, receive, send, *head)
        return await self.app(scope, receive, send)

    def _head(self, k_raw: str, scope) -> tuple[int, dict[bytes, str]] | None:
        """(k, the headers this path reads) when the request head is one this path serves;
        None sends it to FastAPI (anything it would refuse, and anything unusual)."""
        if not _PLAIN_STAGE.match(k_raw) or int(k_raw) > 2**31:
            return None
        headers: dict[bytes, str] = {}
        for name, value in scope["headers"]:
            if name in _HEADERS:
                if name in headers:  # a header twice: FastAPI's reading of it applies
                    return None
                headers[name] = value.decode("latin-1")
        if b"transfer-encoding" in headers:
            return None
        length = headers.get(b"content-length")
        if length is None or not length.isdigit() or int(length) > self.limit:
            return None
        for name in (b"x-deadline-ms", b"request-timeout"):
            if name in headers and not _DEADLINE.match(headers[name]):
                return None
        try:
            check_json_content_type(headers.get(b"content-type"))
            rt = self.runtime
            if rt.settings.auth != "off":
                check_bearer(headers.get(b"authorization"), rt.api_tokens, field="Authorization")
        except ServiceError:
            return None
        return int(k_raw), headers

    async def _serve(self, scope, receive, send, k: int, headers: dict[bytes, str]) -> None:
        rt = self.runtime
        t0 = time.perf_counter()
        refused = late_refusal(rt, scope)
        if refused is not None:
            await refusal_response(rt, send, refused, t0)
            return
        rid = new_request_id(headers.get(b"x-request-id"))
        token = request_id_var.set(rid)
        rid_header = (b"x-request-id", rid.encode())
        status = 500
        limit = self.limit
        started = False

        async def send_once(message) -> None:
            nonlocal started
            started = True
            await send(message)

        async def read_body() -> bytes:
            chunks, n = [], 0
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    raise _Disconnected
                chunk = message.get("body", b"")
                n += len(chunk)
                if n > limit:
                    raise BodyTooLarge
                chunks.append(chunk)
                if not message.get("more_body", False):
                    return b"".join(chunks)

        try:
            deadline_s = parse_deadline_header(headers.get(b"x-deadline-ms"),
                                               headers.get(b"request-timeout"))
            body, replayed = await run_stage_post(
                rt, k, arrival=scope.get(ARRIVAL) or t0, deadline_s=deadline_s,
                idempotency_key=headers.get(b"idempotency-key"), read_body=read_body)
            status = 200
            await send_json(send_once, 200, body, {"Idempotent-Replayed": "true"} if replayed else None,
                            rid_header)
        except ServiceError as e:
            status = e.status
            await send_json(send_once, status, e.body.model_dump_json(exclude_none=True).encode(),
                            error_headers(e), rid_header)
        except BodyTooLarge:
            status = 413
            await reject_body_too_large(send_once, limit, rid_header)
        except _Disconnected:  # the client went away mid-body (or was too slow): nothing to
            # answer; 499 (nginx's "client closed request") or 408 in metrics
            status = 408 if scope.get(TIMED_OUT) else 499
        except Exception as exc:  # noqa: BLE001 - answered 500 and logged, as FastAPI's handler
            log.error("unhandled error on POST %s", scope["path"],
                      exc_info=(type(exc), exc, exc.__traceback__))
            if started:  # the answer was begun: nothing to add (uvicorn closes the connection)
                raise
            await send_json(send_once, 500, internal_error_body().model_dump_json(
                exclude_none=True).encode(), None, rid_header)
        finally:
            observe_request(rt, scope, ROUTE, status, t0)
            request_id_var.reset(token)
