// bf16 kernels (AVX512-BF16: vdpbf16ps multiplies bf16 pairs and accumulates in fp32).
// Same structure as the fp32 kernels in avx512.cpp; weights are packed as bf16 pairs along K
// (one 32-bit word = elements k and k+1, k even), activations are rounded to bf16 (nearest
// even) just before the dot products, accumulation stays fp32. Compiled with AVX512-BF16
// flags, called only after cpu_has_avx512_bf16().
#include <immintrin.h>

#include <cstring>

#include "avx512_bf16_inline.h"
#include "avx512_inline.h"
#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

// ---------------------------------------------------------------- pixel-tile conv
size_t conv2d_bf16_packed_weight_words(const ConvShape& s) {
  return size_t(panels_of(s)) * kConvPanelRows * size_t((s.K() + 1) / 2);
}

namespace {
// Output channels in panels of `width`: packed[panel][k2][lane] = (w[n][2k2], w[n][2k2+1]),
// zero for channels and taps beyond the layer.
void pack_pairs(const ConvShape& s, const float* weight, uint32_t* packed, int width) {
  const int K = s.K(), K2 = (K + 1) / 2, np = (s.out_channels + width - 1) / width;
  for (int pn = 0; pn < np; ++pn)
    for (int k2 = 0; k2 < K2; ++k2)
      for (int j = 0; j < width; ++j) {
        const int n = pn * width + j;
        const float lo = n < s.out_channels ? weight[size_t(n) * K + 2 * k2] : 0.f;
        const float hi = (n < s.out_channels && 2 * k2 + 1 < K) ? weight[size_t(n) * K + 2 * k2 + 1] : 0.f;
        packed[(size_t(pn) * K2 + k2) * width + j] = bf16_pair(lo, hi);
      }
}
}  // namespace

void conv2d_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  pack_pairs(s, weight, packed, kConvPanelRows);
}

size_t conv2d_bf16_scratch_floats(const ConvShape& s) {
  // fp32 im2col tile, then the bf16-pair tile
  return conv2d_f32_avx512_scratch_floats(s) + size_t((s.K() + 1) / 2) * conv_tile_pixels(s);
}

void conv2d_bf16_avx512(const ConvShape& s, const float* x, const uint32_t* packed, const float* bias,
                        const float* slope, float* y, float* scratch, int item_begin, int item_end) {
  const int K = s.K(), K2 = (K + 1) / 2, P = s.P(), np = panels_of(s);
  const int chunks = pixel_tile_chunks(s);
  const int per_chunk = (np + chunks - 1) / chunks;
  float* colf = scratch;
  uint32_t* colb = reinterpret_cast<uint32_t*>(scratch + conv2d_f32_avx512_scratch_floats(s));
  for (int item = item_begin; item < item_end; ++item) {
    const int tile = item / chunks, chunk = item % chunks;
    const int p0 = tile * conv_tile_pixels(s);
    conv2d_f32_im2col_tile(s, x, p0, colf);
    for (int k2 = 0; k2 < K2; ++k2) {
      const float* e = colf + size_t(2 * k2) * conv_tile_pixels(s);
      const bool has_odd = 2 * k2 + 1 < K;
      for (int j = 0; j < conv_tile_pixels(s); j += 16) {
        const __m512 ev = _mm512_loadu_ps(e + j);
        const __m512 od = has_odd ? _mm512_loadu_ps(e + conv_tile_pixels(s) + j) : _mm512_setzero_ps();
        _mm512_storeu_si512(colb + size_t(k2) * conv_tile_pixels(s) + j, pair_rows(ev, od));
      }
    }
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      const uint32_t* a = packed + size_t(pn) * K2 * kConvPanelRows;
      for (int j = 0; j < conv_tile_pixels(s) && p0 + j < P; j += 32) {
        __m512 acc[kConvPanelRows][2];
        for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
        for (int k2 = 0; k2 < K2; ++k2) {
          const __m512bh c0 = (__m512bh)_mm512_loadu_si512(colb + size_t(k2) * conv_tile_pixels(s) + j);
          const __m512bh c1 = (__m512bh)_mm512_loadu_si512(colb + size_t(k2) * conv_tile_pixels(s) + j + 16);
          const uint32_t* ak = a + size_t(k2) * kConvPanelRows;
#pragma GCC unroll 8
          for (int r = 0; r < kConvPanelRows; ++r) {
            const __m512bh w = (__m512bh)_mm512_set1_epi32(int(ak[r]));
            acc[r][0] = _mm512_dpbf16_ps(acc[r][0], c0, w);
            acc[r][1] = _mm512_dpbf16_ps(acc[r][1], c1, w);
          }
        }
        const int left = P - (p0 + j);
        for (int r = 0; r < rows; ++r) {
          const __m512 b = _mm512_set1_ps(bias[n0 + r]), sl = _mm512_set1_ps(slope[n0 + r]);
          float* yr = y + size_t(n0 + r) * P + p0 + j;
          _mm512_mask_storeu_ps(yr, mask16(left), prelu_bias(acc[r][0], b, sl));
          _mm512_mask_storeu_ps(yr + 16, mask16(left - 16), prelu_bias(acc[r][1], b, sl));
        }
      }
    }
  }
}

