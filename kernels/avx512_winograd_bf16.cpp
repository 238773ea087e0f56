// Winograd F(2x2, 3x3) convolution in bf16 (the shared pieces: winograd_inline.h). The same
// steps as the fp32 kernel (avx512_winograd.cpp), with:
//   - input: bf16 channel pairs (the direct bf16 kernel's input); the transform runs in fp32 on
//     both channels of a pair and rounds the transformed patch to bf16 pairs, V[pair][xi][32];
//   - transformed weights rounded to bf16 pairs along the input channels, [panel][xi][pair][8];
//   - products by vdpbf16ps (two channels per instruction), accumulated in fp32;
//   - output transform, bias, PReLU and the fused pool in fp32; a pooled output may be written
//     as bf16 pairs (the next bf16 block's input) or fp32.
// So the rounding differs from the direct bf16 kernel's, which rounds the activations
// themselves: here the transformed values are rounded. Compiled with AVX512-BF16 flags, called
// only after cpu_has_avx512_bf16().
#include <immintrin.h>

#include <utility>

#include "avx512_bf16_inline.h"
#include "avx512_inline.h"
#include "bf16_scalar.h"
#include "kernels.h"
#include "winograd_inline.h"

namespace dpmt::kernels {

namespace {
inline int pairs_of(int c) { return (c + 1) / 2; }

// Input transform of one run for every channel pair: V[cp][xi][lane ..].
void input_transform_pairs(const DirectGeom& g, const uint32_t* x, int ty, int tx0, int n, int lane, uint32_t* V,
                           int cp_begin, int cp_end) {
  const int c0 = 2 * tx0;
  const PatchRow row_of(g.Wp - c0);
  const __mmask16 mv = mask16(n);
  const __m512i high = _mm512_set1_epi32(int(0xFFFF0000u));
  for (int cp = cp_begin; cp < cp_end; ++cp) {
    const float* xc = reinterpret_cast<const float*>(x + size_t(cp) * g.in_plane + c0);  // raw pair words
    __m512 he[4][4], ho[4][4];
    for (int r = 0; r < 4; ++r) {
      if (2 * ty + r >= g.Hp) {
        for (int j = 0; j < 4; ++j) he[r][j] = ho[r][j] = _mm512_setzero_ps();
        continue;
      }
      __m512 d[4], de[4], dd[4];
      row_of.load(xc + size_t(2 * ty + r) * g.Wp, d);
      for (int c = 0; c < 4; ++c) {
        const __m512i w = _mm512_castps_si512(d[c]);
        de[c] = _mm512_castsi512_ps(_mm512_slli_epi32(w, 16));  // channel 2cp
        dd[c] = _mm512_castsi512_ps(_mm512_and_si512(w, high));  // channel 2cp + 1
      }
      wino_bt_row(de, he[r]);
      wino_bt_row(dd, ho[r]);
    }
    __m512 ve[kWinoXi], vo[kWinoXi];
    wino_bt_cols(he, ve);
    wino_bt_cols(ho, vo);
    uint32_t* vc = V + size_t(cp) * kWinoVStride + lane;
    for (int xi = 0; xi < kWinoXi; ++xi) _mm512_mask_storeu_epi32(vc + xi * kWinoTiles, mv, pair_rows(ve[xi], vo[xi]));
  }
}

// M[xi][r][32] = sum over pairs of U[xi][cp][r] . V[cp][xi][32] (two channels per vdpbf16ps).
void products_bf16(int cpairs, const uint32_t* V, const uint32_t* U, float* M) {
  for (int xi = 0; xi < kWinoXi; ++xi) {
    __m512 acc[kConvPanelRows][2];
    for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    const uint32_t* v = V + size_t(xi) * kWinoTiles;
    const uint32_t* u = U + size_t(xi) * cpairs * kConvPanelRows;
    for (int cp = 0; cp < cpairs; ++cp) {
      const __m512bh v0 = (__m512bh)_mm512_loadu_si512(v), v1 = (__m512bh)_mm512_loadu_si512(v + 16);
#pragma GCC unroll 8
      for (int r = 0; r < kConvPanelRows; ++r) {
        const __m512bh w = (__m512bh)_mm512_set1_epi32(int(u[r]));
        acc[r][0] = _mm512_dpbf16_ps(acc[r][0], v0, w);
        acc[r][1] = _mm512_dpbf16_ps(acc[r][1], v1, w);
      }
      v += kWinoVStride;
      u += kConvPanelRows;
    }
    float* m = M + size_t(xi) * kConvPanelRows * kWinoTiles;
    for (int r = 0; r < kConvPanelRows; ++r) {
      _mm512_storeu_ps(m + r * kWinoTiles, acc[r][0]);
      _mm512_storeu_ps(m + r * kWinoTiles + 16, acc[r][1]);
    }
  }
}

// Channel-vector products (few tiles): lanes = output channels, a tile's pair word broadcast.
template <int NT>
void products_cv_bf16(int cpairs, const uint32_t* V, int t0, const uint32_t* U, float* M) {
  for (int xi = 0; xi < kWinoXi; ++xi) {
    __m512 acc[NT][2];
    for (int t = 0; t < NT; ++t) acc[t][0] = acc[t][1] = _mm512_setzero_ps();
    const uint32_t* v = V + size_t(xi) * kWinoTiles + t0;
    const uint32_t* u = U + size_t(xi) * cpairs * kWinoCvChannels;
    for (int cp = 0; cp < cpairs; ++cp) {
      const __m512bh u0 = (__m512bh)_mm512_loadu_si512(u), u1 = (__m512bh)_mm512_loadu_si512(u + 16);
#pragma GCC unroll 12
      for (int t = 0; t < NT; ++t) {
        const __m512bh b = (__m512bh)_mm512_set1_epi32(int(v[t]));
        acc[t][0] = _mm512_dpbf16_ps(acc[t][0], u0, b);
        acc[t][1] = _mm512_dpbf16_ps(acc[t][1], u1, b);
      }
      v += kWinoVStride;
      u += kWinoCvChannels;
    }
    float* m = M + (size_t(xi) * kWinoCvMaxTiles + t0) * kWinoCvChannels;
    for (int t = 0; t < NT; ++t) {
      _mm512_storeu_ps(m + t * kWinoCvChannels, acc[t][0]);
      _mm512_storeu_ps(m + t * kWinoCvChannels + 16, acc[t][1]);
    }
  }
}

template <int... NT>
void products_cv_bf16_n(int nt, int cpairs, const uint32_t* V, int t0, const uint32_t* U, float* M,
                        std::integer_sequence<int, NT...>) {
  ((nt == NT + 1 ? products_cv_bf16<NT + 1>(cpairs, V, t0, U, M) : void()), ...);
}
}  // namespace

size_t conv2d_wino_bf16_packed_weight_words(const ConvShape& s) {
  return size_t(panels_of(s)) * kWinoXi * pairs_of(s.in_channels) * kConvPanelRows;
}

// bf16 pairs of U = G g G^T along the input channels, [panel][xi][pair][8]; a missing odd
// channel and rows past out_channels are zero.
void conv2d_wino_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  const int cin = s.in_channels, cp_n = pairs_of(cin);
  for (int pn = 0; pn < panels_of(s); ++pn)
    for (int r = 0; r < kConvPanelRows; ++r) {
      const int co = pn * kConvPanelRows + r;
      for (int cp = 0; cp < cp_n; ++cp) {
        double ue[kWinoXi] = {}, uo[kWinoXi] = {};
        if (co < s.out_channels) {
          wino_weight(weight + (size_t(co) * cin + 2 * cp) * 9, ue);
          if (2 * cp + 1 < cin) wino_weight(weight + (size_t(co) * cin + 2 * cp + 1) * 9, uo);
        }
        for (int xi = 0; xi < kWinoXi; ++xi)
          packed[((size_t(pn) * kWinoXi + xi) * cp_n + cp) * kConvPanelRows + r] =
              bf16_pair(float(ue[xi]), float(uo[xi]));
      }
    }
}

