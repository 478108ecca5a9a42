// koopline-grpc-front: the gRPC side of `koopline serve`, compiled (KOOPLINE_GRPC_FRONT).
//
// grpcio's Python server costs about 0.7 ms of interpreter time per call before the service
// does any work, and it leaves the calls it has not picked up yet in the gRPC core's queue,
// where nobody can see how long they have waited (past saturation the core cancels them).
// This program serves koopline.v1.QualityControl, grpc.health.v1 and reflection with gRPC's
// C++ callback API, stamps every call as it arrives, and hands it to the serve process over
// one Unix stream socket (the serve process listens; this program connects), where the
// admission gate, the engine and the metrics are the same as for every other post.  It knows
// nothing of the model, the state or the line: it moves bytes and statuses.
//
// Usage: koopline-grpc-front --listen HOST:PORT --backend PATH --max-message BYTES
//                            [--reuse-port 0|1] [--protocol N]
// --protocol: the frame protocol the serve process speaks; another than kProtocol (below)
// exits with status 2 before anything is bound (a prebuilt front of another version).
// Once the port is bound it sends a BOUND frame with the port; it exits when the backend
// socket closes, when told to stop, and with its parent (PR_SET_PDEATHSIG).
//
// Frames, both ways: u32 length (little endian) of what follows, u8 kind, the payload.
//   front -> serve   1 CALL   u64 id, i64 arrival_ns and i64 deadline_ns (CLOCK_MONOTONIC,
//                             deadline 0: none), u16 n, n x (u16 len, key, u32 len, value)
//                             of the call's text metadata (authorization, idempotency-key,
//                             x-request-id), then the MeasurementRequest's bytes
//                    6 BOUND  u32 port
//   serve -> front   2 OK     u64 id, u8 flags (1: replayed), the MeasurementResponse's bytes
//                    3 ERROR  u64 id, u8 status code, u32 len, message, u16 n, n x (u16 len,
//                             key, u32 len, value) trailing metadata
//                    4 HEALTH u8 serving (0 or 1)
//                    5 STOP   u32 grace_ms: stop taking calls, finish those in flight, exit
//                    7 PACE   u32 per_ahead_us, u32 own_us, u32 max_in_flight,
//                             u32 default_deadline_us, u32 headroom (per mille),
//                             u32 others: the admission gate's pace and bounds, and the
//                             posts in flight there that this front did not hand over
//                             (HTTP's), sent whenever that count changes (below)
//   front -> serve   8 REFUSED u8 reason (0: queue, 1: in_flight), i64 arrival_ns,
//                             u32 answer_ns (arrival to Finish), u32 ahead
//
// Admission on arrival.  Past saturation the serve process's one interpreter thread is
// busy computing, and a call it has to refuse waits for it like any other.  So this program
// refuses at once what the admission gate would refuse on arrival (service/admission.py):
// given the gate's pace (PACE: a post ahead costs per_ahead, this one own, at most
// max_in_flight in flight), a call with n posts ahead (the calls already handed over and
// not answered, and the others the serve process last reported) is
// refused with RESOURCE_EXHAUSTED when n >= max_in_flight, or when n x per_ahead, counted
// 1 / (1 - headroom) times over (the gate's margin for posts ahead that run slower than
// their mean), plus own exceeds its deadline (the client's, capped at the default), with
// the gate's message and trailing metadata; the serve process hears of each refusal
// (REFUSED, for its metrics).
// Before the first PACE, and while per_ahead is 0, every call is handed over; the serve
// process's gate still judges every call it receives.

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <poll.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <csignal>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <iostream>
#include <mutex>
#include <string>
#include <thread>
#include <unordered_map>
#include <utility>
#include <vector>

#include "koopline.grpc.pb.h"

namespace {

constexpr int kProtocol = 3;  // the frames below; service/grpc_api/native.py PROTOCOL
constexpr uint8_t kCall = 1, kOk = 2, kError = 3, kHealth = 4, kStop = 5, kBound = 6,
                  kPace = 7, kRefused = 8;
const char* kForwarded[] = {"authorization", "idempotency-key", "x-request-id"};
const char* kServiceName = "koopline.v1.QualityControl";

int64_t mono_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<int64_t>(ts.tv_sec) * 1000000000LL + ts.tv_nsec;
}

