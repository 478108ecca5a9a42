"""The gRPC server: ``koopline.v1.QualityControl`` + ``grpc.health.v1`` + reflection.

A ``grpc.aio`` server on an asyncio loop of its own thread, over the same
:class:`~service.runtime.ServiceRuntime` (and so the same engine, store and model) as the
HTTP API.  As on the HTTP side, a stage post runs inline on the loop when the state store is
in-process (sub-millisecond CPU work: cheaper than a hop to a worker thread; measured: p99
3.1-3.9 ms end to end with the thread-pool server) and on ``grpc_workers`` worker threads
when the store does network I/O (Redis).  Health reports NOT_SERVING until the model is warm
and again while draining.
"""

from __future__ import annotations

import asyncio
import contextvars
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

__all__ = ["SERVICE_NAME", "GrpcServer", "PostCalls", "request_from_proto", "response_to_proto"]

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


class PostCalls:
    """What every gRPC stage post goes through, whichever server carries it (grpc.aio here,
    the compiled front in :mod:`.native`): authorisation, decoding and validation, the
    deadline, admission, the engine's post, and the status and trailing metadata of an error.
    """

    def __init__(self, runtime: ServiceRuntime) -> None:
        self.rt = runtime

    def admit(self, md: dict, request, arrival: float, client_remaining_s: float | None, *,
              stamped_on_arrival: bool = False) -> tuple[int, MeasurementRequest, float | None]:
        """Authorise, decode and validate the call and pass the admission gate (one more post
        in flight: the caller calls ``rt.admission.leave()`` after :meth:`post`); returns the
        stage, the request and the post's deadline.  `stamped_on_arrival`: `arrival` is when
        the call came in (the compiled front's stamp), not when this process read it, and
        the front admitted it at the gate's pace (``AdmissionGate.enter``'s `front_judged`).
        Raises :class:`ServiceError`."""
        if self.rt.settings.auth != "off":
            check_bearer(md.get("authorization"), self.rt.api_tokens, field="authorization")
        k, body = request_from_proto(request)
        try:
            req = MeasurementRequest.model_validate(body)
        except ValidationError as e:
            raise ServiceError(422, **pydantic_error(e.errors())) from None
        # the deadline: the default from arrival, or the client's gRPC deadline when that is
        # sooner (the core counts it from the call's receipt).  Not later: client stacks set
        # gRPC deadlines of seconds for transport reasons, not because so late an answer
        # would still be of use (HTTP's X-Deadline-Ms is an explicit choice and wins)
        remaining = client_remaining_s
        if remaining is not None:
            remaining = min(remaining, self.rt.admission.default_deadline_s)
        self.rt.admission.enter("grpc", arrival, remaining, front_judged=stamped_on_arrival)
        return k, req, remaining

    def post(self, md: dict, k: int, req: MeasurementRequest, arrival: float,
             remaining: float | None):
        """The engine's post, if it can still start in time (raises :class:`Refused` else)."""
        return self.rt.admission.run("grpc", arrival, remaining, functools.partial(
            self.rt.engine.post, k, req, idempotency_key=md.get("idempotency-key"), api="grpc"))

    @staticmethod
    def error_status(e: ServiceError) -> tuple[grpc.StatusCode, tuple[tuple[str, str], ...]]:
        """The status code and trailing metadata of a refused or failed post."""
        code = (grpc.StatusCode.RESOURCE_EXHAUSTED if isinstance(e, Refused)
                else _STATUS.get(e.status, grpc.StatusCode.UNKNOWN))
        trailing = [("koopline-error", e.code)]
        if isinstance(e, Refused):
            trailing.append(("retry-after", str(e.retry_after_s)))
        if e.body.field:
            trailing.append(("koopline-field", e.body.field))
        if e.body.expected_stage is not None:
            trailing.append(("koopline-expected-stage", str(e.body.expected_stage)))
        return code, tuple(trailing)

    def observe(self, code: grpc.StatusCode, arrival: float, dt: float | None = None) -> None:
        """A finished call's metrics (`dt`: its duration, default from `arrival` to now)."""
        if dt is None:
            dt = time.perf_counter() - arrival
        m = self.rt.metrics
        m.child(m.grpc_duration, "PostMeasurements", code.name).observe(dt)
        if self.rt.settings.access_log:
            access_log.info("rpc", extra={"method": "PostMeasurements", "code": code.name,
                                          "duration_ms": round(dt * 1e3, 3)})


#: the message of an unexpected failure (logged with the call's request id)
INTERNAL_MESSAGE = "internal error (logged with this call's request id); nothing was stored"


