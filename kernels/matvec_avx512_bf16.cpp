// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products in bf16 (matvec_avx512.cpp in fp32).
// bf16 (AVX512-BF16: vdpbf16ps multiplies bf16 pairs and accumulates in fp32): weights packed as
// bf16 pairs along K (one 32-bit word = elements k and k+1, k even), activations rounded to bf16
// (nearest even) just before the dot products, fp32 accumulation.
// Compiled with AVX512-BF16 flags; called only after cpu_has_avx512_bf16() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_bf16_inline.h"
#include "avx512_inline.h"
#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

void matvec_bf16_convert_x(const float* x, int cols, uint32_t* xb) {
  const int C2 = (cols + 1) / 2;
  for (int c = 0; c < cols; c += 32) {
    const __m512 lo = _mm512_maskz_loadu_ps(mask16(cols - c), x + c);
    const __m512 hi = _mm512_maskz_loadu_ps(mask16(cols - c - 16), x + c + 16);
    _mm512_mask_storeu_epi32(xb + c / 2, mask16(C2 - c / 2), (__m512i)_mm512_cvtne2ps_pbh(hi, lo));
  }
}

void matvec_bf16_avx512(const uint32_t* Wb, int cols, const uint32_t* xb, const float* bias, float* y,
                        int row_begin, int row_end, bool reverse) {
  const int C2 = (cols + 1) / 2, full = C2 & ~15;
  const __mmask16 tail = mask16(C2 - full);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(C2) * sizeof(uint32_t))) * (reverse ? -1 : 1);
  auto group = [&](int r) {
    const uint32_t* w0 = Wb + size_t(r) * C2;
    __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 16) {
      prefetch_ahead(w0 + c, pf);
      prefetch_ahead(w0 + C2 + c, pf);
      prefetch_ahead(w0 + 2 * size_t(C2) + c, pf);
      prefetch_ahead(w0 + 3 * size_t(C2) + c, pf);
      const __m512bh xv = (__m512bh)_mm512_loadu_si512(xb + c);
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_loadu_si512(w0 + c), xv);
      a1 = _mm512_dpbf16_ps(a1, (__m512bh)_mm512_loadu_si512(w0 + C2 + c), xv);
      a2 = _mm512_dpbf16_ps(a2, (__m512bh)_mm512_loadu_si512(w0 + 2 * size_t(C2) + c), xv);
      a3 = _mm512_dpbf16_ps(a3, (__m512bh)_mm512_loadu_si512(w0 + 3 * size_t(C2) + c), xv);
    }
    if (tail) {
      const __m512bh xv = (__m512bh)_mm512_maskz_loadu_epi32(tail, xb + full);
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + full), xv);
      a1 = _mm512_dpbf16_ps(a1, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + C2 + full), xv);
      a2 = _mm512_dpbf16_ps(a2, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + 2 * size_t(C2) + full), xv);
      a3 = _mm512_dpbf16_ps(a3, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + 3 * size_t(C2) + full), xv);
    }
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
    y[r + 1] = _mm512_reduce_add_ps(a1) + (bias ? bias[r + 1] : 0.f);
    y[r + 2] = _mm512_reduce_add_ps(a2) + (bias ? bias[r + 2] : 0.f);
    y[r + 3] = _mm512_reduce_add_ps(a3) + (bias ? bias[r + 3] : 0.f);
  };
  auto single = [&](int r) {
    const uint32_t* w0 = Wb + size_t(r) * C2;
    __m512 a0 = _mm512_setzero_ps();
    for (int c = 0; c < full; c += 16)
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_loadu_si512(w0 + c), (__m512bh)_mm512_loadu_si512(xb + c));
    if (tail)
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + full),
                            (__m512bh)_mm512_maskz_loadu_epi32(tail, xb + full));
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

void matmat_bf16_avx512(const uint32_t* Wb, int cols, const uint32_t* XB, size_t ldx, int nx, const float* bias,
                        float* Y, size_t ldy, int row_begin, int row_end) {
  const int C2 = (cols + 1) / 2, full = C2 & ~15;
  const __mmask16 tail = mask16(C2 - full);
  constexpr int G = 8;
  for (int r = row_begin; r < row_end; ++r) {
    const uint32_t* w = Wb + size_t(r) * C2;
    for (int j0 = 0; j0 < nx; j0 += G) {
      const int g = imin(G, nx - j0);
      __m512 a[G];
      for (int j = 0; j < G; ++j) a[j] = _mm512_setzero_ps();
      for (int c = 0; c < full; c += 16) {
        const __m512bh wv = (__m512bh)_mm512_loadu_si512(w + c);
        for (int j = 0; j < g; ++j)
          a[j] = _mm512_dpbf16_ps(a[j], wv, (__m512bh)_mm512_loadu_si512(XB + (j0 + j) * ldx + c));
      }
      if (tail) {
        const __m512bh wv = (__m512bh)_mm512_maskz_loadu_epi32(tail, w + full);
        for (int j = 0; j < g; ++j)
          a[j] = _mm512_dpbf16_ps(a[j], wv, (__m512bh)_mm512_maskz_loadu_epi32(tail, XB + (j0 + j) * ldx + full));
      }
      for (int j = 0; j < g; ++j) Y[(j0 + j) * ldy + r] = _mm512_reduce_add_ps(a[j]) + (bias ? bias[r] : 0.f);
    }
  }
}

}  // namespace dpmt::kernels