template <typename T>
void put(std::string& b, T v) {
  b.append(reinterpret_cast<const char*>(&v), sizeof v);  // x86-64 and arm64: little endian
}

void put_str16(std::string& b, const std::string& s) {
  put<uint16_t>(b, static_cast<uint16_t>(s.size()));
  b += s;
}

void put_str32(std::string& b, const std::string& s) {
  put<uint32_t>(b, static_cast<uint32_t>(s.size()));
  b += s;
}

struct Reader {  // bounds-checked reads of one frame's payload
  const char* p;
  const char* end;
  bool ok = true;
  template <typename T>
  T get() {
    T v{};
    if (end - p < static_cast<long>(sizeof v)) {
      ok = false;
      return v;
    }
    std::memcpy(&v, p, sizeof v);
    p += sizeof v;
    return v;
  }
  std::string str(size_t n) {
    if (static_cast<size_t>(end - p) < n) {
      ok = false;
      return {};
    }
    std::string s(p, n);
    p += n;
    return s;
  }
};

// The serve process's socket.  Writes never block a gRPC thread: while the serve process
// is busy (or stopped) it does not read, the socket's buffer fills, and a blocking send of
// a CALL or REFUSED frame would hold the thread that should be refusing the next calls at
// once (measured with the serve process frozen at 1600 calls/s: refusals answered after
// 1-4 s).  A frame is sent at once where the socket takes it whole; otherwise it, and
// every frame after it, waits in an in-memory queue, in order, that a writer thread of its
// own flushes as the socket drains.
class Backend {
 public:
  explicit Backend(int fd) : fd_(fd), writer_([this] { flush_loop(); }) {}

  ~Backend() {
    {
      std::lock_guard<std::mutex> g(write_mu_);
      closing_ = true;
    }
    cv_.notify_all();
    writer_.join();
  }

  // false once the socket failed (the serve process is gone), or the queue is past its
  // bound (it has not read for far longer than any deadline)
  bool send(uint8_t kind, const std::string& payload) {
    std::string frame;
    frame.reserve(5 + payload.size());
    put<uint32_t>(frame, static_cast<uint32_t>(1 + payload.size()));
    frame.push_back(static_cast<char>(kind));
    frame += payload;
    std::lock_guard<std::mutex> g(write_mu_);
    if (broken_) return false;
    size_t off = 0;
    if (queued_.empty()) {
      if (!write_some(frame.data(), frame.size(), &off)) return false;
      if (off == frame.size()) return true;
    }
    if (queued_.size() - sent_ + frame.size() - off > kMaxQueued) return fail();
    queued_.append(frame, off, std::string::npos);
    cv_.notify_one();
    return true;
  }

  // one frame: false at end of stream or on a malformed length
  bool recv(uint8_t* kind, std::string* payload) {
    uint32_t len = 0;
    if (!read_all(reinterpret_cast<char*>(&len), sizeof len) || len == 0 || len > (64u << 20))
      return false;
    std::string buf(len, '\0');
    if (!read_all(buf.data(), len)) return false;
    *kind = static_cast<uint8_t>(buf[0]);
    payload->assign(buf, 1, std::string::npos);
    return true;
  }

 private:
  bool read_all(char* p, size_t n) {
    while (n > 0) {
      ssize_t r = ::read(fd_, p, n);
      if (r < 0 && errno == EINTR) continue;
      if (r <= 0) return false;
      p += r;
      n -= static_cast<size_t>(r);
    }
    return true;
  }

  // the writer thread: waits for the socket to drain, then sends what is queued
  void flush_loop() {
    std::unique_lock<std::mutex> g(write_mu_);
    while (true) {
      cv_.wait(g, [&] { return closing_ || (!queued_.empty() && !broken_); });
      if (closing_) return;
      g.unlock();
      pollfd p{fd_, POLLOUT, 0};
      ::poll(&p, 1, 100);
      g.lock();
      if (!queued_.empty() && !broken_ && write_some(queued_.data(), queued_.size(), &sent_) &&
          sent_ == queued_.size()) {
        queued_.clear();
        sent_ = 0;
      }
    }
  }

