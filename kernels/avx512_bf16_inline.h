// AVX512-BF16 helpers shared by avx512_bf16.cpp and avx512_winograd_bf16.cpp. Include only
// from files compiled with -mavx512bf16; internal linkage (see avx512_inline.h).
#pragma once

#include <immintrin.h>

namespace dpmt::kernels {
namespace {

// Interleaves two fp32 rows (k, k+1) of 16 pixels into 16 bf16 pairs (round to nearest even):
// word l = bf16(even[l]) | bf16(odd[l]) << 16.
inline __m512i pair_rows(__m512 even, __m512 odd) {
  const __m512i packed = (__m512i)_mm512_cvtne2ps_pbh(odd, even);  // words 0-15 even, 16-31 odd
  const __m512i idx = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8,
                                       23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
  return _mm512_permutexvar_epi16(idx, packed);
}

}  // namespace
}  // namespace dpmt::kernels
