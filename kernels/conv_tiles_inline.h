// SPDX-License-Identifier: Apache-2.0
// The inner tiles that the fp32 and bf16 convolution kernels share, written once over a
// multiply-accumulate type M (as the Winograd kernels' arithmetic types do):
//   M::T                 the stored element (float, or a uint32_t bf16 pair)
//   M::V                 its vector (__m512, or __m512bh: 32 bf16 values)
//   M::load(p)           16 elements from p
//   M::broadcast(v)      one element in every lane
//   M::madd(acc, x, w)   acc + x w in fp32 lanes (fmadd, or vdpbf16ps over pairs)
//   M::planes(channels)  stored planes of that many channels (pairs: half, rounded up)
// MaccF32 is in avx512_inline.h, MaccBf16 in avx512_bf16_inline.h. Include only from files
// compiled with AVX-512 flags (after the header of M); internal linkage.
#pragma once

#include <immintrin.h>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {
namespace {

// Direct convolution: 8 output channels x 32 wide pixels. x points at pixel q0 of input plane 0,
// y at pixel q0 of output channel n0. KK > 0 fixes the kernel size at compile time (unrolled
// taps). Weights a: [plane][ky][kx][8 rows].
template <typename M, int KK>
void direct_8x32(int planes, int kk_rt, int Wp, size_t in_plane, const typename M::T* x, const typename M::T* a,
                 int rows, const float* bias, const float* slope, float* y, size_t out_plane, int valid) {
  const int kk = KK > 0 ? KK : kk_rt;
  __m512 acc[kConvPanelRows][2];
  for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  const typename M::T* ak = a;
  for (int cp = 0; cp < planes; ++cp) {
    const typename M::T* xc = x + size_t(cp) * in_plane;
    for (int ky = 0; ky < kk; ++ky) {
      const typename M::T* xr = xc + size_t(ky) * Wp;
#pragma GCC unroll 7
      for (int kx = 0; kx < kk; ++kx) {
        const typename M::V c0 = M::load(xr + kx);
        const typename M::V c1 = M::load(xr + kx + 16);
#pragma GCC unroll 8
        for (int r = 0; r < kConvPanelRows; ++r) {
          const typename M::V w = M::broadcast(ak[r]);
          acc[r][0] = M::madd(acc[r][0], c0, w);
          acc[r][1] = M::madd(acc[r][1], c1, w);
        }
        ak += kConvPanelRows;
      }
    }
  }
  store_tile_8x32(acc, rows, bias, slope, y, out_plane, valid);
}

// The work items [item_begin, item_end) of a direct convolution in element type M (the packed
// weights: per panel planes x k x k x 8 rows).
template <typename M>
void direct_run(const ConvShape& s, const typename M::T* x, const typename M::T* packed, const float* bias,
                const float* slope, float* y, int item_begin, int item_end) {
  const DirectGeom g = conv_direct_geom(s);
  const int planes = M::planes(s.in_channels), kk = s.kernel * s.kernel;
  for_direct_items(s, g, conv_direct_chunks(s), y, item_begin, item_end,
                   [&](int pn, int rows, int q0, float* yt, int valid) {
                     const typename M::T* a = packed + size_t(pn) * planes * kk * kConvPanelRows;
                     const int n0 = pn * kConvPanelRows;
                     if (s.kernel == 3)
                       direct_8x32<M, 3>(planes, 3, g.Wp, g.in_plane, x + q0, a, rows, bias + n0, slope + n0, yt,
                                         g.out_plane, valid);
                     else
                       direct_8x32<M, 0>(planes, s.kernel, g.Wp, g.in_plane, x + q0, a, rows, bias + n0,
                                         slope + n0, yt, g.out_plane, valid);
                   });
}

// Channel-major convolution: MR pixels x 32 output channels from n0, over Kw stored elements
// per pixel (the im2col row: K floats, or (K + 1) / 2 pairs); weights w: [Kw][32].
template <typename M, int MR>
void cm_tile(int Kw, const typename M::T* col, const typename M::T* w, __m512 b0, __m512 b1, __m512 s0, __m512 s1,
             float* y, int P, int p0, int n0, int n_valid) {
  __m512 acc[MR][2];
  for (int r = 0; r < MR; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k = 0; k < Kw; ++k) {
    const typename M::V w0 = M::load(w + size_t(k) * kConvCmChannels);
    const typename M::V w1 = M::load(w + size_t(k) * kConvCmChannels + 16);
#pragma GCC unroll 12
    for (int r = 0; r < MR; ++r) {
      const typename M::V a = M::broadcast(col[size_t(p0 + r) * Kw + k]);
      acc[r][0] = M::madd(acc[r][0], a, w0);
      acc[r][1] = M::madd(acc[r][1], a, w1);
    }
  }
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i idx0 = _mm512_mullo_epi32(_mm512_add_epi32(lane, _mm512_set1_epi32(n0)), _mm512_set1_epi32(P));
  const __m512i idx1 = _mm512_mullo_epi32(_mm512_add_epi32(lane, _mm512_set1_epi32(n0 + 16)), _mm512_set1_epi32(P));
  const __mmask16 m0 = mask16(n_valid), m1 = mask16(n_valid - 16);
  for (int r = 0; r < MR; ++r) {
    _mm512_mask_i32scatter_ps(y + p0 + r, m0, idx0, prelu_bias(acc[r][0], b0, s0), 4);
    _mm512_mask_i32scatter_ps(y + p0 + r, m1, idx1, prelu_bias(acc[r][1], b1, s1), 4);
  }
}

// The work items (output-channel panels of 32) of a channel-major convolution from its im2col
// `col` (pixel-major, Kw elements per pixel), in element type M.
template <typename M>
void cm_run(const ConvShape& s, int Kw, const typename M::T* col, const typename M::T* packed, const float* bias,
            const float* slope, float* y, int item_begin, int item_end) {
  const int P = s.P(), ntiles = (P + 11) / 12;
  for (int pn = item_begin; pn < item_end; ++pn) {
    const int n0 = pn * kConvCmChannels, n_valid = imin(kConvCmChannels, s.out_channels - n0);
    const __mmask16 bm0 = mask16(n_valid), bm1 = mask16(n_valid - 16);
    const __m512 b0 = _mm512_maskz_loadu_ps(bm0, bias + n0), b1 = _mm512_maskz_loadu_ps(bm1, bias + n0 + 16);
    const __m512 s0 = _mm512_maskz_loadu_ps(bm0, slope + n0), s1 = _mm512_maskz_loadu_ps(bm1, slope + n0 + 16);
    const typename M::T* w = packed + size_t(pn) * Kw * kConvCmChannels;
    for (int t = 0; t < ntiles; ++t) {
      // Even tiles: P pixels in ntiles tiles of at most 12.
      const int p0 = int(int64_t(P) * t / ntiles), p1 = int(int64_t(P) * (t + 1) / ntiles);
      switch (p1 - p0) {
#define DPMT_CM_CASE(n) \
  case n:               \
    cm_tile<M, n>(Kw, col, w, b0, b1, s0, s1, y, P, p0, n0, n_valid); \
    break;
        DPMT_CM_CASE(1) DPMT_CM_CASE(2) DPMT_CM_CASE(3) DPMT_CM_CASE(4) DPMT_CM_CASE(5) DPMT_CM_CASE(6)
        DPMT_CM_CASE(7) DPMT_CM_CASE(8) DPMT_CM_CASE(9) DPMT_CM_CASE(10) DPMT_CM_CASE(11) DPMT_CM_CASE(12)
#undef DPMT_CM_CASE
        default: break;
      }
    }
  }
}

}  // namespace
}  // namespace dpmt::kernels
