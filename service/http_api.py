"""The HTTP API (FastAPI): one router per resource, errors as :class:`ErrorBody`.

``create_app(runtime)`` builds the app over a :class:`~service.runtime.ServiceRuntime`;
the app's lifespan starts loading the model in the background (``/healthz`` answers at
once, ``/readyz`` turns 200 when the model is warm) and marks the runtime not ready on
shutdown.  Handlers that do numeric or blocking work are plain ``def`` (FastAPI runs them
in its worker threads, off the event loop).
"""

from __future__ import annotations

import logging
import time
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Header, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from koopline.service.admission import parse_deadline_header
from koopline.service.contracts import (
    ID_PATTERN,
    ActivationResponse,
    ErrorBody,
    LineResponse,
    MeasurementRequest,
    MeasurementResponse,
    ModelsResponse,
    OperatingPointRequest,
    OperatingPointResponse,
    ProductRecord,
    QualityPostRequest,
    QualityPostResponse,
    ReadinessResponse,
    SchemaResponse,
)
from koopline.service.errors import ServiceError, check_bearer, pydantic_error
from koopline.service.http_front import (
    ARRIVAL,
    DEADLINE_PATTERN,
    TIMED_OUT,
    BodyTooLarge,
    StagePostFront,
    check_json_content_type,
    error_headers,
    internal_error_body,
    late_refusal,
    observe_request,
    refusal_response,
    reject_body_too_large,
    run_stage_post,
)
from koopline.service.logs import new_request_id, request_id_var
from koopline.service.metrics import CONTENT_TYPE
from koopline.service.runtime import ServiceRuntime
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = ["create_app", "create_asgi", "http_protocol"]

log = logging.getLogger("koopline.service")

_ERRORS = {s: {"model": ErrorBody} for s in (401, 403, 404, 409, 413, 422, 503)}
_RETRY_AFTER = {"Retry-After": {"description": "seconds to wait before retrying (a post "
                                "refused by admission control)", "schema": {"type": "integer"}}}
_POST_ERRORS = {**_ERRORS, 415: {"model": ErrorBody},
                503: {"model": ErrorBody, "headers": _RETRY_AFTER}}

def http_protocol(header_timeout_s: float, body_timeout_s: float) -> type[HttpToolsProtocol]:
    """uvicorn's httptools protocol with read timeouts and an arrival time stamp.

    A connection that has not sent a complete request head within `header_timeout_s` of
    opening (or of the first byte of a request) is closed, and so is one whose body is not
    complete within `body_timeout_s` of its head (a slowloris connection costs a socket for
    seconds, not forever; uvicorn's own keep-alive timeout covers only idle connections).
    Each request's scope carries :data:`ARRIVAL`, when the loop read its first byte: the
    admission check counts a post's wait from there."""

    class KooplineHttpProtocol(HttpToolsProtocol):
        def connection_made(self, transport) -> None:  # type: ignore[override]
            self._read_timer = None
            super().connection_made(transport)
            self._arm(header_timeout_s, head=True)

        def _arm(self, seconds: float, *, head: bool) -> None:
            self._disarm()
            self._read_timer = self.loop.call_later(seconds, self._read_timeout, head)

        def _disarm(self) -> None:
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def _read_timeout(self, head: bool) -> None:
            self._read_timer = None
            if self.transport.is_closing():
                return
            if not head and self.cycle is not None:
                self.cycle.scope[TIMED_OUT] = True
            log.info("closing a connection: %s not complete within %g s",
                     "request head" if head else "request body",
                     header_timeout_s if head else body_timeout_s)
            self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self.scope[ARRIVAL] = time.perf_counter()  # type: ignore[typeddict-unknown-key]
            if self._read_timer is None:
                self._arm(header_timeout_s, head=True)

        def on_headers_complete(self) -> None:
            super().on_headers_complete()
            self._arm(body_timeout_s, head=False)

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._disarm()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

    return KooplineHttpProtocol


def _error_response(status: int, body: ErrorBody, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status, headers=headers)


# --------------------------------------------------------------------------------------
# ASGI middleware: request id, size limit, timing, access log
# --------------------------------------------------------------------------------------

