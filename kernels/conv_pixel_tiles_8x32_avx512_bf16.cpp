// SPDX-License-Identifier: Apache-2.0
// The im2col pixel-tile convolution in bf16 (conv_pixel_tiles_8x32_avx512.cpp in fp32).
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

size_t conv_pixel_tiles_bf16_packed_weight_words(const ConvShape& s) {
  return size_t(panels_of(s)) * kConvPanelRows * size_t((s.K() + 1) / 2);
}

void conv_pixel_tiles_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  pack_pairs(s, weight, packed, kConvPanelRows);
}

size_t conv_pixel_tiles_bf16_scratch_floats(const ConvShape& s) {
  // fp32 im2col tile, then the bf16-pair tile
  return conv_pixel_tiles_f32_avx512_scratch_floats(s) + size_t((s.K() + 1) / 2) * conv_tile_pixels(s);
}

void conv_pixel_tiles_bf16_avx512(const ConvShape& s, const float* x, const uint32_t* packed, const float* bias,
                        const float* slope, float* y, float* scratch, int item_begin, int item_end) {
  const int K = s.K(), K2 = (K + 1) / 2, P = s.P(), np = panels_of(s);
  const int chunks = pixel_tile_chunks(s);
  const int per_chunk = (np + chunks - 1) / chunks;
  float* colf = scratch;
  uint32_t* colb = reinterpret_cast<uint32_t*>(scratch + conv_pixel_tiles_f32_avx512_scratch_floats(s));
  for (int item = item_begin; item < item_end; ++item) {
    const int tile = item / chunks, chunk = item % chunks;
    const int p0 = tile * conv_tile_pixels(s);
    conv_pixel_tiles_im2col_tile(s, x, p0, colf);
    for (int k2 = 0; k2 < K2; ++k2) {
      const float* e = colf + size_t(2 * k2) * conv_tile_pixels(s);
      const bool has_odd = 2 * k2 + 1 < K;
      for (int j = 0; j < conv_tile_pixels(s); j += 16) {
        const __m512 ev = _mm512_loadu_ps(e + j);
        const __m512 od = has_odd ? _mm512_loadu_ps(e + conv_tile_pixels(s) + j) : _mm512_setzero_ps();
        _mm512_storeu_si512(colb + size_t(k2) * conv_tile_pixels(s) + j, pair_rows(ev, od));
      }
    }
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      const uint32_t* a = packed + size_t(pn) * K2 * kConvPanelRows;
      for (int j = 0; j < conv_tile_pixels(s) && p0 + j < P; j += 32) {
        __m512 acc[kConvPanelRows][2];
        for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
        for (int k2 = 0; k2 < K2; ++k2) {
          const __m512bh c0 = (__m512bh)_mm512_loadu_si512(colb + size_t(k2) * conv_tile_pixels(s) + j);
          const __m512bh c1 = (__m512bh)_mm512_loadu_si512(colb + size_t(k2) * conv_tile_pixels(s) + j + 16);
          const uint32_t* ak = a + size_t(k2) * kConvPanelRows;
#pragma GCC unroll 8
          for (int r = 0; r < kConvPanelRows; ++r) {
            const __m512bh w = (__m512bh)_mm512_set1_epi32(int(ak[r]));
            acc[r][0] = _mm512_dpbf16_ps(acc[r][0], c0, w);
            acc[r][1] = _mm512_dpbf16_ps(acc[r][1], c1, w);
          }
        }
        const int left = P - (p0 + j);
        for (int r = 0; r < rows; ++r) {
          const __m512 b = _mm512_set1_ps(bias[n0 + r]), sl = _mm512_set1_ps(slope[n0 + r]);
          float* yr = y + size_t(n0 + r) * P + p0 + j;
          _mm512_mask_storeu_ps(yr, mask16(left), prelu_bias(acc[r][0], b, sl));
          _mm512_mask_storeu_ps(yr + 16, mask16(left - 16), prelu_bias(acc[r][1], b, sl));
        }
      }
    }
  }
}

}  // namespace dpmt::kernels