// ---------------------------------------------------------------- channel-major conv
size_t conv2d_cm_bf16_packed_weight_words(const ConvShape& s) {
  const int np = (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
  return size_t(np) * kConvCmChannels * size_t((s.K() + 1) / 2);
}

void conv2d_cm_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed) {
  pack_pairs(s, weight, packed, kConvCmChannels);
}

size_t conv2d_cm_bf16_col_words(const ConvShape& s) { return size_t(s.P()) * size_t((s.K() + 1) / 2); }

void conv2d_cm_bf16_convert_col(const ConvShape& s, const float* col, uint32_t* colb) {
  const int K = s.K(), K2 = (K + 1) / 2;
  for (int p = 0; p < s.P(); ++p) {
    const float* src = col + size_t(p) * K;
    uint32_t* dst = colb + size_t(p) * K2;
    for (int k = 0; k < K; k += 32) {
      const __m512 lo = _mm512_maskz_loadu_ps(mask16(K - k), src + k);
      const __m512 hi = _mm512_maskz_loadu_ps(mask16(K - k - 16), src + k + 16);
      const __m512i v = (__m512i)_mm512_cvtne2ps_pbh(hi, lo);  // consecutive: pairs (k, k+1)
      _mm512_mask_storeu_epi32(dst + k / 2, mask16(K2 - k / 2), v);
    }
  }
}

namespace {
template <int MR>
void cm_tile_bf16(int K2, const uint32_t* colb, const uint32_t* w, const float* bias, const float* slope,
                  float* y, int P, int p0, int n0, int n_valid) {
  __m512 acc[MR][2];
  for (int r = 0; r < MR; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k2 = 0; k2 < K2; ++k2) {
    const __m512bh w0 = (__m512bh)_mm512_loadu_si512(w + size_t(k2) * kConvCmChannels);
    const __m512bh w1 = (__m512bh)_mm512_loadu_si512(w + size_t(k2) * kConvCmChannels + 16);
#pragma GCC unroll 12
    for (int r = 0; r < MR; ++r) {
      const __m512bh a = (__m512bh)_mm512_set1_epi32(int(colb[size_t(p0 + r) * K2 + k2]));
      acc[r][0] = _mm512_dpbf16_ps(acc[r][0], a, w0);
      acc[r][1] = _mm512_dpbf16_ps(acc[r][1], a, w1);
    }
  }
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i idx0 = _mm512_mullo_epi32(_mm512_add_epi32(lane, _mm512_set1_epi32(n0)), _mm512_set1_epi32(P));
  const __m512i idx1 = _mm512_mullo_epi32(_mm512_add_epi32(lane, _mm512_set1_epi32(n0 + 16)), _mm512_set1_epi32(P));
  const __mmask16 m0 = mask16(n_valid), m1 = mask16(n_valid - 16);
  const __m512 b0 = _mm512_maskz_loadu_ps(m0, bias + n0), b1 = _mm512_maskz_loadu_ps(m1, bias + n0 + 16);
  const __m512 s0 = _mm512_maskz_loadu_ps(m0, slope + n0), s1 = _mm512_maskz_loadu_ps(m1, slope + n0 + 16);
  for (int r = 0; r < MR; ++r) {
    _mm512_mask_i32scatter_ps(y + p0 + r, m0, idx0, prelu_bias(acc[r][0], b0, s0), 4);
    _mm512_mask_i32scatter_ps(y + p0 + r, m1, idx1, prelu_bias(acc[r][1], b1, s1), 4);
  }
}
}  // namespace

