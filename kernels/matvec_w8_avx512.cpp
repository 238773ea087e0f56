// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products on int8-stored weights with one fp32 scale
// per row (sign-extended and converted to fp32 in registers), fp32 inputs and sums:
// DPMT_PRECISION_INT8_WEIGHTS, a quarter of the bytes of matvec_avx512.cpp's fp32 weights, with
// the same row order and prefetch (matvec_stored_avx512_inline.h). Compiled with AVX-512 flags;
// called only after cpu_has_avx512() (through kernels/conv_table.h).
#include "matvec_stored_avx512_inline.h"

namespace dpmt::kernels {

namespace {
struct StoredInt8 {
  using T = int8_t;
  // 16 int8 weights from p (the lanes of `m`; zero elsewhere) as fp32 (exact).
  static __m512 widen(const int8_t* p, __mmask16 m) {
    return _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(m, p)));
  }
  static __m512 widen(const int8_t* p) {
    return _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))));
  }
};
}  // namespace

void matvec_w8_avx512(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                      int row_begin, int row_end, bool reverse) {
  stored_matvec<StoredInt8>(W, scale, cols, x, bias, y, row_begin, row_end, reverse);
}

void matmat_w8_avx512(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                      const float* bias, float* Y, size_t ldy, int row_begin, int row_end) {
  stored_matmat<StoredInt8>(W, scale, cols, X, ldx, nx, bias, Y, ldy, row_begin, row_end);
}

}  // namespace dpmt::kernels
