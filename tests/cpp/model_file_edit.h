// SPDX-License-Identifier: Apache-2.0
// Helpers of the model-file tests (test_model_files.cpp, test_correction.cpp): load a buffer,
// edit a valid file through the FlatBuffers object API, run a small window.
#pragma once

#include <gtest/gtest.h>

#include <cstdlib>
#include <random>
#include <string>
#include <vector>

#include "dpmt_generated.h"

namespace dpmt {
namespace fb = ::dpmtfb;
}
#include "dpmt/dpmt.hpp"
#include "test_helpers.h"

namespace {

struct LoadResult {
  dpmt_status status;
  std::string message;
};

LoadResult load_bytes(const std::vector<uint8_t>& b) {
  dpmt_model* m = nullptr;
  dpmt_status st = dpmt_model_load_buffer(b.empty() ? "" : (const void*)b.data(), b.size(), &m);
  LoadResult r{st, dpmt_last_error()};
  if (m) {
    EXPECT_EQ(st, DPMT_OK);
    dpmt_model_destroy(&m);
  }
  return r;
}

template <typename F>
std::vector<uint8_t> mutate(const std::vector<uint8_t>& good, F&& f) {
  auto m = dpmt::fb::UnPackSizePrefixedModel(good.data());
  f(*m);
  flatbuffers::FlatBufferBuilder fbb;
  dpmt::fb::FinishSizePrefixedModelBuffer(fbb, dpmt::fb::Model::Pack(fbb, m.get()));
  return std::vector<uint8_t>(fbb.GetBufferPointer(), fbb.GetBufferPointer() + fbb.GetSize());
}

[[maybe_unused]] dpmt::fb::TensorT* tensor(dpmt::fb::ModelT& m, const std::string& name) {
  for (auto& t : m.tensors)
    if (t->name == name) return t.get();
  return nullptr;
}

class ModelFiles : public ::testing::Test {
 protected:
  void SetUp() override {
    good_ = read_bytes(test_model_path("small"));
    ASSERT_GT(good_.size(), 1000u) << "missing " << test_model_path("small");
  }
  std::vector<uint8_t> good_;
};

#define EXPECT_LOAD_FAILS(bytes, code, substring)                                    \
  do {                                                                               \
    LoadResult r_ = load_bytes(bytes);                                               \
    EXPECT_EQ(r_.status, code) << r_.message;                                        \
    EXPECT_NE(r_.message.find(substring), std::string::npos)                         \
        << "message '" << r_.message << "' should mention '" << substring << "'";    \
  } while (0)

}  // namespace

namespace {

// run_window's outputs of 4 random canvases, horizon 3, in a session with raw_outputs `raw`.
void run_four(const std::vector<uint8_t>& bytes, int raw, std::vector<float>& est, std::vector<float>& pred) {
  dpmt_model* m = nullptr;
  ASSERT_EQ(dpmt_model_load_buffer(bytes.data(), bytes.size(), &m), DPMT_OK) << dpmt_last_error();
  dpmt_model_info info{};
  ASSERT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
  for (int i = 0; i < info.num_self_tests; ++i) {  // the self-tests compare the network's own outputs
    dpmt_self_test_result r{};
    ASSERT_EQ(dpmt_model_run_self_test(m, i, &r), DPMT_OK);
    EXPECT_TRUE(r.passed) << "self-test " << i << ": " << r.max_abs_error_predictions;
  }
  const int S = info.input_size, n = 4, horizon = 3;
  std::vector<float> x(size_t(n) * S * S);
  std::mt19937 rng(5);
  std::normal_distribution<float> g;
  for (float& v : x) v = g(rng);
  dpmt_session_config cfg{n, horizon, 1, 0, raw};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
  est.assign(size_t(n) * 4, 0.f);
  pred.assign(size_t(horizon) * 4, 0.f);
  ASSERT_EQ(dpmt_session_run_window(s, x.data(), n, horizon, est.data(), pred.data()), DPMT_OK);
  dpmt_session_destroy(&s);
  dpmt_model_destroy(&m);
}

}  // namespace
