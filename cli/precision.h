// SPDX-License-Identifier: Apache-2.0
// The session precisions (dpmt_precision) by the names every dpmt command takes and prints.
#pragma once
#include <cstring>
#include <string>
#include <vector>

#include "dpmt/dpmt.h"

namespace dpmt::cli {

struct Precision {
  const char* name;
  int value;  // dpmt_precision
  const char* what;
};
inline constexpr Precision kPrecisions[] = {
    {"fp32", DPMT_PRECISION_FP32, "fp32 throughout"},
    {"bf16w", DPMT_PRECISION_BF16_WEIGHTS, "bf16-stored matrices, fp32 arithmetic, any CPU"},
    {"int8w", DPMT_PRECISION_INT8_WEIGHTS, "int8-stored decoder matrices with integer sums, bf16-stored encoder matrices, any CPU"},
    {"bf16", DPMT_PRECISION_BF16, "bf16 convolutions and products, needs AVX512-BF16"},
};

inline std::vector<std::string> precision_names() {
  std::vector<std::string> v;
  for (const Precision& p : kPrecisions) v.emplace_back(p.name);
  return v;
}
// "fp32 (...), bf16w (...), ...": an option's help.
inline std::string precision_help() {
  std::string s;
  for (const Precision& p : kPrecisions) s += std::string(s.empty() ? "" : ", ") + p.name + " (" + p.what + ")";
  return s;
}
// The value of a name from precision_names() (the option's check has refused any other).
inline int precision_value(const std::string& name) {
  for (const Precision& p : kPrecisions)
    if (name == p.name) return p.value;
  return DPMT_PRECISION_FP32;
}
inline const char* precision_name(int value) {
  for (const Precision& p : kPrecisions)
    if (value == p.value) return p.name;
  return "unknown";
}

}  // namespace dpmt::cli
