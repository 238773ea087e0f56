// The channel-major convolution in bf16 (conv_channel_major_32_avx512.cpp in fp32).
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

size_t conv2d_cm_bf16_packed_weight_words(const ConvShape& s) {
  const int np = (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
  return size_t(np) * kConvCmChannels * size_t((s.K() + 1) / 2);
}

void conv2d_cm_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  pack_pairs(s, weight, packed, kConvCmChannels);
}

size_t conv2d_cm_bf16_col_words(const ConvShape& s) { return size_t(s.P()) * size_t((s.K() + 1) / 2); }

void conv2d_cm_bf16_convert_col(const ConvShape& s, const float* col, uint32_t* colb) {
  const int K = s.K(), K2 = (K + 1) / 2;
  for (int p = 0; p < s.P(); ++p) {
    const float* src = col + size_t(p) * K;
    uint32_t* dst = colb + size_t(p) * K2;
    for (int k = 0; k < K; k += 32) {
      const __m512 lo = _mm512_maskz_loadu_ps(mask16(K - k), src + k);
      const __m512 hi = _mm512_maskz_loadu_ps(mask16(K - k - 16), src + k + 16);
      const __m512i v = (__m512i)_mm512_cvtne2ps_pbh(hi, lo);  // consecutive: pairs (k, k+1)
      _mm512_mask_storeu_epi32(dst + k / 2, mask16(K2 - k / 2), v);
    }
  }
}

namespace {
template <int MR>
void cm_tile_bf16(int K2, const uint32_t* colb, const uint32_t* w, const float* bias, const float* slope,
                  float* y, int P, int p0, int n0, int n_valid) {
  __m512 acc[MR][2];
  for (int r = 0; r < MR; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k2 = 0; k2 < K2; ++k2) {
    const __m512bh w0 = (__m512bh)_mm512_loadu_si512(w + size_t(k2) * kConvCmChannels);
    const __m512bh w1 = (__m512bh)_mm512_loadu_si512(w + size_t(k2) * kConvCmChannels + 16);
#pragma GCC unroll 12
    for (int r = 0; r < MR; ++r) {
      const __m512bh a = (__m512bh)_mm512_set1_epi32(int(colb[size_t(p0 + r) * K2 + k2]));
      acc[r][0] = _mm512_dpbf16_ps(acc[r][0], a, w0);
      acc[r][1] = _mm512_dpbf16_ps(acc[r][1], a, w1);
    }
  }
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i idx0 = _mm512_mullo_epi32(_mm512_add_epi32(lane, _mm512_set1_epi32(n0)), _mm512_set1_epi32(P));
  const __m512i idx1 = _mm512_mullo_epi32(_mm512_add_epi32(lane, _mm512_set1_epi32(n0 + 16)), _mm512_set1_epi32(P));
  const __mmask16 m0 = mask16(n_valid), m1 = mask16(n_valid - 16);
  const __m512 b0 = _mm512_maskz_loadu_ps(m0, bias + n0), b1 = _mm512_maskz_loadu_ps(m1, bias + n0 + 16);
  const __m512 s0 = _mm512_maskz_loadu_ps(m0, slope + n0), s1 = _mm512_maskz_loadu_ps(m1, slope + n0 + 16);
  for (int r = 0; r < MR; ++r) {
    _mm512_mask_i32scatter_ps(y + p0 + r, m0, idx0, prelu_bias(acc[r][0], b0, s0), 4);
    _mm512_mask_i32scatter_ps(y + p0 + r, m1, idx1, prelu_bias(acc[r][1], b1, s1), 4);
  }
}
}  // namespace

void conv2d_cm_bf16_avx512(const ConvShape& s, const uint32_t* colb, const uint32_t* packed, const float* bias,
                           const float* slope, float* y, int item_begin, int item_end) {
  const int K2 = (s.K() + 1) / 2, P = s.P(), ntiles = (P + 11) / 12;
  for (int pn = item_begin; pn < item_end; ++pn) {
    const int n0 = pn * kConvCmChannels, n_valid = imin(kConvCmChannels, s.out_channels - n0);
    const uint32_t* w = packed + size_t(pn) * K2 * kConvCmChannels;
    for (int t = 0; t < ntiles; ++t) {
      const int p0 = int(int64_t(P) * t / ntiles), p1 = int(int64_t(P) * (t + 1) / ntiles);
      switch (p1 - p0) {
#define DPMT_CMB_CASE(n) \
  case n:                \
    cm_tile_bf16<n>(K2, colb, w, bias, slope, y, P, p0, n0, n_valid); \
    break;
        DPMT_CMB_CASE(1) DPMT_CMB_CASE(2) DPMT_CMB_CASE(3) DPMT_CMB_CASE(4) DPMT_CMB_CASE(5) DPMT_CMB_CASE(6)
        DPMT_CMB_CASE(7) DPMT_CMB_CASE(8) DPMT_CMB_CASE(9) DPMT_CMB_CASE(10) DPMT_CMB_CASE(11) DPMT_CMB_CASE(12)
#undef DPMT_CMB_CASE
        default: break;
      }
    }
  }
}

}  // namespace dpmt::kernels
