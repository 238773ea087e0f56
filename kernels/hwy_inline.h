// SPDX-License-Identifier: Apache-2.0
// What the portable vector path's files (kernels/*_hwy.cpp) share: Highway's namespace, the
// float vector of the build's static target and its lane count. Include only from *_hwy.cpp
// files (their CMake flags select the target); internal linkage.
#pragma once

#include <hwy/highway.h>

#include <cstddef>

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

}  // namespace
}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
