// SPDX-License-Identifier: Apache-2.0
// Winograd F(2x2, 3x3) convolution in bf16 (the shared pieces: winograd_inline.h). The same
// steps as the fp32 kernel (conv_winograd_2x2_3x3_avx512.cpp), with:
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

#include "avx512_bf16_inline.h"
#include "avx512_inline.h"
#include "bf16_scalar.h"
#include "kernels.h"
#include "winograd_inline.h"

namespace dpmt::kernels {

namespace {
inline int pairs_of(int c) { return (c + 1) / 2; }

// bf16 pair words of U = G g G^T for output channel co and input channels 2 cp, 2 cp + 1
// (zero for a missing odd channel), one per transform position.
void wino_weight_pairs(const float* weight, int cin, int co, int cp, uint32_t (&u)[kWinoXi]) {
  double ue[kWinoXi] = {}, uo[kWinoXi] = {};
  wino_weight(weight + (size_t(co) * cin + 2 * cp) * 9, ue);
  if (2 * cp + 1 < cin) wino_weight(weight + (size_t(co) * cin + 2 * cp + 1) * 9, uo);
  for (int xi = 0; xi < kWinoXi; ++xi) u[xi] = bf16_pair(float(ue[xi]), float(uo[xi]));
}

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

}  // namespace

size_t conv_winograd_bf16_packed_weight_words(const ConvShape& s) {
  return size_t(panels_of(s)) * kWinoXi * pairs_of(s.in_channels) * kConvPanelRows;
}

// bf16 pairs of U = G g G^T along the input channels, [panel][xi][pair][8]; a missing odd
// channel and rows past out_channels are zero.
void conv_winograd_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  const int cin = s.in_channels, cp_n = pairs_of(cin);
  for (int pn = 0; pn < panels_of(s); ++pn)
    for (int r = 0; r < kConvPanelRows; ++r) {
      const int co = pn * kConvPanelRows + r;
      for (int cp = 0; cp < cp_n; ++cp) {
        uint32_t u[kWinoXi] = {};
        if (co < s.out_channels) wino_weight_pairs(weight, cin, co, cp, u);
        for (int xi = 0; xi < kWinoXi; ++xi) packed[((size_t(pn) * kWinoXi + xi) * cp_n + cp) * kConvPanelRows + r] = u[xi];
      }
    }
}

size_t conv_winograd_bf16_scratch_floats(const ConvShape& s) {
  return kWinoVStride * pairs_of(s.in_channels) + size_t(kWinoXi) * kWinoTiles * kConvPanelRows;
}

void conv_winograd_bf16_avx512(const ConvShape& s, const uint32_t* x, const uint32_t* packed, const float* bias,
                             const float* slope, void* y, const Strided* pool, float* scratch, int item_begin,
                             int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv_direct_geom(s);
  const int cpairs = pairs_of(s.in_channels);
  const size_t xs = size_t(kConvPanelRows) * kWinoTiles;
  uint32_t* V = reinterpret_cast<uint32_t*>(scratch);
  float* M = scratch + kWinoVStride * cpairs;
  for_wino_items(
      s, w, item_begin, item_end,
      [&](int block) {
        for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
          input_transform_pairs(g, x, ty, tx0, n, lane, V, 0, cpairs);
        });
      },
      [&](int pn) { wino_products<MaccBf16>(cpairs, V, packed + size_t(pn) * kWinoXi * cpairs * kConvPanelRows, M); },
      [&](int n0, int rows, int ty, int tx0, int n, int lane) {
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

}  // namespace dpmt::kernels

// ---------------------------------------------------------------- few tiles: channel vectors
namespace dpmt::kernels {

size_t conv_winograd_cv_bf16_packed_weight_words(const ConvShape& s) {
  return size_t(kWinoXi) * pairs_of(s.in_channels) * s.out_channels;
}

// [chunk of 32 output channels][xi][pair][32]: bf16 pairs of U along the input channels.
void conv_winograd_cv_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  const int cin = s.in_channels, cp_n = pairs_of(cin);
  for (int co = 0; co < s.out_channels; ++co)
    for (int cp = 0; cp < cp_n; ++cp) {
      uint32_t u[kWinoXi];
      wino_weight_pairs(weight, cin, co, cp, u);
      const int chunk = co / kWinoCvChannels, lane = co % kWinoCvChannels;
      for (int xi = 0; xi < kWinoXi; ++xi)
        packed[((size_t(chunk) * kWinoXi + xi) * cp_n + cp) * kWinoCvChannels + lane] = u[xi];
    }
}

void conv_winograd_cv_input_bf16_avx512(const ConvShape& s, const uint32_t* x, bool pooled, uint32_t* V,
                                      int pair_begin, int pair_end) {
  const WinoGeom w = wino_geom(s, pooled);
  const DirectGeom g = conv_direct_geom(s);
  for_block_runs(w, 0, [&](int ty, int tx0, int n, int lane) {
    input_transform_pairs(g, x, ty, tx0, n, lane, V, pair_begin, pair_end);
  });
}

void conv_winograd_cv_bf16_avx512(const ConvShape& s, const uint32_t* V, const uint32_t* packed, const float* bias,
                                const float* slope, void* y, const Strided* pool, float* scratch, int item_begin,
                                int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv_direct_geom(s);
  const int cpairs = pairs_of(s.in_channels);
  const size_t plane = pool ? pool->plane : g.out_plane;
  const __m512i vplane = lane_offsets(plane);
  const __m256i vpairs =  // pair k of 8 at k * plane (a cast of vplane draws a GCC 12 warning)
      _mm256_mullo_epi32(_mm256_set_epi32(7, 6, 5, 4, 3, 2, 1, 0), _mm256_set1_epi32(int(plane)));
  for_wino_cv_chunks(
      w, packed, size_t(kWinoXi) * cpairs * kWinoCvChannels, bias, slope, scratch, item_begin, item_end,
      [&](const uint32_t* U, int t0, int nt) {
        wino_products_cv_n<MaccBf16>(nt, cpairs, V, t0, U, scratch, std::make_integer_sequence<int, 12>{});
      },
      [&](int c0, int ty, int tx, const __m512 (&out)[2][2]) {
        if (pool && pool->pairs) {  // 16 channels = 8 pair words (channels 2k, 2k + 1 adjacent)
          uint32_t* yw = static_cast<uint32_t*>(y) + size_t(c0 / 2) * plane + pool->offset + size_t(ty) * pool->row + tx;
          _mm256_i32scatter_epi32(reinterpret_cast<int*>(yw), vpairs, (__m256i)_mm512_cvtneps_pbh(wino_pool(out)), 4);
          return;
        }
        wino_cv_store_f32(s, g, pool, vplane, static_cast<float*>(y) + size_t(c0) * plane, ty, tx, out);
      });
}

}  // namespace dpmt::kernels
