// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"
#include "matvec_stored_avx512_inline.h"

namespace dpmt::kernels {

namespace {
struct StoredF32 {
  using T = float;
  static __m512 widen(const float* p, __mmask16 m) { return _mm512_maskz_loadu_ps(m, p); }
  static __m512 widen(const float* p) { return _mm512_loadu_ps(p); }
};
}  // namespace

// Four rows at a time, prefetching the same columns of the next group in this direction
// (matvec_stored_avx512_inline.h, shared with the bf16- and int8-stored products).
void matvec_f32_avx512(const float* W, int cols, const float* x, const float* bias, float* y,
                       int row_begin, int row_end, bool reverse) {
  stored_matvec<StoredF32>(W, cols, x, bias, y, row_begin, row_end, reverse);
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
