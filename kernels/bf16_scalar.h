// SPDX-License-Identifier: Apache-2.0
// Scalar fp32 -> bf16 rounding shared by the reference kernels and the bf16 packing code. In an
// unnamed namespace so that the copy compiled with AVX-512 flags (the *_avx512_bf16.cpp files) can never
// be the one the linker picks for a generic caller.
#pragma once

#include <cstdint>
#include <cstring>

namespace dpmt::kernels {
namespace {

// Round to nearest even; a NaN stays a quiet NaN.
inline uint16_t float_to_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return uint16_t((u >> 16) | 0x40);
  u += 0x7fffu + ((u >> 16) & 1u);
  return uint16_t(u >> 16);
}

// f rounded to bf16 (as float_to_bf16), back in a float: what a bf16 kernel multiplies.
inline float round_to_bf16(float f) {
  const uint32_t u = uint32_t(float_to_bf16(f)) << 16;
  float r;
  std::memcpy(&r, &u, 4);
  return r;
}

// One 32-bit word holding bf16(lo) in the low half and bf16(hi) in the high half.
inline uint32_t bf16_pair(float lo, float hi) {
  return uint32_t(float_to_bf16(lo)) | (uint32_t(float_to_bf16(hi)) << 16);
}

}  // namespace
}  // namespace dpmt::kernels
