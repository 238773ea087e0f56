// SPDX-License-Identifier: Apache-2.0
// The int8-stored products of matvec_w8_avx512.cpp with AVX512-VNNI's vpdpwssd (pairwise int16
// products added to int32 lanes in one instruction): the same exact sums, a third of the
// instructions of widening to fp32. Compiled with AVX-512 + VNNI flags; called only from
// matvec_w8_avx512 after cpu_has_avx512_vnni().
#include "matvec_w8_avx512_inline.h"

namespace dpmt::kernels {

namespace {
struct DotVnni {
  static __m512i add(__m512i acc, __m512i w, __m512i x) { return _mm512_dpwssd_epi32(acc, w, x); }
};
}  // namespace

void matvec_w8_avx512_vnni(const int8_t* W, const float* scale, int cols, const float* x, const float* bias,
                           float* y, int row_begin, int row_end, bool reverse) {
  w8_matvec<DotVnni>(W, scale, cols, x, bias, y, row_begin, row_end, reverse);
}

}  // namespace dpmt::kernels
