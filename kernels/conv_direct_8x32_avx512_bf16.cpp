// The direct stride-1 convolution over bf16 channel pairs (conv_direct_8x32_avx512.cpp in fp32).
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

size_t conv2d_direct_bf16_packed_weight_words(const ConvShape& s) {
  const int kk = s.kernel * s.kernel;
  return size_t(panels_of(s)) * kConvPanelRows * size_t((s.in_channels + 1) / 2) * kk;
}

void conv2d_direct_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  const int kk = s.kernel * s.kernel, C2 = (s.in_channels + 1) / 2, np = panels_of(s);
  auto w = [&](int n, int ci, int t) {
    return (n < s.out_channels && ci < s.in_channels) ? weight[(size_t(n) * s.in_channels + ci) * kk + t] : 0.f;
  };
  size_t i = 0;
  for (int pn = 0; pn < np; ++pn)
    for (int cp = 0; cp < C2; ++cp)
      for (int t = 0; t < kk; ++t)
        for (int r = 0; r < kConvPanelRows; ++r) {
          const int n = pn * kConvPanelRows + r;
          packed[i++] = bf16_pair(w(n, 2 * cp, t), w(n, 2 * cp + 1, t));
        }
}

namespace {
template <int KK>
void direct_bf16_8x32(int cpairs, int kk_rt, int Wp, size_t in_plane, const uint32_t* x, const uint32_t* a, int rows,
                      const float* bias, const float* slope, float* y, size_t out_plane, int valid) {
  const int kk = KK > 0 ? KK : kk_rt;
  __m512 acc[kConvPanelRows][2];
  for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  const uint32_t* ak = a;
  for (int cp = 0; cp < cpairs; ++cp) {
    const uint32_t* xc = x + size_t(cp) * in_plane;
    for (int ky = 0; ky < kk; ++ky) {
      const uint32_t* xr = xc + size_t(ky) * Wp;
#pragma GCC unroll 7
      for (int kx = 0; kx < kk; ++kx) {
        const __m512bh c0 = (__m512bh)_mm512_loadu_si512(xr + kx);
        const __m512bh c1 = (__m512bh)_mm512_loadu_si512(xr + kx + 16);
#pragma GCC unroll 8
        for (int r = 0; r < kConvPanelRows; ++r) {
          const __m512bh wv = (__m512bh)_mm512_set1_epi32(int(ak[r]));
          acc[r][0] = _mm512_dpbf16_ps(acc[r][0], c0, wv);
          acc[r][1] = _mm512_dpbf16_ps(acc[r][1], c1, wv);
        }
        ak += kConvPanelRows;
      }
    }
  }
  store_tile_8x32(acc, rows, bias, slope, y, out_plane, valid);
}
}  // namespace

void conv2d_direct_bf16_avx512(const ConvShape& s, const uint32_t* x, const uint32_t* packed, const float* bias,
                               const float* slope, float* y, int item_begin, int item_end) {
  const DirectGeom g = conv2d_direct_geom(s);
  const int kk = s.kernel * s.kernel, C2 = (s.in_channels + 1) / 2;
  for_direct_items(s, g, conv2d_direct_chunks(s), y, item_begin, item_end,
                   [&](int pn, int rows, int q0, float* yt, int valid) {
                     const uint32_t* a = packed + size_t(pn) * C2 * kk * kConvPanelRows;
                     const int n0 = pn * kConvPanelRows;
                     if (s.kernel == 3)
                       direct_bf16_8x32<3>(C2, 3, g.Wp, g.in_plane, x + q0, a, rows, bias + n0, slope + n0, yt,
                                           g.out_plane, valid);
                     else
                       direct_bf16_8x32<0>(C2, s.kernel, g.Wp, g.in_plane, x + q0, a, rows, bias + n0, slope + n0,
                                           yt, g.out_plane, valid);
                   });
}

}  // namespace dpmt::kernels
