// SPDX-License-Identifier: Apache-2.0
// Matrix-vector and matrix-several-vectors products on int8-stored weights with one fp32 scale
// per row: DPMT_PRECISION_INT8_WEIGHTS, a quarter of the bytes of matvec_avx512.cpp's fp32
// weights. x quantised to int16, exact int32 sums (matvec_w8_avx512_inline.h): AVX512-VNNI's
// vpdpwssd where the CPU has it (matvec_w8_avx512_vnni.cpp), else AVX512-BW's vpmaddwd; the same
// bits either way, and matvec_w8_ref's. Compiled with AVX-512 flags; called only after
// cpu_has_avx512() (through kernels/conv_table.h).
#include "matvec_w8_avx512_inline.h"

namespace dpmt::kernels {

namespace {
struct DotBw {
  static __m512i add(__m512i acc, __m512i w, __m512i x) { return _mm512_add_epi32(acc, _mm512_madd_epi16(w, x)); }
};
// Decided when the library loads (namespace scope: no guard, no lock on the push path).
const bool kVnni = cpu_has_avx512_vnni();
}  // namespace

void matvec_w8_avx512_bw(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                         int row_begin, int row_end, bool reverse) {
  w8_matvec<DotBw>(W, scale, cols, x, bias, y, row_begin, row_end, reverse);
}

void matvec_w8_avx512(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                      int row_begin, int row_end, bool reverse) {
  if (kVnni)
    matvec_w8_avx512_vnni(W, scale, cols, x, bias, y, row_begin, row_end, reverse);
  else
    matvec_w8_avx512_bw(W, scale, cols, x, bias, y, row_begin, row_end, reverse);
}

// Each vector on its own through matvec_w8_avx512 (so each column gives the matvec's bits).
void matmat_w8_avx512(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                      const float* bias, float* Y, size_t ldy, int row_begin, int row_end) {
  for (int j = 0; j < nx; ++j)
    matvec_w8_avx512(W, scale, cols, X + size_t(j) * ldx, bias, Y + size_t(j) * ldy, row_begin, row_end, false);
}

}  // namespace dpmt::kernels
