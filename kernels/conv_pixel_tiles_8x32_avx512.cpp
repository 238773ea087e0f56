// Convolution as im2col pixel tiles (conv_tile_pixels wide) times packed weight panels: 8 output
// channels x 32 pixels per microkernel step, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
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

}  // namespace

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

}  // namespace dpmt::kernels