  // sends data[*off, n) without blocking, as far as the socket takes it (under write_mu_);
  // false when the socket failed (see fail)
  bool write_some(const char* data, size_t n, size_t* off) {
    while (*off < n) {
      ssize_t w = ::send(fd_, data + *off, n - *off, MSG_NOSIGNAL | MSG_DONTWAIT);
      if (w > 0) {
        *off += static_cast<size_t>(w);
      } else if (w < 0 && errno == EINTR) {
        continue;
      } else if (w < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
        return true;
      } else {
        return fail();
      }
    }
    return true;
  }

  // the socket is given up (under write_mu_): shut down, so that the reader sees the end
  // and every call waiting for an answer is answered; returns false
  bool fail() {
    broken_ = true;
    ::shutdown(fd_, SHUT_RDWR);
    return false;
  }

  // bytes of frames the queue may hold (far more than max_in_flight calls and the
  // refusals of minutes at thousands a second)
  static constexpr size_t kMaxQueued = 256u << 20;
  int fd_;
  std::mutex write_mu_;
  std::condition_variable cv_;
  std::string queued_;  // frames, in order, not yet taken by the socket from sent_ on
  size_t sent_ = 0;
  bool broken_ = false, closing_ = false;
  std::thread writer_;  // last: started once the members above exist
};

struct Pending {
  grpc::CallbackServerContext* ctx;
  koopline::v1::MeasurementResponse* resp;
  grpc::ServerUnaryReactor* reactor;
};

struct Pace {  // the admission gate's, from the last PACE frame
  int64_t per_ahead_ns = 0;
  int64_t own_ns = 0;
  uint64_t max_in_flight = 0;
  int64_t default_deadline_ns = 0;
  int64_t headroom_permille = 0;
  uint64_t others = 0;  // posts in flight in the serve process that this front did not hand over
};

std::string fixed1(double v) {
  char b[32];
  std::snprintf(b, sizeof b, "%.1f", v);
  return b;
}

class Front final : public koopline::v1::QualityControl::CallbackService {
 public:
  explicit Front(Backend* backend) : backend_(backend) {}

  void set_pace(const Pace& p) {
    std::lock_guard<std::mutex> g(mu_);
    pace_ = p;
  }

