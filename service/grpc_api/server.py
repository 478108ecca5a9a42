"""The gRPC server: ``koopline.v1.QualityControl`` + ``grpc.health.v1`` + reflection.

grpcio's thread-pool server over the same :class:`~service.runtime.ServiceRuntime` (and so
the same engine, store and model) as the HTTP API.  Its polling thread takes calls from the
gRPC core as they arrive; there :class:`ArrivalAdmission` stamps each stage post and admits
it or refuses it at once (``RESOURCE_EXHAUSTED``, the work ahead or the in-flight bound: see
:mod:`service.admission`), before it queues for a worker.  Admitted posts are computed one at
a time when the state store is in-process (CPU work under one interpreter lock: more at once
only contend) and up to ``grpc_workers`` at a time when the store does network I/O (Redis).
The asyncio server this replaced had no such refusal: past saturation its calls waited in the
core, unseen, until the core cancelled them (``CANCELLED``, counted nowhere).  Measured on a
2-core AMD EPYC host with a canned answer and the same load: 0.52 ms of CPU per call against
0.71 ms for ``grpc.aio``.  Health reports NOT_SERVING until the model is warm and again while
draining.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from koopline.service.admission import Refused
from koopline.service.contracts import MeasurementRequest, MeasurementResponse
from koopline.service.errors import ServiceError, check_bearer, pydantic_error
from koopline.service.grpc_api.codegen import stubs
from koopline.service.logs import new_request_id, request_id_var
from koopline.service.runtime import ServiceRuntime
from pydantic import ValidationError

__all__ = ["SERVICE_NAME", "ArrivalAdmission", "GrpcServer", "request_from_proto", "response_to_proto"]

log = logging.getLogger("koopline.service")
access_log = logging.getLogger("koopline.access")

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
    # one constructor call with nested dicts: the maps are filled in C, not item by item
    Cmd, Dev = pb2.Command, pb2.Deviation
    return pb2.MeasurementResponse(
        product_id=r.product_id, line_id=r.line_id, stage=r.stage, model_version=r.model_version,
        timestamp=r.timestamp.isoformat(),
        commands={j: pb2.StageCommands(inputs={name: Cmd(delta=c.delta, setpoint=c.setpoint)
                                               for name, c in cmds.items()})
                  for j, cmds in r.commands.items()},
        predicted_deviation={
            j: pb2.StageDeviations(qualities={q: Dev(without=d.without, with_commands=d.with_)
                                              for q, d in devs.items()})
            for j, devs in r.predicted_deviation.items()},
        solver=pb2.SolverReport(status=r.solver.status, iterations=r.solver.iterations,
                                solve_ms=r.solver.solve_ms),
        deadline_met=r.deadline_met, fallback=r.fallback, advisory=r.advisory,
        warnings=r.warnings)


POST_METHOD = f"/{SERVICE_NAME}/PostMeasurements"


class QualityControlServicer(pb2_grpc.QualityControlServicer):
    """``PostMeasurements`` over the runtime.  `serial`: held while a post is computed (a
    lock where posts are CPU work under one interpreter lock; no-op where they do I/O)."""

    def __init__(self, runtime: ServiceRuntime, serial=None) -> None:
        self.rt = runtime
        self.serial = serial if serial is not None else contextlib.nullcontext()

    def _authorise(self, md: dict) -> None:
        if self.rt.settings.auth != "off":
            check_bearer(md.get("authorization"), self.rt.api_tokens, field="authorization")

    def PostMeasurements(self, request, context):  # noqa: N802 - gRPC method name
        return self.post(request, context, time.perf_counter())

    def post(self, request, context, arrival: float, *, entered: bool = False,
             refused: Refused | None = None):
        """The call, arrived at `arrival` (``time.perf_counter()``); `entered`: admitted by
        :class:`ArrivalAdmission` (counted in flight), or `refused` by it."""
        t0 = arrival
        md = {k: v for k, v in (context.invocation_metadata() or ()) if isinstance(v, str)}
        token = request_id_var.set(new_request_id(md.get("x-request-id")))
        code = grpc.StatusCode.OK
        gate = self.rt.admission
        try:
            if refused is not None:
                raise refused
            self._authorise(md)
            k, body = request_from_proto(request)
            try:
                req = MeasurementRequest.model_validate(body)
            except ValidationError as e:
                raise ServiceError(422, **pydantic_error(e.errors())) from None
            # the deadline: the default from arrival, or the client's gRPC deadline when
            # that is sooner (the core counts it from the call's receipt).  Not later: client
            # stacks set gRPC deadlines of seconds for transport reasons, not because so late
            # an answer would still be of use (HTTP's X-Deadline-Ms is an explicit choice)
            remaining = context.time_remaining()
            if remaining is not None:
                remaining = min(remaining, gate.default_deadline_s)
            if not entered:
                gate.enter("grpc", t0, remaining)
                entered = True
            with self.serial:
                out = gate.run("grpc", t0, remaining, functools.partial(
                    self.rt.engine.post, k, req, idempotency_key=md.get("idempotency-key"),
                    api="grpc"))
            if out.replayed:
                context.set_trailing_metadata((("idempotent-replayed", "true"),))
            return response_to_proto(out.response)
        except ServiceError as e:
            code = (grpc.StatusCode.RESOURCE_EXHAUSTED if isinstance(e, Refused)
                    else _STATUS.get(e.status, grpc.StatusCode.UNKNOWN))
            trailing = [("koopline-error", e.code)]
            if isinstance(e, Refused):
                trailing.append(("retry-after", str(e.retry_after_s)))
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
            if entered:
                gate.leave()
            dt = time.perf_counter() - t0
            m = self.rt.metrics
            m.child(m.grpc_duration, "PostMeasurements", code.name).observe(dt)
            if self.rt.settings.access_log:
                access_log.info(
                    "rpc", extra={"method": "PostMeasurements", "code": code.name,
                                  "duration_ms": round(dt * 1e3, 3)})
            request_id_var.reset(token)


class ArrivalAdmission(grpc.ServerInterceptor):
    """Stage posts stamped and admitted on grpcio's polling thread, as the calls arrive
    (before they queue for a worker): refused at once when the work ahead would miss the
    deadline or the in-flight bound is hit.  A refused call is answered by a worker that no
    admitted post can occupy (the pool has spare workers), so it does not wait behind posts."""

    def __init__(self, servicer: QualityControlServicer) -> None:
        self.servicer = servicer

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None or handler_call_details.method != POST_METHOD:
            return handler
        arrival = time.perf_counter()
        try:
            self.servicer.rt.admission.enter("grpc", arrival, None)
            kw = {"entered": True}
        except Refused as e:
            kw = {"refused": e}
        return grpc.unary_unary_rpc_method_handler(
            lambda request, context: self.servicer.post(request, context, arrival, **kw),
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer)


class GrpcServer:
    """The gRPC server of one process (grpcio's thread-pool server).

    :meth:`start` binds the port (raising OSError when it cannot) and serves, reporting
    health NOT_SERVING until the runtime is ready; :meth:`stop` finishes in-flight calls
    within a grace period.
    """

    def __init__(self, runtime: ServiceRuntime) -> None:
        self.rt = runtime
        self.port: int | None = None
        self._server: grpc.Server | None = None

    def start(self) -> int:
        """Bind and serve; returns the bound port."""
        s = self.rt.settings
        # posts that do I/O (Redis) run side by side on grpc_workers; CPU-bound ones one at
        # a time.  Either way the pool has room for every admitted post plus spare workers
        # for refusals and health checks
        concurrent = s.grpc_workers if self.rt.offload else 1
        servicer = QualityControlServicer(
            self.rt, None if self.rt.offload else threading.Lock())
        server = grpc.server(
            futures.ThreadPoolExecutor(max(concurrent, s.max_in_flight) + 4,
                                       thread_name_prefix="koopline-grpc"),
            interceptors=[ArrivalAdmission(servicer)],
            options=[("grpc.max_receive_message_length", s.max_body_bytes),
                     ("grpc.so_reuseport", 1 if s.reuse_port else 0),
                     ("grpc.server.max_pending_requests", max(1, s.grpc_max_pending // 2)),
                     ("grpc.server.max_pending_requests_hard_limit", s.grpc_max_pending)])
        pb2_grpc.add_QualityControlServicer_to_server(servicer, server)
        health_servicer = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)

        def on_readiness(ready: bool) -> None:  # called from any thread; thread-safe
            st = health_pb2.HealthCheckResponse.SERVING if ready else \
                health_pb2.HealthCheckResponse.NOT_SERVING
            health_servicer.set("", st)
            health_servicer.set(SERVICE_NAME, st)

        self.rt.on_readiness(on_readiness)  # now, before the port opens: never a stale SERVING
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
             reflection.SERVICE_NAME), server)
        host = s.host if ":" not in s.host else f"[{s.host}]"
        try:
            port = server.add_insecure_port(f"{host}:{s.grpc_port}")
        except RuntimeError as e:
            raise OSError(f"cannot bind the gRPC port {s.host}:{s.grpc_port}: {e}") from None
        if port == 0:
            raise OSError(f"cannot bind the gRPC port {s.host}:{s.grpc_port}")
        server.start()
        self._server, self.port = server, port
        return port

    def stop(self, grace: float = 5.0) -> None:
        """Stop accepting calls, let in-flight ones finish for up to ``grace`` s, then stop."""
        if self._server is None:
            return
        if not self._server.stop(grace).wait(grace + 5.0):
            log.warning("gRPC server did not stop within %.0f s", grace + 5.0)