class _RequestContext:
    """Pure ASGI middleware (no per-request task switch, unlike BaseHTTPMiddleware)."""

    def __init__(self, app, runtime: ServiceRuntime) -> None:
        self.app = app
        self.runtime = runtime
        self.limit = runtime.settings.max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        offered = None
        length = None
        for k, v in scope["headers"]:
            if k == b"x-request-id":
                offered = v.decode("latin-1")
            elif k == b"content-length":
                length = v
        if scope["method"] == "POST" and scope["path"].endswith("/measurements"):
            refused = late_refusal(self.runtime, scope)
            if refused is not None:  # before FastAPI: a refusal must cost far less than a post
                await refusal_response(self.runtime, send, refused, t0)
                return
        rid = new_request_id(offered)
        token = request_id_var.set(rid)
        status_holder = [500]
        rid_header = (b"x-request-id", rid.encode())

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                status_holder[0] = message["status"]
                message["headers"] = [*message.get("headers", []), rid_header]
            await send(message)

        try:
            too_big = False
            if length is not None:
                try:
                    too_big = int(length) > self.limit
                except ValueError:
                    too_big = True
            if too_big:
                await reject_body_too_large(send_with_id, self.limit)
                return
            received = 0

            async def limited_receive():
                nonlocal received
                message = await receive()
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > self.limit:
                        raise BodyTooLarge
                return message

            try:
                await self.app(scope, limited_receive, send_with_id)
            except BodyTooLarge:
                await reject_body_too_large(send_with_id, self.limit)
            except ClientDisconnect:  # the client went away mid-body (or was too slow):
                # nothing to answer; 499 (nginx's "client closed request") or 408 in metrics
                status_holder[0] = 408 if scope.get(TIMED_OUT) else 499
        finally:
            route = getattr(scope.get("route"), "path", "other")
            observe_request(self.runtime, scope, route, status_holder[0], t0)
            request_id_var.reset(token)


# --------------------------------------------------------------------------------------
# dependencies
# --------------------------------------------------------------------------------------

async def _runtime(request: Request) -> ServiceRuntime:
    return request.app.state.runtime


Runtime = Annotated[ServiceRuntime, Depends(_runtime)]


async def require_api_token(rt: Runtime, authorization: Annotated[str | None, Header()] = None) -> None:
    if rt.settings.auth == "off":
        return
    check_bearer(authorization, rt.api_tokens, field="Authorization")


async def require_admin_token(rt: Runtime,
                        authorization: Annotated[str | None, Header()] = None) -> None:
    if rt.settings.auth == "off":
        return
    admin = rt.settings.admin_token
    check_bearer(authorization, [admin.get_secret_value()] if admin else [],
                 field="Authorization", what="this operation needs the admin token")


ApiToken = Depends(require_api_token)
AdminToken = Depends(require_admin_token)
StageNo = Annotated[int, Path(description="1-based stage number", ge=-(2**31), le=2**31)]


# --------------------------------------------------------------------------------------
# routers
# --------------------------------------------------------------------------------------

measurements = APIRouter(tags=["measurements"], dependencies=[ApiToken])



def _downstream_keys_are_integers(schema: dict) -> dict:
    """The request schema with ``downstream_nominal``'s keys declared as they are parsed:
    plain stage numbers (pydantic writes any string for a dict[int, ...])."""
    prop = schema["properties"]["downstream_nominal"]
    for alt in prop.get("anyOf", [prop]):
        if alt.get("type") == "object":
            alt["propertyNames"] = {"pattern": r"^[0-9]+$"}
    return schema


_REQUEST_SCHEMA = _downstream_keys_are_integers(MeasurementRequest.model_json_schema())


@measurements.post(
    "/stages/{k}/measurements", operation_id="post_stage_measurements",
    response_model=MeasurementResponse, responses=_POST_ERRORS,
    openapi_extra={"requestBody": {"required": True, "content": {
        "application/json": {"schema": _REQUEST_SCHEMA}}}},
    summary="Post a product's stage-k measurements; get the downstream commands")
