// SPDX-License-Identifier: Apache-2.0
#pragma once
#include <gtest/gtest.h>

#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "dpmt/dpmt.h"

inline std::string test_model_path(const std::string& name) {
  return std::string(DPMT_TEST_MODELS) + "/" + name + ".dpmt";
}

inline std::vector<uint8_t> read_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::vector<uint8_t>(std::istreambuf_iterator<char>(f), {});
}

// Loads a test model or skips the test with the reason (the make_test_models fixture failed).
inline dpmt_model* load_test_model(const std::string& name) {
  dpmt_model* m = nullptr;
  const std::string p = test_model_path(name);
  if (dpmt_model_load_file(p.c_str(), &m) != DPMT_OK) {
    ADD_FAILURE() << "cannot load " << p << ": " << dpmt_last_error()
                  << " (the make_test_models test creates it)";
    return nullptr;
  }
  return m;
}
