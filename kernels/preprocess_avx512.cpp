// SPDX-License-Identifier: Apache-2.0
// Slice preprocessing: the checked copy, mean and standard deviation, whitening.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

long slice_copy_check_f32_avx512(const float* src, int rows, int cols, long row_stride, float* dst,
                                 bool* all_zero) {
  __mmask16 nonzero = 0;
  for (int r = 0; r < rows; ++r) {
    const float* s = src + r * row_stride;
    float* d = dst + size_t(r) * cols;
    for (int c = 0; c < cols; c += 16) {
      const __mmask16 m = mask16(cols - c);
      const __m512 v = _mm512_maskz_loadu_ps(m, s + c);
      // NaN or infinity: exponent all ones
      const __mmask16 bad = _mm512_mask_fpclass_ps_mask(m, v, 0x01 | 0x08 | 0x10 | 0x80);
      if (bad) {
        *all_zero = false;
        return long(r) * cols + c + __builtin_ctz(unsigned(bad));
      }
      nonzero |= _mm512_mask_cmp_ps_mask(m, v, _mm512_setzero_ps(), _CMP_NEQ_UQ);
      _mm512_mask_storeu_ps(d + c, m, v);
    }
  }
  *all_zero = nonzero == 0;
  return -1;
}

namespace {
// The reference's combination of its eight partial sums (lane k = sum k), after adding the
// leftover elements to sum 0 one by one, as the reference does.
template <typename Tail>
inline double combine8(__m512d v, const Tail& tail) {
  alignas(64) double p[8];
  _mm512_store_pd(p, v);
  tail(p[0]);
  return ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]));
}
inline double sqrt_sd(double v) { return _mm_cvtsd_f64(_mm_sqrt_pd(_mm_set_sd(v))); }
}  // namespace

void mean_sd_f64_avx512(const float* x, size_t n, double* mean, double* sd) {
  __m512d acc = _mm512_setzero_pd();
  size_t i = 0;
  for (; i + 8 <= n; i += 8) acc = _mm512_add_pd(acc, _mm512_cvtps_pd(_mm256_loadu_ps(x + i)));
  const size_t body = i;
  const double m = combine8(acc, [&](double& p0) {
                     for (size_t j = body; j < n; ++j) p0 += x[j];
                   }) / double(n);
  const __m512d vm = _mm512_set1_pd(m);
  acc = _mm512_setzero_pd();
  for (i = 0; i < body; i += 8) {
    const __m512d d = _mm512_sub_pd(_mm512_cvtps_pd(_mm256_loadu_ps(x + i)), vm);
    acc = _mm512_add_pd(acc, _mm512_mul_pd(d, d));
  }
  const double sq = combine8(acc, [&](double& p0) {
    for (size_t j = body; j < n; ++j) p0 += (double(x[j]) - m) * (double(x[j]) - m);
  });
  *mean = m;
  *sd = sqrt_sd(sq / double(n));
}

void whiten_f32_avx512(float* x, size_t n, float mean, float inv) {
  const __m512 m = _mm512_set1_ps(mean), s = _mm512_set1_ps(inv);
  for (size_t i = 0; i < n; i += 16) {
    const __mmask16 k = mask16(int(n - i < 16 ? n - i : 16));
    _mm512_mask_storeu_ps(x + i, k, _mm512_mul_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(k, x + i), m), s));
  }
}

}  // namespace dpmt::kernels
