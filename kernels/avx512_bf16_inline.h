// SPDX-License-Identifier: Apache-2.0
// AVX512-BF16 helpers shared by the *_avx512_bf16.cpp kernels. Include only
// from files compiled with -mavx512bf16; internal linkage (see avx512_inline.h).
#pragma once

#include <immintrin.h>

#include <cstddef>
#include <cstdint>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {
namespace {

// Interleaves two fp32 rows (k, k+1) of 16 pixels into 16 bf16 pairs (round to nearest even):
// word l = bf16(even[l]) | bf16(odd[l]) << 16.
inline __m512i pair_rows(__m512 even, __m512 odd) {
  const __m512i packed = (__m512i)_mm512_cvtne2ps_pbh(odd, even);  // words 0-15 even, 16-31 odd
  const __m512i idx = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8,
                                       23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
  return _mm512_permutexvar_epi16(idx, packed);
}


// Output channels in panels of `width`: packed[panel][k2][lane] = (w[n][2k2], w[n][2k2+1]),
// zero for channels and taps beyond the layer.
inline void pack_pairs(const ConvShape& s, const float* weight, uint32_t* packed, int width) {
  const int K = s.K(), K2 = (K + 1) / 2, np = (s.out_channels + width - 1) / width;
  for (int pn = 0; pn < np; ++pn)
    for (int k2 = 0; k2 < K2; ++k2)
      for (int j = 0; j < width; ++j) {
        const int n = pn * width + j;
        const float lo = n < s.out_channels ? weight[size_t(n) * K + 2 * k2] : 0.f;
        const float hi = (n < s.out_channels && 2 * k2 + 1 < K) ? weight[size_t(n) * K + 2 * k2 + 1] : 0.f;
        packed[(size_t(pn) * K2 + k2) * width + j] = bf16_pair(lo, hi);
      }
}

// bf16 multiply-accumulate for the shared tiles (conv_tiles_inline.h): elements are bf16 pairs
// of consecutive channels or taps, vdpbf16ps adds both products of a pair to an fp32 lane.
struct MaccBf16 {
  using T = uint32_t;
  using V = __m512bh;
  static V load(const uint32_t* p) { return (__m512bh)_mm512_loadu_si512(p); }
  static V broadcast(uint32_t v) { return (__m512bh)_mm512_set1_epi32(int(v)); }
  static __m512 madd(__m512 acc, V x, V w) { return _mm512_dpbf16_ps(acc, x, w); }
  static int planes(int channels) { return (channels + 1) / 2; }
};

}  // namespace
}  // namespace dpmt::kernels
