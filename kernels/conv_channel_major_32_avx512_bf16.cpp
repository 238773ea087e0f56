// SPDX-License-Identifier: Apache-2.0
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
#include "conv_tiles_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

size_t conv_channel_major_bf16_packed_weight_words(const ConvShape& s) {
  const int np = (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
  return size_t(np) * kConvCmChannels * size_t((s.K() + 1) / 2);
}

void conv_channel_major_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  pack_pairs(s, weight, packed, kConvCmChannels);
}

size_t conv_channel_major_bf16_col_words(const ConvShape& s) { return size_t(s.P()) * size_t((s.K() + 1) / 2); }

void conv_channel_major_bf16_convert_col(const ConvShape& s, const float* col, uint32_t* colb) {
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


void conv_channel_major_bf16_avx512(const ConvShape& s, const uint32_t* colb, const uint32_t* packed, const float* bias,
                           const float* slope, float* y, int item_begin, int item_end) {
  cm_run<MaccBf16>(s, (s.K() + 1) / 2, colb, packed, bias, slope, y, item_begin, item_end);
}

}  // namespace dpmt::kernels
