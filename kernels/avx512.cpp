// AVX-512 kernels. This file is compiled with AVX-512 flags and only called after
// cpu_has_avx512() said yes. It uses no std:: templates, so no AVX-512 instantiation can leak
// into the rest of the program through the linker.
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {
inline int imax(int a, int b) { return a > b ? a : b; }
inline int floor_div(int a, int b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }
inline int ceil_div(int a, int b) { return -floor_div(-a, b); }

}  // namespace

// col[k][j] = input pixel feeding output pixel p0 + j through kernel tap k (zero padded).
void conv2d_f32_im2col_tile(const ConvShape& s, const float* x, int p0, float* col) {
  const int kk = s.kernel, P = s.P(), K = s.K();
  for (int k = 0; k < K; ++k) {
    const int ci = k / (kk * kk), ky = (k / kk) % kk, kx = k % kk;
    float* dst = col + static_cast<size_t>(k) * conv_tile_pixels(s);
    int j = 0, p = p0;
    while (j < conv_tile_pixels(s)) {
      if (p >= P) {
        std::memset(dst + j, 0, sizeof(float) * (conv_tile_pixels(s) - j));
        break;
      }
      const int oy = p / s.out_w, ox = p % s.out_w;
      const int seg = imin(s.out_w - ox, conv_tile_pixels(s) - j);
      const int iy = oy * s.stride - s.pad_top + ky;
      float* d = dst + j;
      if (iy < 0 || iy >= s.in_h) {
        std::memset(d, 0, sizeof(float) * seg);
      } else {
        const float* src = x + (static_cast<size_t>(ci) * s.in_h + iy) * s.in_w;
        const int base = ox * s.stride - s.pad_left + kx;  // input column of t = 0
        const int lo = imin(seg, imax(0, ceil_div(-base, s.stride)));
        const int hi = imax(lo, imin(seg, floor_div(s.in_w - 1 - base, s.stride) + 1));
        for (int t = 0; t < lo; ++t) d[t] = 0.f;
        if (s.stride == 1) {
          std::memcpy(d + lo, src + base + lo, sizeof(float) * (hi - lo));
        } else {
          for (int t = lo; t < hi; ++t) d[t] = src[base + t * s.stride];
        }
        for (int t = hi; t < seg; ++t) d[t] = 0.f;
      }
      j += seg;
      p += seg;
    }
  }
}

namespace {

// 8 output channels x 32 pixels, accumulated over all K taps, then bias + PReLU and store.
void microkernel_8x32(int K, int tp, const float* a, const float* col, int rows, const float* bias,
                      const float* slope, float* y, int P, int p) {
  __m512 acc[kConvPanelRows][2];
  for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k = 0; k < K; ++k) {
    const __m512 c0 = _mm512_loadu_ps(col + static_cast<size_t>(k) * tp);
    const __m512 c1 = _mm512_loadu_ps(col + static_cast<size_t>(k) * tp + 16);
    const float* ak = a + static_cast<size_t>(k) * kConvPanelRows;
#pragma GCC unroll 8
    for (int r = 0; r < kConvPanelRows; ++r) {
      const __m512 w = _mm512_set1_ps(ak[r]);
      acc[r][0] = _mm512_fmadd_ps(w, c0, acc[r][0]);
      acc[r][1] = _mm512_fmadd_ps(w, c1, acc[r][1]);
    }
  }
  store_tile_8x32(acc, rows, bias, slope, y + p, size_t(P), P - p);
}
// exp(x) = 2^n * e^r, n = round(x / ln 2), |r| <= ln2 / 2; degree-7 Taylor polynomial for e^r
// (relative error below 1e-7 on that interval), 2^n applied exactly by vscalefps.
inline __m512 exp_ps(__m512 x) {
  x = _mm512_max_ps(_mm512_min_ps(x, _mm512_set1_ps(88.0f)), _mm512_set1_ps(-88.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);  // ln2 split hi/lo
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.f / 5040.f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 720.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 120.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 24.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 6.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  return _mm512_scalef_ps(p, n);
}

inline __m512 sigmoid_ps(__m512 x) {
  const __m512 one = _mm512_set1_ps(1.f);
  return _mm512_div_ps(one, _mm512_add_ps(one, exp_ps(_mm512_sub_ps(_mm512_setzero_ps(), x))));
}

// tanh(x) = sign(x) * (1 - e) / (1 + e), e = exp(-2|x|): no cancellation for large |x|, and
// for small |x| the absolute error stays near 1e-7.
inline __m512 tanh_ps(__m512 x) {
  const __m512 ax = _mm512_abs_ps(x);
  const __m512 e = exp_ps(_mm512_mul_ps(ax, _mm512_set1_ps(-2.f)));
  const __m512 one = _mm512_set1_ps(1.f);
  const __m512 t = _mm512_div_ps(_mm512_sub_ps(one, e), _mm512_add_ps(one, e));
  const __mmask16 neg = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ);
  return _mm512_mask_sub_ps(t, neg, _mm512_setzero_ps(), t);
}