  grpc::ServerUnaryReactor* PostMeasurements(grpc::CallbackServerContext* ctx,
                                             const koopline::v1::MeasurementRequest* req,
                                             koopline::v1::MeasurementResponse* resp) override {
    const int64_t arrival = mono_ns();
    auto* reactor = ctx->DefaultReactor();
    int64_t deadline = 0;
    const auto dl = ctx->deadline();
    if (dl != std::chrono::system_clock::time_point::max()) {
      const auto left = std::chrono::duration_cast<std::chrono::nanoseconds>(
          dl - std::chrono::system_clock::now()).count();
      deadline = arrival + left;
    }
    std::string payload;
    const uint64_t id = next_id_.fetch_add(1);
    put<uint64_t>(payload, id);
    put<int64_t>(payload, arrival);
    put<int64_t>(payload, deadline);
    std::vector<std::pair<std::string, std::string>> md;
    for (const char* key : kForwarded) {
      auto range = ctx->client_metadata().equal_range(key);
      for (auto it = range.first; it != range.second; ++it)
        md.emplace_back(key, std::string(it->second.data(), it->second.size()));
    }
    put<uint16_t>(payload, static_cast<uint16_t>(md.size()));
    for (const auto& [k, v] : md) {
      put_str16(payload, k);
      put_str32(payload, v);
    }
    if (!req->AppendToString(&payload)) {
      reactor->Finish(grpc::Status(grpc::StatusCode::INTERNAL, "cannot re-encode the request"));
      return reactor;
    }
    std::string refusal;
    uint8_t reason = 0;
    uint64_t ahead = 0;
    {
      std::lock_guard<std::mutex> g(mu_);
      if (gone_) {
        reactor->Finish(grpc::Status(grpc::StatusCode::UNAVAILABLE,
                                     "the service process is not answering; retry later"));
        return reactor;
      }
      ahead = pending_.size() + pace_.others;
      refusal = admission(ahead, deadline == 0 ? 0 : deadline - arrival, &reason);
      if (refusal.empty()) pending_.emplace(id, Pending{ctx, resp, reactor});
    }
    if (!refusal.empty()) {
      ctx->AddTrailingMetadata("koopline-error", "overloaded");
      ctx->AddTrailingMetadata("retry-after", "1");
      reactor->Finish(grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED, refusal));
      std::string note;
      put<uint8_t>(note, reason);
      put<int64_t>(note, arrival);
      put<uint32_t>(note, static_cast<uint32_t>(std::min<int64_t>(mono_ns() - arrival, UINT32_MAX)));
      put<uint32_t>(note, static_cast<uint32_t>(ahead));
      if (!backend_->send(kRefused, note)) fail_all();
      return reactor;
    }
    if (!backend_->send(kCall, payload)) fail_all();
    return reactor;
  }

  // the admission gate's refusal on arrival ("" admits; `client_ns` 0: no client deadline),
  // in the gate's words (service/admission.py); under mu_
  std::string admission(uint64_t ahead, int64_t client_ns, uint8_t* reason) const {
    const Pace& p = pace_;
    if (p.per_ahead_ns <= 0 || ahead == 0) return {};
    if (p.max_in_flight > 0 && ahead >= p.max_in_flight) {
      *reason = 1;
      return "refused at once: " + std::to_string(p.max_in_flight) +
             " posts are in flight (KOOPLINE_MAX_IN_FLIGHT); retry later";
    }
    int64_t deadline = p.default_deadline_ns;
    if (client_ns > 0 && client_ns < deadline) deadline = client_ns;
    // ahead x per_ahead / (1 - headroom) + own <= deadline, in integers (headroom < 1000)
    const int64_t queue = static_cast<int64_t>(ahead) * p.per_ahead_ns;
    if (queue * 1000 <= (deadline - p.own_ns) * (1000 - p.headroom_permille)) return {};
    *reason = 0;
    return "refused at once: " + std::to_string(ahead) +
           " posts ahead would keep this one from finishing within its " +
           fixed1(deadline / 1e6) + " ms deadline (about " + fixed1(p.per_ahead_ns / 1e6) +
           " ms each); retry later";
  }

  // the serve process's answer to call `id`
  void answer(Reader& r, bool ok) {
    const uint64_t id = r.get<uint64_t>();
    Pending p{};
    {
      std::lock_guard<std::mutex> g(mu_);
      auto it = pending_.find(id);
      if (it == pending_.end()) return;
      p = it->second;
      pending_.erase(it);
    }
    if (ok) {
      const uint8_t flags = r.get<uint8_t>();
      if (!r.ok || !p.resp->ParseFromArray(r.p, static_cast<int>(r.end - r.p))) {
        p.reactor->Finish(grpc::Status(grpc::StatusCode::INTERNAL, "malformed answer"));
        return;
      }
      if (flags & 1) p.ctx->AddTrailingMetadata("idempotent-replayed", "true");
      p.reactor->Finish(grpc::Status::OK);
      return;
    }
    const auto code = static_cast<grpc::StatusCode>(r.get<uint8_t>());
    const std::string message = r.str(r.get<uint32_t>());
    const uint16_t n = r.get<uint16_t>();
    for (uint16_t i = 0; i < n && r.ok; ++i) {
      std::string k = r.str(r.get<uint16_t>());
      std::string v = r.str(r.get<uint32_t>());
      if (r.ok) p.ctx->AddTrailingMetadata(k, v);
    }
    if (!r.ok) {
      p.reactor->Finish(grpc::Status(grpc::StatusCode::INTERNAL, "malformed answer"));
      return;
    }
    p.reactor->Finish(grpc::Status(code, message));
  }

  // the backend is gone: every call waiting for it, and every later one, is UNAVAILABLE
  void fail_all() {
    std::unordered_map<uint64_t, Pending> pending;
    {
      std::lock_guard<std::mutex> g(mu_);
      gone_ = true;
      pending.swap(pending_);
    }
    for (auto& [id, p] : pending)
      p.reactor->Finish(grpc::Status(grpc::StatusCode::UNAVAILABLE,
                                     "the service process is not answering; retry later"));
  }

 private:
  Backend* backend_;
  std::atomic<uint64_t> next_id_{1};
  std::mutex mu_;
  Pace pace_;
  bool gone_ = false;
  std::unordered_map<uint64_t, Pending> pending_;
};

