// koopline-grpc-loadgen: the compiled gRPC load generator behind `koopline loadtest
// --grpc-client native`.
//
// Same load as the Python client (service/loadtest.py): open loop at a fixed rate (request i
// is due at t0 + i/rate whatever the answers did); each request is one stage post of a
// product sequence: a product whose stage-k answer came back moves on to stage k+1 after
// the transit time, otherwise a new product enters at stage 1.  Latency is measured from
// issuing the call to its completion callback (end to end over loopback), with the C++
// callback API, so the generator's own cost is a few microseconds per call instead of the
// Python client's fraction of a millisecond.
//
// Protocol with the driving Python process (all text, one item per line):
//   stdin  (plan):  "rate <r>" "warmup <s>" "duration <s>" "transit <s>" "target <host:port>"
//                   "line <id>" "prefix <p>" "token <t>" (optional) "stages <N>"
//                   "inputs <k> <name>..." / "qualities <k> <name>..." per stage,
//                   then one "product" line per planned product: for each stage k the
//                   input values, then the quality values ("nan": not measured), then
//                   "end".  After the warm-up the generator prints "warm" and waits for
//                   a line "go" on stdin (the driver reads the server's metrics between).
//   stdout (results of the measured phase): "ok <latency_ms> <solve_ms|-1> <fallback 0/1>"
//                   or "err <grpc-code-name> <message>" per request, then
//                   "summary <sent> <elapsed_s> <max_schedule_lag_ms>".
// Errors in the plan: a message on stderr and exit status 2.

#include <grpcpp/grpcpp.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <deque>
#include <iostream>
#include <memory>
#include <mutex>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "koopline.grpc.pb.h"

namespace {

using Clock = std::chrono::steady_clock;
using koopline::v1::MeasurementRequest;
using koopline::v1::MeasurementResponse;
using koopline::v1::QualityControl;

[[noreturn]] void die(const std::string& what) {
  std::cerr << "koopline-grpc-loadgen: " << what << std::endl;
  std::exit(2);
}

struct StageData {
  std::vector<double> x;  // inputs, in the plan's order of names
  std::vector<double> y;  // qualities; NaN: not measured
};

struct Plan {
  double rate = 0, warmup = 0, duration = 0, transit = 0.2;
  std::string target, line = "default", prefix = "lt", token;
  int stages = 0;
  std::vector<std::vector<std::string>> inputs, qualities;  // per stage
  std::vector<std::vector<StageData>> products;             // product -> stage
};

// A plan number: the whole token must be a finite decimal ("nan" where `allow_nan`).
double number(const std::string& tok, const std::string& what, bool allow_nan = false) {
  if (allow_nan && tok == "nan") return NAN;
  errno = 0;
  char* end = nullptr;
  double v = std::strtod(tok.c_str(), &end);
  bool underflow = errno == ERANGE && std::fabs(v) < 1.0;
  if (tok.empty() || end != tok.c_str() + tok.size() || !std::isfinite(v) ||
      (errno == ERANGE && !underflow))
    die("plan: " + what + ": '" + tok + "' is not a finite number");
  return v;
}

double number_of(std::istringstream& ls, const std::string& what) {
  std::string tok;
  ls >> tok;
  return number(tok, what);
}

Plan read_plan(std::istream& in) {
  Plan p;
  std::string line;
  while (std::getline(in, line)) {
    std::istringstream ls(line);
    std::string key;
    ls >> key;
    if (key.empty()) continue;
    if (key == "end") break;
    if (key == "rate") p.rate = number_of(ls, key);
    else if (key == "warmup") p.warmup = number_of(ls, key);
    else if (key == "duration") p.duration = number_of(ls, key);
    else if (key == "transit") p.transit = number_of(ls, key);
    else if (key == "target") ls >> p.target;
    else if (key == "line") ls >> p.line;
    else if (key == "prefix") ls >> p.prefix;
    else if (key == "token") ls >> p.token;
    else if (key == "stages") {
      ls >> p.stages;
      if (p.stages < 1 || p.stages > 64) die("plan: 'stages' must be 1..64");
      p.inputs.assign(p.stages, {});
      p.qualities.assign(p.stages, {});
    } else if (key == "inputs" || key == "qualities") {
      int k = 0;
      ls >> k;
      if (k < 1 || k > p.stages) die("plan: '" + key + "' names stage " + std::to_string(k) +
                                     " outside 1.." + std::to_string(p.stages));
      auto& names = (key == "inputs" ? p.inputs : p.qualities)[k - 1];
      for (std::string n; ls >> n;) names.push_back(n);
    } else if (key == "product") {
      std::vector<StageData> prod(p.stages);
      for (int k = 0; k < p.stages; ++k) {
        auto read = [&](size_t n, std::vector<double>& out) {
          for (size_t i = 0; i < n; ++i) {
            std::string tok;
            if (!(ls >> tok)) die("plan: product " + std::to_string(p.products.size()) +
                                  " has too few values");
            out.push_back(number(tok, "product " + std::to_string(p.products.size()), true));
          }
        };
        read(p.inputs[k].size(), prod[k].x);
        read(p.qualities[k].size(), prod[k].y);
      }
      std::string extra;
      if (ls >> extra) die("plan: product " + std::to_string(p.products.size()) +
                           " has more values than the stages name");
      p.products.push_back(std::move(prod));
    } else {
      die("plan: unknown line '" + key + "'");
    }
  }
  if (!(p.rate > 0) || !(p.duration > 0) || p.warmup < 0) die("plan: rate and duration must be > 0");
  if (p.target.empty()) die("plan: no target");
  if (p.stages == 0 || p.products.empty()) die("plan: no stages or no products");
  return p;
}

struct Result {
  bool ok;
  double latency_ms, solve_ms;
  bool fallback;
  std::string error;
};

// Which stage post comes next: a due later stage of a product in the line, else a new one.
class Sequencer {
 public:
  Sequencer(const Plan& plan) : plan_(plan) {}
  // (product index, stage 1-based)
  std::pair<long, int> next(Clock::time_point now) {
    std::lock_guard<std::mutex> g(mu_);
    if (!due_.empty() && due_.front().when <= now) {
      auto d = due_.front();
      due_.pop_front();
      return {d.product, d.stage};
    }
    return {next_++, 1};
  }
  void done(long product, int stage, Clock::time_point now) {
    if (stage >= plan_.stages) return;
    auto when = now + std::chrono::duration_cast<Clock::duration>(
                          std::chrono::duration<double>(plan_.transit));
    std::lock_guard<std::mutex> g(mu_);
    due_.push_back({when, product, stage + 1});
  }