inline __m512 gate_ps(__m512 x, Gate g) {
  if (g == Gate::hard_sigmoid)
    return _mm512_min_ps(_mm512_set1_ps(1.f),
                         _mm512_max_ps(_mm512_setzero_ps(),
                                       _mm512_fmadd_ps(x, _mm512_set1_ps(0.2f), _mm512_set1_ps(0.5f))));
  return sigmoid_ps(x);
}

}  // namespace

void lstm_pointwise_f32_avx512(int n, int stride, const float* gates, Gate gate, float* c, float* h) {
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = mask16(n - j);
    const __m512 i = gate_ps(_mm512_maskz_loadu_ps(m, gates + j), gate);
    const __m512 f = gate_ps(_mm512_maskz_loadu_ps(m, gates + stride + j), gate);
    const __m512 g = tanh_ps(_mm512_maskz_loadu_ps(m, gates + 2 * stride + j));
    const __m512 o = gate_ps(_mm512_maskz_loadu_ps(m, gates + 3 * stride + j), gate);
    const __m512 cn = _mm512_fmadd_ps(f, _mm512_maskz_loadu_ps(m, c + j), _mm512_mul_ps(i, g));
    _mm512_mask_storeu_ps(c + j, m, cn);
    _mm512_mask_storeu_ps(h + j, m, _mm512_mul_ps(o, tanh_ps(cn)));
  }
}

void lstm_input_add_f32_avx512(int rows, int in, const float* w_t, const float* bias, const float* x,
                               float* gates, int r0, int r1) {
  for (int r = r0; r < r1; r += 16) {
    const __mmask16 m = mask16(r1 - r);
    __m512 acc = _mm512_maskz_loadu_ps(m, bias + r);
    // Rounded multiply, then rounded add, as the reference does. The explicit-rounding forms
    // keep the compiler from contracting them into a fused multiply-add (-mfma here).
    constexpr int kRn = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;
    for (int i = 0; i < in; ++i) {
      const __m512 p = _mm512_mul_round_ps(_mm512_maskz_loadu_ps(m, w_t + size_t(i) * rows + r), _mm512_set1_ps(x[i]), kRn);
      acc = _mm512_add_round_ps(acc, p, kRn);
    }
    _mm512_mask_storeu_ps(gates + r, m, _mm512_add_round_ps(_mm512_maskz_loadu_ps(m, gates + r), acc, kRn));
  }
}

void tanh_f32_avx512(float* x, int n) {
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = mask16(n - j);
    _mm512_mask_storeu_ps(x + j, m, tanh_ps(_mm512_maskz_loadu_ps(m, x + j)));
  }
}

bool conv2d_cm_applicable(const ConvShape& s) {
  return s.P() <= kConvCmMaxPixels && s.out_channels % 16 == 0 && s.kernel <= kConvCmMaxKernel;
}

