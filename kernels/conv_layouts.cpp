// SPDX-License-Identifier: Apache-2.0
// The layouts of the optimised convolution kernels, shared by every instruction set: the direct
// kernel's padded geometry and work items, the im2col pixel tile, the weight panels and the
// channel-major kernel's shapes. Plain C++, compiled without instruction-set flags, so any
// kernel table may call it on any CPU.
#include <algorithm>
#include <cmath>
#include <cstring>

#include "bf16_scalar.h"
#include "conv_layout_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {
inline size_t round16(size_t n) { return (n + 15) / 16 * 16; }
inline int wide_pixels(const ConvShape& s) { return s.out_h * (s.out_w + s.kernel - 1); }
inline int direct_tiles(const ConvShape& s) { return (wide_pixels(s) + 31) / 32; }
// Layers with few tiles are split over output-channel chunks too, so both threads find work.
inline int direct_chunks(const ConvShape& s) {
  const int t = direct_tiles(s);
  return t >= 8 ? 1 : imin(panels_of(s), (16 + t - 1) / t);
}

inline int imax(int a, int b) { return a > b ? a : b; }
inline int floor_div(int a, int b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }
inline int ceil_div(int a, int b) { return -floor_div(-a, b); }

}  // namespace

DirectGeom conv_direct_geom(const ConvShape& s) {
  DirectGeom g;
  g.Wp = s.out_w + s.kernel - 1;
  g.Hp = s.out_h + s.kernel - 1;
  g.in_plane = round16(size_t(g.Hp) * g.Wp);
  g.out_plane = round16(size_t(wide_pixels(s)));
  return g;
}

bool conv_direct_applicable(const ConvShape& s) {
  const DirectGeom g = conv_direct_geom(s);
  return s.stride == 1 && s.kernel <= 33 && g.Wp >= s.in_w + s.pad_left && g.Hp >= s.in_h + s.pad_top &&
         s.pad_left >= 0 && s.pad_top >= 0;
}

int conv_direct_work_items(const ConvShape& s) { return direct_tiles(s) * direct_chunks(s); }
int conv_direct_chunks(const ConvShape& s) { return direct_chunks(s); }

// col[k][j] = input pixel feeding output pixel p0 + j through kernel tap k (zero padded).
void conv_pixel_tiles_im2col_tile(const ConvShape& s, const float* x, int p0, float* col) {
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

size_t conv_pixel_tiles_packed_weight_floats(const ConvShape& s) {
  return static_cast<size_t>(panels_of(s)) * kConvPanelRows * s.K();
}

void conv_pixel_tiles_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  pack_panels(s, weight, packed, kConvPanelRows);
}

bool conv_channel_major_applicable(const ConvShape& s) {
  return s.P() <= kConvCmMaxPixels && s.out_channels % 16 == 0 && s.kernel <= kConvCmMaxKernel;
}

size_t conv_channel_major_packed_weight_floats(const ConvShape& s) {
  const int panels_cm = (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
  return size_t(panels_cm) * kConvCmChannels * size_t(s.K());
}

void conv_channel_major_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  pack_panels(s, weight, packed, kConvCmChannels);
}

size_t conv_channel_major_col_floats(const ConvShape& s) { return size_t(s.P()) * size_t(s.K()); }


// The bf16 matrix layout (matvec_avx512_bf16.cpp): plain C++, so packing runs on any CPU.
size_t matvec_bf16_row_words(int cols) { return size_t((cols + 1) / 2); }

void matvec_bf16_pack(const float* W, int rows, int cols, uint32_t* packed) {
  const int C2 = (cols + 1) / 2;
  for (int r = 0; r < rows; ++r)
    for (int c2 = 0; c2 < C2; ++c2)
      packed[size_t(r) * C2 + c2] =
          bf16_pair(W[size_t(r) * cols + 2 * c2], 2 * c2 + 1 < cols ? W[size_t(r) * cols + 2 * c2 + 1] : 0.f);
}

void matvec_w16_pack(const float* W, size_t n, uint16_t* packed) {
  for (size_t i = 0; i < n; ++i) packed[i] = float_to_bf16(W[i]);
}

void matvec_w8_pack(const float* W, int rows, int cols, int8_t* q, float* scale) {
  for (int r = 0; r < rows; ++r) {
    const float* w = W + size_t(r) * cols;
    float m = 0.f;
    for (int c = 0; c < cols; ++c) m = std::max(m, std::fabs(w[c]));
    const float s = m / 127.f;
    scale[r] = s;
    int8_t* qr = q + size_t(r) * cols;
    for (int c = 0; c < cols; ++c) {
      // |w / s| <= 127 up to rounding; the clamp keeps a rounded 127.00001 in range
      const double v = s > 0.f ? std::nearbyint(double(w[c]) / double(s)) : 0.0;
      qr[c] = int8_t(std::max(-127.0, std::min(127.0, v)));
    }
  }
}

void conv_channel_major_im2col_ref(const ConvShape& s, const float* x, float* col) {
  const int kk = s.kernel, K = s.K();
  const size_t plane = size_t(s.in_h) * s.in_w;
  float* dst = col;
  for (int oy = 0; oy < s.out_h; ++oy)
    for (int ox = 0; ox < s.out_w; ++ox)
      for (int ci = 0; ci < s.in_channels; ++ci)
        for (int ky = 0; ky < kk; ++ky) {
          const int iy = oy * s.stride - s.pad_top + ky;
          for (int kx = 0; kx < kk; ++kx, ++dst) {
            const int ix = ox * s.stride - s.pad_left + kx;
            *dst = (iy >= 0 && iy < s.in_h && ix >= 0 && ix < s.in_w) ? x[ci * plane + size_t(iy) * s.in_w + ix] : 0.f;
          }
        }
  (void)K;
}

}  // namespace dpmt::kernels
