// cpp-controller: a fixed-rate control loop shaped like a ros2_control controller, asking an
// srpo-server for every command.
//
//   cpp-controller --service robot1/policy [--rate-hz 1000] [--ticks 5000] [--deadline-us 500]
//                  [--timeout-ms 1000] [--wait block|spin] [--block-spin-us 20]
//                  [--domain D] [--iox-root R]
//   cpp-controller --service robot1/policy --ping 20000 [--wait spin] [--warmup 1000]
//                  [--gap-us 0] [--samples]       # round trips: percentiles, or every sample
//
// Each tick is what a ros2_control controller's update() does: read the state interfaces,
// compute the command (here: one request to the server, refused by the server past the tick's
// deadline), write the command interfaces. A tick without a fresh action (timeout, server
// gone, deadline missed) holds the last command and is counted. Prints one JSON line.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <srpo_client.hpp>

namespace {

using Clock = std::chrono::steady_clock;

// The hardware the controller drives: a state it reads, a command it writes. A stand-in for
// ros2_control's state and command interfaces (here a point that drifts toward the command).
struct Hardware {
  std::vector<float> state;
  std::vector<float> command;
  void read_state(float* out) const { std::copy(state.begin(), state.end(), out); }
  void write_command(const float* in, std::size_t n) {
    std::copy(in, in + n, command.begin());
    for (std::size_t i = 0; i < state.size(); ++i)
      state[i] = 0.99f * state[i] + 0.01f * command[i % command.size()];
  }
};

// The controller: configured once, then update() every period.
class PolicyController {
 public:
  PolicyController(srpo::Client client, std::chrono::microseconds deadline)
      : client_(std::move(client)), deadline_(deadline),
        obs_(client_.obs_dim()), action_(client_.act_dim()) {}

  std::size_t obs_dim() const { return obs_.size(); }
  std::size_t act_dim() const { return action_.size(); }

  // read state -> act -> write command, within the tick's deadline
  void update(Hardware& hw) {
    hw.read_state(obs_.data());
    const uint64_t deadline = srpo_unix_now_ns() + static_cast<uint64_t>(deadline_.count()) * 1000;
    const auto t0 = Clock::now();
    auto answer = client_.act_with_deadline(obs_, deadline, action_);
    latencies_ns_.push_back(std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now() - t0).count());
    if (answer) {
      ++answered_;
      versions_.insert(answer->model_version);
      hw.write_command(action_.data(), action_.size());  // a fresh command
    } else {
      ++failures_[answer.error().code_name()];            // hold the last command
      if (answer.error().rejected == SRPO_REJECTED_DEADLINE_EXPIRED) ++missed_deadlines_;
    }
  }

  void count_late_tick() { ++missed_deadlines_; }

  void report(long ticks) const {
    std::vector<long long> l = latencies_ns_;
    std::sort(l.begin(), l.end());
    auto q = [&](double p) { return l.empty() ? 0.0 : l[std::min(l.size() - 1, std::size_t(p * l.size()))] / 1e3; };
    std::printf("{\"ticks\": %ld, \"answered\": %ld, \"missed_deadlines\": %ld, \"p50_us\": %.2f, \"p99_us\": %.2f, \"model_versions\": [",
                ticks, answered_, missed_deadlines_, q(0.5), q(0.99));
    const char* sep = "";
    for (auto v : versions_) { std::printf("%s%llu", sep, (unsigned long long)v); sep = ", "; }
    std::printf("], \"failures\": {");
    sep = "";
    for (auto& [name, n] : failures_) { std::printf("%s\"%s\": %ld", sep, name.c_str(), n); sep = ", "; }
    std::printf("}}\n");
  }

 private:
  srpo::Client client_;
  std::chrono::microseconds deadline_;
  std::vector<float> obs_, action_;
  std::vector<long long> latencies_ns_;
  long answered_ = 0, missed_deadlines_ = 0;
  std::set<uint64_t> versions_;
  std::map<std::string, long> failures_;
};

