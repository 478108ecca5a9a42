"""A Python ``grpc.aio`` QualityControl server answering every post with a fixed answer.

The same grpcio asyncio server as the service's gRPC server
(:class:`service.grpc_api.server.GrpcServer`), none of its work: it measures what grpcio's
Python server costs on a machine before the service does anything.
``python -m service.loadgen.canned <host:port>``; prints "listening" once bound.
"""

from __future__ import annotations

import asyncio
import sys

import grpc
from koopline.service.grpc_api.codegen import stubs

pb2, pb2_grpc = stubs()


class CannedServicer(pb2_grpc.QualityControlServicer):
    async def PostMeasurements(self, request, context):  # noqa: N802 - gRPC method name
        return pb2.MeasurementResponse(
            product_id=request.product_id, line_id=request.line_id, stage=request.stage,
            model_version="canned", solver=pb2.SolverReport(status="none"), deadline_met=True)


async def _serve(address: str) -> None:
    server = grpc.aio.server(options=[("grpc.so_reuseport", 0)])
    pb2_grpc.add_QualityControlServicer_to_server(CannedServicer(), server)
    if server.add_insecure_port(address) == 0:
        raise OSError(f"cannot listen on {address}")
    await server.start()
    print("listening", flush=True)
    await server.wait_for_termination()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m service.loadgen.canned <host:port>", file=sys.stderr)
        return 2
    asyncio.run(_serve(args[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