int connect_unix(const std::string& path) {
  int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return -1;
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  if (path.size() >= sizeof addr.sun_path) {
    close(fd);
    errno = ENAMETOOLONG;
    return -1;
  }
  std::memcpy(addr.sun_path, path.c_str(), path.size() + 1);
  if (connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) {
    close(fd);
    return -1;
  }
  return fd;
}

int usage(const std::string& why) {
  std::cerr << "koopline-grpc-front: " << why
            << "\nusage: koopline-grpc-front --listen HOST:PORT --backend PATH "
               "--max-message BYTES [--reuse-port 0|1] [--protocol N]" << std::endl;
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  prctl(PR_SET_PDEATHSIG, SIGTERM);  // never outlive the serve process
  std::string listen, backend_path;
  long max_message = -1;
  int reuse_port = 0;
  int protocol = kProtocol;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (i + 1 >= argc) return usage("missing a value after " + a);
    const std::string v = argv[++i];
    try {
      if (a == "--listen") listen = v;
      else if (a == "--backend") backend_path = v;
      else if (a == "--max-message") max_message = std::stol(v);
      else if (a == "--reuse-port") reuse_port = std::stoi(v);
      else if (a == "--protocol") protocol = std::stoi(v);
      else return usage("unknown option " + a);
    } catch (const std::exception&) {
      return usage("not a number for " + a + ": " + v);
    }
  }
  if (listen.empty() || backend_path.empty() || max_message <= 0 || max_message > INT32_MAX)
    return usage("--listen, --backend and a positive --max-message are required");
  if (protocol != kProtocol)
    return usage("the serve process speaks frame protocol " + std::to_string(protocol) +
                 ", this front " + std::to_string(kProtocol) + ": rebuild it for this version");

  const int fd = connect_unix(backend_path);
  if (fd < 0) {
    std::cerr << "koopline-grpc-front: cannot connect to " << backend_path << ": "
              << std::strerror(errno) << std::endl;
    return 3;
  }
  Backend backend(fd);
  Front front(&backend);
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, reuse_port ? 1 : 0);
  builder.SetMaxReceiveMessageSize(static_cast<int>(max_message));
  builder.AddListeningPort(listen, grpc::InsecureServerCredentials(), &port);
  builder.RegisterService(&front);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::cerr << "koopline-grpc-front: cannot bind the gRPC port " << listen << std::endl;
    return 4;
  }
  auto* health = server->GetHealthCheckService();
  health->SetServingStatus(false);  // NOT_SERVING until the serve process says it is ready
  {
    std::string p;
    put<uint32_t>(p, static_cast<uint32_t>(port));
    if (!backend.send(kBound, p)) return 5;
  }

  std::atomic<uint32_t> grace_ms{0};
  std::atomic<bool> stop{false};
  std::thread reader([&] {
    uint8_t kind = 0;
    std::string payload;
    while (backend.recv(&kind, &payload)) {
      Reader r{payload.data(), payload.data() + payload.size()};
      if (kind == kOk || kind == kError) {
        front.answer(r, kind == kOk);
      } else if (kind == kHealth) {
        const bool serving = r.get<uint8_t>() != 0;
        health->SetServingStatus(serving);
        health->SetServingStatus(kServiceName, serving);
      } else if (kind == kPace) {
        Pace p;
        p.per_ahead_ns = static_cast<int64_t>(r.get<uint32_t>()) * 1000;
        p.own_ns = static_cast<int64_t>(r.get<uint32_t>()) * 1000;
        p.max_in_flight = r.get<uint32_t>();
        p.default_deadline_ns = static_cast<int64_t>(r.get<uint32_t>()) * 1000;
        p.headroom_permille = std::min<uint32_t>(r.get<uint32_t>(), 1000);
        p.others = r.get<uint32_t>();
        if (r.ok) front.set_pace(p);
      } else if (kind == kStop) {  // go on reading: the calls in flight get their answers
        grace_ms = r.get<uint32_t>();
        stop = true;
      }
    }
    front.fail_all();  // the serve process is gone (or the socket was shut down below)
    stop = true;
  });
  while (!stop) std::this_thread::sleep_for(std::chrono::milliseconds(20));
  health->SetServingStatus(false);
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::milliseconds(grace_ms.load()));
  front.fail_all();
  ::shutdown(fd, SHUT_RDWR);
  reader.join();
  return 0;
}
