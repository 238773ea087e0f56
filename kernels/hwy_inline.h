// SPDX-License-Identifier: Apache-2.0
// What the portable vector path's files (kernels/*_hwy.cpp) share: Highway's namespace, the
// float vector of the build's static target and its lane count, the 4 x 2 accumulator tile. Include only from *_hwy.cpp
// files (their CMake flags select the target); internal linkage.
#pragma once

#include <hwy/highway.h>

#include <cstddef>
#include <cstring>

HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {

namespace hn = hwy::HWY_NAMESPACE;
#if defined(__x86_64__)
static_assert(HWY_STATIC_TARGET == HWY_AVX2, "the x86-64 build of the *_hwy.cpp files must target Highway's AVX2 "
                                             "(CMake flags: without -mpclmul -maes Highway drops to SSSE3)");
#endif
using D = hn::ScalableTag<float>;
using V = hn::Vec<D>;
constexpr size_t kL = hn::MaxLanes(D());  // 8 on AVX2, 4 on NEON

// bias + PReLU of one vector (lanes below zero times the slope).
inline V prelu_bias(V acc, V b, V sl) {
  const D d;
  const V o = hn::Add(acc, b);
  return hn::IfThenElse(hn::Lt(o, hn::Zero(d)), hn::Mul(o, sl), o);
}

// 4 x 2 accumulators (4 output channels x 2 vectors of pixels or tiles) in locals (acc arrays passed by reference may alias the float inputs,
// so accumulating in them directly would store and reload them at every tap), written out once.
struct Acc4x2 {
  V a00, a01, a10, a11, a20, a21, a30, a31;
  Acc4x2() { a00 = a01 = a10 = a11 = a20 = a21 = a30 = a31 = hn::Zero(D()); }
  // rows += w[r] * (c0, c1) for the four weights w[0..3]
  void madd(const float* w, V c0, V c1) {
    const D d;
    V x = hn::Set(d, w[0]);
    a00 = hn::MulAdd(x, c0, a00);
    a01 = hn::MulAdd(x, c1, a01);
    x = hn::Set(d, w[1]);
    a10 = hn::MulAdd(x, c0, a10);
    a11 = hn::MulAdd(x, c1, a11);
    x = hn::Set(d, w[2]);
    a20 = hn::MulAdd(x, c0, a20);
    a21 = hn::MulAdd(x, c1, a21);
    x = hn::Set(d, w[3]);
    a30 = hn::MulAdd(x, c0, a30);
    a31 = hn::MulAdd(x, c1, a31);
  }
  // The four rows at p, p + row_stride, ... (two vectors each).
  void store_rows(float* p, size_t row_stride) const {
    const D d;
    hn::StoreU(a00, d, p), hn::StoreU(a01, d, p + kL);
    hn::StoreU(a10, d, p + row_stride), hn::StoreU(a11, d, p + row_stride + kL);
    hn::StoreU(a20, d, p + 2 * row_stride), hn::StoreU(a21, d, p + 2 * row_stride + kL);
    hn::StoreU(a30, d, p + 3 * row_stride), hn::StoreU(a31, d, p + 3 * row_stride + kL);
  }
  void store(V (&acc)[4][2]) const {
    acc[0][0] = a00, acc[0][1] = a01, acc[1][0] = a10, acc[1][1] = a11;
    acc[2][0] = a20, acc[2][1] = a21, acc[3][0] = a30, acc[3][1] = a31;
  }
};

// The 4 x 2 tile of the direct and pixel-tile kernels (half a panel of kConvPanelRows output
// channels x kStep pixels), and its store with bias + PReLU.
constexpr int kRows = 4;                       // output channels per step (half a panel)
constexpr int kVecs = 2;                       // pixel vectors per step (the steps below are written out for 4 x 2)
constexpr int kStep = kVecs * int(kL);         // pixels per step: 16 on AVX2, 8 on NEON
static_assert(32 % kStep == 0, "a 32-pixel direct tile must split into whole steps");

// Stores rows [0, rows) of a kRows x kStep tile at y + r * row_stride, `valid` pixels of kStep.
inline void store_tile(const V (&acc)[kRows][kVecs], int rows, const float* bias, const float* slope, float* y,
                       size_t row_stride, int valid) {
  const D d;
  for (int r = 0; r < rows; ++r) {
    const V b = hn::Set(d, bias[r]), sl = hn::Set(d, slope[r]);
    float* yr = y + size_t(r) * row_stride;
    if (valid >= kStep) {
      for (int v = 0; v < kVecs; ++v) hn::StoreU(prelu_bias(acc[r][v], b, sl), d, yr + v * kL);
    } else {
      alignas(64) float tmp[kStep];
      for (int v = 0; v < kVecs; ++v) hn::Store(prelu_bias(acc[r][v], b, sl), d, tmp + v * kL);
      std::memcpy(yr, tmp, sizeof(float) * size_t(valid > 0 ? valid : 0));
    }
  }
}

}  // namespace
}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
