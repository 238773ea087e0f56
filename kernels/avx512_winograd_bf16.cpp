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

#include "avx512_bf16_inline.h"
#include "avx512_inline.h"
#include "bf16_scalar.h"
#include "kernels.h"
#include "winograd_inline.h"

namespace dpmt::kernels {

namespace {
inline int pairs_of(int c) { return (c + 1) / 2; }

// Input transform of one run for every channel pair: V[cp][xi][lane ..].
void input_transform_pairs(const ConvShape& s, const DirectGeom& g, const uint32_t* x, int ty, int tx0, int n,
                           int lane, uint32_t* V) {
  const int c0 = 2 * tx0;
  const PatchRow row_of(g.Wp - c0);
  const __mmask16 mv = mask16(n);
  const __m512i high = _mm512_set1_epi32(int(0xFFFF0000u));
  for (int cp = 0; cp < pairs_of(s.in_channels); ++cp) {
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
                   [&](int ty, int tx0, int n, int lane) { input_transform_pairs(s, g, x, ty, tx0, n, lane, V); });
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
