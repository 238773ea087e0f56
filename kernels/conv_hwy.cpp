// SPDX-License-Identifier: Apache-2.0
// The convolution kernels of the portable vector path, written once with Google Highway and
// compiled for one static target per build: AVX2 + FMA on x86-64 (the file's flags, set by
// CMake from its _hwy suffix), NEON on aarch64. Called only through the Highway entries of
// kernels/isa_hwy.cpp, after cpu_has_avx2() on x86-64.
//
// The direct, pixel-tile and channel-major kernels of the AVX-512 table (Winograd: conv_winograd_2x2_3x3_hwy.cpp), on the same packed weights and layouts, with
// tiles sized for 16 (AVX2) or 32 (NEON) vector registers instead of 32 zmm:
//   direct         4 output channels x 2 vectors of wide-row pixels per step (half a panel of 8);
//   pixel-tiles    the same tile over an im2col pixel tile;
//   channel-major  3 pixels x 32 output channels (32 / lanes vectors) over a pixel-major im2col.
// Bias and PReLU as the AVX-512 epilogue. Sums run in another order than the reference's, so
// the results agree within rounding (the table test holds them to 1e-4 relative).
#include <hwy/highway.h>

#include <cstring>

#include "conv_layout_inline.h"
#include "kernels.h"
#include "kernels/hwy_inline.h"
#include "kernels/hwy_kernels.h"

// Highway's target attributes for everything below (its ops are always_inline with them).
HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {

constexpr int kRows = 4;                       // output channels per step (half a panel)
constexpr int kVecs = 2;                       // pixel vectors per step (the steps below are written out for 4 x 2)
constexpr int kStep = kVecs * int(kL);         // pixels per step: 16 on AVX2, 8 on NEON
static_assert(32 % kStep == 0, "a 32-pixel direct tile must split into whole steps");
constexpr int kCmVecs = kConvCmChannels / int(kL);  // vectors per 32 output channels
constexpr int kCmPixels = 3;

// Stores rows [0, rows) of a kRows x kStep tile at y + r * row_stride, `valid` pixels of kStep.
inline void store_tile(const V (&acc)[kRows][kVecs], int rows, const float* bias, const float* slope, float* y,
                       size_t row_stride, int valid) {
  const D d;
  for (int r = 0; r < rows; ++r) {
    const V b = hn::Set(d, bias[r]), sl = hn::Set(d, slope[r]);
    float* yr = y + size_t(r) * row_stride;
    if (valid >= kStep) {
      for (int v = 0; v < kVecs; ++v) hn::StoreU(prelu_bias(acc[r][v], b, sl), d, yr + v * kL);
    } else {
      alignas(64) float tmp[kStep];
      for (int v = 0; v < kVecs; ++v) hn::Store(prelu_bias(acc[r][v], b, sl), d, tmp + v * kL);
      std::memcpy(yr, tmp, sizeof(float) * size_t(valid > 0 ? valid : 0));
    }
  }
}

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

// im2col step: rows r0 .. of a panel (weights a: [K][kConvPanelRows]) times kStep columns of the
// tile col ([K][tp]) from column j.
void tiles_step(int K, int tp, const float* a, const float* col, int r0, V (&acc)[kRows][kVecs]) {
  const D d;
  Acc4x2 t;
  for (int k = 0; k < K; ++k)
    t.madd(a + size_t(k) * kConvPanelRows + r0, hn::LoadU(d, col + size_t(k) * tp), hn::LoadU(d, col + size_t(k) * tp + kL));
  t.store(acc);
}

// Channel-major tile: MR pixels from p0 x 32 output channels from n0.
template <int MR>
void cm_tile(int K, const float* col, const float* w, const float* bias, const float* slope, float* y, int P, int p0,
             int n0, int n_valid) {
  const D d;
  V acc[MR][kCmVecs];
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < kCmVecs; ++v) acc[r][v] = hn::Zero(d);
  for (int k = 0; k < K; ++k) {
    V wv[kCmVecs];
#pragma GCC unroll 8
    for (int v = 0; v < kCmVecs; ++v) wv[v] = hn::LoadU(d, w + size_t(k) * kConvCmChannels + v * kL);
#pragma GCC unroll 4
    for (int r = 0; r < MR; ++r) {
      const V a = hn::Set(d, col[size_t(p0 + r) * K + k]);
#pragma GCC unroll 8
      for (int v = 0; v < kCmVecs; ++v) acc[r][v] = hn::MulAdd(a, wv[v], acc[r][v]);
    }
  }
  alignas(64) float out[kConvCmChannels];
  for (int r = 0; r < MR; ++r) {
    for (int v = 0; v < kCmVecs; ++v)
      hn::Store(prelu_bias(acc[r][v], hn::LoadU(d, bias + v * kL), hn::LoadU(d, slope + v * kL)), d, out + v * kL);
    for (int n = 0; n < n_valid; ++n) y[size_t(n0 + n) * P + p0 + r] = out[n];
  }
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

int conv_channel_major_f32_hwy_work_items(const ConvShape& s) { return (s.out_channels + kConvCmChannels - 1) / kConvCmChannels; }

void conv_channel_major_f32_hwy(const ConvShape& s, const float* col, const float* packed, const float* bias,
                       const float* slope, float* y, int item_begin, int item_end) {
  const int P = s.P(), K = s.K();
  for (int pn = item_begin; pn < item_end; ++pn) {
    const int n0 = pn * kConvCmChannels, n_valid = imin(kConvCmChannels, s.out_channels - n0);
    // bias and slope padded to a whole panel (the panel's weights are zero past the layer)
    alignas(64) float b[kConvCmChannels] = {}, sl[kConvCmChannels] = {};
    std::memcpy(b, bias + n0, sizeof(float) * size_t(n_valid));
    std::memcpy(sl, slope + n0, sizeof(float) * size_t(n_valid));
    const float* w = packed + size_t(pn) * K * kConvCmChannels;
    int p = 0;
    for (; p + kCmPixels <= P; p += kCmPixels) cm_tile<kCmPixels>(K, col, w, b, sl, y, P, p, n0, n_valid);
    for (; p < P; ++p) cm_tile<1>(K, col, w, b, sl, y, P, p, n0, n_valid);
  }
}

}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
