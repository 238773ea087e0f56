// SPDX-License-Identifier: Apache-2.0
// Pieces of Winograd F(2x2, 3x3) shared by the fp32 (conv_winograd_2x2_3x3_avx512.cpp) and bf16
// (conv_winograd_2x2_3x3_avx512_bf16.cpp) kernels: tile geometry, the input and output transforms on
// registers, their stores, and the weight transform. Include only from files compiled with
// AVX-512 flags; everything has internal linkage (see avx512_inline.h).
//
// Each 2x2 block of outputs ("tile") comes from the 4x4 input patch above it as
// A^T [ (G g G^T) .* (B^T d B) ] A (Lavin & Gray, "Fast algorithms for convolutional neural
// networks", 2016): 16 products per input channel and tile instead of 36.
#pragma once

#include <immintrin.h>

#include <cstddef>
#include <utility>

#include "avx512_inline.h"
#include "kernels.h"
#include "kernels/winograd_geom_inline.h"

namespace dpmt::kernels {
namespace {

// The channel-vector variant (layers of at most kWinoCvMaxTiles tiles): output channels in
// chunks of 32 along the lanes.
constexpr int kWinoCvChannels = 32;
constexpr int kWinoCvMaxTiles = 24;

// Reads the 4 x 4 patches of 16 tiles along one row of 32-bit elements (floats, or bf16 channel
// pairs as raw bits) starting at column c0 = 2 * tx0: d[c] lane l = element c0 + 2l + c.
// Columns at or past Wp read as zero (the padding of an odd-width output's last tile).
struct PatchRow {
  __mmask16 m00, m01, m20, m21;
  explicit PatchRow(int left)  // Wp - c0
      : m00(mask16(left)), m01(mask16(left - 16)), m20(mask16(left - 2)), m21(mask16(left - 18)) {}
  void load(const float* p, __m512 (&d)[4]) const {
    const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    const __m512i odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
    const __m512 a0 = _mm512_maskz_loadu_ps(m00, p), a1 = _mm512_maskz_loadu_ps(m01, p + 16);
    const __m512 b0 = _mm512_maskz_loadu_ps(m20, p + 2), b1 = _mm512_maskz_loadu_ps(m21, p + 18);
    d[0] = _mm512_permutex2var_ps(a0, even, a1);
    d[1] = _mm512_permutex2var_ps(a0, odd, a1);
    d[2] = _mm512_permutex2var_ps(b0, even, b1);
    d[3] = _mm512_permutex2var_ps(b0, odd, b1);
  }
};

// B^T along a row of the patch: rows of B^T [1 0 -1 0], [0 1 1 0], [0 -1 1 0], [0 1 0 -1].
inline void wino_bt_row(const __m512 (&d)[4], __m512 (&h)[4]) {
  h[0] = _mm512_sub_ps(d[0], d[2]);
  h[1] = _mm512_add_ps(d[1], d[2]);
  h[2] = _mm512_sub_ps(d[2], d[1]);
  h[3] = _mm512_sub_ps(d[1], d[3]);
}

// B^T down the columns of the row-transformed patch h[r][j]: v[4i + j] = (B^T d B)[i][j].
inline void wino_bt_cols(const __m512 (&h)[4][4], __m512 (&v)[kWinoXi]) {
  for (int j = 0; j < 4; ++j) {
    v[0 * 4 + j] = _mm512_sub_ps(h[0][j], h[2][j]);
    v[1 * 4 + j] = _mm512_add_ps(h[1][j], h[2][j]);
    v[2 * 4 + j] = _mm512_sub_ps(h[2][j], h[1][j]);
    v[3 * 4 + j] = _mm512_sub_ps(h[1][j], h[3][j]);
  }
}

// A^T M A + bias and PReLU for 16 tiles of one output channel: m points at lane 0 of the
// channel's plane 0, planes xs apart; lanes outside mv read as zero. y[a][b] = output (2ty + a,
// 2tx + b). Rows of A^T: [1 1 1 0], [0 1 -1 -1].
inline void wino_outputs(const float* m, size_t xs, __mmask16 mv, __m512 b, __m512 sl, __m512 (&y)[2][2]) {
  __m512 t[2][4];
  for (int j = 0; j < 4; ++j) {
    const __m512 m0 = _mm512_maskz_loadu_ps(mv, m + (0 * 4 + j) * xs);
    const __m512 m1 = _mm512_maskz_loadu_ps(mv, m + (1 * 4 + j) * xs);
    const __m512 m2 = _mm512_maskz_loadu_ps(mv, m + (2 * 4 + j) * xs);
    const __m512 m3 = _mm512_maskz_loadu_ps(mv, m + (3 * 4 + j) * xs);
    t[0][j] = _mm512_add_ps(_mm512_add_ps(m0, m1), m2);
    t[1][j] = _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3);
  }
  for (int a = 0; a < 2; ++a) {
    y[a][0] = prelu_bias(_mm512_add_ps(_mm512_add_ps(t[a][0], t[a][1]), t[a][2]), b, sl);
    y[a][1] = prelu_bias(_mm512_sub_ps(_mm512_sub_ps(t[a][1], t[a][2]), t[a][3]), b, sl);
  }
}

inline __m512 wino_pool(const __m512 (&y)[2][2]) {
  return _mm512_max_ps(_mm512_max_ps(y[0][0], y[0][1]), _mm512_max_ps(y[1][0], y[1][1]));
}

// Stores one channel's outputs of a run of n tiles (ty, tx0 ..) as fp32: the wide rows of the
// direct layout (valid pixels only; yc = the channel's plane), or with `pool` (not pairs) the
// pooled pixels at yc = y + channel * pool->plane.
inline void wino_store_f32(const ConvShape& s, const DirectGeom& g, const Strided* pool, const __m512 (&y)[2][2],
                           float* yc, int ty, int tx0, int n) {
  if (pool) {
    _mm512_mask_storeu_ps(yc + pool->offset + size_t(ty) * pool->row + tx0, mask16(n), wino_pool(y));
    return;
  }
  const __m512i lo = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
  const __m512i hi = _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8);
  const int c0 = 2 * tx0, cols = imin(2 * n, s.out_w - c0);
  const __mmask16 mlo = mask16(cols), mhi = mask16(cols - 16);
  float* yr = yc + size_t(2 * ty) * g.Wp + c0;
  for (int a = 0; a < imin(2, s.out_h - 2 * ty); ++a) {
    float* dst = yr + size_t(a) * g.Wp;
    _mm512_mask_storeu_ps(dst, mlo, _mm512_permutex2var_ps(y[a][0], lo, y[a][1]));
    _mm512_mask_storeu_ps(dst + 16, mhi, _mm512_permutex2var_ps(y[a][0], hi, y[a][1]));
  }
}

