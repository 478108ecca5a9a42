"""`koopline` sub-commands of the service area (heavy imports stay inside the handlers)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add this area's sub-commands to the top-level parser."""
    _register_serve(sub)
    _register_grpc_front(sub)


# --- koopline serve ---------------------------------------------------------------------

# `koopline serve` flags, each named as its ServiceSettings field; every flag also has a
# KOOPLINE_* env var (the flag wins)
_SERVE_FLAGS = (
    "host", "http_port", "grpc_port", "model_store", "model_version", "state_backend",
    "redis_url", "latency_budget_ms", "auth", "log_level", "controller_config", "drain_s",
    "line_config", "line_dir", "advisory_lines", "solver_cache", "grpc_front",
)


def _register_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="run the control service (HTTP + gRPC in one process)",
        description="Run the online control service: uvicorn (HTTP) and the gRPC server in "
        "one process, sharing one model and one product state store.  Every flag has a "
        "KOOPLINE_<FLAG> env var; tokens are read from the environment only "
        "(KOOPLINE_API_TOKENS, KOOPLINE_ADMIN_TOKEN), never from flags.")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, help="HTTP port (default 8000)")
    p.add_argument("--grpc-port", type=int, help="gRPC port (default 50051)")
    p.add_argument("--grpc-front", choices=["auto", "native", "python"],
                   help="gRPC server: native, the compiled front (`koopline grpc-front "
                   "build`); python, grpcio's asyncio server; auto (default): native where built")
    p.add_argument("--model-store", help="the user's bundle registry directory (default: "
                   "user_data_dir('koopline')/models; the shipped bundles are the fallback)")
    p.add_argument("--solver-cache", help="compiled-controller cache (default: "
                   "user_cache_dir('koopline')/solvers)")
    p.add_argument("--model-version", help="bundle version (default: the registry's active one)")
    p.add_argument("--state-backend", choices=["memory", "redis"])
    p.add_argument("--redis-url", help="e.g. redis://127.0.0.1:6379/0")
    p.add_argument("--latency-budget-ms", type=float, help="solve deadline, ms (default 10)")
    p.add_argument("--controller-config", help="ControllerConfig file (.toml/.json)")
    p.add_argument("--line-config", help="line config file (JSON): per line operating point, "
                   "max_step, fallback, feedback and drift settings")
    p.add_argument("--line-dir", help="folder of the registered operating points and audit "
                   "logs (default: <model-store>/lines)")
    p.add_argument("--auth", choices=["on", "off"], help="'off' runs open (logged loudly)")
    p.add_argument("--drain-s", type=float, help="not-ready seconds before stopping on SIGTERM")
    p.add_argument("--advisory-lines", help="comma-separated line ids whose answers are marked "
                   "advisory (recommendations; nothing else changes)")
    p.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(func=_serve)


def _settings_from(args: argparse.Namespace):
    from koopline.model_store.schema import validation_summary
    from koopline.service.settings import ServiceSettings
    from pydantic import ValidationError

    overrides = {f: getattr(args, f) for f in _SERVE_FLAGS if getattr(args, f, None) is not None}
    try:
        return ServiceSettings(**overrides)
    except ValidationError as e:
        raise ValueError(f"invalid service settings: {validation_summary(e)}") from None


def _serve(args: argparse.Namespace) -> int:
    from koopline.service.server import serve

    return serve(_settings_from(args))


# --- koopline grpc-front ----------------------------------------------------------------

def _register_grpc_front(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "grpc-front", help="build or locate the compiled gRPC front of `koopline serve`",
        description="The compiled gRPC front (koopline-grpc-front, gRPC's C++ library) that "
        "`koopline serve` uses for gRPC where it is built (KOOPLINE_GRPC_FRONT=auto): it "
        "refuses calls it cannot serve in time at C++ cost instead of leaving them in the "
        "gRPC core's queue.  Needs Debian's libgrpc++-dev, protobuf-compiler-grpc, "
        "libprotobuf-dev, protobuf-compiler, pkg-config and g++.")
    p.add_argument("action", choices=["build", "status"],
                   help="build: compile it where it is not yet (about 20 s); status: where it "
                   "is, or why it cannot be used")
    p.set_defaults(func=_grpc_front)


def _grpc_front(args: argparse.Namespace) -> int:
    from koopline.service.grpc_api.native import NativeBuildError, build_front, built_front

    tools_dir = args.settings.tools_dir
    if args.action == "status":
        exe, why = built_front(tools_dir, args.settings.grpc_front_exe)
        print(f"grpc-front: {exe}" if exe is not None else f"grpc-front: not available: {why}")
        return 0 if exe is not None else 1
    try:
        print(f"grpc-front: {build_front(tools_dir)}")
    except NativeBuildError as e:
        raise ValueError(f"the compiled gRPC front cannot be built: {e}") from None
    return 0