// Requests back to back (or `gap` apart): client-side round trips after `warmup` untimed ones,
// as percentiles in JSON, or with `samples` every round trip in ns, one per line (what
// srpo-bench's C++ rows read).
int ping(srpo::Client& client, long n, long warmup, std::chrono::microseconds gap, bool samples) {
  std::vector<float> obs(client.obs_dim(), 0.1f), action(client.act_dim());
  std::vector<long long> ns;
  ns.reserve(n);
  for (long i = 0; i < warmup + n; ++i) {
    if (i >= warmup && gap.count() > 0) std::this_thread::sleep_for(gap);
    const auto t0 = Clock::now();
    auto a = client.act(obs, action);
    const auto t1 = Clock::now();
    if (!a) {
      std::fprintf(stderr, "request %ld: %s: %s\n", i, a.error().code_name(), a.error().message.c_str());
      return 1;
    }
    if (i >= warmup) ns.push_back(std::chrono::duration_cast<std::chrono::nanoseconds>(t1 - t0).count());
  }
  if (samples) {
    for (long long x : ns) std::printf("%lld\n", x);
    return 0;
  }
  std::sort(ns.begin(), ns.end());
  auto q = [&](double p) { return ns.empty() ? 0 : ns[std::min(ns.size() - 1, std::size_t(p * ns.size()))]; };
  std::printf("{\"n\": %zu, \"p50_ns\": %lld, \"p99_ns\": %lld, \"p999_ns\": %lld}\n", ns.size(), q(0.5), q(0.99), q(0.999));
  return 0;
}

bool flag(int argc, char** argv, const char* name) {
  for (int i = 1; i < argc; ++i)
    if (std::strcmp(argv[i], name) == 0) return true;
  return false;
}

const char* arg(int argc, char** argv, const char* name, const char* fallback) {
  for (int i = 1; i + 1 < argc; ++i)
    if (std::strcmp(argv[i], name) == 0) return argv[i + 1];
  return fallback;
}

}  // namespace

int main(int argc, char** argv) {
  if (flag(argc, argv, "--help")) {
      std::puts("usage: cpp-controller --service S [--rate-hz 1000] [--ticks 5000] [--deadline-us 500]\n"
                "                      [--timeout-ms 1000] [--wait block|spin] [--domain D] [--iox-root R]\n"
                "                      [--block-spin-us 20] [--ping N [--warmup 1000] [--gap-us 0] [--samples]]");
      return 0;
  }
  srpo::Options options;
  options.domain = arg(argc, argv, "--domain", "");
  options.iox_root = arg(argc, argv, "--iox-root", "");
  options.timeout = std::chrono::milliseconds(std::atol(arg(argc, argv, "--timeout-ms", "1000")));
  options.block_spin = std::chrono::microseconds(std::atol(arg(argc, argv, "--block-spin-us", "20")));
  options.wait = std::strcmp(arg(argc, argv, "--wait", "block"), "spin") == 0 ? srpo::Wait::Spin : srpo::Wait::Block;
  auto connected = srpo::Client::connect(arg(argc, argv, "--service", "srpo/policy"), options);
  if (!connected) {
    std::fprintf(stderr, "connect: %s: %s\n", connected.error().code_name(), connected.error().message.c_str());
    return 1;
  }
  if (const char* n = arg(argc, argv, "--ping", nullptr))
    return ping(*connected, std::atol(n), std::atol(arg(argc, argv, "--warmup", "1000")),
                std::chrono::microseconds(std::atol(arg(argc, argv, "--gap-us", "0"))), flag(argc, argv, "--samples"));

  const long rate_hz = std::atol(arg(argc, argv, "--rate-hz", "1000"));
  const long ticks = std::atol(arg(argc, argv, "--ticks", "5000"));
  const auto deadline = std::chrono::microseconds(std::atol(arg(argc, argv, "--deadline-us", "500")));
  if (rate_hz <= 0 || ticks <= 0) {
    std::fprintf(stderr, "--rate-hz and --ticks must be positive\n");
    return 2;
  }
  PolicyController controller(std::move(connected).value(), deadline);
  Hardware hw{std::vector<float>(controller.obs_dim(), 0.0f), std::vector<float>(controller.act_dim(), 0.0f)};
  const auto period = std::chrono::nanoseconds(1'000'000'000 / rate_hz);
  auto next = Clock::now();
  for (long t = 0; t < ticks; ++t) {
    controller.update(hw);
    next += period;
    if (Clock::now() > next) {
      controller.count_late_tick();  // the tick overran its period
      next = Clock::now();
    }
    std::this_thread::sleep_until(next);
  }
  controller.report(ticks);
  return 0;
}
