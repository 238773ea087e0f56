// SPDX-License-Identifier: Apache-2.0
// `pixel-tiles` of the portable vector path: the direct kernel's 4 x 2 tile over an im2col pixel
// tile.
// Written once with Google Highway and compiled for one static target per build: AVX2 + FMA on
// x86-64 (the file's flags, set by CMake from its _hwy suffix), NEON on aarch64. Called only
// through the Highway set's table (kernels/hwy_table.cpp), after cpu_has_avx2() on x86-64. Same
// packed weights and layouts as the AVX-512 kernel of the same name, with tiles sized for 16
// (AVX2) or 32 (NEON) vector registers instead of 32 zmm; bias and PReLU as its epilogue. Sums
// run in another order than the reference's, so the results agree within rounding (the table
// test holds them to 1e-4 relative).
#include <hwy/highway.h>

#include <cstring>

#include "kernels/conv_layout_inline.h"
#include "kernels/hwy_inline.h"
#include "kernels/hwy_kernels.h"
#include "kernels/kernels.h"

// Highway's target attributes for everything below (its ops are always_inline with them).
HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {

// im2col step: rows r0 .. of a panel (weights a: [K][kConvPanelRows]) times kStep columns of the
// tile col ([K][tp]) from column j.
void tiles_step(int K, int tp, const float* a, const float* col, int r0, V (&acc)[kRows][kVecs]) {
  const D d;
  Acc4x2 t;
  for (int k = 0; k < K; ++k)
    t.madd(a + size_t(k) * kConvPanelRows + r0, hn::LoadU(d, col + size_t(k) * tp), hn::LoadU(d, col + size_t(k) * tp + kL));
  t.store(acc);
}

}  // namespace

size_t conv_pixel_tiles_f32_hwy_scratch_floats(const ConvShape& s) { return size_t(s.K()) * conv_tile_pixels(s); }
int conv_pixel_tiles_f32_hwy_work_items(const ConvShape& s) { return pixel_tiles(s) * pixel_tile_chunks(s); }

void conv_pixel_tiles_f32_hwy(const ConvShape& s, const float* x, const float* packed, const float* bias, const float* slope,
                    float* y, float* scratch, int item_begin, int item_end) {
  const int K = s.K(), P = s.P(), np = panels_of(s), chunks = pixel_tile_chunks(s), tp = conv_tile_pixels(s);
  const int per_chunk = (np + chunks - 1) / chunks;
  for (int item = item_begin; item < item_end; ++item) {
    const int tile = item / chunks, chunk = item % chunks, p0 = tile * tp;
    conv_pixel_tiles_im2col_tile(s, x, p0, scratch);
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      const float* a = packed + size_t(pn) * K * kConvPanelRows;
      for (int j = 0; j < tp && p0 + j < P; j += kStep)
        for (int r0 = 0; r0 < rows; r0 += kRows) {
          V acc[kRows][kVecs];
          tiles_step(K, tp, a, scratch + j, r0, acc);
          store_tile(acc, imin(kRows, rows - r0), bias + n0 + r0, slope + n0 + r0,
                     y + size_t(n0 + r0) * P + p0 + j, size_t(P), P - p0 - j);
        }
    }
  }
}

}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
