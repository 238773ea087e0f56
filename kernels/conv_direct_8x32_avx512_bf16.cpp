// SPDX-License-Identifier: Apache-2.0
// The direct stride-1 convolution over bf16 channel pairs (conv_direct_8x32_avx512.cpp in fp32).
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

size_t conv_direct_bf16_packed_weight_words(const ConvShape& s) {
  const int kk = s.kernel * s.kernel;
  return size_t(panels_of(s)) * kConvPanelRows * size_t((s.in_channels + 1) / 2) * kk;
}

void conv_direct_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  const int kk = s.kernel * s.kernel, C2 = (s.in_channels + 1) / 2, np = panels_of(s);
  auto w = [&](int n, int ci, int t) {
    return (n < s.out_channels && ci < s.in_channels) ? weight[(size_t(n) * s.in_channels + ci) * kk + t] : 0.f;
  };
  size_t i = 0;
  for (int pn = 0; pn < np; ++pn)
    for (int cp = 0; cp < C2; ++cp)
      for (int t = 0; t < kk; ++t)
        for (int r = 0; r < kConvPanelRows; ++r) {
          const int n = pn * kConvPanelRows + r;
          packed[i++] = bf16_pair(w(n, 2 * cp, t), w(n, 2 * cp + 1, t));
        }
}


void conv_direct_bf16_avx512(const ConvShape& s, const uint32_t* x, const uint32_t* packed, const float* bias,
                               const float* slope, float* y, int item_begin, int item_end) {
  direct_run<MaccBf16>(s, x, packed, bias, slope, y, item_begin, item_end);
}

}  // namespace dpmt::kernels