// ---------------------------------------------------------------- the products
// Both variants' products are one register tile: R accumulator pairs (32 lanes each) that
// gain, at each of K steps, the broadcast element a[r] times the two vectors b[0..15],
// b[16..31]; a advances a_step elements per step, b b_step. Ar is the multiply-accumulate type
// of conv_tiles_inline.h: MaccF32 (T = float, an FMA per element) or MaccBf16 (T = uint32_t
// pair words, vdpbf16ps, two channels per element). out[r * 32 ..] gets the sums.
template <class Ar, int R>
inline void rank1_tile(int K, const typename Ar::T* a, size_t a_step, const typename Ar::T* b, size_t b_step,
                       float* out) {
  __m512 acc[R][2];
  for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k = 0; k < K; ++k) {
    const typename Ar::V b0 = Ar::load(b), b1 = Ar::load(b + 16);
#pragma GCC unroll 12
    for (int r = 0; r < R; ++r) {
      const typename Ar::V w = Ar::broadcast(a[r]);
      acc[r][0] = Ar::madd(acc[r][0], b0, w);
      acc[r][1] = Ar::madd(acc[r][1], b1, w);
    }
    a += a_step;
    b += b_step;
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(out + r * 32, acc[r][0]);
    _mm512_storeu_ps(out + r * 32 + 16, acc[r][1]);
  }
}

