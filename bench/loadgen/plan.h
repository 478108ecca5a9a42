// The plan, the product sequencing and the open-loop schedule shared by the compiled load
// generators (grpc_loadgen.cc, http_loadgen.cc): standard C++17 only.
//
// Plan (stdin, one item per line; see grpc_loadgen.cc for the whole protocol):
//   "target <host:port>" "line <id>" "prefix <p>" "token <t>" "transit <s>"
//   "connections <n>" (HTTP keep-alive connections / gRPC channels)
//   the measured load, either fixed: "rate <r>" "duration <s>"
//                    or phased: one "phase <rate_rps> <duration_s>" line per phase, in order
//   "warmup <s>" (unrecorded, at "rate"), "stages <N>", "inputs <k> <name>...",
//   "qualities <k> <name>...", "product <values>..." lines, then "end".
// A bad plan: a message on stderr naming the problem, exit status 2.

#pragma once

#include <time.h>

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <deque>
#include <iostream>
#include <mutex>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

namespace loadplan {

// The program's name in its messages ("koopline-grpc-loadgen: ...").
inline std::string& program() {
  static std::string name = "koopline-loadgen";
  return name;
}

[[noreturn]] inline void die(const std::string& what) {
  std::cerr << program() << ": " << what << std::endl;
  std::exit(2);
}

// CLOCK_MONOTONIC in nanoseconds (the clock timerfd and epoll wait on).
inline long long now_ns() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<long long>(ts.tv_sec) * 1000000000LL + ts.tv_nsec;
}

struct StageData {
  std::vector<double> x;  // inputs, in the plan's order of names
  std::vector<double> y;  // qualities; NaN: not measured
};

struct Phase {
  double rate, seconds;
};

//: at most this many posts in one run (a typo in a rate should not exhaust memory)
constexpr double kMaxPosts = 5e7;

struct Plan {
  double rate = 0, warmup = 0, duration = 0, transit = 0.2;
  std::string target, line = "default", prefix = "lt", token;
  int stages = 0;
  int connections = 0;  // 0: the program's default
  std::vector<Phase> phases;  // empty: the fixed "rate"/"duration" run
  std::vector<std::vector<std::string>> inputs, qualities;  // per stage
  std::vector<std::vector<StageData>> products;             // product -> stage

  bool phased() const { return !phases.empty(); }
  // the measured run's segments: the phases, or the one fixed-rate segment
  std::vector<Phase> measured() const {
    return phased() ? phases : std::vector<Phase>{{rate, duration}};
  }
};

// Posts of a segment: int(seconds * rate), as the Python clients count them.
inline long posts_of(const Phase& p) { return static_cast<long>(p.seconds * p.rate); }