void conv2d_cm_bf16_avx512(const ConvShape& s, const uint32_t* colb, const uint32_t* packed, const float* bias,
                           const float* slope, float* y, int item_begin, int item_end) {
  const int K2 = (s.K() + 1) / 2, P = s.P(), ntiles = (P + 11) / 12;
  for (int pn = item_begin; pn < item_end; ++pn) {
    const int n0 = pn * kConvCmChannels, n_valid = imin(kConvCmChannels, s.out_channels - n0);
    const uint32_t* w = packed + size_t(pn) * K2 * kConvCmChannels;
    for (int t = 0; t < ntiles; ++t) {
      const int p0 = int(int64_t(P) * t / ntiles), p1 = int(int64_t(P) * (t + 1) / ntiles);
      switch (p1 - p0) {
#define DPMT_CMB_CASE(n) \
  case n:                \
    cm_tile_bf16<n>(K2, colb, w, bias, slope, y, P, p0, n0, n_valid); \
    break;
        DPMT_CMB_CASE(1) DPMT_CMB_CASE(2) DPMT_CMB_CASE(3) DPMT_CMB_CASE(4) DPMT_CMB_CASE(5) DPMT_CMB_CASE(6)
        DPMT_CMB_CASE(7) DPMT_CMB_CASE(8) DPMT_CMB_CASE(9) DPMT_CMB_CASE(10) DPMT_CMB_CASE(11) DPMT_CMB_CASE(12)
#undef DPMT_CMB_CASE
        default: break;
      }
    }
  }
}

// ---------------------------------------------------------------- matrix-vector
size_t matvec_bf16_row_words(int cols) { return size_t((cols + 1) / 2); }

void matvec_bf16_pack(const float* W, int rows, int cols, uint32_t* packed) {
  const int C2 = (cols + 1) / 2;
  for (int r = 0; r < rows; ++r)
    for (int c2 = 0; c2 < C2; ++c2)
      packed[size_t(r) * C2 + c2] =
          bf16_pair(W[size_t(r) * cols + 2 * c2], 2 * c2 + 1 < cols ? W[size_t(r) * cols + 2 * c2 + 1] : 0.f);
}

void matvec_bf16_convert_x(const float* x, int cols, uint32_t* xb) {
  const int C2 = (cols + 1) / 2;
  for (int c = 0; c < cols; c += 32) {
    const __m512 lo = _mm512_maskz_loadu_ps(mask16(cols - c), x + c);
    const __m512 hi = _mm512_maskz_loadu_ps(mask16(cols - c - 16), x + c + 16);
    _mm512_mask_storeu_epi32(xb + c / 2, mask16(C2 - c / 2), (__m512i)_mm512_cvtne2ps_pbh(hi, lo));
  }
}

void matvec_bf16_avx512(const uint32_t* Wb, int cols, const uint32_t* xb, const float* bias, float* y,
                        int row_begin, int row_end, bool reverse) {
  const int C2 = (cols + 1) / 2, full = C2 & ~15;
  const __mmask16 tail = mask16(C2 - full);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(C2) * sizeof(uint32_t))) * (reverse ? -1 : 1);
  auto group = [&](int r) {
    const uint32_t* w0 = Wb + size_t(r) * C2;
    __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 16) {
      prefetch_ahead(w0 + c, pf);
      prefetch_ahead(w0 + C2 + c, pf);
      prefetch_ahead(w0 + 2 * size_t(C2) + c, pf);
      prefetch_ahead(w0 + 3 * size_t(C2) + c, pf);
      const __m512bh xv = (__m512bh)_mm512_loadu_si512(xb + c);
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_loadu_si512(w0 + c), xv);
      a1 = _mm512_dpbf16_ps(a1, (__m512bh)_mm512_loadu_si512(w0 + C2 + c), xv);
      a2 = _mm512_dpbf16_ps(a2, (__m512bh)_mm512_loadu_si512(w0 + 2 * size_t(C2) + c), xv);
      a3 = _mm512_dpbf16_ps(a3, (__m512bh)_mm512_loadu_si512(w0 + 3 * size_t(C2) + c), xv);
    }
    if (tail) {
      const __m512bh xv = (__m512bh)_mm512_maskz_loadu_epi32(tail, xb + full);
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + full), xv);
      a1 = _mm512_dpbf16_ps(a1, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + C2 + full), xv);
      a2 = _mm512_dpbf16_ps(a2, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + 2 * size_t(C2) + full), xv);
      a3 = _mm512_dpbf16_ps(a3, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + 3 * size_t(C2) + full), xv);
    }
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
    y[r + 1] = _mm512_reduce_add_ps(a1) + (bias ? bias[r + 1] : 0.f);
    y[r + 2] = _mm512_reduce_add_ps(a2) + (bias ? bias[r + 2] : 0.f);
    y[r + 3] = _mm512_reduce_add_ps(a3) + (bias ? bias[r + 3] : 0.f);
  };
  auto single = [&](int r) {
    const uint32_t* w0 = Wb + size_t(r) * C2;
    __m512 a0 = _mm512_setzero_ps();
    for (int c = 0; c < full; c += 16)
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_loadu_si512(w0 + c), (__m512bh)_mm512_loadu_si512(xb + c));
    if (tail)
      a0 = _mm512_dpbf16_ps(a0, (__m512bh)_mm512_maskz_loadu_epi32(tail, w0 + full),
                            (__m512bh)_mm512_maskz_loadu_epi32(tail, xb + full));
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