// Tile blocks: M[xi][r][32] = sum_k U[xi][k][r] V[k][xi][32] for one panel of 8 output
// channels (U: the panel's weights; k runs over channels, or channel pairs in bf16).
template <class Ar>
inline void wino_products(int K, const typename Ar::T* V, const typename Ar::T* U, float* M) {
  for (int xi = 0; xi < kWinoXi; ++xi)
    rank1_tile<Ar, kConvPanelRows>(K, U + size_t(xi) * K * kConvPanelRows, kConvPanelRows, V + size_t(xi) * kWinoTiles,
                                   kWinoVStride, M + size_t(xi) * kConvPanelRows * kWinoTiles);
}

// Channel vectors: M[xi][t][32] = sum_k V[k][xi][t] U[xi][k][32] for nt <= 12 tiles from t0
// (U: the weights of one chunk of 32 output channels).
template <class Ar, int NT>
inline void wino_products_cv(int K, const typename Ar::T* V, int t0, const typename Ar::T* U, float* M) {
  for (int xi = 0; xi < kWinoXi; ++xi)
    rank1_tile<Ar, NT>(K, V + size_t(xi) * kWinoTiles + t0, kWinoVStride, U + size_t(xi) * K * kWinoCvChannels,
                       kWinoCvChannels, M + (size_t(xi) * kWinoCvMaxTiles + t0) * kWinoCvChannels);
}
template <class Ar, int... NT>
inline void wino_products_cv_n(int nt, int K, const typename Ar::T* V, int t0, const typename Ar::T* U, float* M,
                               std::integer_sequence<int, NT...>) {
  ((nt == NT + 1 ? wino_products_cv<Ar, NT + 1>(K, V, t0, U, M) : void()), ...);
}

// Channel vectors: for each chunk of 32 output channels in [item_begin, item_end), products(U,
// t0, nt) fills M for tiles t0 .. t0 + nt (U: the chunk's weights, chunk_elems apart), then
// store(c0, ty, tx, out) writes each tile's outputs for 16 channels from c0 (bias and PReLU
// applied).
template <typename E, typename Products, typename Store>
inline void for_wino_cv_chunks(const WinoGeom& w, const E* packed, size_t chunk_elems, const float* bias,
                               const float* slope, float* M, int item_begin, int item_end, const Products& products,
                               const Store& store) {
  const size_t xs = size_t(kWinoCvMaxTiles) * kWinoCvChannels;  // between M's planes
  for (int chunk = item_begin; chunk < item_end; ++chunk) {
    const E* U = packed + size_t(chunk) * chunk_elems;
    for (int t0 = 0; t0 < w.T; t0 += 12) products(U, t0, imin(12, w.T - t0));
    for (int t = 0; t < w.T; ++t)
      for (int k = 0; k < kWinoCvChannels / 16; ++k) {
        const int c0 = chunk * kWinoCvChannels + 16 * k;
        __m512 out[2][2];
        wino_outputs(M + size_t(t) * kWinoCvChannels + 16 * k, xs, __mmask16(0xFFFF), _mm512_loadu_ps(bias + c0),
                     _mm512_loadu_ps(slope + c0), out);
        store(c0, t / w.TW, t % w.TW, out);
      }
  }
}

// Channel vectors' fp32 stores of 16 channels from yc (channel planes `plane` apart, vplane
// their lane offsets): the pooled pixel, or the tile's valid outputs in the wide rows.
inline void wino_cv_store_f32(const ConvShape& s, const DirectGeom& g, const Strided* pool, __m512i vplane,
                              float* yc, int ty, int tx, const __m512 (&out)[2][2]) {
  if (pool) {
    _mm512_i32scatter_ps(yc + pool->offset + size_t(ty) * pool->row + tx, vplane, wino_pool(out), 4);
    return;
  }
  for (int a = 0; a < 2 && 2 * ty + a < s.out_h; ++a)
    for (int b = 0; b < 2 && 2 * tx + b < s.out_w; ++b)
      _mm512_i32scatter_ps(yc + size_t(2 * ty + a) * g.Wp + 2 * tx + b, vplane, out[a][b], 4);
}

// Lane l's offset l * plane.
inline __m512i lane_offsets(size_t plane) {
  const __m512i lanes = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  return _mm512_mullo_epi32(lanes, _mm512_set1_epi32(int(plane)));
}

}  // namespace
}  // namespace dpmt::kernels