size_t conv2d_wino_bf16_scratch_floats(const ConvShape& s) {
  return kWinoVStride * pairs_of(s.in_channels) + size_t(kWinoXi) * kWinoTiles * kConvPanelRows;
}

void conv2d_wino_bf16_avx512(const ConvShape& s, const uint32_t* x, const uint32_t* packed, const float* bias,
                             const float* slope, void* y, const Strided* pool, float* scratch, int item_begin,
                             int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv2d_direct_geom(s);
  const int np = panels_of(s), per_chunk = (np + w.chunks - 1) / w.chunks, cpairs = pairs_of(s.in_channels);
  const size_t xs = size_t(kConvPanelRows) * kWinoTiles;
  uint32_t* V = reinterpret_cast<uint32_t*>(scratch);
  float* M = scratch + kWinoVStride * cpairs;
  for (int item = item_begin; item < item_end; ++item) {
    const int block = item / w.chunks, chunk = item % w.chunks;
    for_block_runs(w, block,
                   [&](int ty, int tx0, int n, int lane) { input_transform_pairs(g, x, ty, tx0, n, lane, V, 0, cpairs); });
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      products_bf16(cpairs, V, packed + size_t(pn) * kWinoXi * cpairs * kConvPanelRows, M);
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
        const __mmask16 mv = mask16(n);  // M's lanes past the run may lie past the scratch
        auto outputs = [&](int r, __m512 (&out)[2][2]) {
          wino_outputs(M + size_t(r) * kWinoTiles + lane, xs, mv, _mm512_set1_ps(bias[n0 + r]),
                       _mm512_set1_ps(slope[n0 + r]), out);
        };
        if (pool && pool->pairs) {  // pooled channel pairs (n0 is even): one word per pixel
          uint32_t* yw = static_cast<uint32_t*>(y) + pool->offset + size_t(ty) * pool->row + tx0;
          for (int r = 0; r < rows; r += 2) {
            __m512 e[2][2], o[2][2];
            outputs(r, e);
            __m512 po = _mm512_setzero_ps();  // a missing odd channel is written as zero
            if (r + 1 < rows) {
              outputs(r + 1, o);
              po = wino_pool(o);
            }
            _mm512_mask_storeu_epi32(yw + size_t((n0 + r) / 2) * pool->plane, mv, pair_rows(wino_pool(e), po));
          }
          return;
        }
        const size_t plane = pool ? pool->plane : g.out_plane;
        for (int r = 0; r < rows; ++r) {
          __m512 out[2][2];
          outputs(r, out);
          wino_store_f32(s, g, pool, out, static_cast<float*>(y) + size_t(n0 + r) * plane, ty, tx0, n);
        }
      });
    }
  }
}

}  // namespace dpmt::kernels

