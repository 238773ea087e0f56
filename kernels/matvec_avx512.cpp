// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

void matvec_f32_avx512(const float* W, int cols, const float* x, const float* bias, float* y,
                       int row_begin, int row_end, bool reverse) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols) * sizeof(float))) * (reverse ? -1 : 1);
  // Four rows r .. r + 3, prefetching the same columns of the next group in this direction.
  auto group = [&](int r) {
    const float* w0 = W + static_cast<size_t>(r) * cols;
    const float* w1 = w0 + cols;
    const float* w2 = w1 + cols;
    const float* w3 = w2 + cols;
    __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 16) {
      prefetch_ahead(w0 + c, pf);
      prefetch_ahead(w1 + c, pf);
      prefetch_ahead(w2 + c, pf);
      prefetch_ahead(w3 + c, pf);
      const __m512 xv = _mm512_loadu_ps(x + c);
      a0 = _mm512_fmadd_ps(_mm512_loadu_ps(w0 + c), xv, a0);
      a1 = _mm512_fmadd_ps(_mm512_loadu_ps(w1 + c), xv, a1);
      a2 = _mm512_fmadd_ps(_mm512_loadu_ps(w2 + c), xv, a2);
      a3 = _mm512_fmadd_ps(_mm512_loadu_ps(w3 + c), xv, a3);
    }
    if (tail) {
      const __m512 xv = _mm512_maskz_loadu_ps(tail, x + full);
      a0 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w0 + full), xv, a0);
      a1 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w1 + full), xv, a1);
      a2 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w2 + full), xv, a2);
      a3 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w3 + full), xv, a3);
    }
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
    y[r + 1] = _mm512_reduce_add_ps(a1) + (bias ? bias[r + 1] : 0.f);
    y[r + 2] = _mm512_reduce_add_ps(a2) + (bias ? bias[r + 2] : 0.f);
    y[r + 3] = _mm512_reduce_add_ps(a3) + (bias ? bias[r + 3] : 0.f);
  };
  // One row, with the same arithmetic as a row of a group.
  auto single = [&](int r) {
    const float* w0 = W + static_cast<size_t>(r) * cols;
    __m512 a0 = _mm512_setzero_ps();
    for (int c = 0; c < full; c += 16)
      a0 = _mm512_fmadd_ps(_mm512_loadu_ps(w0 + c), _mm512_loadu_ps(x + c), a0);
    if (tail)
      a0 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w0 + full),
                           _mm512_maskz_loadu_ps(tail, x + full), a0);
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

void matmat_f32_avx512(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                       size_t ldy, int row_begin, int row_end) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  constexpr int G = 8;  // vectors per pass over a row
  for (int r = row_begin; r < row_end; ++r) {
    const float* w = W + static_cast<size_t>(r) * cols;
    for (int j0 = 0; j0 < nx; j0 += G) {
      const int g = imin(G, nx - j0);
      __m512 a[G];
      for (int j = 0; j < G; ++j) a[j] = _mm512_setzero_ps();
      for (int c = 0; c < full; c += 16) {
        const __m512 wv = _mm512_loadu_ps(w + c);
        for (int j = 0; j < g; ++j) a[j] = _mm512_fmadd_ps(wv, _mm512_loadu_ps(X + (j0 + j) * ldx + c), a[j]);
      }
      if (tail) {
        const __m512 wv = _mm512_maskz_loadu_ps(tail, w + full);
        for (int j = 0; j < g; ++j)
          a[j] = _mm512_fmadd_ps(wv, _mm512_maskz_loadu_ps(tail, X + (j0 + j) * ldx + full), a[j]);
      }
      for (int j = 0; j < g; ++j) Y[(j0 + j) * ldy + r] = _mm512_reduce_add_ps(a[j]) + (bias ? bias[r] : 0.f);
    }
  }
}

}  // namespace dpmt::kernels