size_t conv2d_cm_packed_weight_floats(const ConvShape& s) {
  const int panels_cm = (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
  return size_t(panels_cm) * kConvCmChannels * size_t(s.K());
}

namespace {
// Output channels in panels of `width`: packed[panel][k][lane], zero beyond the layer.
void pack_panels(const ConvShape& s, const float* weight, float* packed, int width) {
  const int K = s.K(), np = (s.out_channels + width - 1) / width;
  for (int pn = 0; pn < np; ++pn)
    for (int k = 0; k < K; ++k)
      for (int j = 0; j < width; ++j) {
        const int n = pn * width + j;
        packed[(size_t(pn) * K + k) * width + j] = n < s.out_channels ? weight[size_t(n) * K + k] : 0.f;
      }
}
}  // namespace

void conv2d_cm_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  pack_panels(s, weight, packed, kConvCmChannels);
}

size_t conv2d_cm_col_floats(const ConvShape& s) { return size_t(s.P()) * size_t(s.K()); }

void conv2d_cm_im2col(const ConvShape& s, const float* x, float* col) {
  // Each pixel's taps read the same offsets in every input channel: computed once per pixel
  // (-1 for padding), so the copy has no bounds tests. (The paper's block 6: 9,216 values,
  // 10-14 us with the tests per value.)
  const int kk = s.kernel, taps = kk * kk, K = s.K();
  const size_t plane = size_t(s.in_h) * s.in_w;
  constexpr int kGatherTaps = 49;
  int off[kConvCmMaxKernel * kConvCmMaxKernel];  // kernel <= kConvCmMaxKernel (conv2d_cm_applicable)
  for (int oy = 0; oy < s.out_h; ++oy) {
    for (int ox = 0; ox < s.out_w; ++ox) {
      for (int ky = 0, t = 0; ky < kk; ++ky) {
        const int iy = oy * s.stride - s.pad_top + ky;
        for (int kx = 0; kx < kk; ++kx, ++t) {
          const int ix = ox * s.stride - s.pad_left + kx;
          off[t] = (iy >= 0 && iy < s.in_h && ix >= 0 && ix < s.in_w) ? iy * s.in_w + ix : -1;
        }
      }
      float* dst = col + size_t(oy * s.out_w + ox) * K;
      int ci = 0;
      if (taps <= kGatherTaps && plane * 16 < (size_t(1) << 31)) {
        // 16 channels at a time: their taps * 16 values are `taps` vectors, vector q holding
        // k = 16 q + lane of the block, that is channel k / taps, tap k % taps.
        __m512i idx[kGatherTaps];
        __mmask16 valid[kGatherTaps];
        for (int q = 0; q < taps; ++q) {
          alignas(64) int iv[16];
          __mmask16 m = 0;
          for (int lane = 0; lane < 16; ++lane) {
            const int k = 16 * q + lane, t = k % taps;
            iv[lane] = off[t] >= 0 ? int(size_t(k / taps) * plane) + off[t] : 0;
            if (off[t] >= 0) m = __mmask16(m | (1u << lane));
          }
          idx[q] = _mm512_load_si512(iv);
          valid[q] = m;
        }
        for (; ci + 16 <= s.in_channels; ci += 16, dst += 16 * taps) {
          const float* xc = x + size_t(ci) * plane;
          for (int q = 0; q < taps; ++q)
            _mm512_storeu_ps(dst + 16 * q, _mm512_mask_i32gather_ps(_mm512_setzero_ps(), valid[q], idx[q], xc, 4));
        }
      }
      for (; ci < s.in_channels; ++ci, dst += taps) {
        const float* xc = x + size_t(ci) * plane;
        for (int t = 0; t < taps; ++t) dst[t] = off[t] >= 0 ? xc[off[t]] : 0.f;
      }
    }
  }
}

