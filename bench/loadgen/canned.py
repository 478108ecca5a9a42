"""A Python QualityControl server answering every post with a fixed answer.

The same grpcio thread-pool server as the service's gRPC server
(:class:`service.grpc_api.server.GrpcServer`), none of its work: it measures what grpcio's
Python server costs on a machine before the service does anything.
``python -m service.loadgen.canned <host:port>``; prints "listening" once bound.
"""

from __future__ import annotations

import sys
from concurrent import futures

import grpc
from koopline.service.grpc_api.codegen import stubs

pb2, pb2_grpc = stubs()


class CannedServicer(pb2_grpc.QualityControlServicer):
    def PostMeasurements(self, request, context):  # noqa: N802 - gRPC method name
        return pb2.MeasurementResponse(
            product_id=request.product_id, line_id=request.line_id, stage=request.stage,
            model_version="canned", solver=pb2.SolverReport(status="none"), deadline_met=True)


def _serve(address: str) -> None:
    server = grpc.server(futures.ThreadPoolExecutor(4), options=[("grpc.so_reuseport", 0)])
    pb2_grpc.add_QualityControlServicer_to_server(CannedServicer(), server)
    if server.add_insecure_port(address) == 0:
        raise OSError(f"cannot listen on {address}")
    server.start()
    print("listening", flush=True)
    server.wait_for_termination()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m service.loadgen.canned <host:port>", file=sys.stderr)
        return 2
    _serve(args[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
