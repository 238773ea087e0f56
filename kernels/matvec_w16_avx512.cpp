// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products on bf16-stored weights (uint16, widened to
// fp32 by a 16-bit shift in registers), fp32 inputs and sums: DPMT_PRECISION_BF16_WEIGHTS, half the
// bytes of matvec_avx512.cpp's fp32 weights, with the same row order and prefetch
// (matvec_stored_avx512_inline.h). Compiled with AVX-512 flags; called only after
// cpu_has_avx512() (through kernels/conv_table.h).
#include "matvec_stored_avx512_inline.h"

namespace dpmt::kernels {

namespace {
struct StoredBf16 {
  using T = uint16_t;
  // 16 bf16 weights from p (the lanes of `m`; zero elsewhere) as fp32.
  static __m512 widen(const uint16_t* p, __mmask16 m) {
    return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(m, p)), 16));
  }
  static __m512 widen(const uint16_t* p) {
    return _mm512_castsi512_ps(
        _mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p))), 16));
  }
};
}  // namespace

void matvec_w16_avx512(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                       int row_end, bool reverse) {
  stored_matvec<StoredBf16>(W, cols, x, bias, y, row_begin, row_end, reverse);
}

void matmat_w16_avx512(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                       size_t ldy, int row_begin, int row_end) {
  stored_matmat<StoredBf16>(W, cols, X, ldx, nx, bias, Y, ldy, row_begin, row_end);
}

}  // namespace dpmt::kernels