int conv2d_cm_f32_avx512_work_items(const ConvShape& s) {
  return (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
}

namespace {
template <int MR>
void cm_tile(int K, const float* col, const float* w, __m512 b0, __m512 b1, __m512 s0, __m512 s1,
             float* y, int P, int p0, int n0, int n_valid) {
  __m512 acc[MR][2];
  for (int r = 0; r < MR; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int k = 0; k < K; ++k) {
    const __m512 w0 = _mm512_loadu_ps(w + size_t(k) * kConvCmChannels);
    const __m512 w1 = _mm512_loadu_ps(w + size_t(k) * kConvCmChannels + 16);
#pragma GCC unroll 12
    for (int r = 0; r < MR; ++r) {
      const __m512 a = _mm512_set1_ps(col[size_t(p0 + r) * K + k]);
      acc[r][0] = _mm512_fmadd_ps(a, w0, acc[r][0]);
      acc[r][1] = _mm512_fmadd_ps(a, w1, acc[r][1]);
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
}  // namespace

void conv2d_cm_f32_avx512(const ConvShape& s, const float* col, const float* packed, const float* bias,
                          const float* slope, float* y, int item_begin, int item_end) {
  const int K = s.K(), P = s.P();
  const int ntiles = (P + 11) / 12;
  for (int pn = item_begin; pn < item_end; ++pn) {
    const int n0 = pn * kConvCmChannels;
    const int n_valid = imin(kConvCmChannels, s.out_channels - n0);
    const __mmask16 bm0 = mask16(n_valid), bm1 = mask16(n_valid - 16);
    const __m512 b0 = _mm512_maskz_loadu_ps(bm0, bias + n0), b1 = _mm512_maskz_loadu_ps(bm1, bias + n0 + 16);
    const __m512 s0 = _mm512_maskz_loadu_ps(bm0, slope + n0), s1 = _mm512_maskz_loadu_ps(bm1, slope + n0 + 16);
    const float* w = packed + size_t(pn) * K * kConvCmChannels;
    for (int t = 0; t < ntiles; ++t) {
      // Even tiles: P pixels in ntiles tiles of at most 12.
      const int p0 = int(int64_t(P) * t / ntiles), p1 = int(int64_t(P) * (t + 1) / ntiles);
      switch (p1 - p0) {
#define DPMT_CM_CASE(n) \
  case n:               \
    cm_tile<n>(K, col, w, b0, b1, s0, s1, y, P, p0, n0, n_valid); \
    break;
        DPMT_CM_CASE(1) DPMT_CM_CASE(2) DPMT_CM_CASE(3) DPMT_CM_CASE(4) DPMT_CM_CASE(5) DPMT_CM_CASE(6)
        DPMT_CM_CASE(7) DPMT_CM_CASE(8) DPMT_CM_CASE(9) DPMT_CM_CASE(10) DPMT_CM_CASE(11) DPMT_CM_CASE(12)
#undef DPMT_CM_CASE
        default: break;
      }
    }
  }
}

size_t conv2d_packed_weight_floats(const ConvShape& s) {
  return static_cast<size_t>(panels_of(s)) * kConvPanelRows * s.K();
}

void conv2d_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  pack_panels(s, weight, packed, kConvPanelRows);
}

size_t conv2d_f32_avx512_scratch_floats(const ConvShape& s) {
  return static_cast<size_t>(s.K()) * conv_tile_pixels(s);
}

int conv2d_f32_avx512_work_items(const ConvShape& s) { return pixel_tiles(s) * pixel_tile_chunks(s); }

void conv2d_f32_avx512(const ConvShape& s, const float* x, const float* packed,
                       const float* bias, const float* slope, float* y, float* scratch,
                       int item_begin, int item_end) {
  const int K = s.K(), P = s.P(), np = panels_of(s), chunks = pixel_tile_chunks(s);
  const int per_chunk = (np + chunks - 1) / chunks;
  for (int item = item_begin; item < item_end; ++item) {
    const int tile = item / chunks, chunk = item % chunks;
    const int p0 = tile * conv_tile_pixels(s);
    conv2d_f32_im2col_tile(s, x, p0, scratch);
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      const int n0 = pn * kConvPanelRows;
      const int rows = imin(kConvPanelRows, s.out_channels - n0);
      const float* a = packed + static_cast<size_t>(pn) * K * kConvPanelRows;
      for (int j = 0; j < conv_tile_pixels(s) && p0 + j < P; j += 32) {
        microkernel_8x32(K, conv_tile_pixels(s), a, scratch + j, rows, bias + n0, slope + n0,
                         y + static_cast<size_t>(n0) * P, P, p0 + j);
      }
    }
  }
}

void matvec_f32_avx512(const float* W, int cols, const float* x, const float* bias, float* y,
                       int row_begin, int row_end, bool reverse) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols) * sizeof(float))) * (reverse ? -1 : 1);
  // Four rows r .. r + 3, prefetching the same columns of the next group in this direction.
  auto group = [&](int r) {
    const float* w0 = W + static_cast<size_t>(r) * cols;
    const float* w1 = w0 + cols;
    const float* w2 = w1 + cols;
    const float* w3 = w2 + cols;
    __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 16) {
      prefetch_ahead(w0 + c, pf);
      prefetch_ahead(w1 + c, pf);
      prefetch_ahead(w2 + c, pf);
      prefetch_ahead(w3 + c, pf);
      const __m512 xv = _mm512_loadu_ps(x + c);
      a0 = _mm512_fmadd_ps(_mm512_loadu_ps(w0 + c), xv, a0);
      a1 = _mm512_fmadd_ps(_mm512_loadu_ps(w1 + c), xv, a1);
      a2 = _mm512_fmadd_ps(_mm512_loadu_ps(w2 + c), xv, a2);
      a3 = _mm512_fmadd_ps(_mm512_loadu_ps(w3 + c), xv, a3);
    }
    if (tail) {
      const __m512 xv = _mm512_maskz_loadu_ps(tail, x + full);
      a0 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w0 + full), xv, a0);
      a1 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w1 + full), xv, a1);
      a2 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w2 + full), xv, a2);
      a3 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w3 + full), xv, a3);
    }
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
    y[r + 1] = _mm512_reduce_add_ps(a1) + (bias ? bias[r + 1] : 0.f);
    y[r + 2] = _mm512_reduce_add_ps(a2) + (bias ? bias[r + 2] : 0.f);
    y[r + 3] = _mm512_reduce_add_ps(a3) + (bias ? bias[r + 3] : 0.f);
  };
  // One row, with the same arithmetic as a row of a group.
  auto single = [&](int r) {
    const float* w0 = W + static_cast<size_t>(r) * cols;
    __m512 a0 = _mm512_setzero_ps();
    for (int c = 0; c < full; c += 16)
      a0 = _mm512_fmadd_ps(_mm512_loadu_ps(w0 + c), _mm512_loadu_ps(x + c), a0);
    if (tail)
      a0 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, w0 + full),
                           _mm512_maskz_loadu_ps(tail, x + full), a0);
    y[r] = _mm512_reduce_add_ps(a0) + (bias ? bias[r] : 0.f);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

