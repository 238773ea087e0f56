// SPDX-License-Identifier: Apache-2.0
// `direct` of the portable vector path: 4 output channels x 2 vectors of wide-row pixels per step
// (half a panel of 8 x 32 pixels).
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

// Direct convolution step: rows r0 .. r0 + kRows - 1 of a panel, kStep pixels of wide rows from
// x (pixel q of input plane 0). a: the panel's weights [plane][ky][kx][kConvPanelRows].
template <int KK>
void direct_step(int planes, int kk_rt, int Wp, size_t in_plane, const float* x, const float* a, int r0, V (&acc)[kRows][kVecs]) {
  const D d;
  const int kk = KK > 0 ? KK : kk_rt;
  Acc4x2 t;
  const float* ak = a + r0;
  for (int cp = 0; cp < planes; ++cp) {
    const float* xc = x + size_t(cp) * in_plane;
    for (int ky = 0; ky < kk; ++ky) {
      const float* xr = xc + size_t(ky) * Wp;
#pragma GCC unroll 7
      for (int kx = 0; kx < kk; ++kx) {
        t.madd(ak, hn::LoadU(d, xr + kx), hn::LoadU(d, xr + kx + kL));
        ak += kConvPanelRows;
      }
    }
  }
  t.store(acc);
}

}  // namespace

void conv_direct_f32_hwy(const ConvShape& s, const float* x, const float* packed, const float* bias,
                           const float* slope, float* y, int item_begin, int item_end) {
  const DirectGeom g = conv_direct_geom(s);
  const int planes = s.in_channels, kk = s.kernel * s.kernel;
  for_direct_items(s, g, conv_direct_chunks(s), y, item_begin, item_end,
                   [&](int pn, int rows, int q0, float* yt, int valid) {
                     const float* a = packed + size_t(pn) * planes * kk * kConvPanelRows;
                     const int n0 = pn * kConvPanelRows;
                     for (int j = 0; j < 32 && j < valid; j += kStep) {
                       for (int r0 = 0; r0 < rows; r0 += kRows) {
                         V acc[kRows][kVecs];
                         if (s.kernel == 3)
                           direct_step<3>(planes, 3, g.Wp, g.in_plane, x + q0 + j, a, r0, acc);
                         else
                           direct_step<0>(planes, s.kernel, g.Wp, g.in_plane, x + q0 + j, a, r0, acc);
                         store_tile(acc, imin(kRows, rows - r0), bias + n0 + r0, slope + n0 + r0,
                                    yt + size_t(r0) * g.out_plane + j, g.out_plane, valid - j);
                       }
                     }
                   });
}

}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