async def post_stage_measurements(
    k: StageNo, request: Request, rt: Runtime,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key")] = None,
    x_deadline_ms: Annotated[str | None, Header(
        alias="X-Deadline-Ms", pattern=DEADLINE_PATTERN,
        description="milliseconds from the request's arrival by which the answer is still "
        "of use (default: KOOPLINE_DEFAULT_DEADLINE_MS, else the latency budget); a post "
        "that cannot start in time is refused at once (503)")] = None,
    request_timeout: Annotated[str | None, Header(
        alias="Request-Timeout", pattern=DEADLINE_PATTERN,
        description="the same in seconds (the smaller of both applies)")] = None,
) -> Response:
    if request.path_params.get("k") != str(k):  # " 1", "01", "+1" are not stage numbers
        raise ServiceError(404, "unknown_stage", f"stage {request.path_params.get('k')!r} "
                           "is not a stage number (a plain integer)", field="k")
    check_json_content_type(request.headers.get("content-type"))
    body, replayed = await run_stage_post(
        rt, k, arrival=request.scope.get(ARRIVAL) or time.perf_counter(),
        deadline_s=parse_deadline_header(x_deadline_ms, request_timeout),
        idempotency_key=idempotency_key, read_body=request.body)
    headers = {"Idempotent-Replayed": "true"} if replayed else None
    return Response(body, media_type="application/json", headers=headers)


products = APIRouter(tags=["products"], dependencies=[ApiToken])


@products.get("/products/{product_id}", operation_id="get_product", response_model=ProductRecord,
              responses=_ERRORS, summary="A product's state and the commands issued")
def get_product(
    rt: Runtime,
    product_id: Annotated[str, Path(pattern=ID_PATTERN)],
    line_id: Annotated[str, Query(pattern=ID_PATTERN)] = "default",
) -> ProductRecord:
    state = rt.engine.product(line_id, product_id)
    n = rt.slot.current.schema.n_stages if rt.slot.current else len(state.stages)
    return ProductRecord(product_id=state.product_id, line_id=state.line_id,
                         last_stage=state.last_stage, n_stages=n,
                         complete=state.last_stage >= n, model_version=state.model_version,
                         stages=state.stages)


async def _strict_body(request: Request, model):
    """The body parsed by pydantic's JSON parser in one pass (NaN/Infinity refused naming
    the field), as the stage post does."""
    try:
        return model.model_validate_json(await request.body())
    except ValidationError as e:
        raise ServiceError(422, **pydantic_error(e.errors(), where="body")) from None


@products.post(
    "/products/{product_id}/stages/{k}/quality", operation_id="post_product_quality",
    response_model=QualityPostResponse, responses=_ERRORS,
    openapi_extra={"requestBody": {"required": True, "content": {
        "application/json": {"schema": QualityPostRequest.model_json_schema()}}}},
    summary="Qualities of a recorded stage measured later (a downstream sensor): fed back")
async def post_product_quality(
    rt: Runtime, request: Request, k: StageNo,
    product_id: Annotated[str, Path(pattern=ID_PATTERN)],
) -> QualityPostResponse:
    body = await _strict_body(request, QualityPostRequest)
    return await run_in_threadpool(rt.engine.post_quality, product_id, k, body)


lines = APIRouter(tags=["lines"])
LineId = Annotated[str, Path(pattern=ID_PATTERN, description="the line instance")]


@lines.get("/lines/{line_id}", operation_id="get_line", response_model=LineResponse,
           responses=_ERRORS, dependencies=[ApiToken],
           summary="The line's operating point, envelope, feedback and drift state")
def get_line(rt: Runtime, line_id: LineId) -> LineResponse:
    rt.engine.require_line(line_id)
    return rt.line_control.report(line_id, rt.slot.require())


@lines.get("/lines/{line_id}/operating-point", operation_id="get_operating_point",
           response_model=OperatingPointResponse, responses=_ERRORS, dependencies=[ApiToken],
           summary="The line's operating point (recipe) and where each value comes from")
def get_operating_point(rt: Runtime, line_id: LineId) -> OperatingPointResponse:
    rt.engine.require_line(line_id)
    return rt.line_control.resolved(line_id, rt.slot.require()).response(line_id)


@lines.put("/lines/{line_id}/operating-point", operation_id="put_operating_point",
           response_model=OperatingPointResponse, responses=_ERRORS, dependencies=[AdminToken],
           openapi_extra={"requestBody": {"required": True, "content": {
               "application/json": {"schema": OperatingPointRequest.model_json_schema()}}}},
           summary="Register the line's operating point: a new version, audit-logged (admin)")
