// SPDX-License-Identifier: Apache-2.0
// Thin C++ wrapper over the dpmt C API: RAII handles, exceptions on the C++ side only.
#pragma once

#include <stdexcept>
#include <string>
#include <utility>

#include "dpmt/dpmt.h"

namespace dpmt {

class Error : public std::runtime_error {
 public:
  Error(dpmt_status s, const std::string& msg) : std::runtime_error(msg), status_(s) {}
  dpmt_status status() const { return status_; }

 private:
  dpmt_status status_;
};

inline void check(dpmt_status s) {
  if (s != DPMT_OK) throw Error(s, std::string(dpmt_status_name(s)) + ": " + dpmt_last_error());
}

class Model {
 public:
  explicit Model(const std::string& path) { check(dpmt_model_load_file(path.c_str(), &m_)); }
  Model(const void* data, size_t size) { check(dpmt_model_load_buffer(data, size, &m_)); }
  ~Model() {
    if (m_) dpmt_model_destroy(&m_);
  }
  Model(const Model&) = delete;
  Model& operator=(const Model&) = delete;
  Model(Model&& o) noexcept : m_(std::exchange(o.m_, nullptr)) {}

  const dpmt_model* get() const { return m_; }
  dpmt_model_info info() const {
    dpmt_model_info i{};
    check(dpmt_model_get_info(m_, &i));
    return i;
  }
  dpmt_block_info block(int index) const {
    dpmt_block_info b{};
    check(dpmt_model_get_block(m_, index, &b));
    return b;
  }
  // The kernel this machine runs for the block (a dpmt_conv_kernel_name, "-phase" appended for a
  // phase split: "winograd", "direct-phase", "channel-major", ...).
  std::string block_kernel(int index) const {
    const char* k = dpmt_model_block_kernel(m_, index);
    if (!k) check(DPMT_ERR_INVALID_ARGUMENT);
    return k;
  }
  std::string provenance(const char* key) const {
    const char* v = nullptr;
    check(dpmt_model_get_provenance(m_, key, &v));
    return v;
  }
  size_t session_bytes(int window, int horizon, int threads = 1,
                       dpmt_precision precision = DPMT_PRECISION_FP32) const {
    dpmt_session_config c{window, horizon, threads, precision};
    size_t b = 0;
    check(dpmt_session_memory_size(m_, &c, &b, nullptr));
    return b;
  }

 private:
  dpmt_model* m_ = nullptr;
};

class Session {
 public:
  Session(const Model& model, int window, int horizon, int threads = 1, void* memory = nullptr,
          size_t memory_size = 0, dpmt_precision precision = DPMT_PRECISION_FP32) {
    dpmt_session_config c{window, horizon, threads, precision};
    check(dpmt_session_create(model.get(), &c, memory, memory_size, &s_));
  }
  ~Session() {
    if (s_) dpmt_session_destroy(&s_);
  }
  Session(const Session&) = delete;
  Session& operator=(const Session&) = delete;
  Session(Session&& o) noexcept : s_(std::exchange(o.s_, nullptr)) {}

  dpmt_session* get() { return s_; }
  dpmt_result push(const dpmt_slice& slice) {
    dpmt_result r{};
    check(dpmt_session_push(s_, &slice, &r));
    return r;
  }
  dpmt_result push_lost() {
    dpmt_result r{};
    check(dpmt_session_push_lost(s_, &r));
    return r;
  }
  void advance() { check(dpmt_session_advance(s_)); }
  void reset() { check(dpmt_session_reset(s_)); }
  void run_window(const float* slices, int n, int horizon, float* estimates, float* predictions) {
    check(dpmt_session_run_window(s_, slices, n, horizon, estimates, predictions));
  }

 private:
  dpmt_session* s_ = nullptr;
};

}  // namespace dpmt