 private:
  struct Due {
    Clock::time_point when;
    long product;
    int stage;
  };
  const Plan& plan_;
  std::mutex mu_;
  std::deque<Due> due_;
  long next_ = 0;
};

class Runner {
 public:
  Runner(const Plan& plan, std::shared_ptr<grpc::Channel> ch)
      : plan_(plan), stub_(QualityControl::NewStub(ch)), seq_(plan) {}

  // Runs one phase of `seconds`; returns the results and fills sent/elapsed/lag.
  std::vector<Result> phase(double seconds, long* sent, double* elapsed_s, double* max_lag_ms) {
    const long n = static_cast<long>(seconds * plan_.rate);
    const auto t0 = Clock::now();
    double lag = 0;
    for (long i = 0; i < n; ++i) {
      auto due = t0 + std::chrono::duration_cast<Clock::duration>(
                          std::chrono::duration<double>(i / plan_.rate));
      std::this_thread::sleep_until(due);
      auto now = Clock::now();
      lag = std::max(lag, std::chrono::duration<double, std::milli>(now - due).count());
      auto [product, stage] = seq_.next(now);
      issue(product, stage);
    }
    std::unique_lock<std::mutex> g(mu_);
    // stragglers: 30 s, as the Python client; then cancel them (each completes with
    // CANCELLED, an error of the run) and wait for every callback before going on
    if (!cv_.wait_for(g, std::chrono::seconds(30), [&] { return in_flight_.empty(); })) {
      for (auto* c : in_flight_) c->ctx.TryCancel();
      cv_.wait(g, [&] { return in_flight_.empty(); });
    }
    *sent = n;
    *elapsed_s = std::chrono::duration<double>(Clock::now() - t0).count();
    *max_lag_ms = lag;
    std::vector<Result> out;
    out.swap(results_);
    return out;
  }

 private:
  struct Call {
    grpc::ClientContext ctx;
    MeasurementRequest req;
    MeasurementResponse resp;
    long product;
    int stage;
    Clock::time_point t_send;
  };