async def put_operating_point(rt: Runtime, request: Request, line_id: LineId
                              ) -> OperatingPointResponse:
    body = await _strict_body(request, OperatingPointRequest)
    rt.engine.require_line(line_id)
    return await run_in_threadpool(rt.line_control.register, line_id, body, rt.slot.require())


models = APIRouter(tags=["models"])


@models.get("/schema", operation_id="get_schema", response_model=SchemaResponse,
            responses=_ERRORS, dependencies=[ApiToken],
            summary="The served stage schema and nominal operating point")
def get_schema(rt: Runtime) -> Response:
    m = rt.slot.require()
    return Response(rt.schema_body(m), media_type="application/json")


@models.get("/models", operation_id="list_models", response_model=ModelsResponse,
            responses=_ERRORS, dependencies=[ApiToken], summary="Bundles in the registry")
def list_models(rt: Runtime) -> ModelsResponse:
    return rt.models()


@models.post("/models/{version}/activate", operation_id="activate_model",
             response_model=ActivationResponse, responses=_ERRORS, dependencies=[AdminToken],
             summary="Load, warm and switch to a bundle version (admin)")
def activate_model(rt: Runtime, version: Annotated[str, Path(max_length=100)]
                   ) -> ActivationResponse:
    return rt.activate(version)


ops = APIRouter(tags=["operations"])


@ops.get("/healthz", operation_id="healthz", summary="Liveness: the process answers")
async def healthz() -> dict:
    return {"status": "ok"}


@ops.get("/readyz", operation_id="readyz", response_model=ReadinessResponse,
         responses={503: {"model": ReadinessResponse}},
         summary="Readiness: a model is loaded and its solver warm")
def readyz(rt: Runtime) -> JSONResponse:
    r = rt.readiness()
    return JSONResponse(r.model_dump(exclude_none=True), status_code=200 if r.ready else 503)


@ops.get("/metrics", operation_id="metrics", summary="Prometheus metrics",
         response_class=Response, responses={200: {"content": {
             "text/plain": {"schema": {"type": "string"}}},
             "description": "Prometheus text exposition format"}})
def metrics(rt: Runtime) -> Response:
    return Response(rt.metrics.exposition(), media_type=CONTENT_TYPE)


# --------------------------------------------------------------------------------------
# the app
# --------------------------------------------------------------------------------------

def _validation_body(exc: RequestValidationError) -> ErrorBody:
    errors = list(exc.errors())
    loc = list(errors[0].get("loc", ()))
    where = "body"
    if loc and loc[0] in ("body", "path", "query", "header"):
        where = str(loc[0])
        errors[0] = {**errors[0], "loc": tuple(loc[1:])}
    kw = pydantic_error(errors, where=where)
    return ErrorBody(error=kw["code"], message=kw["message"], field=kw["field"])


def create_app(runtime: ServiceRuntime) -> FastAPI:
    """The FastAPI app over `runtime` (the lifespan starts the model load)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime.start()
        try:
            yield
        finally:
            runtime.begin_drain()

    app = FastAPI(
        title="koopline control service",
        version="1",
        description="Feed-forward quality control for multistage lines: post a product's "
        "stage measurements, get set-point adjustments for its downstream stages.",
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    for r in (measurements, products, lines, models, ops):
        app.include_router(r)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return _error_response(exc.status, exc.body, error_headers(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        return _error_response(422, _validation_body(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _error_response(exc.status_code, ErrorBody(error=code, message=str(exc.detail)),
                               getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        log.error("unhandled error on %s %s", request.method, request.url.path,
                  exc_info=(type(exc), exc, exc.__traceback__))
        return _error_response(500, internal_error_body())

    app.add_middleware(_RequestContext, runtime=runtime)
    return app


def create_asgi(runtime: ServiceRuntime):
    """What uvicorn serves: :func:`create_app`'s app, behind the stage post's front
    (:mod:`service.http_front`) unless ``KOOPLINE_HTTP_FRONT`` is off."""
    app = create_app(runtime)
    return StagePostFront(app, runtime) if runtime.settings.http_front else app