class QualityControlServicer(pb2_grpc.QualityControlServicer):
    def __init__(self, runtime: ServiceRuntime, workers: futures.Executor | None) -> None:
        self.rt = runtime
        self.calls = PostCalls(runtime)
        self.workers = workers  # None: run the post inline on the loop

    async def PostMeasurements(self, request, context):  # noqa: N802 - gRPC method name
        t0 = time.perf_counter()
        md = {k: v for k, v in (context.invocation_metadata() or ()) if isinstance(v, str)}
        token = request_id_var.set(new_request_id(md.get("x-request-id")))
        code = grpc.StatusCode.OK
        try:
            k, req, remaining = self.calls.admit(md, request, t0, context.time_remaining())
            try:
                post = functools.partial(self.calls.post, md, k, req, t0, remaining)
                if self.workers is None:
                    out = post()
                else:  # the worker sees this call's request id (log lines)
                    ctx = contextvars.copy_context()
                    out = await asyncio.get_running_loop().run_in_executor(
                        self.workers, ctx.run, post)
            finally:
                self.rt.admission.leave()
            if out.replayed:
                context.set_trailing_metadata((("idempotent-replayed", "true"),))
            return response_to_proto(out.response)
        except ServiceError as e:
            code, trailing = self.calls.error_status(e)
            context.set_trailing_metadata(trailing)
            await context.abort(code, e.body.message)
        except Exception:
            if code is not grpc.StatusCode.OK:  # context.abort above raised: pass it on
                raise
            code = grpc.StatusCode.INTERNAL
            log.exception("unhandled error in PostMeasurements")
            await context.abort(code, INTERNAL_MESSAGE)
        finally:
            self.calls.observe(code, t0)
            request_id_var.reset(token)


class GrpcServer:
    """The gRPC server of one process, on its own thread and asyncio loop.

    :meth:`start` binds the port (raising OSError when it cannot) and serves, reporting
    health NOT_SERVING until the runtime is ready; :meth:`stop` finishes in-flight calls
    within a grace period and joins the thread.
    """

    def __init__(self, runtime: ServiceRuntime) -> None:
        self.rt = runtime
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: grpc.aio.Server | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._workers = (futures.ThreadPoolExecutor(runtime.settings.grpc_workers,
                                                    thread_name_prefix="koopline-grpc")
                         if runtime.offload else None)

    def start(self) -> int:
        """Bind and serve; returns the bound port."""
        self._thread = threading.Thread(target=self._run, name="koopline-grpc-loop", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error
        assert self.port is not None
        return self.port

    def stop(self, grace: float = 5.0) -> None:
        """Stop accepting calls, let in-flight ones finish for up to ``grace`` s, then stop."""
        if self._loop is None or self._server is None or self._thread is None:
            return
        fut = asyncio.run_coroutine_threadsafe(self._server.stop(grace), self._loop)
        try:
            fut.result(grace + 5.0)
        except (futures.TimeoutError, RuntimeError):
            log.warning("gRPC server did not stop within %.0f s", grace + 5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if self._workers is not None:
            self._workers.shutdown(wait=False, cancel_futures=True)

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._serve())
        except BaseException as e:  # noqa: BLE001 - handed to start()'s caller
            self._error = e
            self._started.set()
            loop.close()
            return
        self._loop = loop
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    async def _serve(self) -> None:
        s = self.rt.settings
        # calls wait in the gRPC core's queue until this loop picks them up, unseen by the
        # admission gate: the core cancels calls beyond grpc_max_pending at once
        server = grpc.aio.server(options=[
            ("grpc.max_receive_message_length", s.max_body_bytes), ("grpc.so_reuseport", 1 if s.reuse_port else 0),
            ("grpc.server.max_pending_requests", max(1, s.grpc_max_pending // 2)),
            ("grpc.server.max_pending_requests_hard_limit", s.grpc_max_pending)])
        pb2_grpc.add_QualityControlServicer_to_server(
            QualityControlServicer(self.rt, self._workers), server)
        health_servicer = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
        loop = asyncio.get_running_loop()

        async def set_health(ready: bool) -> None:
            st = health_pb2.HealthCheckResponse.SERVING if ready else \
                health_pb2.HealthCheckResponse.NOT_SERVING
            await health_servicer.set("", st)
            await health_servicer.set(SERVICE_NAME, st)

        await set_health(self.rt.is_ready())  # before the port opens: never a stale SERVING

        def on_readiness(ready: bool) -> None:  # called from any thread
            if loop.is_closed():
                return
            fut = asyncio.run_coroutine_threadsafe(set_health(ready), loop)
            if threading.current_thread() is not self._thread:
                try:
                    fut.result(5.0)  # the change is visible when the caller goes on
                except (futures.TimeoutError, RuntimeError):
                    log.warning("gRPC health not updated to %s", "SERVING" if ready else "NOT_SERVING")

        self.rt.on_readiness(on_readiness)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
             reflection.SERVICE_NAME), server)
        host = s.host if ":" not in s.host else f"[{s.host}]"
        try:
            port = server.add_insecure_port(f"{host}:{s.grpc_port}")
        except RuntimeError as e:  # grpc.aio raises where the sync server returned 0
            raise OSError(f"cannot bind the gRPC port {s.host}:{s.grpc_port}: {e}") from None
        if port == 0:
            raise OSError(f"cannot bind the gRPC port {s.host}:{s.grpc_port}")
        await server.start()
        self._server, self.port = server, port