void matmat_f32_avx512(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                       size_t ldy, int row_begin, int row_end) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  constexpr int G = 8;  // vectors per pass over a row
  for (int r = row_begin; r < row_end; ++r) {
    const float* w = W + static_cast<size_t>(r) * cols;
    for (int j0 = 0; j0 < nx; j0 += G) {
      const int g = imin(G, nx - j0);
      __m512 a[G];
      for (int j = 0; j < G; ++j) a[j] = _mm512_setzero_ps();
      for (int c = 0; c < full; c += 16) {
        const __m512 wv = _mm512_loadu_ps(w + c);
        for (int j = 0; j < g; ++j) a[j] = _mm512_fmadd_ps(wv, _mm512_loadu_ps(X + (j0 + j) * ldx + c), a[j]);
      }
      if (tail) {
        const __m512 wv = _mm512_maskz_loadu_ps(tail, w + full);
        for (int j = 0; j < g; ++j)
          a[j] = _mm512_fmadd_ps(wv, _mm512_maskz_loadu_ps(tail, X + (j0 + j) * ldx + full), a[j]);
      }
      for (int j = 0; j < g; ++j) Y[(j0 + j) * ldy + r] = _mm512_reduce_add_ps(a[j]) + (bias ? bias[r] : 0.f);
    }
  }
}