// A plan number: the whole token must be a finite decimal ("nan" where `allow_nan`).
inline double number(const std::string& tok, const std::string& what, bool allow_nan = false) {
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

inline double number_of(std::istringstream& ls, const std::string& what) {
  std::string tok;
  ls >> tok;
  return number(tok, what);
}

inline int integer_of(std::istringstream& ls, const std::string& what, int lo, int hi) {
  std::string tok, extra;
  ls >> tok;
  char* end = nullptr;
  long v = std::strtol(tok.c_str(), &end, 10);
  if (tok.empty() || end != tok.c_str() + tok.size() || v < lo || v > hi || (ls >> extra))
    die("plan: '" + what + "' must be an integer " + std::to_string(lo) + ".." +
        std::to_string(hi) + ", got '" + tok + "'");
  return static_cast<int>(v);
}

inline Plan read_plan(std::istream& in) {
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
    else if (key == "connections") p.connections = integer_of(ls, key, 1, 10000);
    else if (key == "phase") {
      const std::string what = "phase " + std::to_string(p.phases.size() + 1);
      std::string r, d, extra;
      if (!(ls >> r >> d) || (ls >> extra))
        die("plan: " + what + ": expected 'phase <rate_rps> <duration_s>', got '" + line + "'");
      Phase ph{number(r, what + " rate"), number(d, what + " duration")};
      if (!(ph.rate > 0) || !(ph.seconds > 0))
        die("plan: " + what + ": rate and duration must be > 0, got '" + line + "'");
      p.phases.push_back(ph);
    } else if (key == "stages") {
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
  if (p.phased()) {
    if (p.duration != 0)
      die("plan: 'duration' and 'phase' lines exclude each other (a fixed-rate run, or phases)");
    if (p.warmup < 0) die("plan: warmup must be >= 0");
    if (p.warmup > 0 && !(p.rate > 0)) die("plan: 'warmup' needs 'rate' (the warm-up's rate) > 0");
  } else if (!(p.rate > 0) || !(p.duration > 0) || p.warmup < 0) {
    die("plan: rate and duration must be > 0");
  }
  double posts = p.warmup * p.rate;
  for (const auto& ph : p.measured()) posts += ph.seconds * ph.rate;
  if (posts > kMaxPosts)
    die("plan: " + std::to_string(static_cast<long long>(posts)) + " posts in all, more than " +
        std::to_string(static_cast<long long>(kMaxPosts)));
  if (p.transit < 0) die("plan: transit must be >= 0");
  if (p.target.empty()) die("plan: no target");
  if (p.stages == 0 || p.products.empty()) die("plan: no stages or no products");
  return p;
}

// Which stage post comes next: a due later stage of a product in the line, else a new one
// (thread-safe; times in now_ns()).
class Sequencer {
 public:
  explicit Sequencer(const Plan& plan) : plan_(plan) {}
  // (product index, stage 1-based)
  std::pair<long, int> next(long long now) {
    std::lock_guard<std::mutex> g(mu_);
    if (!due_.empty() && due_.front().when <= now) {
      auto d = due_.front();
      due_.pop_front();
      return {d.product, d.stage};
    }
    return {next_++, 1};
  }
  // The answer of `product`'s post at `stage` came back accepted at `now`.
  void done(long product, int stage, long long now) {
    if (stage >= plan_.stages) return;
    long long when = now + static_cast<long long>(plan_.transit * 1e9);
    std::lock_guard<std::mutex> g(mu_);
    due_.push_back({when, product, stage + 1});
  }

 private:
  struct Due {
    long long when;
    long product;
    int stage;
  };
  const Plan& plan_;
  std::mutex mu_;
  std::deque<Due> due_;
  long next_ = 0;
};

// The open-loop schedule of a run over segments: post i of segment s is due at the
// segment's start + i / rate (seconds from the run's start), whatever the answers did.
class Schedule {
 public:
  explicit Schedule(std::vector<Phase> segments) : seg_(std::move(segments)) {
    for (const auto& s : seg_) total_ += posts_of(s);
    skip_empty();
  }
  long total() const { return total_; }
  bool done() const { return s_ >= seg_.size(); }
  size_t phase() const { return s_; }  // 0-based segment of the next post
  double due_s() const { return start_ + i_ / seg_[s_].rate; }
  void advance() {
    ++i_;
    skip_empty();
  }

 private:
  void skip_empty() {
    while (s_ < seg_.size() && i_ >= posts_of(seg_[s_])) {
      start_ += seg_[s_].seconds;
      ++s_;
      i_ = 0;
    }
  }
  std::vector<Phase> seg_;
  long total_ = 0;
  size_t s_ = 0;
  long i_ = 0;
  double start_ = 0;
};

// JSON string literal of `s` (names and ids of the plan).
inline std::string json_string(const std::string& s) {
  std::string out = "\"";
  for (unsigned char c : s) {
    if (c == '"' || c == '\\') {
      out += '\\';
      out += static_cast<char>(c);
    } else if (c < 0x20) {
      char buf[8];
      std::snprintf(buf, sizeof buf, "\\u%04x", c);
      out += buf;
    } else {
      out += static_cast<char>(c);
    }
  }
  return out + "\"";
}

// A message on one line, at most 300 characters (for the results).
inline std::string one_line(std::string msg) {
  for (auto& ch : msg)
    if (ch == '\n' || ch == '\r') ch = ' ';
  return msg.substr(0, 300);
}

}  // namespace loadplan
