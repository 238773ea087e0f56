// The reference convolution + bias + PReLU (any shape; NCHW, weights [out][in][k][k]).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where AVX-512 is missing (or DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

void conv2d_f32_ref(const ConvShape& s, const float* x, const float* weight, const float* bias,
                    const float* slope, float* y) {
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
              acc += weight[((n * s.in_channels + ci) * k + ky) * k + kx] *
                     x[(ci * s.in_h + iy) * s.in_w + ix];
            }
          }
        }
        acc += bias[n];
        y[(n * s.out_h + oy) * s.out_w + ox] = acc >= 0.f ? acc : acc * slope[n];
      }
    }
  }
}

}  // namespace dpmt::kernels
