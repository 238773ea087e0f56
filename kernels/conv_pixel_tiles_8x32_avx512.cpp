// SPDX-License-Identifier: Apache-2.0
// Convolution as im2col pixel tiles (conv_tile_pixels wide) times packed weight panels: 8 output
// channels x 32 pixels per microkernel step, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {


namespace {

// 8 output channels x 32 pixels, accumulated over all K taps, then bias + PReLU and store.
void microkernel_8x32(int K, int tp, const float* a, const float* col, int rows, const float* bias,
                      const float* slope, float* y, int P, int p) {
  __m512 acc[kConvPanelRows][2];
  for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k = 0; k < K; ++k) {
    const __m512 c0 = _mm512_loadu_ps(col + static_cast<size_t>(k) * tp);
    const __m512 c1 = _mm512_loadu_ps(col + static_cast<size_t>(k) * tp + 16);
    const float* ak = a + static_cast<size_t>(k) * kConvPanelRows;
#pragma GCC unroll 8
    for (int r = 0; r < kConvPanelRows; ++r) {
      const __m512 w = _mm512_set1_ps(ak[r]);
      acc[r][0] = _mm512_fmadd_ps(w, c0, acc[r][0]);
      acc[r][1] = _mm512_fmadd_ps(w, c1, acc[r][1]);
    }
  }
  store_tile_8x32(acc, rows, bias, slope, y + p, size_t(P), P - p);
}

}  // namespace

size_t conv_pixel_tiles_f32_avx512_scratch_floats(const ConvShape& s) {
  return static_cast<size_t>(s.K()) * conv_tile_pixels(s);
}

int conv_pixel_tiles_f32_avx512_work_items(const ConvShape& s) { return pixel_tiles(s) * pixel_tile_chunks(s); }

void conv_pixel_tiles_f32_avx512(const ConvShape& s, const float* x, const float* packed,
                       const float* bias, const float* slope, float* y, float* scratch,
                       int item_begin, int item_end) {
  const int K = s.K(), P = s.P(), np = panels_of(s), chunks = pixel_tile_chunks(s);
  const int per_chunk = (np + chunks - 1) / chunks;
  for (int item = item_begin; item < item_end; ++item) {
    const int tile = item / chunks, chunk = item % chunks;
    const int p0 = tile * conv_tile_pixels(s);
    conv_pixel_tiles_im2col_tile(s, x, p0, scratch);
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      const int n0 = pn * kConvPanelRows;
      const int rows = imin(kConvPanelRows, s.out_channels - n0);
      const float* a = packed + static_cast<size_t>(pn) * K * kConvPanelRows;
      for (int j = 0; j < conv_tile_pixels(s) && p0 + j < P; j += 32) {
        microkernel_8x32(K, conv_tile_pixels(s), a, scratch + j, rows, bias + n0, slope + n0,
                         y + static_cast<size_t>(n0) * P, P, p0 + j);
      }
    }
  }
}

}  // namespace dpmt::kernels
