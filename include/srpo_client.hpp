// srpo_client.hpp: a header-only C++17 wrapper over the C ABI of srpo-client (srpo_client.h).
//
//   auto client = srpo::Client::connect("robot1/policy");
//   if (!client) { std::cerr << client.error().message << "\n"; return 1; }
//   std::array<float, 17> obs{};  std::array<float, 6> action{};
//   if (auto a = client->act(obs, action)) use(action, a->model_version);
//   else if (a.error().code == SRPO_CODE_TIMEOUT) hold_last_command();
//
// Errors are values, not exceptions: every call returns an srpo::Result<T> holding either the
// value or an srpo::Error (code, the server's rejection status, message). A controller's
// update() runs in a real-time loop where a timeout or a replaced server is an ordinary tick
// to handle, not an exceptional one, and where unwinding (which may allocate and take locks)
// is unwelcome; a Result is checked in place and costs nothing on success. No call allocates
// on success; a failure copies its message into the Error.
//
// Threads: a Client belongs to the thread that connected it. Calls from another thread return
// SRPO_CODE_WRONG_THREAD (and destroying it there leaks the connection rather than touch it):
// connect one Client per controller thread.
#ifndef SRPO_CLIENT_HPP
#define SRPO_CLIENT_HPP

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <utility>
#include <variant>

#include "srpo_client.h"

namespace srpo {

/// Why a call failed.
struct Error {
  /// What kind of failure (SRPO_CODE_*).
  SrpoCode code = SRPO_CODE_OK;
  /// With SRPO_CODE_REJECTED: the server's status (SRPO_REJECTED_*).
  uint32_t rejected = SRPO_REJECTED_NONE;
  /// The library's message (srpo_last_error at the time of the failure).
  std::string message;

  /// "SRPO_CODE_TIMEOUT", ...
  const char* code_name() const noexcept { return srpo_code_name(static_cast<int32_t>(code)); }

  /// The failure of the call that just returned `code` on this thread.
  static Error last(SrpoCode code, uint32_t rejected = SRPO_REJECTED_NONE) {
    return Error{code, rejected, srpo_last_error()};
  }
};

/// A value or an Error (an expected-like type; std::expected is C++23).
template <class T>
class [[nodiscard]] Result {
 public:
  Result(T value) : v_(std::in_place_index<0>, std::move(value)) {}
  Result(Error error) : v_(std::in_place_index<1>, std::move(error)) {}

  bool ok() const noexcept { return v_.index() == 0; }
  explicit operator bool() const noexcept { return ok(); }
  /// The value; only when ok().
  T& value() & { return std::get<0>(v_); }
  const T& value() const& { return std::get<0>(v_); }
  T&& value() && { return std::get<0>(std::move(v_)); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }
  T& operator*() & { return value(); }
  /// The error; only when !ok().
  const Error& error() const { return std::get<1>(v_); }

 private:
  std::variant<T, Error> v_;
};

/// What an answer says besides the action values.
using Answer = SrpoAnswer;
/// The server's status.
using ServerStatus = SrpoServerStatus;

/// How to wait for answers.
enum class Wait : uint32_t { Spin = SRPO_WAIT_SPIN, Block = SRPO_WAIT_BLOCK };

/// Connection options; the defaults are the library's (srpo_options_default).
struct Options {
  std::chrono::nanoseconds timeout{srpo_options_default().timeout_ns};
  std::chrono::nanoseconds connect_timeout{srpo_options_default().connect_timeout_ns};
  Wait wait = static_cast<Wait>(srpo_options_default().wait);
  std::chrono::nanoseconds block_spin{srpo_options_default().block_spin_ns};
  /// Dims this controller is written for (0: accept the service's).
  uint32_t expect_obs_dim = 0;
  uint32_t expect_act_dim = 0;
  /// iceoryx2 domain and root directory (empty: the defaults); must match the server's.
  std::string domain;
  std::string iox_root;
};

/// A connection to one srpo-server; move-only, closed when destroyed.
class Client {
 public:
  /// Connects to the server of `service`, waiting up to options.connect_timeout for one.
  static Result<Client> connect(const std::string& service, const Options& options = Options()) {
    SrpoOptions o = srpo_options_default();
    o.timeout_ns = static_cast<uint64_t>(options.timeout.count());
    o.connect_timeout_ns = static_cast<uint64_t>(options.connect_timeout.count());
    o.wait = static_cast<uint32_t>(options.wait);
    o.block_spin_ns = static_cast<uint64_t>(options.block_spin.count());
    o.expect_obs_dim = options.expect_obs_dim;
    o.expect_act_dim = options.expect_act_dim;
    o.domain = options.domain.empty() ? nullptr : options.domain.c_str();
    o.iox_root = options.iox_root.empty() ? nullptr : options.iox_root.c_str();
    SrpoClient* handle = nullptr;
    SrpoCode code = srpo_client_connect(service.c_str(), &o, &handle);
    if (code != SRPO_CODE_OK) return Error::last(code);
    return Client(handle);
  }

