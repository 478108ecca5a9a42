// koopline-grpc-canned: a koopline.v1.QualityControl server that answers every
// PostMeasurements at once with a fixed stage-3 answer (no model, no state, no Python).
// With the Python canned server (canned.py) it measures the floor under the service's gRPC
// latency on a machine: what the transport, the machine's thread wake-ups and, for the
// Python one, grpcio's server machinery cost before the service does any work.
// Usage: koopline-grpc-canned <host:port>; prints "listening" once bound.

#include <grpcpp/grpcpp.h>

#include <iostream>

#include "koopline.grpc.pb.h"

namespace {

class Canned final : public koopline::v1::QualityControl::CallbackService {
  grpc::ServerUnaryReactor* PostMeasurements(grpc::CallbackServerContext* ctx,
                                             const koopline::v1::MeasurementRequest* req,
                                             koopline::v1::MeasurementResponse* resp) override {
    resp->set_product_id(req->product_id());
    resp->set_line_id(req->line_id());
    resp->set_stage(req->stage());
    resp->set_model_version("canned");
    resp->mutable_solver()->set_status("none");
    resp->set_deadline_met(true);
    auto* r = ctx->DefaultReactor();
    r->Finish(grpc::Status::OK);
    return r;
  }
};

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::cerr << "usage: koopline-grpc-canned <host:port>" << std::endl;
    return 2;
  }
  Canned service;
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);  // as canned.py: a port of its own
  builder.AddListeningPort(argv[1], grpc::InsecureServerCredentials(), &port);
  builder.RegisterService(&service);
  auto server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::cerr << "koopline-grpc-canned: cannot listen on " << argv[1] << std::endl;
    return 3;
  }
  std::cout << "listening" << std::endl;
  server->Wait();
  return 0;
}
