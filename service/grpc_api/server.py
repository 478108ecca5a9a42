"""The gRPC server: ``koopline.v1.QualityControl`` + ``grpc.health.v1`` + reflection.

A synchronous ``grpc.server`` with a thread pool, over the same
:class:`~service.runtime.ServiceRuntime` (and so the same engine, store and model) as the
HTTP API.  Health reports NOT_SERVING until the model is warm and again while draining.
"""

from __future__ import annotations

import logging
import time
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from pydantic import ValidationError

from service.contracts import MeasurementRequest, MeasurementResponse
from service.errors import ServiceError, check_bearer, pydantic_error
from service.grpc_api.codegen import stubs
from service.logs import new_request_id, request_id_var
from service.runtime import ServiceRuntime

__all__ = ["SERVICE_NAME", "build_server", "request_from_proto", "response_to_proto"]

log = logging.getLogger("koopline.service")

pb2, pb2_grpc = stubs()
SERVICE_NAME = pb2.DESCRIPTOR.services_by_name["QualityControl"].full_name

_STATUS = {
    401: grpc.StatusCode.UNAUTHENTICATED,
    403: grpc.StatusCode.PERMISSION_DENIED,
    404: grpc.StatusCode.NOT_FOUND,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    503: grpc.StatusCode.UNAVAILABLE,
}


def request_from_proto(msg) -> tuple[int, dict]:
    """The stage and the JSON-shaped body of a ``MeasurementRequest`` message."""
    body: dict = {"product_id": msg.product_id, "measurements": dict(msg.measurements)}
    if msg.line_id:
        body["line_id"] = msg.line_id
    if msg.quality:
        body["quality"] = dict(msg.quality)
    if msg.timestamp:
        body["timestamp"] = msg.timestamp
    if msg.downstream_nominal:
        body["downstream_nominal"] = {int(k): dict(v.values)
                                      for k, v in msg.downstream_nominal.items()}
    return int(msg.stage), body


def response_to_proto(r: MeasurementResponse):
    out = pb2.MeasurementResponse(
        product_id=r.product_id, line_id=r.line_id, stage=r.stage, model_version=r.model_version,
        timestamp=r.timestamp.isoformat(),
        solver=pb2.SolverReport(status=r.solver.status, iterations=r.solver.iterations,
                                solve_ms=r.solver.solve_ms),
        deadline_met=r.deadline_met, fallback=r.fallback)
    for j, cmds in r.commands.items():
        sc = out.commands[j]
        for name, c in cmds.items():
            sc.inputs[name].delta = c.delta
            sc.inputs[name].setpoint = c.setpoint
    for j, devs in r.predicted_deviation.items():
        sd = out.predicted_deviation[j]
        for q, d in devs.items():
            sd.qualities[q].without = d.without
            sd.qualities[q].with_commands = d.with_
    return out


class QualityControlServicer(pb2_grpc.QualityControlServicer):
    def __init__(self, runtime: ServiceRuntime) -> None:
        self.rt = runtime

    def _authorise(self, md: dict) -> None:
        if self.rt.settings.auth != "off":
            check_bearer(md.get("authorization"), self.rt.api_tokens, field="authorization")

    def PostMeasurements(self, request, context):  # noqa: N802 - gRPC method name
        t0 = time.perf_counter()
        md = {k: v for k, v in context.invocation_metadata() if isinstance(v, str)}
        token = request_id_var.set(new_request_id(md.get("x-request-id")))
        code = grpc.StatusCode.OK
        try:
            self._authorise(md)
            k, body = request_from_proto(request)
            try:
                req = MeasurementRequest.model_validate(body)
            except ValidationError as e:
                raise ServiceError(422, **pydantic_error(e.errors())) from None
            out = self.rt.engine.post(k, req, idempotency_key=md.get("idempotency-key"),
                                      api="grpc")
            if out.replayed:
                context.set_trailing_metadata((("idempotent-replayed", "true"),))
            return response_to_proto(out.response)
        except ServiceError as e:
            code = _STATUS.get(e.status, grpc.StatusCode.UNKNOWN)
            trailing = [("koopline-error", e.code)]
            if e.body.field:
                trailing.append(("koopline-field", e.body.field))
            if e.body.expected_stage is not None:
                trailing.append(("koopline-expected-stage", str(e.body.expected_stage)))
            context.set_trailing_metadata(tuple(trailing))
            context.abort(code, e.body.message)
        except Exception:
            if code is not grpc.StatusCode.OK:  # context.abort above raised: pass it on
                raise
            code = grpc.StatusCode.INTERNAL
            log.exception("unhandled error in PostMeasurements")
            context.abort(code, "internal error (logged with this call's request id); "
                          "nothing was stored")
        finally:
            dt = time.perf_counter() - t0
            self.rt.metrics.grpc_duration.labels("PostMeasurements", code.name).observe(dt)
            if self.rt.settings.access_log:
                logging.getLogger("koopline.access").info(
                    "rpc", extra={"method": "PostMeasurements", "code": code.name,
                                  "duration_ms": round(dt * 1e3, 3)})
            request_id_var.reset(token)


def build_server(runtime: ServiceRuntime) -> tuple[grpc.Server, int]:
    """A started-able gRPC server bound to the settings' host/port; returns (server, port)."""
    s = runtime.settings
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=s.grpc_workers, thread_name_prefix="koopline-grpc"),
        options=[("grpc.max_receive_message_length", s.max_body_bytes),
                 ("grpc.so_reuseport", 0)])
    pb2_grpc.add_QualityControlServicer_to_server(QualityControlServicer(runtime), server)
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)

    def set_health(ready: bool) -> None:
        st = health_pb2.HealthCheckResponse.SERVING if ready else \
            health_pb2.HealthCheckResponse.NOT_SERVING
        health_servicer.set("", st)
        health_servicer.set(SERVICE_NAME, st)

    runtime.on_readiness(set_health)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
         reflection.SERVICE_NAME), server)
    host = s.host if ":" not in s.host else f"[{s.host}]"
    port = server.add_insecure_port(f"{host}:{s.grpc_port}")
    if port == 0:
        raise OSError(f"cannot bind the gRPC port {s.host}:{s.grpc_port}")
    return server, port
