// SPDX-License-Identifier: Apache-2.0
// The phase split (space to depth) that turns a strided convolution into a stride-1 one: the
// split's shape and weights (at load) and the split of an input (on the push path, every
// instruction set; plain C++).
#include <algorithm>
#include <cmath>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

ConvShape conv_phase_split_shape(const ConvShape& s) {
  ConvShape p = s;
  const int kp = (s.kernel + s.stride - 1) / s.stride;
  p.in_channels = s.in_channels * s.stride * s.stride;
  p.kernel = kp;
  p.stride = 1;
  p.pad_top = p.pad_left = 0;
  p.in_h = s.out_h + kp - 1;
  p.in_w = s.out_w + kp - 1;
  return p;
}

void conv_phase_split_weights(const ConvShape& s, const float* weight, float* pw) {
  const int st = s.stride, k = s.kernel, kp = (k + st - 1) / st, cp = s.in_channels * st * st;
  for (int n = 0; n < s.out_channels; ++n)
    for (int ci = 0; ci < s.in_channels; ++ci)
      for (int a = 0; a < st; ++a)
        for (int b = 0; b < st; ++b)
          for (int u = 0; u < kp; ++u)
            for (int v = 0; v < kp; ++v) {
              const int ky = st * u + a, kx = st * v + b, c = (ci * st + a) * st + b;
              pw[((size_t(n) * cp + c) * kp + u) * kp + v] =
                  (ky < k && kx < k) ? weight[((size_t(n) * s.in_channels + ci) * k + ky) * k + kx] : 0.f;
            }
}

void space_to_depth_f32(const ConvShape& s, const float* x, void* yv, const Strided& ys, int c_begin, int c_end) {
  const ConvShape p = conv_phase_split_shape(s);
  const int st = s.stride;
  // One output row of phase channel c into row[0, p.in_w).
  auto phase_row = [&](int c, int i, float* row) {
    const int ci = c / (st * st), a = (c / st) % st, b = c % st;
    const int r = st * i + a - s.pad_top;
    if (c >= p.in_channels || r < 0 || r >= s.in_h) {
      for (int j = 0; j < p.in_w; ++j) row[j] = 0.f;
      return;
    }
    const float* src = x + (size_t(ci) * s.in_h + r) * s.in_w;
    for (int j = 0; j < p.in_w; ++j) {
      const int col = st * j + b - s.pad_left;
      row[j] = (col >= 0 && col < s.in_w) ? src[col] : 0.f;
    }
  };
  if (!ys.pairs) {
    float* y = static_cast<float*>(yv);
    for (int c = c_begin; c < c_end; ++c)
      for (int i = 0; i < p.in_h; ++i) phase_row(c, i, y + ys.offset + size_t(c) * ys.plane + size_t(i) * ys.row);
    return;
  }
  uint32_t* y = static_cast<uint32_t*>(yv);
  float lo[1024], hi[1024];  // p.in_w <= Limits::kMaxInputSize / 1 + kernel
  for (int c = c_begin & ~1; c < c_end; c += 2)
    for (int i = 0; i < p.in_h; ++i) {
      phase_row(c, i, lo);
      phase_row(c + 1, i, hi);
      uint32_t* dst = y + ys.offset + size_t(c / 2) * ys.plane + size_t(i) * ys.row;
      for (int j = 0; j < p.in_w; ++j) dst[j] = bf16_pair(lo[j], hi[j]);
    }
}

}  // namespace dpmt::kernels
