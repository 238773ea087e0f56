// SPDX-License-Identifier: Apache-2.0
// Small AVX-512F helpers shared by the optimised kernel files (*_avx512.cpp and
// *_avx512_bf16.cpp). Include only from files compiled with AVX-512 flags. Everything is in an
// unnamed namespace, so each file gets its own copy and nothing compiled with AVX-512 can be
// picked by the linker for a caller in a generic file.
#pragma once

#include <immintrin.h>

#include <cstddef>

#include "conv_layout_inline.h"
#include "kernels.h"

namespace dpmt::kernels {
namespace {

// fp32 multiply-accumulate for the shared tiles (conv_tiles_inline.h).
struct MaccF32 {
  using T = float;
  using V = __m512;
  static V load(const float* p) { return _mm512_loadu_ps(p); }
  static V broadcast(float v) { return _mm512_set1_ps(v); }
  static __m512 madd(__m512 acc, V x, V w) { return _mm512_fmadd_ps(w, x, acc); }
  static int planes(int channels) { return channels; }
};

// Lanes [0, left) of a 16-lane vector; empty for left <= 0.
inline __mmask16 mask16(int left) {
  return left >= 16 ? __mmask16(0xFFFF) : __mmask16(left > 0 ? (1u << left) - 1 : 0);
}

// Conv epilogue: bias, then PReLU with per-lane slopes.
inline __m512 prelu_bias(__m512 acc, __m512 b, __m512 sl) {
  const __m512 o = _mm512_add_ps(acc, b);
  return _mm512_mask_mul_ps(o, _mm512_cmp_ps_mask(o, _mm512_setzero_ps(), _CMP_LT_OQ), o, sl);
}

// Epilogue of a kConvPanelRows x 32-pixel conv tile: bias and PReLU per output channel, stored
// at y + r * row_stride for rows r < rows, `valid` pixels of the 32 (masked).
inline void store_tile_8x32(const __m512 (&acc)[kConvPanelRows][2], int rows, const float* bias, const float* slope,
                            float* y, size_t row_stride, int valid) {
  const __mmask16 m0 = mask16(valid), m1 = mask16(valid - 16);
  for (int r = 0; r < rows; ++r) {
    const __m512 b = _mm512_set1_ps(bias[r]), sl = _mm512_set1_ps(slope[r]);
    float* yr = y + size_t(r) * row_stride;
    _mm512_mask_storeu_ps(yr, m0, prelu_bias(acc[r][0], b, sl));
    _mm512_mask_storeu_ps(yr + 16, m1, prelu_bias(acc[r][1], b, sl));
  }
}

// 2x2/stride-2 max pool of 16 output pixels from input rows r0, r1 (input columns 2j ..), for
// an output row of `left` more pixels; lanes past it are zero.
inline __m512 pool16(const float* r0, const float* r1, int left) {
  const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
  const __mmask16 ma = mask16(2 * left), mb = mask16(2 * left - 16);
  const __m512 a = _mm512_max_ps(_mm512_maskz_loadu_ps(ma, r0), _mm512_maskz_loadu_ps(ma, r1));
  const __m512 b = _mm512_max_ps(_mm512_maskz_loadu_ps(mb, r0 + 16), _mm512_maskz_loadu_ps(mb, r1 + 16));
  return _mm512_max_ps(_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b));
}

// Prefetch (into L1) the line `ahead` bytes from p (negative: before it). A hint only: it never
// faults, also outside an allocation.
inline void prefetch_ahead(const void* p, ptrdiff_t ahead) {
  _mm_prefetch(static_cast<const char*>(p) + ahead, _MM_HINT_T0);
}

}  // namespace
}  // namespace dpmt::kernels