// ---------------------------------------------------------------- few tiles: channel vectors
namespace dpmt::kernels {

size_t conv2d_wino_cv_bf16_packed_weight_words(const ConvShape& s) {
  return size_t(kWinoXi) * pairs_of(s.in_channels) * s.out_channels;
}

// [chunk of 32 output channels][xi][pair][32]: bf16 pairs of U along the input channels.
void conv2d_wino_cv_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  const int cin = s.in_channels, cp_n = pairs_of(cin);
  for (int co = 0; co < s.out_channels; ++co)
    for (int cp = 0; cp < cp_n; ++cp) {
      double ue[kWinoXi] = {}, uo[kWinoXi] = {};
      wino_weight(weight + (size_t(co) * cin + 2 * cp) * 9, ue);
      if (2 * cp + 1 < cin) wino_weight(weight + (size_t(co) * cin + 2 * cp + 1) * 9, uo);
      const int chunk = co / kWinoCvChannels, lane = co % kWinoCvChannels;
      for (int xi = 0; xi < kWinoXi; ++xi)
        packed[((size_t(chunk) * kWinoXi + xi) * cp_n + cp) * kWinoCvChannels + lane] =
            bf16_pair(float(ue[xi]), float(uo[xi]));
    }
}

void conv2d_wino_cv_input_bf16_avx512(const ConvShape& s, const uint32_t* x, bool pooled, uint32_t* V,
                                      int pair_begin, int pair_end) {
  const WinoGeom w = wino_geom(s, pooled);
  const DirectGeom g = conv2d_direct_geom(s);
  for_block_runs(w, 0, [&](int ty, int tx0, int n, int lane) {
    input_transform_pairs(g, x, ty, tx0, n, lane, V, pair_begin, pair_end);
  });
}