  Client(Client&& other) noexcept : handle_(std::exchange(other.handle_, nullptr)) {}
  Client& operator=(Client&& other) noexcept {
    if (this != &other) {
      srpo_client_close(handle_);
      handle_ = std::exchange(other.handle_, nullptr);
    }
    return *this;
  }
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;
  ~Client() { srpo_client_close(handle_); }

  /// Observation and action widths of the service.
  std::size_t obs_dim() const noexcept { return srpo_client_obs_dim(handle_); }
  std::size_t act_dim() const noexcept { return srpo_client_act_dim(handle_); }

  /// The action for one observation (obs_len == obs_dim) into action (>= act_dim values).
  Result<Answer> act(const float* obs, std::size_t obs_len, float* action, std::size_t action_len) {
    return act_with_deadline(obs, obs_len, 0, action, action_len);
  }
  /// As act(), refused by the server after deadline_unix_ns (srpo_unix_now_ns() + budget).
  Result<Answer> act_with_deadline(const float* obs, std::size_t obs_len, uint64_t deadline_unix_ns,
                                   float* action, std::size_t action_len) {
    Answer a{};
    SrpoCode code = srpo_client_act_with_deadline(handle_, obs, obs_len, deadline_unix_ns, action,
                                                  action_len, &a);
    if (code != SRPO_CODE_OK) return Error::last(code, a.rejected);
    return a;
  }
  /// Containers with data() and size() (std::vector<float>, std::array<float, N>, ...).
  template <class Obs, class Action>
  Result<Answer> act(const Obs& obs, Action& action) {
    return act(obs.data(), obs.size(), action.data(), action.size());
  }
  template <class Obs, class Action>
  Result<Answer> act_with_deadline(const Obs& obs, uint64_t deadline_unix_ns, Action& action) {
    return act_with_deadline(obs.data(), obs.size(), deadline_unix_ns, action.data(), action.size());
  }

  /// Up to 64 observations, row-major [count][obs_dim], answered as one batch into
  /// [count][act_dim]; the Answer's count is the rows answered.
  Result<Answer> act_batch(const float* obs, std::size_t obs_len, float* actions, std::size_t actions_len) {
    Answer a{};
    SrpoCode code = srpo_client_act_batch(handle_, obs, obs_len, actions, actions_len, &a);
    if (code != SRPO_CODE_OK) return Error::last(code, a.rejected);
    return a;
  }

  /// The server's status: model version, dims, uptime, counters, service-time percentiles.
  Result<ServerStatus> status() {
    ServerStatus s{};
    SrpoCode code = srpo_client_status(handle_, &s);
    if (code != SRPO_CODE_OK) return Error::last(code);
    return s;
  }

  /// The C handle, for calls this wrapper does not cover.
  SrpoClient* handle() const noexcept { return handle_; }

 private:
  explicit Client(SrpoClient* handle) noexcept : handle_(handle) {}
  SrpoClient* handle_ = nullptr;
};

}  // namespace srpo

#endif  // SRPO_CLIENT_HPP
