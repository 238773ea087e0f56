// SPDX-License-Identifier: Apache-2.0
// The AVX-512 int8-stored products (kernels.h, "int8-stored weights, integer sums"): x quantised
// to int16 once per product, each row's q x summed exactly in int32 lanes, 32 columns per step,
// four-row groups with one prefetch per cache line of each row and the row order of every other
// matrix-vector kernel. The `Dot` policy adds the pairwise products of 32 int16 to 16 int32
// lanes: AVX512-BW's vpmaddwd + vpaddd (matvec_w8_avx512.cpp) or AVX512-VNNI's vpdpwssd
// (matvec_w8_avx512_vnni.cpp); the sums, and so the outputs, are the same bits. Include only from
// files compiled with AVX-512 flags.
#pragma once

#include <immintrin.h>

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>

#include "avx512_inline.h"
#include "conv_layout_inline.h"
#include "kernels.h"

namespace dpmt::kernels {
namespace {

// matvec_w8_quantize_x's rule, 16 lanes at a time: the same products and conversions (the
// maximum of the magnitudes is exact in any order), so the same xq and sx.
inline float w8_quantize_x(const float* x, int cols, int16_t* xq) {
  const int full = cols & ~15, padded = (cols + 31) / 32 * 32;
  const __mmask16 tail = mask16(cols - full);
  const __m512 zero = _mm512_setzero_ps();
  __m512 m = zero, bad = zero;  // bad: the sum of x * 0, NaN iff some x is not finite
  for (int c = 0; c < full; c += 16) {
    const __m512 v = _mm512_loadu_ps(x + c);
    m = _mm512_max_ps(m, _mm512_abs_ps(v));
    bad = _mm512_add_ps(bad, _mm512_mul_ps(v, zero));
  }
  if (tail) {
    const __m512 v = _mm512_maskz_loadu_ps(tail, x + full);
    m = _mm512_max_ps(m, _mm512_abs_ps(v));
    bad = _mm512_add_ps(bad, _mm512_mul_ps(v, zero));
  }
  const float mx = _mm512_reduce_max_ps(m);
  const bool finite = !std::isnan(_mm512_reduce_add_ps(bad));
  if (!finite || !(mx >= std::numeric_limits<float>::min())) {  // zero, or denormal: as zero
    for (int c = 0; c < padded; c += 32) _mm512_store_si512(xq + c, _mm512_setzero_si512());
    return finite ? 0.f : std::numeric_limits<float>::quiet_NaN();
  }
  const int X = matvec_w8_x_range(cols);
  const float inv = float(X) / mx;
  const __m512 iv = _mm512_set1_ps(inv);
  const __m512i hi = _mm512_set1_epi32(X), lo = _mm512_set1_epi32(-X);
  for (int c = 0; c < padded; c += 16) {
    const __mmask16 k = c < full ? __mmask16(0xffff) : (c == full ? tail : __mmask16(0));
    const __m512i q = _mm512_cvtps_epi32(_mm512_mul_ps(_mm512_maskz_loadu_ps(k, x + c), iv));  // nearest even
    _mm256_store_si256(reinterpret_cast<__m256i*>(xq + c),
                       _mm512_cvtepi32_epi16(_mm512_min_epi32(hi, _mm512_max_epi32(lo, q))));
  }
  return mx / float(X);
}

// A row's exact sum to its output: (sum * sx) * s[r] + bias[r], each step rounded on its own as
// matvec_w8_ref does (the builtin multiplies are never fused with the add).
inline float w8_out(int32_t sum, float sx, const float* scale, const float* bias, int r) {
  const __m128 t = _mm_mul_ss(_mm_mul_ss(_mm_set_ss(float(sum)), _mm_set_ss(sx)), _mm_set_ss(scale[r]));
  return _mm_cvtss_f32(t) + (bias ? bias[r] : 0.f);
}

// 32 int8 weights from p (the lanes of `m`; zero elsewhere) as int16.
inline __m512i w8_load(const int8_t* p) {
  return _mm512_cvtepi8_epi16(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)));
}
inline __m512i w8_load(const int8_t* p, __mmask32 m) { return _mm512_cvtepi8_epi16(_mm256_maskz_loadu_epi8(m, p)); }

template <typename Dot>
void w8_matvec(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
               int row_begin, int row_end, bool reverse) {
  if (matvec_w8_too_wide(cols, y, row_begin, row_end)) return;
  alignas(64) int16_t xq[kMatvecW8MaxCols + 32];
  const float sx = w8_quantize_x(x, cols, xq);
  const int full = cols & ~31;
  const __mmask32 tail = cols > full ? __mmask32((uint64_t(1) << (cols - full)) - 1) : __mmask32(0);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols))) * (reverse ? -1 : 1);
  auto group = [&](int r) {
    const int8_t* w0 = W + static_cast<size_t>(r) * cols;
    const int8_t* w1 = w0 + cols;
    const int8_t* w2 = w1 + cols;
    const int8_t* w3 = w2 + cols;
    __m512i a0 = _mm512_setzero_si512(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 32) {
      if ((c & 63) == 0) {  // one prefetch per cache line of each row
        prefetch_ahead(w0 + c, pf);
        prefetch_ahead(w1 + c, pf);
        prefetch_ahead(w2 + c, pf);
        prefetch_ahead(w3 + c, pf);
      }
      const __m512i xv = _mm512_load_si512(xq + c);
      a0 = Dot::add(a0, w8_load(w0 + c), xv);
      a1 = Dot::add(a1, w8_load(w1 + c), xv);
      a2 = Dot::add(a2, w8_load(w2 + c), xv);
      a3 = Dot::add(a3, w8_load(w3 + c), xv);
    }
    if (tail) {
      const __m512i xv = _mm512_load_si512(xq + full);
      a0 = Dot::add(a0, w8_load(w0 + full, tail), xv);
      a1 = Dot::add(a1, w8_load(w1 + full, tail), xv);
      a2 = Dot::add(a2, w8_load(w2 + full, tail), xv);
      a3 = Dot::add(a3, w8_load(w3 + full, tail), xv);
    }
    y[r] = w8_out(_mm512_reduce_add_epi32(a0), sx, scale, bias, r);
    y[r + 1] = w8_out(_mm512_reduce_add_epi32(a1), sx, scale, bias, r + 1);
    y[r + 2] = w8_out(_mm512_reduce_add_epi32(a2), sx, scale, bias, r + 2);
    y[r + 3] = w8_out(_mm512_reduce_add_epi32(a3), sx, scale, bias, r + 3);
  };
  auto single = [&](int r) {
    const int8_t* w = W + static_cast<size_t>(r) * cols;
    __m512i a = _mm512_setzero_si512();
    for (int c = 0; c < full; c += 32) a = Dot::add(a, w8_load(w + c), _mm512_load_si512(xq + c));
    if (tail) a = Dot::add(a, w8_load(w + full, tail), _mm512_load_si512(xq + full));
    y[r] = w8_out(_mm512_reduce_add_epi32(a), sx, scale, bias, r);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

}  // namespace
}  // namespace dpmt::kernels