// ---------------------------------------------------------------- slice preprocessing
long slice_copy_check_f32_avx512(const float* src, int rows, int cols, long row_stride, float* dst,
                                 bool* all_zero) {
  __mmask16 nonzero = 0;
  for (int r = 0; r < rows; ++r) {
    const float* s = src + r * row_stride;
    float* d = dst + size_t(r) * cols;
    for (int c = 0; c < cols; c += 16) {
      const __mmask16 m = mask16(cols - c);
      const __m512 v = _mm512_maskz_loadu_ps(m, s + c);
      // NaN or infinity: exponent all ones
      const __mmask16 bad = _mm512_mask_fpclass_ps_mask(m, v, 0x01 | 0x08 | 0x10 | 0x80);
      if (bad) {
        *all_zero = false;
        return long(r) * cols + c + __builtin_ctz(unsigned(bad));
      }
      nonzero |= _mm512_mask_cmp_ps_mask(m, v, _mm512_setzero_ps(), _CMP_NEQ_UQ);
      _mm512_mask_storeu_ps(d + c, m, v);
    }
  }
  *all_zero = nonzero == 0;
  return -1;
}

namespace {
// The reference's combination of its eight partial sums (lane k = sum k), after adding the
// leftover elements to sum 0 one by one, as the reference does.
template <typename Tail>
inline double combine8(__m512d v, const Tail& tail) {
  alignas(64) double p[8];
  _mm512_store_pd(p, v);
  tail(p[0]);
  return ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]));
}
inline double sqrt_sd(double v) { return _mm_cvtsd_f64(_mm_sqrt_pd(_mm_set_sd(v))); }
}  // namespace

void mean_sd_f64_avx512(const float* x, size_t n, double* mean, double* sd) {
  __m512d acc = _mm512_setzero_pd();
  size_t i = 0;
  for (; i + 8 <= n; i += 8) acc = _mm512_add_pd(acc, _mm512_cvtps_pd(_mm256_loadu_ps(x + i)));
  const size_t body = i;
  const double m = combine8(acc, [&](double& p0) {
                     for (size_t j = body; j < n; ++j) p0 += x[j];
                   }) / double(n);
  const __m512d vm = _mm512_set1_pd(m);
  acc = _mm512_setzero_pd();
  for (i = 0; i < body; i += 8) {
    const __m512d d = _mm512_sub_pd(_mm512_cvtps_pd(_mm256_loadu_ps(x + i)), vm);
    acc = _mm512_add_pd(acc, _mm512_mul_pd(d, d));
  }
  const double sq = combine8(acc, [&](double& p0) {
    for (size_t j = body; j < n; ++j) p0 += (double(x[j]) - m) * (double(x[j]) - m);
  });
  *mean = m;
  *sd = sqrt_sd(sq / double(n));
}

void whiten_f32_avx512(float* x, size_t n, float mean, float inv) {
  const __m512 m = _mm512_set1_ps(mean), s = _mm512_set1_ps(inv);
  for (size_t i = 0; i < n; i += 16) {
    const __mmask16 k = mask16(int(n - i < 16 ? n - i : 16));
    _mm512_mask_storeu_ps(x + i, k, _mm512_mul_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(k, x + i), m), s));
  }
}

}  // namespace dpmt::kernels