void matmat_bf16_avx512(const uint32_t* Wb, int cols, const uint32_t* XB, size_t ldx, int nx, const float* bias,
                        float* Y, size_t ldy, int row_begin, int row_end) {
  const int C2 = (cols + 1) / 2, full = C2 & ~15;
  const __mmask16 tail = mask16(C2 - full);
  constexpr int G = 8;
  for (int r = row_begin; r < row_end; ++r) {
    const uint32_t* w = Wb + size_t(r) * C2;
    for (int j0 = 0; j0 < nx; j0 += G) {
      const int g = imin(G, nx - j0);
      __m512 a[G];
      for (int j = 0; j < G; ++j) a[j] = _mm512_setzero_ps();
      for (int c = 0; c < full; c += 16) {
        const __m512bh wv = (__m512bh)_mm512_loadu_si512(w + c);
        for (int j = 0; j < g; ++j)
          a[j] = _mm512_dpbf16_ps(a[j], wv, (__m512bh)_mm512_loadu_si512(XB + (j0 + j) * ldx + c));
      }
      if (tail) {
        const __m512bh wv = (__m512bh)_mm512_maskz_loadu_epi32(tail, w + full);
        for (int j = 0; j < g; ++j)
          a[j] = _mm512_dpbf16_ps(a[j], wv, (__m512bh)_mm512_maskz_loadu_epi32(tail, XB + (j0 + j) * ldx + full));
      }
      for (int j = 0; j < g; ++j) Y[(j0 + j) * ldy + r] = _mm512_reduce_add_ps(a[j]) + (bias ? bias[r] : 0.f);
    }
  }
}

}  // namespace dpmt::kernels

// ---------------------------------------------------------------- direct conv (bf16 channel pairs)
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

// Channels c, c+1 (c even) read as fp32 (copied or pooled), written as one bf16 pair per pixel.
void relayout_pairs_bf16_avx512(int channels, int h, int w, bool pool, const float* x, const Strided& xs,
                                uint32_t* y, const Strided& ys, int c_begin, int c_end) {
  const int oh = pool ? h / 2 : h, ow = pool ? w / 2 : w;
  // 16 output pixels of channel c at output row oy, columns j.. (zero for a missing channel)
  auto load = [&](int c, int oy, int j) -> __m512 {
    if (c >= channels) return _mm512_setzero_ps();
    const float* base = x + xs.offset + size_t(c) * xs.plane;
    if (!pool) return _mm512_maskz_loadu_ps(mask16(ow - j), base + size_t(oy) * xs.row + j);
    const float* r0 = base + size_t(2 * oy) * xs.row + 2 * j;
    return pool16(r0, r0 + xs.row, ow - j);
  };
  for (int c = c_begin & ~1; c < c_end; c += 2)
    for (int oy = 0; oy < oh; ++oy) {
      uint32_t* dst = y + ys.offset + size_t(c / 2) * ys.plane + size_t(oy) * ys.row;
      for (int j = 0; j < ow; j += 16)
        _mm512_mask_storeu_epi32(dst + j, mask16(ow - j), pair_rows(load(c, oy, j), load(c + 1, oy, j)));
    }
}

}  // namespace dpmt::kernels
