// Channel-major convolution for layers of few pixels: a pixel-major im2col of the whole layer,
// then tiles of up to 12 pixels x 32 output channels, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

bool conv2d_cm_applicable(const ConvShape& s) {
  return s.P() <= kConvCmMaxPixels && s.out_channels % 16 == 0 && s.kernel <= kConvCmMaxKernel;
}

size_t conv2d_cm_packed_weight_floats(const ConvShape& s) {
  const int panels_cm = (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
  return size_t(panels_cm) * kConvCmChannels * size_t(s.K());
}

void conv2d_cm_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  pack_panels(s, weight, packed, kConvCmChannels);
}

size_t conv2d_cm_col_floats(const ConvShape& s) { return size_t(s.P()) * size_t(s.K()); }

void conv2d_cm_im2col(const ConvShape& s, const float* x, float* col) {
  // Each pixel's taps read the same offsets in every input channel: computed once per pixel
  // (-1 for padding), so the copy has no bounds tests (bench/README.md).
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

}  // namespace dpmt::kernels
