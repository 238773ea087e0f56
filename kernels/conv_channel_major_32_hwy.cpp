// SPDX-License-Identifier: Apache-2.0
// `channel-major` of the portable vector path: 3 pixels x 32 output channels (32 / lanes vectors)
// over a pixel-major im2col.
// Written once with Google Highway and compiled for one static target per build: AVX2 + FMA on
// x86-64 (the file's flags, set by CMake from its _hwy suffix), NEON on aarch64. Called only
// through the Highway set's table (kernels/hwy_table.cpp), after cpu_has_avx2() on x86-64. Same
// packed weights and layouts as the AVX-512 kernel of the same name, with tiles sized for 16
// (AVX2) or 32 (NEON) vector registers instead of 32 zmm; bias and PReLU as its epilogue. Sums
// run in another order than the reference's, so the results agree within rounding (the table
// test holds them to 1e-4 relative).
#include <hwy/highway.h>

#include <cstring>

#include "kernels/conv_layout_inline.h"
#include "kernels/hwy_inline.h"
#include "kernels/hwy_kernels.h"
#include "kernels/kernels.h"

// Highway's target attributes for everything below (its ops are always_inline with them).
HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {

constexpr int kCmVecs = kConvCmChannels / int(kL);  // vectors per 32 output channels
constexpr int kCmPixels = 3;

// Channel-major tile: MR pixels from p0 x 32 output channels from n0.
template <int MR>
void cm_tile(int K, const float* col, const float* w, const float* bias, const float* slope, float* y, int P, int p0,
             int n0, int n_valid) {
  const D d;
  V acc[MR][kCmVecs];
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < kCmVecs; ++v) acc[r][v] = hn::Zero(d);
  for (int k = 0; k < K; ++k) {
    V wv[kCmVecs];
#pragma GCC unroll 8
    for (int v = 0; v < kCmVecs; ++v) wv[v] = hn::LoadU(d, w + size_t(k) * kConvCmChannels + v * kL);
#pragma GCC unroll 4
    for (int r = 0; r < MR; ++r) {
      const V a = hn::Set(d, col[size_t(p0 + r) * K + k]);
#pragma GCC unroll 8
      for (int v = 0; v < kCmVecs; ++v) acc[r][v] = hn::MulAdd(a, wv[v], acc[r][v]);
    }
  }
  alignas(64) float out[kConvCmChannels];
  for (int r = 0; r < MR; ++r) {
    for (int v = 0; v < kCmVecs; ++v)
      hn::Store(prelu_bias(acc[r][v], hn::LoadU(d, bias + v * kL), hn::LoadU(d, slope + v * kL)), d, out + v * kL);
    for (int n = 0; n < n_valid; ++n) y[size_t(n0 + n) * P + p0 + r] = out[n];
  }
}

}  // namespace

int conv_channel_major_f32_hwy_work_items(const ConvShape& s) { return (s.out_channels + kConvCmChannels - 1) / kConvCmChannels; }

void conv_channel_major_f32_hwy(const ConvShape& s, const float* col, const float* packed, const float* bias,
                       const float* slope, float* y, int item_begin, int item_end) {
  const int P = s.P(), K = s.K();
  for (int pn = item_begin; pn < item_end; ++pn) {
    const int n0 = pn * kConvCmChannels, n_valid = imin(kConvCmChannels, s.out_channels - n0);
    // bias and slope padded to a whole panel (the panel's weights are zero past the layer)
    alignas(64) float b[kConvCmChannels] = {}, sl[kConvCmChannels] = {};
    std::memcpy(b, bias + n0, sizeof(float) * size_t(n_valid));
    std::memcpy(sl, slope + n0, sizeof(float) * size_t(n_valid));
    const float* w = packed + size_t(pn) * K * kConvCmChannels;
    int p = 0;
    for (; p + kCmPixels <= P; p += kCmPixels) cm_tile<kCmPixels>(K, col, w, b, sl, y, P, p, n0, n_valid);
    for (; p < P; ++p) cm_tile<1>(K, col, w, b, sl, y, P, p, n0, n_valid);
  }
}

}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