  void issue(long product, int stage) {
    auto* c = new Call;
    c->product = product;
    c->stage = stage;
    const auto& data = plan_.products[product % plan_.products.size()][stage - 1];
    c->req.set_stage(stage);
    c->req.set_product_id(plan_.prefix + "-" + std::to_string(product));
    c->req.set_line_id(plan_.line);
    auto* m = c->req.mutable_measurements();
    for (size_t i = 0; i < data.x.size(); ++i) (*m)[plan_.inputs[stage - 1][i]] = data.x[i];
    auto* q = c->req.mutable_quality();
    for (size_t i = 0; i < data.y.size(); ++i)
      if (!std::isnan(data.y[i])) (*q)[plan_.qualities[stage - 1][i]] = data.y[i];
    if (!plan_.token.empty()) c->ctx.AddMetadata("authorization", "Bearer " + plan_.token);
    c->ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
    {
      std::lock_guard<std::mutex> g(mu_);
      in_flight_.insert(c);
    }
    c->t_send = Clock::now();
    stub_->async()->PostMeasurements(&c->ctx, &c->req, &c->resp,
                                     [this, c](grpc::Status s) { complete(c, s); });
  }

  void complete(Call* c, const grpc::Status& s) {
    auto now = Clock::now();
    Result r{};
    r.latency_ms = std::chrono::duration<double, std::milli>(now - c->t_send).count();
    if (s.ok()) {
      r.ok = true;
      r.solve_ms = c->resp.solver().status() == "none" ? -1.0 : c->resp.solver().solve_ms();
      r.fallback = c->resp.fallback();
      seq_.done(c->product, c->stage, now);
    } else {
      r.ok = false;
      r.error = code_name(s.error_code()) + " " + s.error_message();
    }
    std::lock_guard<std::mutex> g(mu_);
    in_flight_.erase(c);
    delete c;
    results_.push_back(std::move(r));
    if (in_flight_.empty()) cv_.notify_all();
  }

  static std::string code_name(grpc::StatusCode c) {
    static const char* names[] = {"OK", "CANCELLED", "UNKNOWN", "INVALID_ARGUMENT",
                                  "DEADLINE_EXCEEDED", "NOT_FOUND", "ALREADY_EXISTS",
                                  "PERMISSION_DENIED", "RESOURCE_EXHAUSTED",
                                  "FAILED_PRECONDITION", "ABORTED", "OUT_OF_RANGE",
                                  "UNIMPLEMENTED", "INTERNAL", "UNAVAILABLE", "DATA_LOSS",
                                  "UNAUTHENTICATED"};
    int i = static_cast<int>(c);
    return (i >= 0 && i <= 16) ? names[i] : "CODE_" + std::to_string(i);
  }

  const Plan& plan_;
  std::unique_ptr<QualityControl::Stub> stub_;
  Sequencer seq_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::set<Call*> in_flight_;  // issued, callback not yet run (guarded by mu_)
  std::vector<Result> results_;
};

}  // namespace

int main() {
  std::ios::sync_with_stdio(false);
  Plan plan = read_plan(std::cin);
  auto channel = grpc::CreateChannel(plan.target, grpc::InsecureChannelCredentials());
  if (!channel->WaitForConnected(std::chrono::system_clock::now() + std::chrono::seconds(10))) {
    std::cerr << "koopline-grpc-loadgen: cannot connect to " << plan.target << " within 10 s"
              << std::endl;
    return 3;
  }
  Runner runner(plan, channel);
  long sent;
  double elapsed, lag;
  if (plan.warmup > 0) runner.phase(plan.warmup, &sent, &elapsed, &lag);
  std::cout << "warm" << std::endl;
  std::string go;
  if (!std::getline(std::cin, go) || go != "go") return 0;  // the driver gave up
  auto results = runner.phase(plan.duration, &sent, &elapsed, &lag);
  std::string out;
  out.reserve(results.size() * 32);
  char buf[96];
  for (const auto& r : results) {
    if (r.ok) {
      std::snprintf(buf, sizeof buf, "ok %.6f %.6f %d\n", r.latency_ms, r.solve_ms,
                    r.fallback ? 1 : 0);
      out += buf;
    } else {
      std::string msg = r.error;
      for (auto& ch : msg)
        if (ch == '\n' || ch == '\r') ch = ' ';
      out += "err " + msg.substr(0, 300) + "\n";
    }
  }
  std::snprintf(buf, sizeof buf, "summary %ld %.6f %.6f\n", sent, elapsed, lag);
  out += buf;
  std::cout << out << std::flush;
  return 0;
}
