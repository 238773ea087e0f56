// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products on bf16-stored weights (uint16, widened to
// fp32 by a 16-bit shift in registers), fp32 inputs and sums: DPMT_PRECISION_BF16_WEIGHTS, half the
// bytes of matvec_avx512.cpp's fp32 weights, with the same row order and prefetch.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {
// 16 bf16 weights from p (the lanes of `m`; zero elsewhere) as fp32.
inline __m512 widen16(const uint16_t* p, __mmask16 m) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(m, p)), 16));
}
inline __m512 widen16(const uint16_t* p) {
  return _mm512_castsi512_ps(
      _mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p))), 16));
}
// One row's sum, as every caller computes it (so matmat and matvec agree bit for bit).
inline float row_dot(const uint16_t* w, const float* x, int full, __mmask16 tail, int cols) {
  __m512 a = _mm512_setzero_ps();
  for (int c = 0; c < full; c += 16) a = _mm512_fmadd_ps(widen16(w + c), _mm512_loadu_ps(x + c), a);
  if (tail) a = _mm512_fmadd_ps(widen16(w + full, tail), _mm512_maskz_loadu_ps(tail, x + full), a);
  (void)cols;
  return _mm512_reduce_add_ps(a);
}
}  // namespace

void matvec_w16_avx512(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                       int row_end, bool reverse) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols) * sizeof(uint16_t))) * (reverse ? -1 : 1);
  auto group = [&](int r) {
    const uint16_t* w0 = W + static_cast<size_t>(r) * cols;
    const uint16_t* w1 = w0 + cols;
    const uint16_t* w2 = w1 + cols;
    const uint16_t* w3 = w2 + cols;
    __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 16) {
      if ((c & 31) == 0) {  // one prefetch per cache line (32 weights) of each row
        prefetch_ahead(w0 + c, pf);
        prefetch_ahead(w1 + c, pf);
        prefetch_ahead(w2 + c, pf);
        prefetch_ahead(w3 + c, pf);
      }
      const __m512 xv = _mm512_loadu_ps(x + c);
      a0 = _mm512_fmadd_ps(widen16(w0 + c), xv, a0);
      a1 = _mm512_fmadd_ps(widen16(w1 + c), xv, a1);
      a2 = _mm512_fmadd_ps(widen16(w2 + c), xv, a2);
      a3 = _mm512_fmadd_ps(widen16(w3 + c), xv, a3);
    }
    if (tail) {
      const __m512 xv = _mm512_maskz_loadu_ps(tail, x + full);
      a0 = _mm512_fmadd_ps(widen16(w0 + full, tail), xv, a0);
      a1 = _mm512_fmadd_ps(widen16(w1 + full, tail), xv, a1);
      a2 = _mm512_fmadd_ps(widen16(w2 + full, tail), xv, a2);
      a3 = _mm512_fmadd_ps(widen16(w3 + full, tail), xv, a3);
    }
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
    y[r + 1] = _mm512_reduce_add_ps(a1) + (bias ? bias[r + 1] : 0.f);
    y[r + 2] = _mm512_reduce_add_ps(a2) + (bias ? bias[r + 2] : 0.f);
    y[r + 3] = _mm512_reduce_add_ps(a3) + (bias ? bias[r + 3] : 0.f);
  };
  auto single = [&](int r) {
    y[r] = row_dot(W + static_cast<size_t>(r) * cols, x, full, tail, cols) + (bias ? bias[r] : 0.f);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

void matmat_w16_avx512(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                       size_t ldy, int row_begin, int row_end) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  for (int r = row_begin; r < row_end; ++r)
    for (int j = 0; j < nx; ++j)
      Y[size_t(j) * ldy + r] =
          row_dot(W + static_cast<size_t>(r) * cols, X + size_t(j) * ldx, full, tail, cols) + (bias ? bias[r] : 0.f);
}

}  // namespace dpmt::kernels