void conv2d_wino_cv_bf16_avx512(const ConvShape& s, const uint32_t* V, const uint32_t* packed, const float* bias,
                                const float* slope, void* y, const Strided* pool, float* scratch, int item_begin,
                                int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv2d_direct_geom(s);
  const int cpairs = pairs_of(s.in_channels);
  const size_t plane = pool ? pool->plane : g.out_plane;
  const __m512i lanes = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i vplane = _mm512_mullo_epi32(lanes, _mm512_set1_epi32(int(plane)));
  const __m256i vpairs =  // pair k of 8 at k * plane
      _mm256_mullo_epi32(_mm256_set_epi32(7, 6, 5, 4, 3, 2, 1, 0), _mm256_set1_epi32(int(plane)));
  float* M = scratch;
  const size_t xs = size_t(kWinoCvMaxTiles) * kWinoCvChannels;
  for (int chunk = item_begin; chunk < item_end; ++chunk) {
    const uint32_t* U = packed + size_t(chunk) * kWinoXi * cpairs * kWinoCvChannels;
    for (int t0 = 0; t0 < w.T; t0 += 12)
      products_cv_bf16_n(imin(12, w.T - t0), cpairs, V, t0, U, M, std::make_integer_sequence<int, 12>{});
    for (int t = 0; t < w.T; ++t) {
      const int ty = t / w.TW, tx = t % w.TW;
      for (int k = 0; k < kWinoCvChannels / 16; ++k) {
        const int c0 = chunk * kWinoCvChannels + 16 * k;
        __m512 out[2][2];
        wino_outputs(M + size_t(t) * kWinoCvChannels + 16 * k, xs, __mmask16(0xFFFF), _mm512_loadu_ps(bias + c0),
                     _mm512_loadu_ps(slope + c0), out);
        if (pool && pool->pairs) {  // 16 channels = 8 pair words (channels 2k, 2k + 1 adjacent)
          uint32_t* yw = static_cast<uint32_t*>(y) + size_t(c0 / 2) * plane + pool->offset + size_t(ty) * pool->row + tx;
          _mm256_i32scatter_epi32(reinterpret_cast<int*>(yw), vpairs, (__m256i)_mm512_cvtneps_pbh(wino_pool(out)), 4);
          continue;
        }
        float* yc = static_cast<float*>(y) + size_t(c0) * plane;
        if (pool) {
          _mm512_i32scatter_ps(yc + pool->offset + size_t(ty) * pool->row + tx, vplane, wino_pool(out), 4);
          continue;
        }
        for (int a = 0; a < 2 && 2 * ty + a < s.out_h; ++a)
          for (int b = 0; b < 2 && 2 * tx + b < s.out_w; ++b)
            _mm512_i32scatter_ps(yc + size_t(2 * ty + a) * g.Wp + 2 * tx + b, vplane, out[a][b], 4);
      }
    }
  }
}

}  // namespace dpmt::kernels
