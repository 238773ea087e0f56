// SPDX-License-Identifier: Apache-2.0
// The reference convolution + bias + PReLU (any shape; NCHW, weights [out][in][k][k]).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where no vector instruction set does (or with DPMT_ISA=reference, DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>
#include <cstring>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {

// The reference convolution; `Round` applied to every weight and input value.
template <typename Round>
void conv_reference_impl(const ConvShape& s, const float* x, const float* weight, const float* bias, const float* slope,
                     float* y, Round round) {
  const int k = s.kernel;
  for (int n = 0; n < s.out_channels; ++n) {
    for (int oy = 0; oy < s.out_h; ++oy) {
      for (int ox = 0; ox < s.out_w; ++ox) {
        float acc = 0.f;
        for (int ci = 0; ci < s.in_channels; ++ci) {
          for (int ky = 0; ky < k; ++ky) {
            const int iy = oy * s.stride - s.pad_top + ky;
            if (iy < 0 || iy >= s.in_h) continue;
            for (int kx = 0; kx < k; ++kx) {
              const int ix = ox * s.stride - s.pad_left + kx;
              if (ix < 0 || ix >= s.in_w) continue;
              acc += round(weight[((n * s.in_channels + ci) * k + ky) * k + kx]) *
                     round(x[(ci * s.in_h + iy) * s.in_w + ix]);
            }
          }
        }
        acc += bias[n];
        y[(n * s.out_h + oy) * s.out_w + ox] = acc >= 0.f ? acc : acc * slope[n];
      }
    }
  }
}

}  // namespace

void conv_reference_f32(const ConvShape& s, const float* x, const float* weight, const float* bias,
                    const float* slope, float* y) {
  conv_reference_impl(s, x, weight, bias, slope, y, [](float v) { return v; });
}

void conv_reference_bf16(const ConvShape& s, const float* x, const float* weight, const float* bias,
                     const float* slope, float* y) {
  conv_reference_impl(s, x, weight, bias, slope, y, round_to_bf16);
}

size_t conv_winograd_bf16_ref_scratch_floats(const ConvShape& s) {
  const size_t TH = size_t(s.out_h + 1) / 2, TW = size_t(s.out_w + 1) / 2;
  return size_t(s.out_channels) * s.in_channels * 16 + TH * TW * s.in_channels * 16;
}

void conv_winograd_bf16_ref(const ConvShape& s, const float* x, const float* w, const float* b, const float* sl,
                          float* y, float* scratch) {
  const double G[4][3] = {{1, 0, 0}, {0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0, 0, 1}};
  const int cin = s.in_channels, TH = (s.out_h + 1) / 2, TW = (s.out_w + 1) / 2;
  float* U = scratch;                                    // transformed weights, [co][ci][16]
  float* V = scratch + size_t(s.out_channels) * cin * 16;  // transformed patches, [tile][ci][16]
  for (int co = 0; co < s.out_channels; ++co)
    for (int ci = 0; ci < cin; ++ci) {
      const float* gk = w + (size_t(co) * cin + ci) * 9;
      for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) {
          double u = 0;
          for (int a = 0; a < 3; ++a)
            for (int c = 0; c < 3; ++c) u += G[i][a] * double(gk[a * 3 + c]) * G[j][c];
          U[(size_t(co) * cin + ci) * 16 + 4 * i + j] = round_to_bf16(float(u));
        }
    }
  auto at = [&](int ci, int r, int c) {  // zero-padded, bf16-rounded input
    const int iy = r - s.pad_top, ix = c - s.pad_left;
    if (iy < 0 || ix < 0 || iy >= s.in_h || ix >= s.in_w) return 0.f;
    return round_to_bf16(x[(size_t(ci) * s.in_h + iy) * s.in_w + ix]);
  };
  for (int ty = 0; ty < TH; ++ty)
    for (int tx = 0; tx < TW; ++tx)
      for (int ci = 0; ci < cin; ++ci) {
        float h[4][4];
        for (int r = 0; r < 4; ++r) {
          float dd[4];
          for (int c = 0; c < 4; ++c) dd[c] = at(ci, 2 * ty + r, 2 * tx + c);
          h[r][0] = dd[0] - dd[2], h[r][1] = dd[1] + dd[2], h[r][2] = dd[2] - dd[1], h[r][3] = dd[1] - dd[3];
        }
        float* v = &V[((size_t(ty) * TW + tx) * cin + ci) * 16];
        for (int j = 0; j < 4; ++j) {
          v[0 + j] = round_to_bf16(h[0][j] - h[2][j]);
          v[4 + j] = round_to_bf16(h[1][j] + h[2][j]);
          v[8 + j] = round_to_bf16(h[2][j] - h[1][j]);
          v[12 + j] = round_to_bf16(h[1][j] - h[3][j]);
        }
      }
  for (int co = 0; co < s.out_channels; ++co)
    for (int ty = 0; ty < TH; ++ty)
      for (int tx = 0; tx < TW; ++tx) {
        float m[16] = {};
        for (int ci = 0; ci < cin; ++ci)
          for (int k = 0; k < 16; ++k)
            m[k] += U[(size_t(co) * cin + ci) * 16 + k] * V[((size_t(ty) * TW + tx) * cin + ci) * 16 + k];
        float t[2][4];
        for (int j = 0; j < 4; ++j) {
          t[0][j] = m[j] + m[4 + j] + m[8 + j];
          t[1][j] = m[4 + j] - m[8 + j] - m[12 + j];
        }
        for (int a = 0; a < 2; ++a)
          for (int c = 0; c < 2; ++c) {
            const int oy = 2 * ty + a, ox = 2 * tx + c;
            if (oy >= s.out_h || ox >= s.out_w) continue;
            float o = (c == 0 ? t[a][0] + t[a][1] + t[a][2] : t[a][1] - t[a][2] - t[a][3]) + b[co];
            if (o < 0) o *= sl[co];
            y[(size_t(co) * s.out_h + oy) * s.out_w + ox] = o;
          }
      }
}

}  // namespace dpmt::kernels
