"""``koopline serve``: the HTTP (uvicorn) and gRPC servers in one process.

Both servers share one :class:`~service.runtime.ServiceRuntime`: one model slot, one state
store, one metrics registry.  Start-up: the gRPC server binds and reports NOT_SERVING, uvicorn
binds and answers ``/healthz`` at once, the model loads and warms in the background, then
``/readyz`` turns 200 and gRPC health SERVING.  Shutdown (SIGTERM/SIGINT): the process turns
not-ready for ``drain_s`` seconds (load balancers stop sending), then uvicorn finishes its
in-flight requests and the gRPC server stops with a grace period.  A second signal stops at
once.  Run one such process per replica; several replicas share product state through
Redis (``KOOPLINE_STATE_BACKEND=redis``).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import sys
import threading

import uvicorn
from koopline.service.logs import configure_logging, stop_logging
from koopline.service.runtime import ServiceRuntime
from koopline.service.settings import ServiceSettings
from koopline.service.state import StateStoreError

__all__ = ["serve"]

log = logging.getLogger("koopline.service")


def serve(settings: ServiceSettings) -> int:
    """Run both servers until a signal stops them; returns the exit status."""
    from koopline.service.http_api import create_asgi, http_protocol

    configure_logging(settings.log_level)
    sys.setswitchinterval(settings.switch_interval_ms / 1e3)
    if settings.auth == "off":
        for _ in range(3):
            log.warning("AUTHENTICATION IS OFF (KOOPLINE_AUTH=off): anyone who reaches this "
                        "port can post measurements and switch models")
    log.info("starting", extra={"settings": settings.describe()})
    try:
        runtime = ServiceRuntime(settings)
    except StateStoreError as e:
        log.error("cannot start: %s", e)
        stop_logging()
        raise ValueError(str(e)) from None  # the CLI prints it as one line, exit status 2
    grpc_server = _grpc_server(runtime)
    grpc_port = grpc_server.start()
    app = create_asgi(runtime)
    config = uvicorn.Config(app, host=settings.host, port=settings.http_port, loop="uvloop",
                            http=http_protocol(settings.http_header_timeout_s,
                                               settings.http_body_timeout_s),
                            lifespan="on", log_config=None, access_log=False,
                            server_header=False, timeout_graceful_shutdown=10)
    server = _DrainingServer(config, runtime)
    sockets = [_shared_socket(settings.host, settings.http_port)] if settings.reuse_port else None
    log.info("listening", extra={"http": f"{settings.host}:{settings.http_port}",
                                 "grpc": f"{settings.host}:{grpc_port}",
                                 "reuse_port": settings.reuse_port})
    try:
        server.run(sockets=sockets)
    finally:
        runtime.begin_drain()
        grpc_server.stop(grace=5.0)
        runtime.close()
        log.info("stopped")
        stop_logging()
    return 0


def _grpc_server(runtime: ServiceRuntime):
    """The gRPC server ``KOOPLINE_GRPC_FRONT`` asks for: the compiled front where it is
    built (auto) or required (native: ValueError naming why it cannot be had), else grpcio's
    asyncio server."""
    from koopline.service.grpc_api.native import NativeGrpcServer, built_front
    from koopline.service.grpc_api.server import GrpcServer

    choice = runtime.settings.grpc_front
    if choice != "python":
        exe, why = built_front(runtime.settings.tools_dir, runtime.settings.grpc_front_exe)
        if exe is not None:
            log.info("gRPC through the compiled front", extra={"grpc_front": str(exe)})
            return NativeGrpcServer(runtime, exe)
        if choice == "native":
            raise ValueError(f"KOOPLINE_GRPC_FRONT=native: the compiled gRPC front cannot be "
                             f"had: {why}")
        log.info("gRPC through grpcio's asyncio server (the compiled front: %s)", why)
    return GrpcServer(runtime)


def _shared_socket(host: str, port: int) -> socket.socket:
    """A listening-ready socket bound with SO_REUSEPORT (other serve processes may bind the
    same port; the kernel spreads new connections among them)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise OSError(f"cannot bind the HTTP port {host}:{port} with SO_REUSEPORT: {e}") from None
    sock.set_inheritable(True)
    return sock


class _DrainingServer(uvicorn.Server):
    """uvicorn.Server whose first SIGTERM/SIGINT drains (not ready) before stopping."""

    def __init__(self, config: uvicorn.Config, runtime: ServiceRuntime) -> None:
        super().__init__(config)
        self.runtime = runtime

    @contextlib.contextmanager
    def capture_signals(self):
        with super().capture_signals():
            yield
            # uvicorn re-raises a captured signal after its shutdown, killing the process
            # before the gRPC server stops; this process exits by itself, status 0
            self._captured_signals.clear()

    def handle_exit(self, sig, frame) -> None:  # the signal handler, in the main thread
        drain = self.runtime.settings.drain_s
        first = not self.runtime.draining
        self.runtime.begin_drain()
        if first and drain > 0:
            t = threading.Timer(drain, super().handle_exit, (sig, frame))
            t.daemon = True
            t.start()
        else:
            super().handle_exit(sig, frame)
